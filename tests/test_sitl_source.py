"""The SITL camera without SITL: frame times at the configured rate, or paced to what the
renderer manages with one warning (a made-up SIM_STATE getter stands for the bridge)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_config
from companion.runtime.sitl_source import PACE_AFTER, SitlSource
from companion.types import SimState


def source(fps: float, fresh: bool = True) -> SitlSource:
    """A source at ``fps`` whose vehicle sits 1 m above the default world's bed, moving
    north at 0.3 m/s; ``fresh``: its SIM_STATE is always new, else 1 s old."""
    cfg = load_config(None)

    def sim_state() -> SimState:
        t = time.monotonic() - (0.0 if fresh else 1.0)
        return SimState(t, -35.0, 149.0, -2.0, 0.0, 0.0, math.radians(20.0), 0.3, 0.0, 0.0,
                        0.0, 0.0, 0.0)

    return SitlSource("sitl", replace(cfg.camera, fps=fps), cfg.lasers, cfg.service,
                      sim_state)


def run(src: SitlSource, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` frames: (before each read, its frame's time, after it, the rate set by it)."""
    src.open()
    rows = []
    for _ in range(n):
        before = time.monotonic()
        image = src.read()
        assert image is not None and image.shape == (480, 640, 3)
        rows.append((before, src.last_t, time.monotonic(), src.fps))
    return tuple(np.array(rows).T)


def paced_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and "paced to" in r.getMessage()]


def test_a_rate_beyond_the_renderer_is_paced_with_one_warning(caplog):
    caplog.set_level(logging.INFO, logger="companion.runtime.sitl_source")
    src = source(1000.0)
    before, t, after, fps = run(src, PACE_AFTER + 20)
    (warning,) = paced_warnings(caplog)
    assert "too slow for [camera] fps 1000" in warning
    assert src.paced and src.fps < 1000.0
    # each frame is stamped with when its pose was taken: its slot, which a late read
    # began less than a (paced) interval after ...
    assert np.all(before - 1.0 / fps.min() < t) and np.all(t <= after)
    for tk in t[-10:]:
        assert src._truths[tk][0].pose.t == tk
    # ... the frames a paced interval apart at least (the one set by the frame before)
    assert np.all(np.diff(t) >= 1.0 / fps[:-1] - 1e-9)
    paced = np.diff(t[PACE_AFTER:])
    assert paced.mean() >= src.render_s / src.rendered  # no faster than it renders
    assert f"paced to {fps[PACE_AFTER - 1]:.1f} frames/s" in warning
    src.close()
    assert "frames/s delivered" in caplog.records[-1].getMessage()


def test_a_rate_the_renderer_keeps_is_kept_exactly(caplog):
    caplog.set_level(logging.INFO, logger="companion.runtime.sitl_source")
    src = source(5.0)
    _, t, _, fps = run(src, PACE_AFTER + 2)
    assert not paced_warnings(caplog) and not src.paced
    np.testing.assert_allclose(np.diff(t), 0.2, atol=1e-9)  # the configured slots
    assert np.all(fps == 5.0)


def test_no_frame_from_a_stale_sim_state():
    src = source(30.0, fresh=False)
    src.open()
    assert src.read() is None and src.anchor is None
    t0 = time.monotonic()
    assert src.read() is None
    assert time.monotonic() - t0 == pytest.approx(1 / 30, abs=0.03)  # still at the rate
