"""Start-up: process start to the first navigation message at a MAVLink peer.

The service is started as its own process (``python -m companion run``) sending to a
pymavlink peer in this process (the soak's: HEARTBEAT and ATTITUDE back over loopback UDP);
the time runs from just before the process is spawned to the peer's first body-odometry
message, median of several starts. Also ``companion replay`` of the same video: wall time
against the processing time it reports, the difference being its start-up.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from companion.soak import Peer, stop

TARGETS_S = {"file": 1.0, "synthetic": 1.5}  # issue 18: camera or file 1.0 s, synthetic 1.5 s


@dataclass
class StartupRow:
    source: str
    seconds: list[float]

    @property
    def median(self) -> float:
        return statistics.median(self.seconds) if self.seconds else float("nan")


def first_delta_seconds(source: str, timeout_s: float = 30.0) -> float:
    """Seconds from spawning ``companion run --source SOURCE`` to the peer's first
    navigation message, VISION_POSITION_ESTIMATE or _DELTA (NaN if none within ``timeout_s``)."""
    peer = Peer()
    peer.start()
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--source", source,
         "--mavlink", f"udpout:127.0.0.1:{peer.port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while time.monotonic() - t0 < timeout_s and proc.poll() is None:
            if peer.navigation():
                return time.monotonic() - t0
            time.sleep(0.002)
        return float("nan")
    finally:
        stop(proc, peer)


def replay_overhead(video: Path, config: Path, out_dir: Path) -> tuple[float, float]:
    """(wall seconds of ``companion replay``, the processing seconds it reports)."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(video), "--config",
                        str(config), "--csv", str(out_dir / "replay.csv")],
                       capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    # "N frames in S s (F frames/s) -> OUT"
    words = r.stderr.strip().splitlines()[-1].split() if r.stderr.strip() else []
    processing = float(words[3]) if len(words) > 3 and words[2] == "in" else float("nan")
    return wall, processing


def measure(starts: int = 5, frames: int = 60) -> str:
    """The start-up table: a synthetic video written first (not timed), then ``starts``
    starts of the file and of the synthetic source, then one replay of the video."""
    from companion.sim import SyntheticScene, write_dataset

    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        out = write_dataset(SyntheticScene("clear", seed=0), Path(tmp), n_frames=frames)
        video = Path(out) / "video.avi"
        rows = [StartupRow("file", []), StartupRow("synthetic", [])]
        for _ in range(starts):
            rows[0].seconds.append(first_delta_seconds(str(video)))
            rows[1].seconds.append(first_delta_seconds("synthetic:clear"))
        wall, processing = replay_overhead(video, Path(out) / "config.toml", Path(tmp))
    return render(rows, frames, wall, processing)


def render(rows: list[StartupRow], frames: int, wall: float, processing: float) -> str:
    lines = ["", "Start-up: process start to the first navigation message "
             "(VISION_POSITION_ESTIMATE or _DELTA) at a pymavlink "
             f"peer (median of {len(rows[0].seconds)} starts)", "",
             "| source | median s | min s | max s | target s | |", "|---|---:|---:|---:|---:|---|"]
    for row in rows:
        s = row.seconds
        target = TARGETS_S[row.source]
        ok = "ok" if row.median <= target else "OVER"
        lines.append(f"| {row.source} | {row.median:.2f} | {min(s):.2f} | {max(s):.2f} | "
                     f"{target:.1f} | {ok} |")
    lines.append(f"\n`companion replay` of a {frames}-frame video: {wall:.2f} s wall = "
                 f"{processing:.2f} s processing + {wall - processing:.2f} s start-up\n")
    return "\n".join(lines) + "\n"
