"""Smoke test of the speed / load benchmarks: they run end to end on tiny inputs and
return well-formed results. No timing is asserted (numbers depend on the machine)."""

from __future__ import annotations

import importlib.util
import io
import json
import math
from pathlib import Path

import pytest

from benchmarks import daemon_load, replay_speed, run_all, speed

CSV = Path(speed.DEFAULT_CSV)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _tiny_csv(tmp_path: Path, n: int = 200) -> Path:
    """The x-io recording's first rows if present, else a synthetic one (same columns)."""
    if CSV.is_file():
        return CSV
    p = tmp_path / "sensor_data.csv"
    rows = ["Time (s),Gx,Gy,Gz,Ax,Ay,Az,Mx,My,Mz"]
    for k in range(n):
        t = k * 0.01
        rows.append(f"{t},{0.5 * math.sin(t)},0.1,-0.2,0.01,-0.02,1.0,15.3,0.4,-41.0")
    p.write_text("\n".join(rows) + "\n")
    return p


def test_speed_runs_on_200_samples(tmp_path):
    cases = [c for c in speed.CASES if not (
        (c == "imufusion" and importlib.util.find_spec("imufusion") is None)
        or (c == "ahrs_madgwick" and importlib.util.find_spec("ahrs") is None))]
    res = speed.run(str(_tiny_csv(tmp_path)), samples=200, reps=2, cases=cases)
    assert res["benchmark"] == "speed"
    assert set(res["results"]) == set(cases)
    for name, r in res["results"].items():
        for key in ("us_per_sample", "min_us", "max_us"):
            assert _finite(r[key]) and r[key] > 0, (name, key, r)
        assert r["samples"] > 0 and r["reps"] == 2
    assert "mahony_vs_imufusion" in res["ratios"] or "imufusion" not in cases
    assert "ahrs_vs_mahony" in res["ratios"] or "ahrs_madgwick" not in cases
    assert all(_finite(v) for v in res["ratios"].values())
    buf = io.StringIO()
    speed.print_table(res, buf)
    assert "mahony_update" in buf.getvalue()
    json.dumps(res)  # JSON-able


def test_daemon_load_runs_for_3_s():
    r = daemon_load.run_one(duration_s=3.0, imu_rate_hz=100.0, gps_rate_hz=10.0, settle_s=1.0)
    assert r["rc"] == 0, r.get("stderr_tail")
    for key in ("cpu_pct_total", "cpu_pct_steady", "steady_daemon_only_cpu_pct", "wall_s", "peak_rss_mib",
                "imu_ratio", "daemon_only_cpu_pct"):
        assert _finite(r[key]), (key, r[key])
    assert isinstance(r["dropped"], int) and r["dropped"] == 0  # none dropped at 100 Hz (README)
    assert isinstance(r["imu_received"], int) and r["imu_received"] > 0
    assert isinstance(r["imu_expected"], int) and r["imu_expected"] > 0
    assert "MainThread" in r["threads_cpu_s"] and "imu" in r["threads_cpu_s"]
    assert all(_finite(v) for v in r["threads_cpu_s"].values())
    assert all(_finite(v) for v in r["steady_threads_cpu_pct"].values())
    assert r["command"].startswith("companion demo")
    buf = io.StringIO()
    daemon_load.print_table({"runs": [r]}, buf)
    assert r["profile"] == "robust" and "robust" in buf.getvalue()  # the daemon's default
    json.dumps(r)


@pytest.fixture(scope="module")
def tiny_replay():
    """``benchmarks.replay_speed`` on a 6 s log, replayed once (a few seconds)."""
    return replay_speed.run(minutes=0.1, reps=1, paper=False)


def test_replay_speed_on_a_6_s_log(tiny_replay):
    res = tiny_replay
    assert res["benchmark"] == "replay_speed" and res["identical"], res["runs"]
    lg = res["log"]
    assert math.isclose(lg["duration_s"], 6.0, abs_tol=0.1) and lg["complete"]
    assert lg["records"]["/imu/raw"] >= 590 and lg["records"]["/gps/fix"] >= 59
    assert len(lg["paths"]) == 1 and lg["profile"] == "robust"
    (r,) = res["runs"]
    assert r["rc"] == 0 and r["command"].startswith("companion replay ") and "--check" in r["command"]
    for v in (r["wall_s"], r["cpu_s"], res["startup"]["wall_s"], res["x_real_time"], lg["gen_wall_s"]):
        assert _finite(v) and v > 0
    assert "paper" not in res
    buf = io.StringIO()
    replay_speed.print_table(res, buf)
    assert "IDENTICAL" in buf.getvalue()
    json.dumps(res)


def test_run_all_table_format(tiny_replay):
    rep_rows, _ = run_all.replay_rows(False, res=tiny_replay)
    rows = [run_all._row("a", 1.5, "ms", "<= 2", True, "python -m x"), *rep_rows]
    buf = io.StringIO()
    run_all.print_table(rows, buf)
    out = buf.getvalue().splitlines()
    assert out[0].split()[:5] == ["name", "value", "unit", "target", "pass"]
    assert "PASS" in out[1]
    assert rows[1]["name"].startswith("replay throughput, 0.1-min 100 Hz log")
    assert rows[1]["unit"] == "x real time" and rows[1]["target"] == ">= 300"
    assert rows[1]["command"] == "python -m benchmarks.replay_speed --minutes 0.1 --reps 1 --no-paper"
    assert run_all.markdown_table(rows).startswith("| name |")


@pytest.mark.parametrize("mod", ["benchmarks.latency", "benchmarks.run_all", "benchmarks.daemon_load",
                                 "benchmarks.replay_speed"])
def test_modules_import_and_their_command_lines_parse(mod, capsys):
    """Each module imports, says what it measures, and its ``python -m`` entry point
    parses (``--help`` exits 0 with a usage line)."""
    m = importlib.import_module(mod)
    assert m.__doc__ and m.__doc__.strip().splitlines()[0].strip()
    assert callable(getattr(m, "main", None)), f"{mod} has no main()"
    with pytest.raises(SystemExit) as exc:
        m.main(["--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out
