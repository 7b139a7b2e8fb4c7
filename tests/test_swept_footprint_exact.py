"""The swept footprint's arrays, bincount normal equations and batched edges (issue 34)
against the dense reference it replaced (tests/dense_footprint.py): the same shifts,
registration and swept depths, bit for bit, over sweeps with turns, lost spots, odometry
restarts and uneven frame intervals."""

from __future__ import annotations

import numpy as np
import pytest

from companion.vision.swept_footprint import SweptFootprint
from tests.dense_footprint import DenseFootprint

SPOTS = np.array([[-0.07, -0.07], [0.07, -0.07], [0.07, 0.07], [-0.07, 0.07]])


@pytest.mark.parametrize("lost", [0.0, 0.003, 0.05, 0.3])
def test_the_footprint_equals_the_dense_reference_bit_for_bit(lost):
    shifted = ties = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        new, ref = SweptFootprint(1.0, 0.07), DenseFootprint(1.0, 0.07)
        t, speed, turn = 0.0, rng.uniform(0.05, 0.5), rng.uniform(-0.6, 0.6)
        amp = rng.uniform(0.0, 0.03)
        for i in range(150):
            t += rng.choice([1 / 30, 1 / 15, 0.05]) if rng.uniform() > 0.01 else 2.0
            yaw = turn * t
            c, s = np.cos(yaw), np.sin(yaw)
            world = np.array([speed * t, 0.0]) + SPOTS @ np.array(((c, -s), (s, c))).T
            depth = (0.8 + 0.02 * np.sin(t) - amp * np.sin(2 * np.pi * world[:, 0] / 0.2)
                     + rng.normal(0, 0.0007, 4))
            hits = np.column_stack((SPOTS, depth))
            hits[rng.uniform(size=4) < lost] = np.nan
            plane = (0.8 + rng.normal(0, 0.003), rng.normal(0, 0.01), rng.normal(0, 0.01))
            velocity = None if i == 0 or rng.uniform() < 0.01 else \
                np.array((speed * c, speed * s, rng.normal(0, 0.03)))
            got = new.update(t, hits, yaw, velocity, plane)
            assert got == ref.update(t, hits, yaw, velocity, plane)
            assert (new.edges, new.tie_rms) == (ref.edges, ref.tie_rms)
            points = rng.uniform(-0.3, 0.3, (20, 2))
            np.testing.assert_array_equal(new.depth_at(points, 0.2), ref.depth_at(points, 0.2))
            shifted += got != 0.0
            ties += ref._registered
    assert shifted > 50 and ties > 300  # the sweeps do tie and shift
