"""Tuning from the page: validated as `check-config`, stages rebuilt off the frame path.

A change is validated by :meth:`companion.config.Config.replace` (the ranges and messages
of ``check-config``); for a vision section the stage is rebuilt here, in the web thread,
and the loop only swaps it in between frames (the stage restarts as after a reset).
Other sections are kept for saving and take effect at the next start.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config import Config, ConfigError, dump_toml
from companion.pipeline import Pipeline, VisionSensor
from companion.vision.camera import CameraModel
from companion.vision.interest_areas import TokenTracker
from companion.vision.laser_triangulation import LaserAltimeter
from companion.vision.line_geometry import LineDetector
from companion.vision.line_rate import LineRateEstimator
from companion.vision.supervisor import Supervisor
from companion.vision.token_motion import MotionEstimator

# sections whose stage is rebuilt live, with the stage attribute of VisionSensor
LIVE = ("supervisor", "line", "rate", "altimeter", "tokens", "motion", "camera", "lasers")
# the sections shown for tuning on the page (the vision stages and the fusion)
TUNABLE = LIVE + ("fusion",)
_CAMERA_STAGES = ("camera", "line", "rate", "altimeter", "tokens", "motion")


def _stage(config: Config, section: str) -> Any:
    cam = CameraModel(config.camera)
    return {
        "supervisor": lambda: Supervisor(config.supervisor),
        "line": lambda: LineDetector(config.line, cam),
        "rate": lambda: LineRateEstimator(config.rate, cam),
        "altimeter": lambda: LaserAltimeter(config.altimeter, cam, config.lasers),
        "tokens": lambda: TokenTracker(config.tokens, cam),
        "motion": lambda: MotionEstimator(config.motion, cam),
    }[section]()


def prepare(config: Config, section: str, key: str, value: Any
            ) -> tuple[Config, Callable[[Pipeline], None] | None]:
    """The configuration with one key changed and the function that applies it live.

    Raises
    ------
    ConfigError
        The value is refused; the message is that of ``check-config``.
    """
    if section not in TUNABLE:
        raise ConfigError(f"[{section}]: not tunable from the page")
    new = config.replace(section, **{key: value})
    if section not in LIVE:
        return new, None
    try:
        if section in ("camera", "lasers"):
            sensor = VisionSensor(new)
            stages = {name: getattr(sensor, name) for name in _CAMERA_STAGES}
        else:
            stages = {section: _stage(new, section)}
    except ValueError as e:  # a stage's cross-check of its parameters
        raise ConfigError(f"[{section}] {key}: {e}") from None

    def apply(pipeline: Pipeline) -> None:
        pipeline.sensor.config = new
        for name, stage in stages.items():
            setattr(pipeline.sensor, name, stage)

    return new, apply


def keys(config: Config) -> list[dict[str, Any]]:
    """The tunable keys with value, help, range and whether they apply live."""
    out = []
    for section in TUNABLE:
        obj = getattr(config, section)
        for f in dataclasses.fields(obj):
            meta = f.metadata
            out.append({
                "section": section, "key": f.name, "value": getattr(obj, f.name),
                "help": meta.get("help", ""), "lo": meta.get("lo"), "hi": meta.get("hi"),
                "choices": list(meta["choices"]) if meta.get("choices") else None,
                "live": section in LIVE,
            })
    return out


def save(config: Config, path: Path) -> Path | None:
    """Write the configuration to ``path``, the old file kept as ``path.bak``.

    Returns the backup's path (None when there was no old file). The new text is written
    to a temporary file first and renamed, so a failed write leaves the old file.
    Raises OSError with the reason when the directory cannot be written.
    """
    text = ("# ROV vision companion configuration, saved from the commissioning page.\n\n"
            + dump_toml(config))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    backup = None
    if path.exists():
        backup = path.with_name(path.name + ".bak")
        shutil.copy2(path, backup)
    os.replace(tmp, path)
    return backup
