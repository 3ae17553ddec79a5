"""`companion demo --wmm`: the simulated earth field and the fusion both use the World
Magnetic Model's declination at the origin, so the true heading still matches truth."""

import re
import subprocess

from conftest import REPO, companion_cmd, free_udp_port
from fusion.declination import declination_deg


def test_demo_with_wmm_declination(tmp_path):
    r = subprocess.run(
        companion_cmd("demo", "--wmm", "--duration", "16", "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}",
                      "--log-dir", str(tmp_path)),
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    m = re.search(r"declination ([+-]\d+\.\d+) deg \(WMM-2025", r.stderr)
    assert m, r.stderr
    from datetime import datetime, timezone

    assert abs(float(m.group(1)) - declination_deg(37.5665, 126.978, 30.0, datetime.now(timezone.utc))) < 0.05
    att = float(re.search(r"attitude max (\d+\.\d+) deg", r.stdout).group(1))
    assert att < 5.0, r.stdout
