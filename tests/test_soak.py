"""The soak (companion/soak.py) for one minute: no leak, no drift, no exception."""

from __future__ import annotations

import subprocess
import sys


def test_one_minute_soak_passes(tmp_path):
    out = tmp_path / "soak.txt"
    r = subprocess.run([sys.executable, "-m", "companion.soak", "--minutes", "1", "--out",
                        str(out)], capture_output=True, text=True, timeout=180)
    report = out.read_text()
    assert r.returncode == 0 and "verdict: PASS" in report, report + r.stderr[-2000:]
    rows = [line for line in report.splitlines() if line[:7].strip().replace(".", "").isdigit()]
    assert len(rows) >= 25  # a sample every 2 s for a minute
    assert sum(float(row.split()[3]) > 20 for row in rows) >= 20  # frames kept flowing
