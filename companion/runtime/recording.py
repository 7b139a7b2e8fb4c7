"""Recording of the processed camera stream, so that a dive can be replayed exactly.

A recording is ``NAME.avi`` (lossless FFV1, so replay sees the same pixels), the sidecar
``NAME.frames.csv`` (per frame: capture time, the autopilot's attitude matched to it and
how many changes of the ATTITUDE history it was matched from), ``NAME.attitude.csv``
(the history's changes, each ATTITUDE as it arrived) and ``NAME.config.toml`` (the
effective configuration). ``companion replay NAME.avi`` reads them when they are there
and then reproduces the live numbers.
"""

from __future__ import annotations

import csv
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.config import Config, dump_toml
from companion.types import Attitude, Frame

log = logging.getLogger("companion.runtime.recording")

ATTITUDE_FIELDS = ["roll", "pitch", "yaw", "p", "q", "r"]
SIDECAR_FIELDS = ["index", "t", *ATTITUDE_FIELDS, "t_camera", "attitude_changes"]


@dataclass(frozen=True)
class SidecarRow:
    """One frame of a recording's sidecar."""

    t: float  # capture time, monotonic seconds
    t_camera: float | None  # on the camera's clock (Frame.t_camera); None in older sidecars
    attitude: Attitude | None
    # changes of the ATTITUDE history the frame was matched from (attitude_path's first
    # ones); None: the attitude given as it is (older sidecars, a simulation)
    attitude_changes: int | None = None


def sidecar_path(video: Path) -> Path:
    return video.with_suffix(".frames.csv")


def attitude_path(video: Path) -> Path:
    return video.with_suffix(".attitude.csv")


class Recorder:
    def __init__(self, directory: Path, config: Config) -> None:
        self.config = config
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.video_path = directory / f"dive-{stamp}.avi"
        self._writer: cv2.VideoWriter | None = None
        self._csv = None
        self._rows = None
        self._failed = False
        self._journal = None
        self._journal_lock = threading.Lock()
        try:
            directory.mkdir(parents=True, exist_ok=True)
            self.video_path.with_suffix(".config.toml").write_text(dump_toml(config))
            self._csv = open(sidecar_path(self.video_path), "w", newline="")  # noqa: SIM115
            self._rows = csv.writer(self._csv)
            self._rows.writerow(SIDECAR_FIELDS)
        except OSError as e:
            self._fail(e)

    def _fail(self, e: Exception) -> None:
        if not self._failed:
            log.error("recording to %s stopped: %s; the sensor keeps running",
                      self.video_path.parent, e)
        self._failed = True
        self.close()

    def write_attitude(self, entry: tuple) -> None:
        """One change of the ATTITUDE history (its ``journal``; the link's thread)."""
        with self._journal_lock:
            if self._failed:
                return
            try:
                if self._journal is None:
                    self._journal = open(attitude_path(self.video_path), "w",  # noqa: SIM115
                                         newline="")
                csv.writer(self._journal).writerow([repr(x) if isinstance(x, float) else x
                                                    for x in entry])
            except (OSError, ValueError) as e:  # ValueError: closed by a failed write
                self._fail(e)

    def write(self, frame: Frame, attitude: Attitude | None,
              attitude_changes: int | None = None) -> None:
        if self._failed or self._rows is None:
            return
        try:
            if self._writer is None:
                h, w = frame.image.shape[:2]
                self._writer = cv2.VideoWriter(
                    str(self.video_path), cv2.VideoWriter_fourcc(*"FFV1"),
                    self.config.camera.fps, (w, h),
                )
                if not self._writer.isOpened():
                    raise OSError("cannot open the video writer")
            self._writer.write(frame.image)
            a = attitude
            # repr: the full float, so that replay computes with the very same numbers
            att = [""] * 6 if a is None else [repr(x) for x in (a.roll, a.pitch, a.yaw, a.p,
                                                                 a.q, a.r)]
            t_camera = "" if frame.t_camera is None else repr(frame.t_camera)
            changes = "" if attitude_changes is None else attitude_changes
            self._rows.writerow([frame.index, repr(frame.t), *att, t_camera, changes])
            self._csv.flush()
            if self._journal is not None:
                with self._journal_lock:
                    self._journal.flush()
        except (OSError, cv2.error) as e:
            self._fail(e)

    def close(self) -> None:
        if self._journal is not None:
            try:
                self._journal.close()
            except OSError:
                pass
            self._journal = None
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self._csv is not None:
            try:
                self._csv.close()
            except OSError:
                pass
            self._csv = None
            self._rows = None


def replayed_frame(sidecar: list[SidecarRow] | None, index: int, image: np.ndarray,
                   video_t: float) -> tuple[Frame, Attitude | None]:
    """Frame ``index`` of a recording as it was taken: its sidecar's capture times and
    attitude, else the video's time and no attitude (a plain video, or past the sidecar)."""
    if sidecar is None or index >= len(sidecar):
        return Frame(index, video_t, image), None
    row = sidecar[index]
    return Frame(index, row.t, image, row.t_camera), row.attitude


def read_sidecar(video: Path) -> list[SidecarRow] | None:
    """Per-frame capture times and attitude of a recording, None if it has no sidecar."""
    path = sidecar_path(video)
    if not path.is_file():
        return None
    out: list[SidecarRow] = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            t = float(row["t"])
            att = None
            if row["roll"]:
                att = Attitude(t, *(float(row[k]) for k in ATTITUDE_FIELDS))
            t_camera = row.get("t_camera") or None
            changes = row.get("attitude_changes") or None
            out.append(SidecarRow(t, None if t_camera is None else float(t_camera), att,
                                  None if changes is None else int(changes)))
    return out


def read_attitude_journal(video: Path) -> list[tuple] | None:
    """The ATTITUDE history's changes of a recording, None if it has none."""
    path = attitude_path(video)
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        return [(row[0], *(float(x) for x in row[1:])) for row in csv.reader(f) if row]
