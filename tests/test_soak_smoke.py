"""Smoke test of ``benchmarks.soak``: ~2 simulated minutes end to end (a few seconds of
wall time): the output is well formed, the verdict is the conjunction of its checks, and
the checks a 2-minute run can decide (open fds, error counters, filter resets, the
recorder) pass. Memory and covariance growth are not asserted: they need hours.""" 

from __future__ import annotations

import io
import json
import math

from benchmarks import soak

REPORT_KEYS = {"sim_hours", "wall_s", "rss_mb", "gc_objects", "fds", "driver", "nav",
               "gps_source", "fed", "est", "mavlink", "recorder", "errors"}
CHECKS = {"memory_flat", "fds_constant", "error_counters_flat", "covariance_bounded",
          "no_resets", "recorder_complete"}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def test_soak_two_simulated_minutes(tmp_path):
    buf = io.StringIO()
    verdict = soak.run_soak(hours=2 / 60, imu_rate_hz=100.0, profile="paper",
                            scenario="car_drive", report_s=30.0, warmup_s=30.0,
                            out=buf, log_dir=str(tmp_path / "logs"))
    lines = [json.loads(s) for s in buf.getvalue().splitlines()]
    assert len(lines) >= 3
    reports, last = lines[:-1], lines[-1]
    assert set(last) == {"verdict"} and last["verdict"] == verdict
    assert len(reports) == 4  # every 30 simulated s over 2 minutes
    for r in reports:
        assert REPORT_KEYS <= set(r)
        for k in ("sim_hours", "wall_s", "rss_mb", "gc_objects", "fds"):
            assert _num(r[k]), (k, r[k])
        assert isinstance(r["nav"]["phase"], str)
        assert all(_num(v) for v in r["errors"].values())
        assert all(_num(v) for v in r["driver"].values())
        assert all(_num(v) for v in r["est"].values())
    hours = [r["sim_hours"] for r in reports]
    assert hours == sorted(hours) and math.isclose(hours[-1], 2 / 60, rel_tol=0.02)
    assert reports[-1]["fed"]["imu"] > 0 and reports[-1]["fed"]["gps"] > 0
    assert CHECKS == set(verdict["checks"])
    oks = {k: c["ok"] for k, c in verdict["checks"].items()}
    # the verdict is what its checks say: all True -> pass, any None (not decidable) -> None
    expected = None if None in oks.values() else all(v is True for v in oks.values())
    assert verdict["pass"] is expected, (verdict["pass"], oks)
    # decidable and true even in 2 minutes: 3 reports after the warm-up, a clean recorder
    for k in ("fds_constant", "error_counters_flat", "no_resets", "recorder_complete"):
        assert oks[k] is True, (k, verdict["checks"][k])
    for k in ("wall_s", "wall_s_per_sim_hour", "projected_24h_wall_min", "sim_hours"):
        assert _num(verdict[k]), k
    # rotated-away files are deleted; what is left is the open/last file only
    assert len(list((tmp_path / "logs").glob("soak-*"))) <= 2
