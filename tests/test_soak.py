"""The soak (companion/soak.py) for one minute: no leak, no drift, no exception."""

from __future__ import annotations

import subprocess
import sys

from companion.soak import Sample, verdict


def _heap(kb: list[int]) -> list[Sample]:
    return [Sample(t=12.0 + 2 * i, rss_kb=k + 50_000, fds=11, fps=30.0, cpu_ms_per_frame=15.0,
                   nav=30, anon_kb=k) for i, k in enumerate(kb)]


def test_the_heap_check_tells_a_leak_from_the_allocators_sawtooth():
    sawtooth = [120_000, 134_000, 121_000, 136_000, 122_000, 135_000, 120_000, 136_000]
    leak = [120_000 + 3_000 * i for i in range(8)]  # +20 % over the run
    ok, notes = verdict(_heap(sawtooth), "", True, 60.0, 0.05, 0.15)
    assert ok, notes
    ok, notes = verdict(_heap(leak), "", True, 60.0, 0.05, 0.15)
    assert not ok and any(n.startswith("FAIL: memory") for n in notes), notes


def _cpu(ms: list[float]) -> list[Sample]:
    return [Sample(t=12.0 + 2 * i, rss_kb=170_000, fds=11, fps=30.0, cpu_ms_per_frame=m,
                   nav=30, anon_kb=120_000) for i, m in enumerate(ms)]


def test_the_drift_check_tells_a_slower_frame_from_a_busy_neighbour():
    busy = [30.0, 31.0, 30.5, 30.2, 31.5, 30.1] + [30.4, 62.0, 45.0, 30.3, 50.0, 38.0]
    slower = [30.0, 31.0, 30.5, 30.2, 31.5, 30.1] + [36.5, 37.0, 36.2, 38.0, 36.8, 37.5]
    ok, notes = verdict(_cpu(busy), "", True, 60.0, 0.05, 0.15)
    assert ok, notes
    ok, notes = verdict(_cpu(slower), "", True, 60.0, 0.05, 0.15)
    assert not ok and any(n.startswith("FAIL: frame time") for n in notes), notes


def test_one_minute_soak_passes(tmp_path):
    out = tmp_path / "soak.txt"
    # One minute on a shared machine: neighbours come and go within it, so the drift limit
    # is twice the long soak's (15 %), which would still catch a frame time growing. The
    # memory limit likewise: a 2 s sample can land on the transient arrays of a token
    # search (RssAnon 126-142 MB within one healthy minute), which a ten-minute soak's
    # halves average out; a leak of a frame's image (0.9 MB) per second still fails.
    r = subprocess.run([sys.executable, "-m", "companion.soak", "--minutes", "1", "--out",
                        str(out), "--max-drift", "0.3", "--max-growth", "0.12"],
                       capture_output=True, text=True, timeout=180)
    report = out.read_text()
    assert r.returncode == 0 and "verdict: PASS" in report, report + r.stderr[-2000:]
    rows = [line for line in report.splitlines() if line[:7].strip().replace(".", "").isdigit()]
    assert len(rows) >= 25  # a sample every 2 s for a minute
    # Frames and navigation messages kept flowing in every sample after the warm-up (how
    # many per second is this shared machine's, and the verdict checks its drift).
    after = [row.split() for row in rows if float(row.split()[0]) >= 12.0]
    assert after and all(float(r[3]) > 0 and int(r[5]) > 0 for r in after), report
