"""Every source a user has, end to end through the daemon process: a TOML config ->
``python -m companion.cli run --config F`` -> the configured source -> fusion (or the
GPS pass-through) -> GPS_INPUT received on a UDP socket by an independent pymavlink
listener. The other end of each source is real where it can be here: a real gpsd fed by
gpsfake with a capture of the gpsd corpus; a second process publishing DroneCAN Fix2
through dronecan over python-can's ``udp_multicast`` interface; a fake sysfs IIO tree and
a FIFO for the kernel's buffer (no IIO device in CI); a real pseudo-terminal for the serial
reader (the plausibility fuzz)."""

import json
import math
import os
import random
import shutil
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from conftest import REPO, companion_cmd, corpus, free_tcp_port, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

ORIGIN = (52.5148, 13.4642, 40.0)  # where the simulated and published vehicles stand


def write_config(tmp_path: Path, body: str, port: int) -> Path:
    cfg = tmp_path / "config.toml"
    cfg.write_text(textwrap.dedent(f"""\
        version = 1
        [mavlink]
        endpoints = ["udpout:127.0.0.1:{port}"]
        [log]
        dir = "{tmp_path / 'log'}"
        [fusion]
        calibration_file = ""
        [sim]
        scenario = "static"
        origin = [{ORIGIN[0]}, {ORIGIN[1]}, {ORIGIN[2]}]
        """) + textwrap.dedent(body))
    return cfg


def run_daemon(cfg: Path, port: int, seconds: float, until=None):
    """``companion run --config cfg`` for ``seconds`` (or until ``until(msgs)``); -> (wire
    messages as (t, msg), the log's records by topic, stderr)."""
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    proc = subprocess.Popen(companion_cmd("run", "--config", str(cfg)), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msgs, t0 = [], time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            m = listener.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() != "BAD_DATA":
                msgs.append((time.monotonic() - t0, m))
            if proc.poll() is not None:
                break
            if until is not None and until(msgs):
                break
    finally:
        if proc.poll() is None:
            proc.terminate()
        out, err = proc.communicate(timeout=30)
        listener.close()
    assert proc.returncode == 0, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    (log,) = (cfg.parent / "log").glob("*.mcap")
    return msgs, read_log(log), err


def read_log(path):
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def of_type(msgs, name):
    return [m for _, m in msgs if m.get_type() == name]


def texts(msgs):
    return [m.text for m in of_type(msgs, "STATUSTEXT")]


def fused_3d(n):
    return lambda msgs: len([m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 3]) >= n


# --- imu.backend = "none": the receiver's fix passed through --------------------------

def test_no_imu_passes_the_fix_through_with_honest_fields(tmp_path):
    port = free_udp_port()
    cfg = write_config(tmp_path, """
        [imu]
        backend = "none"
        [gps]
        backend = "sim"
        baudrate = 115200
        """, port)
    msgs, log, err = run_daemon(cfg, port, 30.0, until=fused_3d(40))
    gi = of_type(msgs, "GPS_INPUT")
    assert len(gi) >= 40 and all(m.fix_type >= 3 for m in gi[5:])
    assert not of_type(msgs, "ATTITUDE"), "ATTITUDE sent without an IMU"
    assert not [t for t in texts(msgs) if "IMU" in t], texts(msgs)
    assert "IMU lost" not in err
    fixes = {(round(f["lat_deg"] * 1e7), round(f["lon_deg"] * 1e7)): f for f in log["/gps/fix"]}
    for m in gi:
        f = fixes.get((m.lat, m.lon))
        assert f is not None, (m.lat, m.lon)  # the receiver's own position, not an estimate
        assert m.yaw == 0  # no heading without an IMU (0 = unknown)
        assert m.alt == pytest.approx(f["alt_msl_m"], abs=1e-3)
        assert m.satellites_visible == f["satellites"] and m.hdop == pytest.approx(f["hdop"], abs=1e-3)
        # the simulated receiver sends GST: its 1-sigma, not a made-up default, per axis
        # as EKF3 reads it (the fix's radial hypot(stdLat, stdLong) over sqrt 2)
        assert m.horiz_accuracy == pytest.approx(f["h_acc_m"] / math.sqrt(2.0), rel=1e-3)
        assert m.vert_accuracy == pytest.approx(f["v_acc_m"], rel=1e-3)
        assert m.ignore_flags & 32  # NMEA has no speed accuracy: SPEED_ACCURACY ignored, not invented
        assert m.ignore_flags & 16  # nor a vertical velocity: VEL_VERT ignored, vd is no measurement
        assert not m.ignore_flags & (1 | 2 | 8 | 64 | 128)  # alt, HDOP, horizontal velocity, accuracies known
    health = log["/nav/health"][-1]["sources"]
    assert health["gps_ok"] is True


# --- gps.backend = "gpsd": a real gpsd fed by gpsfake ----------------------------------

def need_gpsfake() -> str:
    exe = shutil.which("gpsfake")
    if exe is None or (shutil.which("gpsd") is None and not Path("/usr/sbin/gpsd").exists()):
        pytest.skip("gpsfake/gpsd not installed (apt-get install -y gpsd gpsd-clients; .ci/run does)")
    if not Path("/usr/bin/python3").exists():
        pytest.skip("gpsfake needs /usr/bin/python3 (the system python with the gps module)")
    return exe


def gga_positions(path: Path) -> set[tuple[int, int]]:
    """degE7 (lat, lon) of the capture's GGA fixes."""
    def deg(v, hemi):
        d = int(float(v) / 100)
        x = d + (float(v) - 100 * d) / 60.0
        return -x if hemi in "SW" else x

    out = set()
    for line in path.read_text(errors="replace").splitlines():
        f = line.split(",")
        if len(f) > 6 and f[0][3:] == "GGA" and f[2] and f[4] and f[6] not in ("", "0"):
            out.add((round(deg(f[2], f[3]) * 1e7), round(deg(f[4], f[5]) * 1e7)))
    return out


@pytest.mark.parametrize("imu", ["none", "sim"])
def test_gpsd_backend_through_a_real_gpsd(tmp_path, imu):
    """gpsfake replays a capture into a real gpsd; the daemon reads gpsd's JSON. With no
    IMU each GPS_INPUT is a capture epoch's own position; with the simulated IMU (at rest,
    as the capture's receiver nearly is) the fused estimate stays on the capture's track."""
    exe = need_gpsfake()
    capture = corpus("sirfstarv-nmea.log")
    gport, port = free_tcp_port(), free_udp_port()
    env = dict(os.environ, PATH="/usr/sbin:/usr/bin:/sbin:/bin:" + os.environ.get("PATH", ""))
    # -c 0.03 s between sentences (imu none: the capture's ~120 epochs over ~11 s); the
    # fused run first calibrates at rest (fusion.calibration_s): slower, ~23 s
    cycle = "0.03" if imu == "none" else "0.06"
    fake = subprocess.Popen([exe, "-1", "-q", "-P", str(gport), "-c", cycle, str(capture)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        cfg = write_config(tmp_path, f"""
            [imu]
            backend = "{imu}"
            [gps]
            backend = "gpsd"
            gpsd_host = "127.0.0.1"
            gpsd_port = {gport}
            """, port)
        truth = gga_positions(capture)

        def done(msgs):  # enough seen (gpsfake itself stays up while a client is connected)
            if imu == "sim":
                return fused_3d(25)(msgs)
            gi = [m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 2]
            return len(gi) >= 20 and len({(m.lat, m.lon) for m in gi}) >= min(5, len(truth))

        msgs, log, err = run_daemon(cfg, port, 40.0, until=lambda m: fake.poll() is not None or done(m))
    finally:
        if fake.poll() is None:
            fake.kill()
        fake.wait()
        Path(f"/tmp/gpsfake-{fake.pid}.sock").unlink(missing_ok=True)
    assert all(f["source"].startswith("gpsd") for f in log["/gps/fix"])
    if imu == "none":
        gi = [m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 2]
        assert len(gi) >= 20, (len(gi), err[-2000:])
        assert all(any(abs(m.lat - a) <= 1 and abs(m.lon - b) <= 1 for a, b in truth) for m in gi)
        # it followed the capture epoch by epoch (the first may come before the daemon connects)
        assert len({(m.lat, m.lon) for m in gi}) >= min(5, len(truth))
        assert not of_type(msgs, "ATTITUDE")
        return
    gi = [m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 3]
    assert len(gi) >= 20, (of_type(msgs, "GPS_INPUT")[-3:], err[-2000:])
    lat0 = sum(a for a, _ in truth) / len(truth) / 1e7
    lon0 = sum(b for _, b in truth) / len(truth) / 1e7
    for m in gi:  # fused, within a few metres of the capture's (nearly fixed) position
        assert abs(m.lat / 1e7 - lat0) < 5e-5 and abs(m.lon / 1e7 - lon0) < 5e-5, (m.lat, m.lon)
    assert of_type(msgs, "ATTITUDE")


# --- gps.backend = "dronecan" beside a simulated IMU ----------------------------------

PUBLISHER = r"""
import sys, time, math
from datetime import datetime, timezone
import dronecan
from drivers.dronecan_gnss import open_dronecan_node
channel, lat, lon, alt = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
node, _ = open_dronecan_node(channel, "udp_multicast", node_id=42)
G = dronecan.uavcan.equipment.gnss
print("ready", flush=True)
i = 0
while True:
    m = G.Fix2()
    now = datetime.now(timezone.utc)
    m.gnss_timestamp.usec = int(now.timestamp() * 1e6) + 18_000_000  # GPS time
    m.gnss_time_standard, m.num_leap_seconds = 3, 0
    m.latitude_deg_1e8 = round(lat * 1e8)
    m.longitude_deg_1e8 = round(lon * 1e8)
    m.height_msl_mm = round(alt * 1000)
    m.height_ellipsoid_mm = round((alt + 40.0) * 1000)
    m.ned_velocity = [0.0, 0.0, 0.0]
    m.sats_used, m.status, m.mode, m.sub_mode = 14, 3, 0, 0
    m.covariance = [0.36, 0.36, 1.0, 0.01, 0.01, 0.01]
    aux = G.Auxiliary()
    aux.hdop, aux.vdop, aux.sats_visible, aux.sats_used = 0.8, 1.2, 20, 14
    for k in ("gdop", "pdop", "tdop", "ndop", "edop"):
        setattr(aux, k, float("nan"))
    node.broadcast(aux)
    node.broadcast(m)
    node.spin(0.2)  # 5 Hz
    i += 1
"""


def test_dronecan_backend_with_a_simulated_imu(tmp_path):
    pytest.importorskip("msgpack", reason="python-can's udp_multicast interface needs msgpack")
    group = f"239.74.{random.randint(1, 250)}.{random.randint(1, 250)}"  # a bus of this test's own
    port = free_udp_port()
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, group, *map(str, ORIGIN)], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert pub.stdout.readline().strip() == "ready", pub.stderr.read()
        cfg = write_config(tmp_path, f"""
            [imu]
            backend = "sim"
            [gps]
            backend = "dronecan"
            can_interface = "udp_multicast"
            can_channel = "{group}"
            can_bitrate = 1000000
            can_source_node = 42
            """, port)
        msgs, log, err = run_daemon(cfg, port, 40.0, until=fused_3d(30))
    finally:
        pub.kill()
        pub.communicate(timeout=10)
    gi = [m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 3]
    assert len(gi) >= 30, (of_type(msgs, "GPS_INPUT")[-3:], err[-2000:])
    for m in gi:  # the fused estimate, on the published position
        assert abs(m.lat / 1e7 - ORIGIN[0]) < 2e-5 and abs(m.lon / 1e7 - ORIGIN[1]) < 3e-5
        assert m.satellites_visible == 14 and m.hdop == pytest.approx(0.8, abs=0.01)
    assert of_type(msgs, "ATTITUDE")  # the simulated IMU's attitude
    assert all(f["source"] == "dronecan:42" for f in log["/gps/fix"])
    assert log["/imu/raw"]


# --- imu.backend = "iio" (a fake sysfs tree) beside the simulated receiver -------------

def test_iio_backend_with_the_simulated_receiver(tmp_path):
    from test_drivers_iio import ACCEL_SCALE, Fifo, fake_tree, pack

    dev, _ = fake_tree(tmp_path / "sys")
    fifo = Fifo(tmp_path / "iio-node")  # our end holds it open: the daemon never sees EOF
    stop = threading.Event()
    rng = random.Random(3)
    one_g = round(9.80665 / float(ACCEL_SCALE))

    def kernel():  # the inv_mpu6050 driver's buffer at 100 Hz: chip level, at rest
        t = time.monotonic_ns()
        while not stop.is_set():
            recs = b""
            now = time.monotonic_ns()
            while t <= now:
                acc = (rng.randint(-8, 8), rng.randint(-8, 8), one_g + rng.randint(-8, 8))
                gyr = tuple(rng.randint(-3, 3) for _ in range(3))
                recs += pack(acc, 500, gyr, t)
                t += 10_000_000
            try:
                fifo.write(recs)
            except BlockingIOError:
                pass  # nobody reads yet: the kernel's buffer overflows too
            time.sleep(0.02)

    th = threading.Thread(target=kernel, daemon=True)
    th.start()
    port = free_udp_port()
    try:
        cfg = write_config(tmp_path, f"""
            [imu]
            backend = "iio"
            iio_device = "{dev}"
            iio_dev_node = "{fifo.path}"
            sample_rate_hz = 100
            [gps]
            backend = "sim"
            baudrate = 115200
            """, port)
        msgs, log, err = run_daemon(cfg, port, 40.0, until=fused_3d(30))
    finally:
        stop.set()
        th.join(5)
        fifo.close()
    gi = [m for m in of_type(msgs, "GPS_INPUT") if m.fix_type >= 3]
    assert len(gi) >= 30, err[-2000:]
    for m in gi:
        assert abs(m.lat / 1e7 - ORIGIN[0]) < 5e-5 and abs(m.lon / 1e7 - ORIGIN[1]) < 5e-5
    att = of_type(msgs, "ATTITUDE")
    assert len(att) >= 20 and all(abs(a.roll) < 0.05 and abs(a.pitch) < 0.05 for a in att[-10:])
    assert len(log["/imu/raw"]) >= 500 and log["/mag/raw"]  # the kernel's samples and the ak8975
    assert (dev / "sampling_frequency").read_text().strip() == "100"


# --- the plausibility gate: a fuzzed NMEA stream on a real pty ------------------------

FUZZ_CAPTURES = ("bundg_zeus_9.log", "sirfstarv-nmea.log", "nmea-rtk.log", "saab-r4.log")


def _nmea_checksum(body: bytes) -> bytes:
    x = 0
    for b in body:
        x ^= b
    return b"%02X" % x


def mutated_chunks(seed: int, n: int) -> list[bytes]:
    """``n`` chunks of 8 corpus sentences each, seeded: in about one sentence in three,
    1-3 bytes of the body are replaced (digits by digits, signs, exponents or separators:
    what line noise does to numbers), and half of those get a matching checksum again,
    standing in for the ~1 in 256 corrupted sentences that NMEA's 8-bit XOR lets through
    on a real UART (concentrated, so that a few thousand chunks hold enough of them)."""
    rng = random.Random(seed)
    data = b"".join(corpus(c).read_bytes() for c in FUZZ_CAPTURES)
    lines = [ln.strip() for ln in data.splitlines() if ln.startswith((b"$", b"!")) and b"*" in ln]
    out = []
    for _ in range(n):
        start = rng.randrange(len(lines))
        chunk = []
        for ln in lines[start:start + 8]:
            if rng.random() < 0.33:
                star = ln.rindex(b"*")
                body = bytearray(ln[1:star])
                for _ in range(rng.randint(1, 3)):
                    i = rng.randrange(len(body))
                    body[i] = rng.choice(b"0123456789" if chr(body[i]).isdigit() else b"0123456789.,-E")
                    if rng.random() < 0.3:
                        body[i:i] = rng.choice((b"E9", b"E12", b"9999", b"-"))
                cs = _nmea_checksum(bytes(body)) if rng.random() < 0.5 else ln[star + 1:star + 3]
                ln = ln[:1] + bytes(body) + b"*" + cs
            chunk.append(ln + b"\r\n")
        out.append(b"".join(chunk))
    return out


def fix_problems(lat, lon, alt, speeds, hdop):
    from drivers import plausible as P

    bad = []
    if not (math.isfinite(lat) and abs(lat) <= P.LAT_MAX_DEG):
        bad.append(("lat", lat))
    if not (math.isfinite(lon) and abs(lon) <= P.LON_MAX_DEG):
        bad.append(("lon", lon))
    if alt is not None and not (math.isfinite(alt) and P.ALT_MIN_M <= alt <= P.ALT_MAX_M):
        bad.append(("alt", alt))
    for v in speeds:
        if v is not None and not (math.isfinite(v) and abs(v) <= P.SPEED_MAX_M_S):
            bad.append(("speed", v))
    if hdop is not None and not (math.isfinite(hdop) and 0 <= hdop <= P.DOP_MAX):
        bad.append(("hdop", hdop))
    return bad


def test_fuzzed_nmea_on_a_pty_never_puts_an_implausible_value_on_the_wire(tmp_path):
    from drivers.gps_stream import GnssFixAssembler

    chunks = mutated_chunks(seed=12, n=2500)
    # Without the gate, this very stream decodes to impossible fixes (so this test can fail)
    asm = GnssFixAssembler(prefer_ubx=False)
    raw = [f for c in chunks for f in asm.feed_bytes(c, 0)]
    ungated = [f for f in raw if f.lat_deg is not None and fix_problems(
        f.lat_deg, f.lon_deg, f.alt_msl_m, [f.speed_m_s, *(f.vel_ned_m_s or ())], f.hdop)]
    assert ungated, "the fuzz found nothing implausible: raise n or change the seed"

    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    port = free_udp_port()
    cfg = write_config(tmp_path, f"""
        [imu]
        backend = "none"
        [gps]
        backend = "serial"
        port = "{os.ttyname(slave)}"
        baudrate = 115200
        [health]
        gps_stale_s = 60.0
        """, port)
    stop = threading.Event()

    def writer():
        time.sleep(1.5)  # the daemon opens the port
        for c in chunks:
            if stop.is_set():
                return
            os.write(master, c)
            time.sleep(0.0035)

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    try:
        msgs, log, err = run_daemon(cfg, port, 19.0, until=lambda m: not th.is_alive())
    finally:
        stop.set()
        th.join(5)
        os.close(master)
        os.close(slave)
    gi = of_type(msgs, "GPS_INPUT")
    assert len(gi) >= 20, err[-2000:]  # fixes did get through
    for m in gi:
        for k, v in m.to_dict().items():
            if isinstance(v, float):
                assert math.isfinite(v), (k, v)
        assert not fix_problems(m.lat / 1e7, m.lon / 1e7, m.alt, [m.vn, m.ve, m.vd], m.hdop), m
    gate = log["/nav/health"][-1]["gps_gate"]  # the daemon's own gate did the rejecting
    assert sum(gate["rejected"].values()) >= 1 and gate["passed"] >= 20, gate
    fixes = log["/gps/fix"]
    assert len(fixes) >= 20
    for f in fixes:
        if f["lat_deg"] is not None:
            speeds = [f["speed_m_s"], *(f["vel_ned_m_s"] or ())]
            assert not fix_problems(f["lat_deg"], f["lon_deg"], f["alt_msl_m"], speeds, f["hdop"]), f


def test_run_check_reaches_a_real_gpsd(tmp_path):
    """``run --check`` with ``gps.backend = "gpsd"``: gpsd (from gpsfake) greets the probe
    with its VERSION object; the checklist names it."""
    exe = need_gpsfake()
    gport = free_tcp_port()
    env = dict(os.environ, PATH="/usr/sbin:/usr/bin:/sbin:/bin:" + os.environ.get("PATH", ""))
    fake = subprocess.Popen([exe, "-q", "-P", str(gport), "-c", "0.2", str(corpus("sirfstarv-nmea.log"))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        cfg = write_config(tmp_path, f"""
            [imu]
            backend = "none"
            [gps]
            backend = "gpsd"
            gpsd_host = "127.0.0.1"
            gpsd_port = {gport}
            """, free_udp_port())
        deadline = time.monotonic() + 10.0
        while True:  # gpsfake starts its gpsd in the background
            r = subprocess.run(companion_cmd("run", "--config", str(cfg), "--check"), cwd=REPO,
                               capture_output=True, text=True, timeout=30)
            if r.returncode == 0 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert r.returncode == 0, r.stdout + r.stderr
        line = next(s for s in r.stdout.splitlines() if "gps.gpsd_host" in s)
        assert line.split()[0] == "ok" and "gpsd 3" in line, line
    finally:
        fake.kill()
        fake.wait()
        Path(f"/tmp/gpsfake-{fake.pid}.sock").unlink(missing_ok=True)
