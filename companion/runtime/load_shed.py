"""Shedding work when the CPU cannot keep up with the camera (issue 34, budget mode).

The capture keeps only the newest frame, so a slow loop drops frames rather than queue
them; but then the velocity's time steps grow. Before that the service sheds, in order
(each adds to the ones before): 1. ``page``: the page's images at 2 per second, without
overlays; 2. ``tokens24``: at most 24 tokens, sought half as often, spread over the image;
3. ``tokens16``: at most 16 (four times the motion's minimum); 4. ``line_rate``: the line
template's velocity (the fusion lives on the tokens); 5. ``refine``: the tokens' sub-pixel
peak by the parabola alone (no Gauss-Newton steps); 6. ``line_half``: the line found on
every other frame, held in between (12.5 Hz at 25 frames/s), last: its position is what
the follower steers by.

The load is the loop's duty, the share of the wall time spent on frames rather than
waiting for one, over one-second windows: above ``shed_above`` one more step per window;
below ``restore_below`` for 5 s the last step is restored.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import TYPE_CHECKING

from companion.runtime.service_params import ServiceParams
from companion.vision.interest_areas import TokenParams

if TYPE_CHECKING:
    from companion.config import Config
    from companion.pipeline import VisionSensor

log = logging.getLogger("companion.runtime.load_shed")

STEPS = ("page", "tokens24", "tokens16", "line_rate", "refine", "line_half")
TOKEN_LIMITS = {"tokens24": 24, "tokens16": 16}
RESTORE_S = 5.0  # calm this long before a step is restored
WINDOW_S = 1.0  # the duty's window: a step's saving shows within it


class LoadShedder:
    """The shed level from the loop's duty; ``shed`` names what is shed now."""

    def __init__(self, params: ServiceParams) -> None:
        self.params = params
        self.level = 0
        self.duty = math.nan  # of the last whole window
        self._window_t: float | None = None
        self._busy = 0.0
        self._calm_since: float | None = None

    @property
    def shed(self) -> tuple[str, ...]:
        return STEPS[:self.level]

    def update(self, busy_s: float, now: float) -> bool:
        """The loop spent ``busy_s`` (wall) on a frame, ending at ``now`` (monotonic).
        Returns whether the level changed."""
        if self._window_t is None:
            self._window_t = now - busy_s
        self._busy += busy_s
        if now - self._window_t < WINDOW_S:
            return False
        self.duty = self._busy / (now - self._window_t)
        self._window_t, self._busy = now, 0.0
        p = self.params
        if not p.shed_load:
            return False
        if self.duty > p.shed_above:
            self._calm_since = None
            return self.level < len(STEPS) and self._set(self.level + 1)
        if self.duty >= p.restore_below or self.level == 0:
            self._calm_since = None
            return False
        self._calm_since = now if self._calm_since is None else self._calm_since
        if now - self._calm_since < RESTORE_S:
            return False
        self._calm_since = now
        return self._set(self.level - 1)

    def _set(self, level: int) -> bool:
        verb = "shedding" if level > self.level else "restoring"
        step = STEPS[max(level, self.level) - 1]
        self.level = level
        log.info("CPU: %s %s (the loop busy %.0f %% of the time; shed now: %s)", verb, step,
                 100 * self.duty, ",".join(self.shed) or "nothing")
        return True


def token_limit(shed: tuple[str, ...], configured: int) -> int:
    """Most tokens tracked with ``shed``: the configured number or a shed step's limit."""
    limits = [TOKEN_LIMITS[s] for s in shed if s in TOKEN_LIMITS]
    return min([configured, *limits])


def shed_token_params(shed: tuple[str, ...], configured: TokenParams) -> TokenParams:
    """The token tracker's parameters with ``shed``: from the ``configured`` ones, fewer
    tokens and, once any is shed, new ones sought half as often; with ``refine`` no
    Gauss-Newton steps after the parabolic peak."""
    limit = token_limit(shed, configured.max_tokens)
    params = configured
    if limit != configured.max_tokens:
        params = dataclasses.replace(params, max_tokens=limit,
                                     spawn_interval=2 * configured.spawn_interval)
    if "refine" in shed and configured.subpixel_iterations:
        params = dataclasses.replace(params, subpixel_iterations=0)
    return params


def apply(shed: tuple[str, ...], sensor: VisionSensor, config: Config) -> None:
    """Set the vision ``sensor``'s stages for ``shed`` (from ``config``'s when restored);
    the page's step is the service's."""
    sensor.tokens.params = shed_token_params(shed, config.tokens)
    sensor.tokens.keep_at_most(sensor.tokens.params.max_tokens)
    if "line_rate" in shed and not sensor.shed_rate:
        sensor.rate.reset()  # its template would be stale when restored
    sensor.shed_rate = "line_rate" in shed
    sensor.line_every = 2 if "line_half" in shed else 1
