"""What lies on the bed (companion.sim.features): buried stretches left out of the image and
of the truth, plain ropes without bands, clutter darkening the bed, in the closed loop's
scene and in the bench's."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_config
from companion.sim import features
from companion.sim.render import SyntheticScene
from companion.sim.sitl_scene import SitlScene
from companion.sim.sitl_world import LOCATION_SCALING_FACTOR, Anchor, PolylinePath, sim_pose
from companion.sim.world_file import WORLDS
from companion.types import SimState

LAT0, LON0 = -35.0, 149.0
CFG = load_config(None)
ANCHOR = Anchor(LAT0, LON0, 0.0)  # heading north: the lines run north


def at(world, forward_m: float, starboard_m: float = 0.0):
    s = SimState(100.0, LAT0 + forward_m / LOCATION_SCALING_FACTOR * 1e-7,
                 LON0 + starboard_m / (LOCATION_SCALING_FACTOR * math.cos(math.radians(LAT0)))
                 * 1e-7, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return sim_pose(s, ANCHOR, world.seabed(ANCHOR))


def render(world, pose):
    scene = SitlScene(world, ANCHOR, CFG.camera, CFG.lasers)
    image, truth = scene.render_pose(0, pose)
    return scene, image.astype(float).mean(axis=2), truth


def pixels(scene, pose, xy):
    """Exact (distorted) image pixels of bed points (north, east)."""
    pts = scene.to_camera(pose.pose, scene._seabed_3d(np.asarray(xy, float)))
    return np.round(scene.model.project(pts)).astype(int)


def between_bands(a: float, b: float) -> np.ndarray:
    """Abscissae in [a, b] halfway between two bands (0.045 m past a band's centre)."""
    k = np.arange(math.ceil(a / 0.09), math.floor(b / 0.09))
    return k * 0.09 + 0.045


def test_a_buried_stretch_is_absent_from_the_image():
    """1.0 m buried from 5.0 m along the line; the camera over 5.0 m sees the buried half
    ahead (the bed only) and the rope behind, pixel for pixel as the unburied world's."""
    gap = WORLDS["gap_1_0"]
    whole = replace(gap, buried=())
    pose = at(gap, 4.0)  # 5.0 m along the line (it starts 1 m behind the anchor)
    scene, img, truth = render(gap, pose)
    _, ref, truth_ref = render(whole, pose)
    line = gap.line(ANCHOR)
    ahead = pixels(scene, pose, line.points(between_bands(5.03, 5.35)))
    behind = pixels(scene, pose, line.points(between_bands(4.65, 4.97)))
    assert len(ahead) >= 3 and len(behind) >= 3
    bed = np.median(ref[:, : int(CFG.camera.cx) - 60])
    rope_ref = ref[ahead[:, 1], ahead[:, 0]]
    assert rope_ref.max() < 0.5 * bed  # where the rope lies in the unburied world
    assert img[ahead[:, 1], ahead[:, 0]].min() > 0.75 * bed  # buried: the bed only
    np.testing.assert_array_equal(img[behind[:, 1], behind[:, 0]],
                                  ref[behind[:, 1], behind[:, 0]])
    # 0.4 m of the line in view (> a third of the image height): still visible
    assert truth.line_visible and truth_ref.line_visible
    assert truth.line_offset_m == pytest.approx(0.0, abs=1e-9)


def test_the_truth_loses_the_line_where_all_in_view_is_buried():
    gap = WORLDS["gap_1_0"]
    _, _, truth = render(gap, at(gap, 4.5))  # over the gap's middle: all buried in view
    assert truth.image_usable and not truth.line_visible
    assert math.isnan(truth.line_offset_m)
    _, _, truth = render(replace(gap, buried=()), at(gap, 4.5))
    assert truth.line_visible


def test_a_plain_rope_has_no_bands_and_clutter_darkens_the_bed():
    """The clutter world: a plain rope 0.5 m to starboard (dark all along), a crack
    (the bed times 0.3 along its middle)."""
    world = WORLDS["clutter"]
    pose = at(world, 3.0, 0.25)  # between the two ropes
    scene, img, truth = render(world, pose)
    _, bare, _ = render(replace(world, lines=(), clutter=()), pose)
    line = world.line(ANCHOR)
    rope = pixels(scene, pose, line.points(np.arange(3.7, 4.3, 0.01), 0.5))
    assert np.all(img[rope[:, 1], rope[:, 0]] < 0.5 * bare[rope[:, 1], rope[:, 0]])
    assert truth.line_offset_m == pytest.approx(-0.25, abs=1e-6)  # ours, not the plain one
    pose = at(world, 6.0, 0.0)  # over the crack, 7 m along the line
    scene, img, _ = render(world, pose)
    _, bare, _ = render(replace(world, clutter=()), pose)
    crack = world.features(ANCHOR)[0]
    assert isinstance(crack, features.Stripe) and crack.shade == 0.3
    mid = pixels(scene, pose, crack.path.points(np.array([1.25, 1.35, 1.65, 1.75])))
    ratio = img[mid[:, 1], mid[:, 0]] / bare[mid[:, 1], mid[:, 0]]
    assert np.all(np.abs(ratio - 0.3) < 0.1), ratio


def test_the_bench_scene_draws_features_too():
    """features.draw on a bench frame: a stripe across the view darkens the bed where it
    lies and nowhere else."""
    scene = SyntheticScene("clear")
    pose = scene.motion.pose(0.0)
    centre = pose.position[:2]
    stripe = features.Stripe(PolylinePath((tuple(centre + (0.0, -1.0)),
                                           tuple(centre + (0.0, 1.0)))), 0.04, 0.5)
    light = scene._lighting(pose, 0.0, np.ones(3, np.float32))
    img = scene._seabed_albedo(pose).astype(np.float32) * light
    before = img.copy()
    features.draw(img, light, scene._feature_view(pose), [stripe])
    px = scene._project_canvas(pose, np.array([centre]))[0].round().astype(int)
    assert img[px[1], px[0]] == pytest.approx(0.5 * before[px[1], px[0]], rel=1e-5)
    far = scene._project_canvas(pose, np.array([centre + (0.2, 0.0)]))[0].round().astype(int)
    np.testing.assert_array_equal(img[far[1], far[0]], before[far[1], far[0]])
