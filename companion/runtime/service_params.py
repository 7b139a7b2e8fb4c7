"""Parameters of the service loop (config section [service])."""

from __future__ import annotations

from dataclasses import dataclass

from companion.params import param


@dataclass(frozen=True)
class ServiceParams:
    source: str = param(
        "synthetic", "frame source: camera:N, /dev/videoN, a stream URL, a video file, "
        "synthetic[:SCENARIO] or sitl[:WORLD] (rendered from a simulator's SIM_STATE)"
    )
    mavlink: str = param(
        "udpout:127.0.0.1:14550", "pymavlink connection string to the autopilot "
        "(udpout:, udpin:, tcp:, or DEVICE,BAUD)"
    )
    tlog: str = param(
        "", "tlog path for every MAVLink message sent and received; empty for none"
    )
    record_dir: str = param(
        "", "directory for recordings of the processed camera stream (lossless video "
        "plus frame times and attitude) to replay later; empty for none"
    )
    status_interval_s: float = param(5.0, "seconds between status lines", lo=0.5, hi=3600)
    frame_timeout_s: float = param(
        1.0, "seconds without a frame before the camera counts as lost", lo=0.05, hi=60
    )
    reopen_backoff_min_s: float = param(
        0.5, "first wait before reopening a lost camera, seconds", lo=0.01, hi=60
    )
    reopen_backoff_max_s: float = param(
        8.0, "longest wait between camera reopen attempts, seconds", lo=0.1, hi=600
    )
    realtime: bool = param(
        True, "play video files and the synthetic scene at their frame rate (false: as "
        "fast as frames can be processed)"
    )
    loop_video: bool = param(
        False, "play a video file again from its start when it ends (soaks, demos)"
    )
    exposure: float = param(
        -1.0, "camera exposure (cv2.CAP_PROP_EXPOSURE); -1 leaves the camera's automatic "
        "exposure", lo=-1.0, hi=100000
    )
    opencv_threads: int = param(
        1, "OpenCV worker threads for the vision pipeline (0 = OpenCV's default)", lo=0,
        hi=64,
    )
    shed_load: bool = param(
        True, "when the loop is busy more than shed_above of the time, shed work in the "
        "documented order (the page's overlays, fewer tokens, the line template's "
        "velocity, the tokens' sub-pixel refinement, then the line on every other frame) "
        "instead of dropping frames; restored when it calms down"
    )
    shed_above: float = param(
        0.9, "share of the wall time the loop spends on frames above which one more step "
        "is shed (per second)", lo=0.1, hi=1.0,
    )
    restore_below: float = param(
        0.6, "... below which, for 5 s, the last step shed is restored", lo=0.0, hi=1.0,
    )
    allow_simulated_on_real: bool = param(
        False, "let a simulated camera (synthetic, sitl, a video file) feed an autopilot "
        "that is not a simulator (sends no SIM_STATE); off, navigation messages are "
        "withheld from it"
    )
    simulator_wait_s: float = param(
        5.0, "seconds after the autopilot's first heartbeat to wait for its SIM_STATE "
        "before a simulated camera refuses it", lo=1.0, hi=60.0
    )

    def __post_init__(self) -> None:
        if self.reopen_backoff_max_s < self.reopen_backoff_min_s:
            raise ValueError("reopen_backoff_max_s must be >= reopen_backoff_min_s")
        if self.restore_below >= self.shed_above:
            raise ValueError("restore_below must be < shed_above")
