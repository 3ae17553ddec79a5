/* The compiled navigation core: the hot kernels of fusion.ekf.ErrorStateEkf and
 * fusion.yaw_gsf.YawGsf, written against the plain CPython C API (no numpy headers, no
 * binding library: the buffer protocol reads numpy arrays, so the extension builds with
 * nothing but a C compiler and Python.h). See fusion/navcore.py for the selection and
 * docs/compiled-core-choice.md for why this tool was chosen (measured against numba, Cython,
 * SymForce) and docs/benchmarks.md "Compiled core" for what it costs and saves.
 *
 * Every function here is the transcription of one Python reference function (named in its
 * comment); the Python one stays the reference and tests/test_navcore.py checks the two
 * agree. Scalar code keeps the reference's operation order and is built with
 * -ffp-contract=off (no fused multiply-add), so the scalar kernels (nominal integration,
 * the GPS yaw estimator's bank prediction) give the same bits as CPython's float
 * arithmetic and libm. The matrix kernels differ from numpy's BLAS only in summation order
 * (a few ulp; the test states the tolerance).
 *
 * Pure: no clock, no I/O, no global state. The GIL is held throughout: each call is a
 * few microseconds, less than releasing and re-taking it would cost.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define NMAX 24 /* error states at most (15 or 17 today) */
#define MMAX 6  /* rows of one measurement at most (3 today) */

/* ------------------------------------------------------------------ helpers */
static int get_f64(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0 ||
        view->len != n * 8) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd contiguous float64", what, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* n floats from a list or tuple of numbers, or from a contiguous float64 buffer */
static int get_vec(PyObject *obj, double *out, Py_ssize_t n, const char *what)
{
    if (PyList_Check(obj) || PyTuple_Check(obj)) {
        if (PySequence_Fast_GET_SIZE(obj) != n) {
            PyErr_Format(PyExc_ValueError, "%s: expected %zd values", what, n);
            return -1;
        }
        PyObject **items = PySequence_Fast_ITEMS(obj);
        for (Py_ssize_t i = 0; i < n; i++) {
            double x = PyFloat_AsDouble(items[i]);
            if (x == -1.0 && PyErr_Occurred())
                return -1;
            out[i] = x;
        }
        return 0;
    }
    Py_buffer v;
    if (get_f64(obj, &v, n, 0, what) < 0)
        return -1;
    memcpy(out, v.buf, (size_t)n * sizeof(double));
    PyBuffer_Release(&v);
    return 0;
}

/* Python's max(a, b) / min(a, b) for floats: the first argument unless the second is
 * strictly greater / smaller (so NaN propagates exactly as in the reference). */
static inline double py_max(double a, double b) { return (b > a) ? b : a; }
static inline double py_min(double a, double b) { return (b < a) ? b : a; }

static int list_get3(PyObject *lst, double *out, Py_ssize_t n)
{
    if (!PyList_Check(lst) || PyList_GET_SIZE(lst) != n) {
        PyErr_SetString(PyExc_TypeError, "expected a list of floats");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = PyFloat_AsDouble(PyList_GET_ITEM(lst, i));
        if (x == -1.0 && PyErr_Occurred())
            return -1;
        out[i] = x;
    }
    return 0;
}

static int list_set(PyObject *lst, const double *val, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(val[i]);
        if (f == NULL)
            return -1;
        PyList_SetItem(lst, i, f); /* steals f, drops the old item */
    }
    return 0;
}

/* ------------------------------------------------------------------ nominal step
 * fusion.ekf.integrate_nominal(p, v, q, wx, wy, wz, fx, fy, fz, g, dt) -> (fn, fe, fd)
 * p, v, q: lists, updated in place (Sola sec. 5.3.1). */
static PyObject *integrate_nominal(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "integrate_nominal takes 11 arguments");
        return NULL;
    }
    double p[3], v[3], q[4], a[8];
    if (list_get3(args[0], p, 3) < 0 || list_get3(args[1], v, 3) < 0 || list_get3(args[2], q, 4) < 0)
        return NULL;
    for (int i = 0; i < 8; i++) {
        a[i] = PyFloat_AsDouble(args[3 + i]);
        if (a[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double wx = a[0], wy = a[1], wz = a[2], fx = a[3], fy = a[4], fz = a[5], g = a[6], dt = a[7];
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    /* rotmat_from_quat */
    double ww = qw * qw, xx = qx * qx, yy = qy * qy, zz = qz * qz;
    double r0 = ww + xx - yy - zz, r1 = 2 * (qx * qy - qw * qz), r2 = 2 * (qx * qz + qw * qy);
    double r3 = 2 * (qx * qy + qw * qz), r4 = ww - xx + yy - zz, r5 = 2 * (qy * qz - qw * qx);
    double r6 = 2 * (qx * qz - qw * qy), r7 = 2 * (qy * qz + qw * qx), r8 = ww - xx - yy + zz;
    double fn = r0 * fx + r1 * fy + r2 * fz;
    double fe = r3 * fx + r4 * fy + r5 * fz;
    double fd = r6 * fx + r7 * fy + r8 * fz;
    double an = fn, ae = fe, ad = fd + g;
    double hdt2 = 0.5 * dt * dt;
    p[0] += v[0] * dt + an * hdt2;
    p[1] += v[1] * dt + ae * hdt2;
    p[2] += v[2] * dt + ad * hdt2;
    v[0] += an * dt;
    v[1] += ae * dt;
    v[2] += ad * dt;
    double ang = sqrt(wx * wx + wy * wy + wz * wz) * dt, s, c;
    if (ang > 1e-12) {
        s = sin(0.5 * ang) / ang * dt;
        c = cos(0.5 * ang);
    } else {
        s = 0.5 * dt;
        c = 1.0;
    }
    double dx = wx * s, dy = wy * s, dz = wz * s;
    double nw = qw * c - qx * dx - qy * dy - qz * dz;
    double nx = qw * dx + qx * c + qy * dz - qz * dy;
    double ny = qw * dy - qx * dz + qy * c + qz * dx;
    double nz = qw * dz + qx * dy - qy * dx + qz * c;
    double n = 1.0 / sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
    double qn[4] = {nw * n, nx * n, ny * n, nz * n};
    if (list_set(args[0], p, 3) < 0 || list_set(args[1], v, 3) < 0 || list_set(args[2], qn, 4) < 0)
        return NULL;
    return Py_BuildValue("(ddd)", fn, fe, fd);
}

/* ------------------------------------------------------------------ covariance
 * fusion.ekf.ErrorStateEkf.flush_covariance's P <- F P F' + Qd:
 * cov_propagate(P_in, P_out, n, q_list, fn, fe, fd, dt, sa2, sg2, swg2, swa2, swm2)
 * F as the reference builds it (I + the dp, dv, dtheta blocks), used row-sparse. */
static PyObject *cov_propagate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "cov_propagate takes 13 arguments");
        return NULL;
    }
    Py_ssize_t n = PyLong_AsSsize_t(args[2]);
    if (n < 15 || n > NMAX) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "n out of range");
        return NULL;
    }
    double q[4], a[9];
    if (list_get3(args[3], q, 4) < 0)
        return NULL;
    for (int i = 0; i < 9; i++) {
        a[i] = PyFloat_AsDouble(args[4 + i]);
        if (a[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double fn = a[0], fe = a[1], fd = a[2], dt = a[3];
    double sa2 = a[4], sg2 = a[5], swg2 = a[6], swa2 = a[7], swm2 = a[8];
    Py_buffer bi, bo;
    if (get_f64(args[0], &bi, n * n, 0, "P_in") < 0)
        return NULL;
    if (get_f64(args[1], &bo, n * n, 1, "P_out") < 0) {
        PyBuffer_Release(&bi);
        return NULL;
    }
    const double *P = (const double *)bi.buf;
    double *out = (double *)bo.buf;
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double ww = qw * qw, xx = qx * qx, yy = qy * qy, zz = qz * qz;
    double r[9] = {ww + xx - yy - zz, 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy),
                   2 * (qx * qy + qw * qz), ww - xx + yy - zz, 2 * (qy * qz - qw * qx),
                   2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), ww - xx - yy + zz};
    /* F, dense (as the reference), then a list of each row's non-zero columns */
    double F[NMAX][NMAX];
    memset(F, 0, sizeof F);
    for (Py_ssize_t i = 0; i < n; i++)
        F[i][i] = 1.0;
    F[0][3] = F[1][4] = F[2][5] = dt;
    F[3][6] = 0.0; F[3][7] = fd * dt; F[3][8] = -fe * dt;
    F[4][6] = -fd * dt; F[4][7] = 0.0; F[4][8] = fn * dt;
    F[5][6] = fe * dt; F[5][7] = -fn * dt; F[5][8] = 0.0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double m = r[3 * i + j] * (-dt);
            F[3 + i][12 + j] = m;
            F[6 + i][9 + j] = m;
            F[i][12 + j] = m * (0.5 * dt);
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            F[i][6 + j] = F[3 + i][6 + j] * (0.5 * dt);
    int nzc[NMAX][NMAX], nzn[NMAX];
    for (Py_ssize_t i = 0; i < n; i++) {
        nzn[i] = 0;
        for (Py_ssize_t k = 0; k < n; k++)
            if (F[i][k] != 0.0)
                nzc[i][nzn[i]++] = (int)k;
    }
    /* T = F P (row i of T: sum over F's non-zeros of row i) */
    double T[NMAX][NMAX];
    for (Py_ssize_t i = 0; i < n; i++) {
        for (Py_ssize_t j = 0; j < n; j++) {
            double acc = 0.0;
            for (int e = 0; e < nzn[i]; e++) {
                int k = nzc[i][e];
                acc += F[i][k] * P[k * n + j];
            }
            T[i][j] = acc;
        }
    }
    /* out = T F' : out[i][j] = sum_k T[i][k] F[j][k] */
    for (Py_ssize_t i = 0; i < n; i++) {
        for (Py_ssize_t j = 0; j < n; j++) {
            double acc = 0.0;
            for (int e = 0; e < nzn[j]; e++) {
                int k = nzc[j][e];
                acc += T[i][k] * F[j][k];
            }
            out[i * n + j] = acc;
        }
    }
    for (Py_ssize_t i = 15; i < n; i++)
        out[i * n + i] += swm2 * dt;
    for (int i = 3; i < 6; i++)
        out[i * n + i] += sa2 * dt;
    for (int i = 6; i < 9; i++)
        out[i * n + i] += sg2 * dt;
    for (int i = 9; i < 12; i++)
        out[i * n + i] += swg2 * dt;
    for (int i = 12; i < 15; i++)
        out[i * n + i] += swa2 * dt;
    PyBuffer_Release(&bi);
    PyBuffer_Release(&bo);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------ measurement update
 * fusion.ekf.ErrorStateEkf.update's algebra:
 * joseph_update(P_in, P_out, n, H, R, y, m, gate, force, keep) -> (code, nis, dx)
 * code -1: S singular (LinAlgError in the reference), 0: gated (or NIS not finite),
 * 1: accepted, P_out = sym((I-KH) P (I-KH)' + K R K') and dx = K y (a list).
 * H (m x n, row-major), R (m x m), y (m): lists/tuples of floats or float64 buffers.
 * keep: None, or a bytes of n flags (0: that state's gain row is zeroed). */
static int invert(double *S, double *Si, int m)
{
    /* Gauss-Jordan with partial pivoting (LAPACK's getrf/getri pivot the same way);
     * an exactly zero pivot is "singular", as numpy.linalg.inv reports it. */
    double A[MMAX][2 * MMAX];
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) {
            A[i][j] = S[i * m + j];
            A[i][m + j] = (i == j) ? 1.0 : 0.0;
        }
    for (int c = 0; c < m; c++) {
        int piv = c;
        for (int i = c + 1; i < m; i++)
            if (fabs(A[i][c]) > fabs(A[piv][c]))
                piv = i;
        if (A[piv][c] == 0.0)
            return -1;
        if (piv != c)
            for (int j = 0; j < 2 * m; j++) {
                double t = A[c][j];
                A[c][j] = A[piv][j];
                A[piv][j] = t;
            }
        double d = A[c][c];
        for (int j = 0; j < 2 * m; j++)
            A[c][j] /= d;
        for (int i = 0; i < m; i++) {
            if (i == c)
                continue;
            double f = A[i][c];
            if (f != 0.0)
                for (int j = 0; j < 2 * m; j++)
                    A[i][j] -= f * A[c][j];
        }
    }
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++)
            Si[i * m + j] = A[i][m + j];
    return 0;
}

static PyObject *joseph_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "joseph_update takes 10 arguments");
        return NULL;
    }
    Py_ssize_t n = PyLong_AsSsize_t(args[2]);
    Py_ssize_t m = PyLong_AsSsize_t(args[6]);
    if (n < 1 || n > NMAX || m < 1 || m > MMAX) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "n or m out of range");
        return NULL;
    }
    double gate = PyFloat_AsDouble(args[7]);
    if (gate == -1.0 && PyErr_Occurred())
        return NULL;
    int force = PyObject_IsTrue(args[8]);
    if (force < 0)
        return NULL;
    const char *keep = NULL;
    if (args[9] != Py_None) {
        if (!PyBytes_Check(args[9]) || PyBytes_GET_SIZE(args[9]) != n) {
            PyErr_SetString(PyExc_TypeError, "keep: None or bytes of length n");
            return NULL;
        }
        keep = PyBytes_AS_STRING(args[9]);
    }
    Py_buffer bP, bO;
    double H[MMAX * NMAX], R[MMAX * MMAX], y[MMAX];
    if (get_vec(args[3], H, m * n, "H") < 0 || get_vec(args[4], R, m * m, "R") < 0 ||
        get_vec(args[5], y, m, "y") < 0)
        return NULL;
    if (get_f64(args[0], &bP, n * n, 0, "P_in") < 0)
        return NULL;
    if (get_f64(args[1], &bO, n * n, 1, "P_out") < 0) {
        PyBuffer_Release(&bP);
        return NULL;
    }
    const double *P = bP.buf;
    double *out = bO.buf;
    PyObject *result = NULL;
    /* PHt (n x m), S = H PHt + R (m x m) */
    double PHt[NMAX][MMAX], S[MMAX * MMAX], Si[MMAX * MMAX];
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t k = 0; k < m; k++) {
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < n; j++)
                acc += P[i * n + j] * H[k * n + j];
            PHt[i][k] = acc;
        }
    for (Py_ssize_t a = 0; a < m; a++)
        for (Py_ssize_t b = 0; b < m; b++) {
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < n; j++)
                acc += H[a * n + j] * PHt[j][b];
            S[a * m + b] = acc + R[a * m + b];
        }
    if (invert(S, Si, (int)m) < 0) {
        result = Py_BuildValue("(idO)", -1, Py_HUGE_VAL, Py_None);
        goto done;
    }
    double nis = 0.0;
    {
        double Siy[MMAX];
        for (Py_ssize_t a = 0; a < m; a++) {
            double acc = 0.0;
            for (Py_ssize_t b = 0; b < m; b++)
                acc += Si[a * m + b] * y[b];
            Siy[a] = acc;
        }
        for (Py_ssize_t a = 0; a < m; a++)
            nis += y[a] * Siy[a];
    }
    if (!isfinite(nis) || (!force && nis > gate)) {
        result = Py_BuildValue("(idO)", 0, nis, Py_None);
        goto done;
    }
    {
        /* K = PHt Si, rows not kept zeroed */
        double K[NMAX][MMAX];
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t b = 0; b < m; b++) {
                double acc = 0.0;
                if (keep == NULL || keep[i])
                    for (Py_ssize_t a = 0; a < m; a++)
                        acc += PHt[i][a] * Si[a * m + b];
                K[i][b] = acc;
            }
        /* A = I - K H ; M = A P ; out = M A' + K R K'  (dense, as the reference) */
        double A[NMAX][NMAX], M[NMAX][NMAX], KR[NMAX][MMAX];
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t j = 0; j < n; j++) {
                double acc = 0.0;
                for (Py_ssize_t b = 0; b < m; b++)
                    acc += K[i][b] * H[b * n + j];
                A[i][j] = ((i == j) ? 1.0 : 0.0) - acc;
            }
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t j = 0; j < n; j++) {
                double acc = 0.0;
                for (Py_ssize_t k = 0; k < n; k++)
                    acc += A[i][k] * P[k * n + j];
                M[i][j] = acc;
            }
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t b = 0; b < m; b++) {
                double acc = 0.0;
                for (Py_ssize_t a = 0; a < m; a++)
                    acc += K[i][a] * R[a * m + b];
                KR[i][b] = acc;
            }
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t j = 0; j < n; j++) {
                double acc = 0.0;
                for (Py_ssize_t k = 0; k < n; k++)
                    acc += M[i][k] * A[j][k];
                double kr = 0.0;
                for (Py_ssize_t b = 0; b < m; b++)
                    kr += KR[i][b] * K[j][b];
                out[i * n + j] = acc + kr;
            }
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t j = i + 1; j < n; j++) {
                double s = 0.5 * (out[i * n + j] + out[j * n + i]);
                out[i * n + j] = out[j * n + i] = s;
            }
        PyObject *dx = PyList_New(n);
        if (dx == NULL)
            goto done;
        for (Py_ssize_t i = 0; i < n; i++) {
            double acc = 0.0;
            for (Py_ssize_t b = 0; b < m; b++)
                acc += K[i][b] * y[b];
            PyList_SET_ITEM(dx, i, PyFloat_FromDouble(acc));
        }
        result = Py_BuildValue("(idN)", 1, nis, dx);
    }
done:
    PyBuffer_Release(&bP);
    PyBuffer_Release(&bO);
    return result;
}

/* ------------------------------------------------------------------ health
 * fusion.ekf.ErrorStateEkf.is_healthy: healthy(p, v, q, bg, ba, P, n, max_pos, max_vel,
 * max_variance) -> bool. The same sums in the same order; the trace as a plain sum (numpy
 * sums in eight lanes: the two differ in the last bits, which only a trace within an ulp
 * of max_variance could tell apart). */
static PyObject *healthy(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "healthy takes 10 arguments");
        return NULL;
    }
    double p[3], v[3], q[4], bg[3], ba[3];
    if (list_get3(args[0], p, 3) < 0 || list_get3(args[1], v, 3) < 0 || list_get3(args[2], q, 4) < 0 ||
        list_get3(args[3], bg, 3) < 0 || list_get3(args[4], ba, 3) < 0)
        return NULL;
    Py_ssize_t n = PyLong_AsSsize_t(args[6]);
    double max_pos = PyFloat_AsDouble(args[7]), max_vel = PyFloat_AsDouble(args[8]);
    double max_var = PyFloat_AsDouble(args[9]);
    if (PyErr_Occurred())
        return NULL;
    if (n < 1 || n > NMAX) {
        PyErr_SetString(PyExc_ValueError, "n out of range");
        return NULL;
    }
    double sp = 0.0, sv = 0.0, sq = 0.0, sg = 0.0, sa = 0.0;
    for (int i = 0; i < 3; i++) {
        sp += p[i];
        sv += v[i];
        sg += bg[i];
        sa += ba[i];
    }
    for (int i = 0; i < 4; i++)
        sq += q[i];
    double tot = sp + sv + sq + sg + sa;
    if (tot - tot != 0.0)
        Py_RETURN_FALSE;
    if (py_max(py_max(fabs(p[0]), fabs(p[1])), fabs(p[2])) > max_pos ||
        py_max(py_max(fabs(v[0]), fabs(v[1])), fabs(v[2])) > max_vel)
        Py_RETURN_FALSE;
    Py_buffer bP;
    if (get_f64(args[5], &bP, n * n, 0, "P") < 0)
        return NULL;
    const double *P = bP.buf;
    double tr = 0.0;
    for (Py_ssize_t i = 0; i < n; i++)
        tr += P[i * n + i];
    PyBuffer_Release(&bP);
    if (!isfinite(tr) || tr > max_var)
        Py_RETURN_FALSE;
    Py_RETURN_TRUE;
}

/* ------------------------------------------------------------------ error injection
 * fusion.ekf.ErrorStateEkf._inject: inject(p, v, bg, ba, q, mount, dx, max_bg, max_ba,
 * max_mount) -> (q_new, mount_new or None). p, v, bg, ba updated in place (as the
 * reference does); the attitude and the mount come back as new lists (the reference
 * replaces them); q_new is q itself when the angle is zero. */
static PyObject *inject(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "inject takes 10 arguments");
        return NULL;
    }
    PyObject *dxl = args[6];
    if (!PyList_Check(dxl)) {
        PyErr_SetString(PyExc_TypeError, "dx: a list");
        return NULL;
    }
    Py_ssize_t n = PyList_GET_SIZE(dxl);
    if (n < 15 || n > NMAX) {
        PyErr_SetString(PyExc_ValueError, "dx: 15..24 values");
        return NULL;
    }
    double d[NMAX], p[3], v[3], bg[3], ba[3], q[4];
    if (list_get3(dxl, d, n) < 0 || list_get3(args[0], p, 3) < 0 || list_get3(args[1], v, 3) < 0 ||
        list_get3(args[2], bg, 3) < 0 || list_get3(args[3], ba, 3) < 0 || list_get3(args[4], q, 4) < 0)
        return NULL;
    double mbg = PyFloat_AsDouble(args[7]), mba = PyFloat_AsDouble(args[8]);
    double mm = PyFloat_AsDouble(args[9]);
    if (PyErr_Occurred())
        return NULL;
    for (int i = 0; i < 3; i++) {
        p[i] += d[i];
        v[i] += d[3 + i];
        bg[i] = py_max(-mbg, py_min(mbg, bg[i] + d[9 + i]));
        ba[i] = py_max(-mba, py_min(mba, ba[i] + d[12 + i]));
    }
    if (list_set(args[0], p, 3) < 0 || list_set(args[1], v, 3) < 0 || list_set(args[2], bg, 3) < 0 ||
        list_set(args[3], ba, 3) < 0)
        return NULL;
    PyObject *mount_new = Py_None;
    Py_INCREF(Py_None);
    if (n > 15) {
        double mt[2];
        if (list_get3(args[5], mt, 2) < 0) {
            Py_DECREF(Py_None);
            return NULL;
        }
        Py_DECREF(Py_None);
        mount_new = Py_BuildValue("[dd]", py_max(-mm, py_min(mm, mt[0] + d[15])),
                                  py_max(-mm, py_min(mm, mt[1] + d[16])));
        if (mount_new == NULL)
            return NULL;
    }
    double tx = d[6], ty = d[7], tz = d[8];
    double ang = sqrt(tx * tx + ty * ty + tz * tz);
    PyObject *q_new;
    if (ang > 1e-15) {
        double sh = sin(0.5 * ang) / ang;
        double dw = cos(0.5 * ang), dxq = tx * sh, dyq = ty * sh, dzq = tz * sh;
        double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
        double nw = dw * qw - dxq * qx - dyq * qy - dzq * qz;
        double nx = dw * qx + dxq * qw + dyq * qz - dzq * qy;
        double ny = dw * qy - dxq * qz + dyq * qw + dzq * qx;
        double nz = dw * qz + dxq * qy - dyq * qx + dzq * qw;
        double nn = 1.0 / sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
        q_new = Py_BuildValue("[dddd]", nw * nn, nx * nn, ny * nn, nz * nn);
    } else {
        q_new = args[4];
        Py_INCREF(q_new);
    }
    if (q_new == NULL) {
        Py_DECREF(mount_new);
        return NULL;
    }
    return Py_BuildValue("(NN)", q_new, mount_new);
}

/* ------------------------------------------------------------------ GPS yaw estimator
 * fusion.yaw_gsf.YawGsf._predict_models's loop over the bank (PX4 ahrsPredict and
 * predictEKF / YawEstPredictCovariance), on the reference's own per-model float lists:
 * gsf_predict_models(R_list, bias_list, X_list, P_list, run_ekf, gps_acc, c) where c is a
 * tuple of 20 floats:
 *  dt, dax, day, daz, dvx, dvy, dvz, inv_dt, ax0, ay0, az0, kg0, lim, bias_k, spin_max2,
 *  dvel_var, daz_var, an, ae, tas
 * and 3 more: g0, tilt_gain, zero_g_comp, along (24 in all). Inner lists are updated in
 * place (the reference replaces them by equal new lists). */
#define GSF_NC 24
static PyObject *gsf_predict_models(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "gsf_predict_models takes 7 arguments");
        return NULL;
    }
    PyObject *Rl = args[0], *Bl = args[1], *Xl = args[2], *Pl = args[3];
    int run_ekf = PyObject_IsTrue(args[4]);
    int gps_acc = PyObject_IsTrue(args[5]);
    if (run_ekf < 0 || gps_acc < 0)
        return NULL;
    if (!PyTuple_Check(args[6]) || PyTuple_GET_SIZE(args[6]) != GSF_NC) {
        PyErr_SetString(PyExc_TypeError, "c: a tuple of 24 floats");
        return NULL;
    }
    double c[GSF_NC];
    for (int i = 0; i < GSF_NC; i++) {
        c[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(args[6], i));
        if (c[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double dt = c[0], dax = c[1], day = c[2], daz = c[3], dvx = c[4], dvy = c[5], dvz = c[6];
    double inv_dt = c[7], ax0 = c[8], ay0 = c[9], az0 = c[10], kg0 = c[11], lim = c[12];
    double bias_k = c[13], spin_max2 = c[14], dvel_var = c[15], daz_var = c[16];
    double an = c[17], ae = c[18], tas = c[19], g0 = c[20], tilt_gain = c[21];
    double zero_g_comp = c[22], along = c[23];
    if (!PyList_Check(Rl) || !PyList_Check(Bl) || !PyList_Check(Xl) || !PyList_Check(Pl)) {
        PyErr_SetString(PyExc_TypeError, "R, bias, X, P: lists");
        return NULL;
    }
    Py_ssize_t nm = PyList_GET_SIZE(Rl);
    if (PyList_GET_SIZE(Bl) != nm || PyList_GET_SIZE(Xl) != nm || PyList_GET_SIZE(Pl) != nm) {
        PyErr_SetString(PyExc_ValueError, "R, bias, X, P: one entry per model");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < nm; i++) {
        double r[9], b[3];
        PyObject *Ri = PyList_GET_ITEM(Rl, i), *Bi = PyList_GET_ITEM(Bl, i);
        if (list_get3(Ri, r, 9) < 0 || list_get3(Bi, b, 3) < 0)
            return NULL;
        double kg = kg0;
        double r00 = r[0], r01 = r[1], r02 = r[2], r10 = r[3], r11 = r[4], r12 = r[5];
        double r20 = r[6], r21 = r[7], r22 = r[8];
        double b0 = b[0], b1 = b[1], b2 = b[2];
        double wx = dax * inv_dt - b0, wy = day * inv_dt - b1, wz = daz * inv_dt - b2;
        double ax = 0.0, ay = 0.0, az = 0.0, cx, cy, cz;
        if (gps_acc) {
            ax = ax0 - (r00 * an + r10 * ae);
            ay = ay0 - (r01 * an + r11 * ae);
            az = az0 - (r02 * an + r12 * ae);
            double nc = sqrt(ax * ax + ay * ay + az * az);
            double dgc = fabs(nc - g0) / g0;
            double gc = tilt_gain * pow(1.0 - py_min(dgc / zero_g_comp, 1.0), 2.0);
            kg = (nc > 0.0) ? gc / nc : 0.0;
        }
        if (kg > 0.0) {
            if (!gps_acc) {
                ax = ax0; ay = ay0; az = az0;
            }
            if (tas > 0.0) {
                ax -= along;
                ay -= tas * wz;
                az += tas * wy;
            }
            cx = (r21 * az - r22 * ay) * kg;
            cy = (r22 * ax - r20 * az) * kg;
            cz = (r20 * ay - r21 * ax) * kg;
            if (wx * wx + wy * wy + wz * wz < spin_max2) {
                b0 = py_min(py_max(b0 - cx * bias_k, -lim), lim);
                b1 = py_min(py_max(b1 - cy * bias_k, -lim), lim);
                b2 = py_min(py_max(b2 - cz * bias_k, -lim), lim);
                double nb[3] = {b0, b1, b2};
                if (list_set(Bi, nb, 3) < 0)
                    return NULL;
            }
        } else {
            cx = cy = cz = 0.0;
        }
        double x = dax + (cx - b0) * dt, y = day + (cy - b1) * dt, z = daz + (cz - b2) * dt;
        double th2 = x * x + y * y + z * z, ka, kb;
        if (th2 < 1e-6) {
            ka = 1.0 - th2 / 6.0;
            kb = 0.5 - th2 / 24.0;
        } else {
            double th = sqrt(th2);
            ka = sin(th) / th;
            kb = (1.0 - cos(th)) / th2;
        }
        double bxy = kb * x * y, bxz = kb * x * z, byz = kb * y * z;
        double xx = x * x, yy = y * y, zz = z * z;
        double e00 = 1.0 - kb * (yy + zz), e11 = 1.0 - kb * (xx + zz), e22 = 1.0 - kb * (xx + yy);
        double e01 = bxy - ka * z, e10 = bxy + ka * z;
        double e02 = bxz + ka * y, e20 = bxz - ka * y;
        double e12 = byz - ka * x, e21 = byz + ka * x;
        double nr[9];
        nr[0] = r00 * e00 + r01 * e10 + r02 * e20;
        nr[1] = r00 * e01 + r01 * e11 + r02 * e21;
        nr[2] = r00 * e02 + r01 * e12 + r02 * e22;
        nr[3] = r10 * e00 + r11 * e10 + r12 * e20;
        nr[4] = r10 * e01 + r11 * e11 + r12 * e21;
        nr[5] = r10 * e02 + r11 * e12 + r12 * e22;
        nr[6] = r20 * e00 + r21 * e10 + r22 * e20;
        nr[7] = r20 * e01 + r21 * e11 + r22 * e21;
        nr[8] = r20 * e02 + r21 * e12 + r22 * e22;
        if (list_set(Ri, nr, 9) < 0)
            return NULL;
        if (!run_ekf)
            continue;
        PyObject *Xi = PyList_GET_ITEM(Xl, i), *Pi = PyList_GET_ITEM(Pl, i);
        double X[3], P[6];
        if (list_get3(Xi, X, 3) < 0 || list_get3(Pi, P, 6) < 0)
            return NULL;
        double dvn = nr[0] * dvx + nr[1] * dvy + nr[2] * dvz;
        double dve = nr[3] * dvx + nr[4] * dvy + nr[5] * dvz;
        X[0] += dvn;
        X[1] += dve;
        X[2] = atan2(nr[3], nr[0]);
        double p00 = P[0], p01 = P[1], p02 = P[2], p11 = P[3], p12 = P[4], p22 = P[5];
        double fa = -dve, fc = dvn;
        double nP[6];
        nP[0] = py_max(p00 + 2.0 * fa * p02 + fa * fa * p22 + dvel_var, 1e-6);
        nP[1] = p01 + fa * p12 + fc * p02 + fa * fc * p22;
        nP[2] = p02 + fa * p22;
        nP[3] = py_max(p11 + 2.0 * fc * p12 + fc * fc * p22 + dvel_var, 1e-6);
        nP[4] = p12 + fc * p22;
        nP[5] = py_max(p22 + daz_var, 1e-6);
        if (list_set(Xi, X, 3) < 0 || list_set(Pi, nP, 6) < 0)
            return NULL;
    }
    Py_RETURN_NONE;
}

/* fusion.yaw_gsf.YawGsf._update_ekf's per-model algebra (PX4 updateEKF /
 * YawEstComputeMeasurementUpdate), on the reference's float lists:
 * gsf_update(R_list, X_list, P_list, vn, ve, obs_var, outlier_ratio, clip_ratio)
 *   -> (-1, None, None, None): a det(S) <= 1e-12 or not finite, nothing changed;
 *      ( 0, None, None, None): every model's test ratio beyond outlier_ratio, nothing changed;
 *      ( 1, test_ratio, det, innov): every model updated in place (X, P; the yaw change
 *        turned into its AHRS R), the per-model test ratios, det(S) and innovations
 *        (state - measurement) for the Gaussian-sum weights, which stay in Python. */
static double np_remainder(double a, double b)
{
    /* numpy.remainder for floats (npy_divmod): the result takes the divisor's sign */
    double mod = fmod(a, b);
    if (mod != 0.0) {
        if ((b < 0) != (mod < 0))
            mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

#define GSF_MAX_MODELS 16
static PyObject *gsf_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "gsf_update takes 8 arguments");
        return NULL;
    }
    PyObject *Rl = args[0], *Xl = args[1], *Pl = args[2];
    if (!PyList_Check(Rl) || !PyList_Check(Xl) || !PyList_Check(Pl)) {
        PyErr_SetString(PyExc_TypeError, "R, X, P: lists");
        return NULL;
    }
    Py_ssize_t nm = PyList_GET_SIZE(Rl);
    if (nm < 1 || nm > GSF_MAX_MODELS || PyList_GET_SIZE(Xl) != nm || PyList_GET_SIZE(Pl) != nm) {
        PyErr_SetString(PyExc_ValueError, "R, X, P: one entry per model (1..16)");
        return NULL;
    }
    double c[5];
    for (int i = 0; i < 5; i++) {
        c[i] = PyFloat_AsDouble(args[3 + i]);
        if (c[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double vn = c[0], ve = c[1], obs_var = c[2], outlier = c[3], clip = c[4];
    double X[GSF_MAX_MODELS][3], P[GSF_MAX_MODELS][6], det[GSF_MAX_MODELS];
    double in0[GSF_MAX_MODELS], in1[GSF_MAX_MODELS], tr[GSF_MAX_MODELS];
    double si00[GSF_MAX_MODELS], si01[GSF_MAX_MODELS], si11[GSF_MAX_MODELS];
    int bad = 0, all_out = 1;
    for (Py_ssize_t i = 0; i < nm; i++) {
        if (list_get3(PyList_GET_ITEM(Xl, i), X[i], 3) < 0 || list_get3(PyList_GET_ITEM(Pl, i), P[i], 6) < 0)
            return NULL;
        double s00 = P[i][0] + obs_var, s11 = P[i][3] + obs_var, s01 = P[i][1];
        det[i] = s00 * s11 - s01 * s01;
        if (!(det[i] > 1e-12) || !isfinite(det[i]))
            bad = 1;
        si00[i] = s11 / det[i];
        si11[i] = s00 / det[i];
        si01[i] = -s01 / det[i];
        in0[i] = X[i][0] - vn;
        in1[i] = X[i][1] - ve;
        /* innov' S^-1 innov */
        tr[i] = in0[i] * (si00[i] * in0[i] + si01[i] * in1[i]) + in1[i] * (si01[i] * in0[i] + si11[i] * in1[i]);
        if (!(tr[i] > outlier))
            all_out = 0;
    }
    if (bad)
        return Py_BuildValue("(iOOO)", -1, Py_None, Py_None, Py_None);
    if (all_out)
        return Py_BuildValue("(iOOO)", 0, Py_None, Py_None, Py_None);
    PyObject *trl = PyList_New(nm), *detl = PyList_New(nm), *innl = PyList_New(nm);
    if (trl == NULL || detl == NULL || innl == NULL)
        goto fail;
    for (Py_ssize_t i = 0; i < nm; i++) {
        double *p = P[i];
        /* the full symmetric 3x3 from the upper triangle p00 p01 p02 p11 p12 p22 */
        double M[3][3] = {{p[0], p[1], p[2]}, {p[1], p[3], p[4]}, {p[2], p[4], p[5]}};
        double K[3][2];
        for (int r = 0; r < 3; r++) {
            K[r][0] = M[r][0] * si00[i] + M[r][1] * si01[i];
            K[r][1] = M[r][0] * si01[i] + M[r][1] * si11[i];
        }
        double N[3][3];
        for (int r = 0; r < 3; r++)
            for (int q = 0; q < 3; q++)
                N[r][q] = M[r][q] - (K[r][0] * M[0][q] + K[r][1] * M[1][q]);
        /* _sym_floor: symmetrise, variances >= 1e-6 */
        double np6[6];
        np6[0] = py_max(N[0][0], 1e-6);
        np6[1] = 0.5 * (N[0][1] + N[1][0]);
        np6[2] = 0.5 * (N[0][2] + N[2][0]);
        np6[3] = py_max(N[1][1], 1e-6);
        np6[4] = 0.5 * (N[1][2] + N[2][1]);
        np6[5] = py_max(N[2][2], 1e-6);
        double scale = (tr[i] > clip) ? sqrt(clip / py_max(tr[i], 1e-300)) : 1.0;
        double old_yaw = X[i][2], nx[3];
        for (int r = 0; r < 3; r++)
            nx[r] = X[i][r] - (K[r][0] * in0[i] + K[r][1] * in1[i]) * scale;
        double dyaw = nx[2] - old_yaw;
        nx[2] = np_remainder(nx[2] + M_PI, 2.0 * M_PI) - M_PI;
        /* the yaw change into the AHRS: R <- Rz(dyaw) R */
        double r[9];
        if (list_get3(PyList_GET_ITEM(Rl, i), r, 9) < 0)
            goto fail;
        double cz = cos(dyaw), sz = sin(dyaw), nr[9];
        for (int q = 0; q < 3; q++) {
            nr[q] = cz * r[q] - sz * r[3 + q];
            nr[3 + q] = sz * r[q] + cz * r[3 + q];
            nr[6 + q] = r[6 + q];
        }
        if (list_set(PyList_GET_ITEM(Rl, i), nr, 9) < 0 || list_set(PyList_GET_ITEM(Xl, i), nx, 3) < 0 ||
            list_set(PyList_GET_ITEM(Pl, i), np6, 6) < 0)
            goto fail;
        PyList_SET_ITEM(trl, i, PyFloat_FromDouble(tr[i]));
        PyList_SET_ITEM(detl, i, PyFloat_FromDouble(det[i]));
        PyList_SET_ITEM(innl, i, Py_BuildValue("(dd)", in0[i], in1[i]));
    }
    return Py_BuildValue("(iNNN)", 1, trl, detl, innl);
fail:
    Py_XDECREF(trl);
    Py_XDECREF(detl);
    Py_XDECREF(innl);
    return NULL;
}

static PyMethodDef methods[] = {
    {"integrate_nominal", (PyCFunction)(void (*)(void))integrate_nominal, METH_FASTCALL,
     "fusion.ekf.integrate_nominal, compiled"},
    {"cov_propagate", (PyCFunction)(void (*)(void))cov_propagate, METH_FASTCALL,
     "ErrorStateEkf.flush_covariance's F P F' + Qd, compiled"},
    {"joseph_update", (PyCFunction)(void (*)(void))joseph_update, METH_FASTCALL,
     "ErrorStateEkf.update's gated Joseph-form update, compiled"},
    {"healthy", (PyCFunction)(void (*)(void))healthy, METH_FASTCALL,
     "ErrorStateEkf.is_healthy, compiled"},
    {"inject", (PyCFunction)(void (*)(void))inject, METH_FASTCALL,
     "ErrorStateEkf._inject, compiled"},
    {"gsf_update", (PyCFunction)(void (*)(void))gsf_update, METH_FASTCALL,
     "YawGsf._update_ekf's per-model update, compiled"},
    {"gsf_predict_models", (PyCFunction)(void (*)(void))gsf_predict_models, METH_FASTCALL,
     "YawGsf._predict_models's loop over the bank, compiled"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "fusion._navcore",
    "The compiled navigation core (see fusion/navcore.py).", -1, methods,
};

PyMODINIT_FUNC PyInit__navcore(void) { return PyModule_Create(&module); }
