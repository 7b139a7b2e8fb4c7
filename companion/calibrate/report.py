"""What a calibration prints and draws: the TOML section, the residuals, a PNG.

The PNG is drawn with OpenCV (no plotting library needed on the vehicle): on the left the
detected corners of every view over the image (coverage) with the residuals magnified,
on the right each view's rms reprojection error.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from companion.calibrate.intrinsics import Intrinsics
from companion.calibrate.laser_rays import RayFit

RESIDUAL_GAIN = 40.0  # residual vectors are drawn this many times longer


def _value(v: object) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_value(e) for e in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def section_toml(name: str, params: object) -> str:
    """``[name]`` and one ``key = value`` line per field of a parameter dataclass."""
    lines = [f"[{name}]"]
    lines += [f"{f.name} = {_value(getattr(params, f.name))}"
              for f in dataclasses.fields(params)]
    return "\n".join(lines) + "\n"


def camera_text(result: Intrinsics) -> str:
    """Residual lines (TOML comments) of a camera calibration."""
    out = [f"# {len(result.views)} views, rms reprojection error {result.rms_px:.3f} px, "
           f"image coverage {100 * result.coverage:.0f} % (8 x 6 cells)"]
    out += [f"#   {v.name}: {e:.3f} px, {len(v.image_points)} corners"
            for v, e in zip(result.views, result.view_rms_px, strict=True)]
    if result.dropped:
        out.append(f"# dropped (rms > 3x the median): {', '.join(result.dropped)}")
    return "\n".join(out) + "\n"


def lasers_text(fit: RayFit, how: str) -> str:
    out = [f"# {fit.n_samples} {how}; per laser: rms image residual, rms depth residual (eq. 3)"]
    out += [f"#   laser {j}: {fit.residual_px[j]:.3f} px, {1000 * fit.depth_residual_m[j]:.2f} mm"
            for j in range(len(fit.residual_px))]
    out.append(f"# area law (eq. 8) Z = sqrt(k / S): k = {fit.k_px2m2:.1f} px^2 m^2 "
               f"(rms {100 * fit.area_residual_rel:.2f} %); the altimeter uses fx fy A0 = "
               f"{fit.k_origins_px2m2:.1f} from these origins")
    return "\n".join(out) + "\n"


def camera_plot(result: Intrinsics, path: Path) -> None:
    """Write the coverage / residual picture of a camera calibration to ``path`` (PNG)."""
    w, h = result.size
    left = np.full((h, w, 3), 255, np.uint8)
    n = len(result.views)
    for i, (v, res) in enumerate(zip(result.views, result.residuals, strict=True)):
        hue = int(170 * i / max(n - 1, 1))
        colour = cv2.cvtColor(np.uint8([[[hue, 255, 200]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
        for p, r in zip(v.image_points, res, strict=True):
            a = (int(round(p[0])), int(round(p[1])))
            b = (int(round(p[0] + RESIDUAL_GAIN * r[0])), int(round(p[1] + RESIDUAL_GAIN * r[1])))
            cv2.circle(left, a, 2, colour, -1, cv2.LINE_AA)
            cv2.line(left, a, b, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(left, (0, 0), (w - 1, h - 1), (0, 0, 0), 1)
    cv2.putText(left, f"corners of {n} views, residuals x{RESIDUAL_GAIN:.0f}", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    right = np.full((h, 360, 3), 255, np.uint8)
    top = max(max(result.view_rms_px), 1e-6)
    bar_h = max(2, min(24, (h - 60) // max(n, 1)))
    for i, e in enumerate(result.view_rms_px):
        y = 40 + i * bar_h
        cv2.rectangle(right, (60, y), (60 + int(280 * e / top), y + bar_h - 2), (180, 120, 40), -1)
        cv2.putText(right, f"{i}", (30, y + bar_h - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(right, f"rms per view, max {top:.3f} px (all {result.rms_px:.3f})", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), np.hstack((left, right))):
        raise OSError(f"cannot write {path}")
