"""The unit file passes systemd-analyze verify (no output at all) and has exposure <= 2.0."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

UNIT = REPO / "systemd" / "gps-ins-companion.service"
INSTALLED_EXEC = "/opt/gps-ins-companion/bin/companion"

pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                reason="systemd-analyze is not installed on this machine")


@pytest.fixture()
def unit_copy(tmp_path: Path) -> Path:
    # verify checks that ExecStart= is executable: point it at this environment's Python,
    # which stands where `make install-service` puts the console script.
    text = UNIT.read_text()
    assert INSTALLED_EXEC in text
    out = tmp_path / UNIT.name
    out.write_text(text.replace(INSTALLED_EXEC, sys.executable))
    return out


def test_verify_prints_nothing(unit_copy):
    # verify exits 0 on parse errors and prints them as warnings: fail on any output.
    r = subprocess.run(["systemd-analyze", "verify", str(unit_copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "" and r.stderr.strip() == "", r.stdout + r.stderr


def test_security_exposure_at_most_2(unit_copy):
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit_copy)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.0


def test_unit_has_the_required_settings():
    text = UNIT.read_text()
    for line in ["Type=notify", "Restart=on-failure", "DevicePolicy=closed", "ProtectSystem=strict",
                 "SupplementaryGroups=i2c dialout", "StateDirectory=gps-ins-companion"]:
        assert line in text.splitlines(), line
    assert re.search(r"^WatchdogSec=\d+", text, re.M)
    assert "PrivateDevices=yes" not in text  # would hide /dev/i2c-* and the serial ports
    unit_section = text.split("[Service]")[0]
    assert "StartLimitIntervalSec=" in unit_section and "StartLimitBurst=" in unit_section
