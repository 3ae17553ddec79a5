"""``benchmarks.profile`` (issue 16): its function -> stage rules name functions that
exist (a rename breaks this test, not the table silently), the stage of real functions,
the charging of unmapped helpers to their callers, the per-thread profilers, and a tiny
profiled replay whose CPU lands in the navigator's stages. No timing is asserted."""

from __future__ import annotations

import importlib
import importlib.util
import re
import threading
import time

import pytest

from benchmarks import profile as bp

PROJECT_PACKAGES = ("companion", "drivers", "fusion", "mavlink_bridge")


def _resolve(module: str, qualname: str) -> bool:
    """Whether ``qualname`` (fnmatch pattern, ``<locals>`` allowed) names something in
    ``module``."""
    mod = importlib.import_module(module)
    if qualname == "*":
        return True
    parts = qualname.split(".")
    objs = [mod]
    for i, part in enumerate(parts):
        if part == "<locals>":  # a nested function: a code constant of the enclosing one
            name = parts[i + 1]
            return any(getattr(getattr(o, "__code__", None), "co_consts", None) and any(
                getattr(c, "co_name", None) == name for c in o.__code__.co_consts) for o in objs)
        nxt = []
        for o in objs:
            names = [n for n in vars(o) if re.fullmatch(part.replace("*", ".*"), n)] \
                if hasattr(o, "__dict__") else []
            nxt += [getattr(o, n) for n in names]
        if not nxt:
            return False
        objs = nxt
    return True


@pytest.mark.parametrize("pattern,stage", bp.RULES, ids=[p for p, _ in bp.RULES])
def test_rule_names_real_code(pattern, stage):
    assert stage in bp.STAGE_LABELS
    module, _, qualname = pattern.partition(":")
    top = module.split(".")[0].rstrip("*")
    if top not in PROJECT_PACKAGES:  # a library: installed
        assert importlib.util.find_spec(top) is not None, pattern
        return
    if "*" in module:  # a package's modules
        pkg = importlib.import_module(module.split("*")[0].rstrip("."))
        assert hasattr(pkg, "__path__"), pattern
        return
    assert _resolve(module, qualname), f"{pattern}: no such function (renamed? update benchmarks.profile.RULES)"


def _stage(fn) -> str | None:
    code = fn.__code__
    return bp.stage_of(bp.module_of(code.co_filename), code.co_qualname)


def test_real_functions_map_to_their_stages():
    from companion.daemon import Daemon, NavigatorFeed
    from companion.recorder import McapRecorder, encode_imu
    from companion.session import NavSession, TruthScore
    from companion.sink import SinkThread
    from drivers.gps_nmea import NmeaFixAssembler
    from drivers.mpu9150 import Mpu9150Driver
    from drivers.sim.mpu9150_model import SimI2CBus
    from fusion.ekf import ErrorStateEkf
    from fusion.gps_control import GpsFusion
    from fusion.gravity_control import GravityFusion
    from fusion.mag_control import MagDisturbance, MagFusion
    from fusion.robust import RobustNavigator
    from fusion.yaw_gsf import YawGsf
    from mavlink_bridge.link import MavlinkBridge

    expected = {
        Mpu9150Driver.poll: "driver", NmeaFixAssembler.feed: "driver",
        Daemon._emit: "queue",
        NavSession.on_sample: "feed", NavigatorFeed.feed: "feed", RobustNavigator.on_imu: "feed",
        RobustNavigator._process_imu: "predict", ErrorStateEkf.predict: "predict",
        GravityFusion._aiding: "updates", GpsFusion._fuse_gps: "updates",
        MagFusion._fuse_mag: "updates", MagDisturbance.judge: "updates", ErrorStateEkf.fuse_gravity: "updates",
        YawGsf.predict: "gsf", YawGsf.fuse_velocity: "gsf",
        RobustNavigator.estimate: "estimate", NavSession.estimate: "estimate",
        MavlinkBridge.tick: "mavlink",
        encode_imu: "record", SinkThread.write_imu: "record", NavSession.write_fed: "record",
        SinkThread._run: "writer", McapRecorder._write: "writer",
        NavSession._check_health: "health", NavSession.status_line: "health",
        Daemon.run: "loop", NavSession.tick: "loop",
        SimI2CBus.i2c_rdwr: "sim", TruthScore.add: "sim",
    }
    got = {f.__qualname__: _stage(f) for f in expected}
    assert got == {f.__qualname__: s for f, s in expected.items()}
    # unmapped helpers are charged to their callers (no rule)
    from fusion.ekf import quat_yaw

    assert _stage(quat_yaw) is None
    assert bp.module_of(RobustNavigator.on_imu.__code__.co_filename) == "fusion.robust"
    assert bp.thread_stage("imu") == "driver" and bp.thread_stage("sim-gps") == "sim"
    assert bp.thread_stage("log-writer") == "writer" and bp.thread_stage("whatever") == "other"


# -- the attribution, on a profile of these functions --------------------------------------
def _helper(n: int) -> float:
    s = 0.0
    for i in range(n):
        s += i * 0.5
    return s


def _entry_a() -> None:
    _helper(20_000)


def _entry_b() -> None:
    _helper(20_000)
    _helper(20_000)


def _entry_c() -> None:
    _entry_b()  # unmapped: charged through to its caller's stage


RULES = [("tests.test_benchmark_profile:_entry_a", "predict"),
         ("tests.test_benchmark_profile:_entry_b", "updates"),
         ("tests.test_benchmark_profile:_run_c", "gsf")]


def _run_c() -> None:
    for _ in range(2):
        _entry_c()


def test_unmapped_helpers_are_charged_to_their_callers_stage():
    import cProfile

    p = cProfile.Profile(time.thread_time, builtins=False)
    p.enable()
    for _ in range(5):
        _entry_a()
        _entry_b()
    p.disable()
    table = bp.stats_table(p.getstats())
    stages, dists = bp.attribute(table, "other", RULES)
    helper = next(k for k in table if k[1] == "_helper")
    assert table[helper]["calls"] == 15
    d = dists[helper]
    assert set(d) == {"predict", "updates"}
    assert 0.2 < d["predict"] < 0.45  # 5 of 15 calls, the same work each
    assert stages["updates"] > stages["predict"] > 0.0
    assert stages.get("other", 0.0) < 0.1 * sum(stages.values())
    assert sum(stages.values()) == pytest.approx(sum(n["inline"] for n in table.values()))
    # through an unmapped caller (_entry_c, rule-less) to the mapped one above it
    p = cProfile.Profile(time.thread_time, builtins=False)
    p.enable()
    _run_c()
    p.disable()
    stages, _ = bp.attribute(bp.stats_table(p.getstats()), "other", RULES)
    assert stages.get("updates", 0.0) > 0.0  # _entry_b's own rule
    assert stages.get("gsf", 0.0) < 0.05 * sum(stages.values())  # only _run_c's loop
    # the profiler's cost taken out: never negative, less than before
    cor = bp.corrected(table, (0.5e-6, 0.5e-6))
    assert all(n["inline"] >= 0.0 for n in cor.values())
    assert sum(n["inline"] for n in cor.values()) < sum(n["inline"] for n in table.values())


def test_thread_profiler_profiles_other_threads():
    tp = bp.ThreadProfiler(True)
    tp.install()
    try:
        tp.open_window()
        t = threading.Thread(target=_entry_b, name="imu")
        t.start()
        t.join(10)
        tp.close_window()
    finally:
        tp.uninstall()
    assert "install" not in threading.Thread.run.__qualname__  # the wrapper is gone
    recs = [r for r in tp.threads() if r.name == "imu"]
    assert len(recs) == 1 and recs[0].stats
    names = {getattr(e.code, "co_name", "") for e in recs[0].stats}
    assert {"_entry_b", "_helper"} <= names
    s = bp.summarise(tp, 1.0, 100, "loop", top=3)
    assert s["stages"]["total"]["cpu_s"] > 0.0
    assert s["threads"]["imu"]["stage_of_unaccounted"] == "driver"


def test_profiled_replay_of_a_tiny_log(tmp_path):
    """A 6 s log (accelerated), replayed under the profiler: the navigator's stages and the
    log's get CPU, little is left unplaced, the totals add up."""
    log = bp.make_replay_log(tmp_path, 6.0)
    r = bp.run_replay(log["paths"], tmp_path / "out.mcap", profile=True, top=5)
    st = r["stages"]
    for key in ("driver", "feed", "predict", "updates", "gsf", "estimate", "record", "writer"):
        assert st[key]["cpu_s"] > 0.0, key
    assert st["mavlink"]["cpu_s"] == 0.0 and st["sim"]["cpu_s"] == 0.0  # replay has neither
    total = st["total"]["cpu_s"]
    assert st["other"]["cpu_s"] < 0.1 * total
    assert sum(st[k]["cpu_s"] for k, _ in bp.STAGES) == pytest.approx(total, rel=1e-3, abs=1e-3)
    assert r["imu_samples"] > 400 and r["identical"] is True
    assert len(r["top"]) == 5 and all(t["stage"] in bp.STAGE_LABELS for t in r["top"])
    md = bp.markdown({"runs": [r]})
    assert md.count("\n") == len(bp.STAGES) + 1 + 2 + 3
