"""The robust profile's attitude without GPS on BROAD trials (real IMU data, optical ground
truth), against VQF: per trial total RMSE <= max(1.5 x VQF, VQF + 1 deg) (docs/robust.md,
"Attitude without GPS").

Data: ``../shared/datasets/broad/*.hdf5`` relative to the repository root (not shipped);
reading it needs h5py (in the dev extra). Without either the test is skipped, saying why.
VQF numbers are computed in the same run if the ``vqf`` package is importable, else the
VQF totals measured with vqf 2.x on these files are used.

Four representative trials (~25 s): the two slow translations (10, 14: the tilt used to be
"explained" as accelerometer bias there, 30 deg / 20 deg total), tapping (24: shocks) and
fast rotation with breaks (09: the rotation-compensated low-pass at high rates). The whole
set runs with ``python -m benchmarks.attitude_broad --only robust,vqf --markdown``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BROAD = ROOT.parent / "shared" / "datasets" / "broad"
TRIALS = (
    "09_undisturbed_fast_rotation_with_breaks_B",
    "10_undisturbed_slow_translation_A",
    "14_undisturbed_slow_translation_with_breaks_B",
    "24_disturbed_tapping_A",
)
# VQF (default parameters, 9D) total RMSE in deg on these files, measured with vqf 2.x.
VQF_TOTAL_DEG = {
    "02_undisturbed_slow_rotation_B": 1.38,
    "03_undisturbed_slow_rotation_C": 1.93,
    "05_undisturbed_slow_rotation_with_breaks_B": 0.99,
    "09_undisturbed_fast_rotation_with_breaks_B": 1.49,
    "10_undisturbed_slow_translation_A": 1.80,
    "14_undisturbed_slow_translation_with_breaks_B": 0.73,
    "16_undisturbed_fast_translation_B": 0.74,
    "24_disturbed_tapping_A": 1.55,
    "30_disturbed_stationary_magnet_C": 2.57,
    "32_disturbed_attached_magnet_1cm": 7.67,
    "34_disturbed_attached_magnet_3cm": 3.35,
}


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


@pytest.mark.timeout(120)
@pytest.mark.parametrize("trial", TRIALS)
def test_robust_attitude_without_gps_within_vqf_bound(trial):
    from benchmarks.attitude_broad import evaluate_trial, vqf_bound_deg

    have_vqf = importlib.util.find_spec("vqf") is not None
    res = evaluate_trial(str(BROAD / f"{trial}.hdf5"), ("robust", "vqf") if have_vqf else ("robust",))
    vqf_total = res["vqf"]["total_deg"] if have_vqf else VQF_TOTAL_DEG[trial]
    robust = res["robust"]
    bound = vqf_bound_deg(vqf_total)
    assert robust["total_deg"] <= bound, (
        f"{trial}: robust total {robust['total_deg']:.2f} deg (heading {robust['heading_deg']:.2f}, "
        f"inclination {robust['inclination_deg']:.2f}) > bound {bound:.2f} (VQF {vqf_total:.2f})"
    )
    assert robust["resets"] == 0
