"""The robust profile's attitude without GPS on BROAD trials (real IMU data, optical ground
truth), against VQF: per trial total RMSE <= max(1.5 x VQF, VQF + 1 deg) (docs/robust.md,
"Attitude without GPS").

Data: ``../shared/datasets/broad/*.hdf5`` relative to the repository root (not shipped);
reading it needs h5py (in the dev extra). Without either the test is skipped, saying why.
VQF numbers are computed in the same run if the ``vqf`` package is importable, else the
VQF totals measured with vqf 2.x on these files are used.

All 11 trials, evaluated once for the module (~30 s of CPU): each within its bound, and
issue 17's means: the robust total, heading and inclination means each <= VQF's on the
same trials. The same numbers print with ``python -m benchmarks.attitude_broad --only
robust,vqf --markdown``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BROAD = ROOT.parent / "shared" / "datasets" / "broad"
# VQF (default parameters, 9D) total / heading / inclination RMSE in deg on these files,
# measured with vqf 2.x (benchmarks.attitude_broad): used when vqf is not installed.
VQF_DEG = {
    "02_undisturbed_slow_rotation_B": (1.38, 1.31, 0.43),
    "03_undisturbed_slow_rotation_C": (1.93, 1.88, 0.42),
    "05_undisturbed_slow_rotation_with_breaks_B": (0.99, 0.92, 0.35),
    "09_undisturbed_fast_rotation_with_breaks_B": (1.49, 1.20, 0.87),
    "10_undisturbed_slow_translation_A": (1.80, 1.78, 0.30),
    "14_undisturbed_slow_translation_with_breaks_B": (0.73, 0.61, 0.41),
    "16_undisturbed_fast_translation_B": (0.74, 0.51, 0.54),
    "24_disturbed_tapping_A": (1.55, 1.42, 0.61),
    "30_disturbed_stationary_magnet_C": (2.57, 2.25, 1.25),
    "32_disturbed_attached_magnet_1cm": (7.67, 7.65, 0.56),
    "34_disturbed_attached_magnet_3cm": (3.35, 3.29, 0.65),
}
TRIALS = tuple(VQF_DEG)


def _skip_reason() -> str | None:
    if not BROAD.is_dir():
        return f"BROAD data not present ({BROAD})"
    if importlib.util.find_spec("h5py") is None:
        return "h5py not installed (dev extra): cannot read the BROAD HDF5 files"
    missing = [t for t in TRIALS if not (BROAD / f"{t}.hdf5").is_file()]
    if missing:
        return f"BROAD trials missing: {', '.join(missing)}"
    return None


_REASON = _skip_reason()
pytestmark = pytest.mark.skipif(_REASON is not None, reason=_REASON or "")


KEYS = ("total_deg", "heading_deg", "inclination_deg")


@pytest.fixture(scope="module")
def broad():
    """{trial: (robust result, VQF (total, heading, inclination))} for all 11 trials."""
    from benchmarks.attitude_broad import evaluate_trial

    have_vqf = importlib.util.find_spec("vqf") is not None
    out = {}
    for trial in TRIALS:
        res = evaluate_trial(str(BROAD / f"{trial}.hdf5"), ("robust", "vqf") if have_vqf else ("robust",))
        vqf = tuple(res["vqf"][k] for k in KEYS) if have_vqf else VQF_DEG[trial]
        out[trial] = (res["robust"], vqf)
    return out


@pytest.mark.timeout(300)
@pytest.mark.parametrize("trial", TRIALS)
def test_robust_attitude_without_gps_within_vqf_bound(broad, trial):
    from benchmarks.attitude_broad import vqf_bound_deg

    robust, vqf = broad[trial]
    bound = vqf_bound_deg(vqf[0])
    assert robust["total_deg"] <= bound, (
        f"{trial}: robust total {robust['total_deg']:.2f} deg (heading {robust['heading_deg']:.2f}, "
        f"inclination {robust['inclination_deg']:.2f}) > bound {bound:.2f} (VQF {vqf[0]:.2f})"
    )
    assert robust["resets"] == 0


def test_means_at_most_vqfs(broad):
    """Issue 17: the robust total, heading and inclination means over the 11 trials are each
    at most online VQF's on the same trials."""
    n = len(broad)
    rob = [sum(r[k] for r, _ in broad.values()) / n for k in KEYS]
    vqf = [sum(v[i] for _, v in broad.values()) / n for i in range(3)]
    for name, r, v in zip(("total", "heading", "inclination"), rob, vqf):
        assert r <= v, f"robust {name} mean {r:.3f} deg > VQF's {v:.3f}"
