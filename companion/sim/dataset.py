"""Writing a scene to disk: lossless video, the calibration TOML and the truth CSV."""

from __future__ import annotations

import csv
import dataclasses
import math
import pathlib

import cv2

from companion.sim.render import SyntheticScene, Truth


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def config_toml(scene: SyntheticScene) -> str:
    """``[camera]`` and ``[lasers]`` sections with the DESIGN.md key names."""
    lines = [f"# synthetic scenario {scene.scenario.name!r}, seed {scene.seed}"]
    for section, params in (("camera", scene.camera), ("lasers", scene.lasers)):
        lines.append(f"\n[{section}]")
        for f in dataclasses.fields(params):
            value = getattr(params, f.name)
            if f.name == "fps":
                value = float(scene.fps)
            if isinstance(value, (list, tuple)):
                value = [[float(x) for x in v] if isinstance(v, (list, tuple)) else float(v)
                         for v in value]
            lines.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _csv_value(value: object) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def write_dataset(
    scene: SyntheticScene, out_dir: str | pathlib.Path, n_frames: int | None = None
) -> pathlib.Path:
    """Render ``n_frames`` (default: the scenario's length) into ``out_dir``.

    Writes ``video.avi`` (lossless FFV1), ``config.toml`` and ``truth.csv`` (one row per
    frame, every :class:`Truth` field; booleans 0/1, NaN as ``nan``). Returns ``out_dir``.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = scene.n_frames if n_frames is None else int(n_frames)
    size = (scene.camera.width, scene.camera.height)
    writer = cv2.VideoWriter(str(out / "video.avi"), cv2.VideoWriter_fourcc(*"FFV1"),
                             scene.fps, size)
    if not writer.isOpened():
        raise RuntimeError("cannot open an FFV1 video writer")
    names = [f.name for f in dataclasses.fields(Truth)]
    try:
        with open(out / "truth.csv", "w", newline="") as fh:
            rows = csv.writer(fh)
            rows.writerow(names)
            for i in range(n):
                image, truth = scene.render(i)
                writer.write(image)
                rows.writerow([_csv_value(getattr(truth, k)) for k in names])
    finally:
        writer.release()
    (out / "config.toml").write_text(config_toml(scene))
    return out
