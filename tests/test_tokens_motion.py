"""Tokens (Caccia section 5) and motion from their displacements (section 6)."""

import cv2
import numpy as np
import pytest

from companion.bench.run import scenario_config
from companion.pipeline import Pipeline
from companion.sim import SyntheticScene
from companion.types import Frame
from companion.vision.camera import CameraModel, CameraParams
from companion.vision.interest_areas import (
    TokenParams,
    TokenTracker,
    laplacian_8,
    local_variance,
    structure_ratio,
)
from companion.vision.laser_triangulation import AltimeterParams, LaserAltimeter
from companion.vision.pyramid import downscale
from companion.vision.token_motion import MotionEstimator, MotionParams, derotate, token_depths
from companion.vision.tracking_image import tracking_image

CAM = CameraModel(CameraParams())
DT = 1 / 30


def _texture(rng, shape=(1200, 1600)):
    tex = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 2.5)
    return np.clip((tex - tex.mean()) * 4 + 110, 0, 255).astype(np.float32)


def _shifted(tex, ox, oy, rng):
    g = cv2.warpAffine(tex, np.float32([[1, 0, -ox], [0, 1, -oy]]), (640, 480),
                       flags=cv2.INTER_CUBIC) + rng.normal(0, 1.5, (480, 640))
    return np.clip(np.stack([g, g, 0.25 * g], axis=-1), 0, 255).astype(np.uint8)


def test_band_pass_and_variance():
    flat = np.full((480, 640), 100, np.uint8)
    assert np.allclose(laplacian_8(downscale(flat, 4)), 0.0)
    assert laplacian_8(downscale(flat, 4)).shape == (120, 160)
    rng = np.random.default_rng(0)
    noisy = rng.integers(0, 255, (480, 640)).astype(np.uint8)
    assert local_variance(laplacian_8(downscale(noisy, 4)), 8).min() > 4.5


# The paper's tracker (log intensity), the default one (caustic filters switched on by
# the scene: off on this texture) and the caustic filters forced on: per-token precision,
# pixels (rms, |median|).
PAPER_TRACKING = TokenParams(ridge_px=0, highpass_px=0, template_px=32)


@pytest.mark.parametrize("params, rms, bias", [
    (PAPER_TRACKING, 0.1, 0.06),
    (TokenParams(), 0.1, 0.06),
    (TokenParams(caustics_ratio=0.0), 0.15, 0.1),
])
def test_tracker_subpixel_shift_and_spot_exclusion(params, rms, bias):
    rng = np.random.default_rng(1)
    tex = _texture(rng)
    tr = TokenTracker(params, CAM)
    spots = np.array([[250.0, 170.0], [390.0, 170.0], [390.0, 310.0], [np.nan, np.nan]])
    reach = params.template_px / 2 + params.exclude_radius_px
    off, step, errs, counts = np.array([300.0, 300.0]), np.array([3.3, -1.7]), [], []
    for _ in range(25):
        pairs = tr.update(_shifted(tex, *off, rng), exclude_px=spots)
        if len(pairs):
            errs.append(pairs[:, 1] - pairs[:, 0] + step)
            counts.append(len(pairs))
            d = np.abs(pairs[:, 1][:, None, :] - spots[None, :3])
            assert not np.any(np.all(d < reach, axis=2))  # no template over a spot
        off = off + step
    errs = np.vstack(errs)
    assert min(counts) >= 12
    assert np.sqrt(np.mean(errs**2)) < rms  # pixels, per token
    assert np.abs(np.median(errs, axis=0)).max() < bias


def _half_grating(rng):
    """The texture with its left half replaced by strong stripes that vary along x only
    (a joint, a straight edge: structure in one direction)."""
    tex = _texture(rng)
    x = np.arange(tex.shape[1], dtype=np.float32)
    stripes = 110 + 90 * np.sin(2 * np.pi * x / 24)
    tex[:, :620] = stripes[None, :620]
    return tex


def test_structure_ratio_on_blocks_and_crops_equals_the_whole_frame_s_box():
    """The structure tensor boxed on 2 x 2 blocks equals the 16 x 16 box of the frame
    halved at the blocks' top-left pixels, and each sub-image's crop the whole frame's."""
    rng = np.random.default_rng(3)
    half = np.clip(_texture(rng, (240, 320)) + rng.normal(0, 20, (240, 320)), 0, 255
                   ).astype(np.uint8)
    img = half.astype(np.float32)
    g = [cv2.Sobel(img, cv2.CV_32F, dx, 1 - dx, ksize=3, borderType=cv2.BORDER_REFLECT)
         for dx in (1, 0)]
    box = {"ksize": (16, 16), "normalize": False, "borderType": cv2.BORDER_REFLECT}
    a, b, c = (cv2.boxFilter(u * v, cv2.CV_32F, **box)[::2, ::2]
               for u, v in ((g[0], g[0]), (g[0], g[1]), (g[1], g[1])))
    root = np.sqrt(0.25 * (a - c) ** 2 + b * b)
    ref = (0.5 * (a + c) - root) / np.maximum(0.5 * (a + c) + root, 1e-12)
    inner = np.s_[4:-4, 4:-4]  # blocks whose box lies inside the frame
    at = np.arange(120 * 160).reshape(120, 160)[inner]
    np.testing.assert_array_equal(structure_ratio(half, 8, at), ref[inner])
    tr = TokenTracker(TokenParams(), CAM)
    whole = structure_ratio(half, 8, np.arange(120 * 160))
    for cell in range(len(tr._cells)):
        crop, at = tr._structure_crop(half, cell)
        real = tr._cell_members[cell] < len(tr._centres) - 1
        np.testing.assert_array_equal(structure_ratio(crop, 8, at)[real],
                                      whole[tr._structure_index[tr._cell_members[cell]]][real])


@pytest.mark.parametrize("ratio", [0.0, TokenParams().min_structure_ratio])
def test_tokens_need_structure_in_two_directions(ratio):
    rng = np.random.default_rng(5)
    tex = _half_grating(rng)
    tr = TokenTracker(TokenParams(min_structure_ratio=ratio), CAM)
    off, step, errs, xs = np.array([300.0, 300.0]), np.array([3.3, -1.7]), [], []
    for _ in range(15):
        pairs = tr.update(_shifted(tex, *off, rng))
        if len(pairs):
            errs.append(pairs[:, 1] - pairs[:, 0] + step)
            xs.append(pairs[:, 1, 0] + off[0])  # where on the texture
        off = off + step
    errs, xs = np.vstack(errs), np.concatenate(xs)
    on_stripes = xs < 620 - TokenParams().template_px / 2
    if ratio == 0.0:
        # The stripes' variance wins the paper's test; along them a match slides.
        assert on_stripes.mean() > 0.2
        assert np.percentile(np.abs(errs[on_stripes, 1]), 90) > 0.5
    else:
        assert not on_stripes.any()
        assert np.sqrt(np.mean(errs**2)) < 0.1


def _snow_token_rmse(exclude_asymmetry: float, n: int = 240) -> float:
    """The pipeline's token velocity RMSE (m/s, scaled to the true altitude, against the
    interval's mean velocity) over the first ``n`` frames of snow_mjpeg, with attitude."""
    scene = SyntheticScene("snow_mjpeg", seed=0)
    cfg = scenario_config(scene).replace("tokens", snow_exclude_asymmetry=exclude_asymmetry)
    pipe, errs, prev = Pipeline(cfg), [], None
    for i in range(n):
        image, truth = scene.render(i)
        m, _ = pipe.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        if prev is not None and m.tokens.ok and m.altimeter.ok:
            s = truth.altitude_m / m.altimeter.altitude_m
            errs.append((m.tokens.u * s - (truth.u + prev.u) / 2,
                         m.tokens.v * s - (truth.v + prev.v) / 2))
        prev = truth
    assert len(errs) > 0.95 * n
    return float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))


def test_tokens_with_a_snow_particle_are_left_out_of_the_motion():
    # 150 particles: a quarter of the frames have half the tokens' windows with one.
    kept = _snow_token_rmse(TokenParams().snow_exclude_asymmetry)
    every = _snow_token_rmse(0.0)
    assert kept < 0.9 * every and kept < 0.0045


def test_tracking_image_removes_caustic_folds_and_light_gain():
    """Thin bright folds multiplying the light, and a gain change, all but vanish from the
    tracking image (steps 2-4 of the tokens module); raw intensity keeps them."""
    rng = np.random.default_rng(4)
    albedo = _texture(rng)[:480, :640] / 255.0
    yy, xx = np.mgrid[:480, :640]
    folds = 1.0
    for phase in (xx / 97.0 + 0.3 * np.sin(yy / 41.0), yy / 83.0 + 0.3 * np.sin(xx / 53.0)):
        folds = folds + 6.0 * np.exp(-((np.sin(2 * np.pi * phase) / 0.06) ** 2))  # ~4 px wide
    clean = np.clip(100 * albedo, 0, 255).astype(np.uint8)
    lit = np.clip(70 * albedo * folds, 0, 255).astype(np.uint8)

    def ncc(a, b):
        a, b = a - a.mean(), b - b.mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    p = TokenParams()
    ti = [tracking_image(g, p.ridge_px, p.highpass_px) for g in (clean, lit)]
    log = [tracking_image(g, 0, 0) for g in (clean, lit)]
    assert ti[0].shape == (480, 640)
    inner = np.s_[20:-20, 20:-20]
    assert ncc(ti[0][inner], ti[1][inner]) > 0.88
    assert ncc(log[0][inner], log[1][inner]) < 0.65
    assert ncc(clean.astype(float), lit.astype(float)) < 0.35


def _synthetic_pairs(rng, v_body, w_body, plane, n=20, noise=0.0, outliers=0,
                     box=((40, 40), (600, 440))):
    """Pairs from projecting seabed points before/after a known motion (exact geometry),
    the points drawn in the pixel ``box``."""
    R = CAM.R_body_cam
    px = rng.uniform(*box, (n, 2))
    xy = CAM.normalize(px)
    Z = token_depths(xy, plane)
    X = np.column_stack((xy * Z[:, None], Z))
    rot, _ = cv2.Rodrigues(R.T @ np.asarray(w_body, float) * DT)
    # A constant body velocity under a constant turn: its displacement, in the previous
    # frame's axes, is the velocity turned by half the interval's rotation.
    half, _ = cv2.Rodrigues(np.asarray(w_body, float) * (DT / 2))
    Xn = (X - R.T @ half @ np.asarray(v_body, float) * DT) @ rot  # R^T (X - d), row-wise
    px2 = CAM.project(Xn) + rng.normal(0, noise, (n, 2))
    px2[:outliers] += rng.choice([-1, 1], (outliers, 2)) * rng.uniform(3, 10, (outliers, 2))
    A = np.column_stack((Xn[:, :2], np.ones(n)))
    plane_now = np.linalg.lstsq(A, Xn[:, 2], rcond=None)[0]
    return np.stack((px, px2), axis=1), tuple(plane_now)


def test_heave_prior_holds_the_divergence_of_a_clustered_few_tokens():
    # Tokens in one corner: their divergence barely tells dz from a translation, and eq. 17
    # alone trades one for the other; the altitude's rate as a prior keeps (u, v).
    rng = np.random.default_rng(5)
    me = MotionEstimator(MotionParams(), CAM)
    v = np.array([0.3, 0.1, 0.1])
    err = {None: [], 0.1: []}
    for _ in range(40):
        pairs, plane = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 1.0), n=8,
                                        noise=0.05, box=((420, 300), (600, 440)))
        for prior, e in err.items():
            tv = me.update(pairs, DT, plane, prior, (0.0, 0.0, 0.0))
            e.append(np.hypot(tv.u - v[0], tv.v - v[1]))
    alone, held = (float(np.sqrt(np.mean(np.square(err[k])))) for k in (None, 0.1))
    assert held < 0.75 * alone, (held, alone)  # 0.6 (seeds: 0.5-0.6)


def test_rotational_flow_signs_match_first_order_field():
    xy = np.array([[0.3, -0.2], [-0.1, 0.25], [0.0, 0.0]])
    omega = np.array([0.02, -0.03, 0.05])
    # Points as seen after the camera rotated by omega dt (no translation) ...
    rot, _ = cv2.Rodrigues(omega * DT)
    rays = np.column_stack((xy, np.ones(3))) @ rot
    cur = rays[:, :2] / rays[:, 2:]
    x, y = xy.T
    wx, wy, wz = omega
    flow = np.column_stack((x * y * wx - (1 + x * x) * wy + y * wz,
                            (1 + y * y) * wx - x * y * wy - x * wz))
    assert np.allclose((cur - xy) / DT, flow, rtol=0.02, atol=1e-4)
    # ... and derotation undoes it.
    back, _ = derotate(cur, np.ones(3), omega, DT)
    assert np.allclose(back, xy, atol=1e-12)


@pytest.mark.parametrize("heave_prior", [None, 0.04])
def test_motion_exact_with_rotation_heave_and_outliers(heave_prior):
    rng = np.random.default_rng(2)
    me = MotionEstimator(MotionParams(), CAM)
    v, w = np.array([0.25, -0.1, 0.04]), np.array([0.05, -0.04, 0.17])
    pairs, plane = _synthetic_pairs(rng, v, w, (0.1, -0.05, 0.9), outliers=4)
    tv = me.update(pairs, DT, plane, heave_prior, tuple(w))
    assert tv.ok and tv.n_inliers == 16
    # The prior is of the previous frame's body z (not the interval's middle one's).
    assert np.allclose([tv.u, tv.v, tv.w], v, atol=1e-6 if heave_prior is None else 1e-5)
    wrong = me.update(pairs, DT, plane, heave_prior, None)
    assert abs(wrong.u - v[0]) > 0.02  # pitch rate read as surge without derotation


def test_motion_ignores_a_coherent_minority():
    """Tokens caught by the two drifting caustic layers move with them, ~3 px/frame off the
    seabed: the RANSAC start takes the largest group, the seabed's 8 of 20 tokens."""
    rng = np.random.default_rng(5)
    me = MotionEstimator(MotionParams(), CAM)
    v = np.array([0.3, 0.05, 0.0])
    pairs, plane = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 0.8), noise=0.05)
    pairs[:6, 1] += [2.5, -1.7]
    pairs[6:12, 1] += [-1.0, 2.6]
    tv = me.update(pairs, DT, plane, 0.0, (0.0, 0.0, 0.0))
    assert tv.ok and tv.n_inliers == 8
    assert np.hypot(tv.u - v[0], tv.v - v[1]) < 0.003


def test_motion_covariance_and_minimum_tokens():
    rng = np.random.default_rng(3)
    me = MotionEstimator(MotionParams(), CAM)
    v = np.array([0.2, 0.1, 0.0])
    errs, sds = [], []
    for _ in range(40):
        pairs, plane = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 1.0), noise=0.1)
        tv = me.update(pairs, DT, 1.0, 0.0, (0.0, 0.0, 0.0))
        errs.append([tv.u - v[0], tv.v - v[1]])
        sds.append(np.sqrt(np.diag(tv.cov)))
    ratio = np.std(errs, axis=0) / np.mean(sds, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.6))  # covariance matches the scatter
    few, _ = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 1.0), n=3)
    assert not me.update(few, DT, 1.0, 0.0, None).ok


@pytest.mark.parametrize("noise_frames, lo, hi", [(30, 1.2, 3.2), (0, 8.0, np.inf)])
def test_covariance_floor_covers_errors_shared_by_all_tokens(noise_frames, lo, hi):
    """Each frame all tokens share one 0.3 px error (a caustic layer's pull, say) besides
    their own 0.1 px noise: the least-squares covariance alone (noise_frames = 0) is far too
    confident, the common-mode floor brings the normalized error near its 2 dof."""
    rng = np.random.default_rng(6)
    me = MotionEstimator(MotionParams(noise_frames=noise_frames), CAM)
    nees = []
    for k in range(150):
        v = np.array([0.2 + 0.002 * k, 0.1 - 0.001 * k, 0.0])  # accelerating
        pairs, _ = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 1.0), noise=0.1)
        pairs[:, 1] += rng.normal(0.0, 0.3, 2)
        tv = me.update(pairs, DT, 1.0, 0.0, (0.0, 0.0, 0.0))
        e = np.array([tv.u - v[0], tv.v - v[1]])
        if k >= 30:
            nees.append(e @ np.linalg.solve(tv.cov, e))
    assert lo < np.mean(nees) < hi


class _Pipeline:
    """Lasers -> tokens -> motion on one synthetic scenario, scored against truth."""

    def __init__(self, name, n, derotate=True):
        sim = pytest.importorskip("companion.sim")
        scene = sim.SyntheticScene(name, seed=0)
        cam = CameraModel(scene.camera)
        alt = LaserAltimeter(AltimeterParams(), cam, scene.lasers)
        tracker = TokenTracker(TokenParams(), cam)
        motion = MotionEstimator(MotionParams(), cam)
        dt = 1.0 / scene.fps
        self.errors, self.speeds, self.usable, self.ok, self.line_out_ok = [], [], 0, 0, 0
        self.signed = []
        self.line_out = 0
        prev, prev_alt, plane = None, None, None
        for i in range(n):
            img, truth = scene.render(i)
            fix = alt.update(img, scene.attitude(truth.t))
            pairs = tracker.update(img, exclude_px=np.array(fix.spots_px))
            if fix.ok:
                plane = fix.plane
            heave = None
            if fix.ok and prev_alt is not None:
                heave = -(fix.altitude_m - prev_alt) / dt
            prev_alt = fix.altitude_m if fix.ok else None
            if prev is not None and truth.image_usable and prev.image_usable:
                a0, a1 = scene.attitude(prev.t), scene.attitude(truth.t)
                rates = 0.5 * np.array([a0.p + a1.p, a0.q + a1.q, a0.r + a1.r])
                tv = motion.update(pairs, dt, plane if plane is not None else np.nan, heave,
                                   tuple(rates) if derotate else None)
                self.usable += 1
                self.line_out += not truth.line_visible
                if tv.ok:
                    self.ok += 1
                    self.line_out_ok += not truth.line_visible
                    ref = 0.5 * np.array([truth.u + prev.u, truth.v + prev.v])
                    self.errors.append(np.hypot(tv.u - ref[0], tv.v - ref[1]))
                    self.signed.append((tv.u - ref[0], tv.v - ref[1]))
                    self.speeds.append(np.hypot(*ref))
            prev = truth

    def rmse(self):
        return float(np.sqrt(np.mean(np.square(self.errors))))

    def budget(self, rel, absolute):
        return rel * float(np.sqrt(np.mean(np.square(self.speeds)))) + absolute


@pytest.mark.parametrize("name, n, rel, absolute", [
    ("clear", 90, 0.03, 0.005),
    ("turbid", 90, 0.06, 0.01),
])
def test_scene_velocity(name, n, rel, absolute):
    run = _Pipeline(name, n)
    assert run.ok >= 0.95 * run.usable
    assert run.rmse() <= run.budget(rel, absolute)


def test_scene_velocity_without_the_line():
    run = _Pipeline("line_loss", 150)
    assert run.line_out > 20
    assert run.ok >= 0.95 * run.usable and run.line_out_ok >= 0.95 * run.line_out
    assert run.rmse() <= run.budget(0.03, 0.005)


def test_wobble_derotation_at_least_halves_the_error():
    with_rates = _Pipeline("wobble", 60)
    without = _Pipeline("wobble", 60, derotate=False)
    assert with_rates.rmse() <= 0.5 * without.rmse()
    assert with_rates.rmse() <= with_rates.budget(0.03, 0.005)


def test_scene_velocity_under_caustics_without_bias():
    """The caustic layer drifting ~3 px/frame no longer drags the seabed tokens: with the
    13 px opening and high-pass the mean error from frame 70 on (altitude > 0.8 m) was
    (-15, -9) mm/s."""
    run = _Pipeline("caustics", 150)
    assert run.ok >= 0.95 * run.usable
    assert run.rmse() <= run.budget(0.03, 0.005)
    assert np.abs(np.mean(run.signed, axis=0)).max() < 0.005


def test_motion_without_consensus_nor_heave_gives_no_estimate():
    """Six tokens of which no two agree within consensus_px, heave and rates unknown: the
    RANSAC start keeps one token, too few for (dx, dy, dz) -- no estimate (the weighted
    normal matrix is singular; it used to raise LinAlgError)."""
    rng = np.random.default_rng(7)
    prev = rng.uniform([100, 100], [540, 380], (6, 2))
    cur = prev + np.column_stack((3.0 * np.arange(6), -2.0 * np.arange(6)))
    tv = MotionEstimator(MotionParams(), CAM).update(np.stack((prev, cur), axis=1), DT, 1.0)
    assert not tv.ok and tv.n_inliers == 1


@pytest.mark.parametrize("excess", [[[2.0, 0.5], [0.5, 1.0]], [[1.0, 2.0], [2.0, 0.5]],
                                    [[-1.0, 0.2], [0.2, -2.0]], [[0.0, 0.0], [0.0, 0.0]]])
def test_motion_common_floor_is_the_psd_projection_of_the_excess(excess):
    me = MotionEstimator(MotionParams(), CAM)
    me._n_d2 = 1
    me._d2 = [6.0 * excess[0][0], 6.0 * excess[0][1], 6.0 * excess[1][1]]
    me._ls = [0.0, 0.0, 0.0]
    val, vec = np.linalg.eigh(np.array(excess))
    assert np.allclose(me.common_floor(), (vec * np.maximum(val, 0.0)) @ vec.T, atol=1e-15)


def test_common_floor_leaves_out_the_laser_altitude_s_frame_to_frame_noise():
    """The lasers' depth jitters by 1 % a frame (compressed video smears the spots): the
    token velocity, scaled by it, jitters by 3 mm/s at 0.3 m/s. The fusion rescales both
    channels to its smoothed altitude, so that jitter is no error of what it fuses: the
    covariance's common-mode floor is measured on the image motion per unit depth and
    stays near the least-squares part (measured on the velocity it took the jitter in:
    about 3 mm/s)."""
    rng = np.random.default_rng(26)
    v = np.array([0.3, -0.1, 0.0])
    me = MotionEstimator(MotionParams(), CAM)
    for _ in range(60):
        pairs, _ = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 0.8), n=20, noise=0.02)
        c = 0.8 * (1.0 + 0.01 * rng.standard_normal())
        tv = me.update(pairs, DT, (0.0, 0.0, c), 0.0, (0.0, 0.0, 0.0))
        assert tv.ok and tv.u == pytest.approx(v[0] * c / 0.8, abs=0.002)
    assert np.sqrt(np.linalg.eigvalsh(tv.cov).max()) < 0.001


def test_caustic_filters_follow_the_scene_and_a_switch_restarts_the_tokens():
    sim = pytest.importorskip("companion.sim")
    clear, caustics = sim.SyntheticScene("clear", seed=0), sim.SyntheticScene("caustics", seed=0)
    tr = TokenTracker(TokenParams(), CameraModel(clear.camera))
    tr.update(clear.render(0)[0])
    # 40 sub-images; those whose best template has a bright tail (the line's white
    # patches, pale grains) get no token, refused as marine snow would be (35; 38 without)
    assert len(tr.update(clear.render(1)[0])) >= 30 and tr.caustics is False
    assert len(tr.update(caustics.render(40)[0])) == 0 and tr.caustics  # restarted ...
    assert len(tr.positions) >= 30  # ... with new tokens at once
    assert len(tr.update(caustics.render(41)[0])) >= 15 and tr.caustics
    always = TokenTracker(TokenParams(caustics_ratio=0.0), CameraModel(clear.camera))
    always.update(clear.render(0)[0])
    assert always.caustics


def test_camera_only_solves_the_turn_with_the_translation():
    """No rates: a 20 deg/s turn about the optical axis with 5 outliers of 20 tokens is
    solved with the translation (eqs. 16-17 plus the turn); left out, it reads as sway."""
    rng = np.random.default_rng(21)
    v, w = np.array([0.3, -0.1, 0.0]), np.array([0.0, 0.0, np.radians(20.0)])
    pairs, plane = _synthetic_pairs(rng, v, w, (0.0, 0.0, 0.8), n=20, noise=0.05, outliers=5)
    tv = MotionEstimator(MotionParams(), CAM).update(pairs, DT, plane, 0.0, None)
    assert tv.ok and tv.rates_from_image and tv.n_inliers == 15
    assert np.hypot(tv.u - v[0], tv.v - v[1]) < 0.002
    assert tv.rates[2] == pytest.approx(w[2], abs=0.01)
    assert tv.rates[:2] == (0.0, 0.0)  # roll and pitch unchecked on one frame: none
    fixed = MotionEstimator(MotionParams(turn_iterations=0), CAM).update(pairs, DT, plane, 0.0,
                                                                          None)
    assert np.hypot(fixed.u - v[0], fixed.v - v[1]) > 0.005


def _tilting_run(tilt_rates, plane_turns: bool, n_frames=30, seed=24):
    """Camera-only frames of exact pairs under ``tilt_rates`` (roll, pitch, rad/s); the
    laser plane turns with the camera or stays still. The last frame's result."""
    rng = np.random.default_rng(seed)
    v = np.array([0.3, -0.1, 0.0])
    w = np.array([*tilt_rates, np.radians(5.0)])
    turn = CAM.R_body_cam.T @ w * DT if plane_turns else np.zeros(3)  # camera frame
    me = MotionEstimator(MotionParams(), CAM)
    a = b = 0.0
    for _ in range(n_frames):
        pairs, _ = _synthetic_pairs(rng, v, w, (a, b, 0.8), n=20, noise=0.02)
        b -= turn[0]
        a += turn[1]  # the seabed's normal turns against the camera (TiltCheck)
        tv = me.update(pairs, DT, (a, b, 0.8), 0.0, None)
    return v, w, tv


def test_camera_only_roll_and_pitch_when_the_laser_plane_turns_with_them():
    """No rates: 10 deg/s of roll and pitch read as ~0.14 m/s of translation at 0.8 m.
    The tokens' second-order flow solves them; they are used once the laser plane has
    turned with them over the check's window."""
    rate = np.radians(10.0)
    v, w, tv = _tilting_run((rate, -rate), True)
    assert tv.ok and tv.rates_from_image
    assert tv.rates == pytest.approx(tuple(w), abs=np.radians(2.0))
    assert np.hypot(tv.u - v[0], tv.v - v[1]) < 0.02
    # The same tokens, the plane still: an unconfirmed tilt is taken as zero.
    v, w, still = _tilting_run((rate, -rate), False)
    assert still.rates[:2] == (0.0, 0.0) and np.hypot(still.u - v[0], still.v - v[1]) > 0.1


def test_an_unconfirmed_tilt_is_in_the_covariance():
    """Before the laser plane has confirmed the roll and pitch the tokens show (the first
    frames), they are left out, and the velocity errs by ~0.2 m/s: its covariance holds
    what they would have changed, so the fusion does not hold on to it once they are
    used. The same tokens without roll and pitch: no such term."""
    rate = np.radians(10.0)
    for n_frames, tilted in ((3, True), (3, False)):
        v, w, tv = _tilting_run((rate, -rate) if tilted else (0.0, 0.0), True, n_frames)
        error = np.hypot(tv.u - v[0], tv.v - v[1])
        sigma = np.sqrt(np.linalg.eigvalsh(tv.cov).max())
        assert tv.rates[:2] == (0.0, 0.0)
        if tilted:
            assert error > 0.1 and sigma > 0.5 * error
        else:
            assert error < 0.005 and sigma < 0.005


def test_camera_only_tilt_holds_through_a_reversal():
    """No rates: roll and pitch of +-3 deg at 2.5 and 3.3 s (wobble's; peaks of 7.5 and
    5.7 deg/s, up to 0.1 m/s of false translation at 0.8 m). Where the check's window lies
    astride a reversal the plane's net turn is too small to tell, but the rates at its end
    are not: the last verdict holds, and on every frame from the first agreement the
    velocity is within 2 cm/s (a verdict dropped there errs by up to 0.1 m/s)."""
    rng = np.random.default_rng(25)
    v = np.array([0.3, -0.1, 0.0])
    amp = np.radians(3.0)
    me = MotionEstimator(MotionParams(), CAM)
    a = b = 0.0
    errors, agreed = [], False
    for k in range(150):
        w = np.array([amp * 2 * np.pi / p * np.cos(2 * np.pi * k * DT / p) for p in (2.5, 3.3)]
                     + [np.radians(5.0)])
        pairs, _ = _synthetic_pairs(rng, v, w, (a, b, 0.8), n=20, noise=0.02)
        turn = CAM.R_body_cam.T @ w * DT
        b -= turn[0]
        a += turn[1]
        tv = me.update(pairs, DT, (a, b, 0.8), 0.0, None)
        agreed |= tv.rates[:2] != (0.0, 0.0)
        if agreed and np.hypot(*w[:2]) > np.radians(3.0):
            errors.append(np.hypot(tv.u - v[0], tv.v - v[1]))
    assert len(errors) > 100
    assert max(errors) < 0.02


def test_autopilot_rates_are_checked_against_the_image():
    """Right rates: fused with the image's turn, they stay within their noise (the
    rate_noise_rps key's 3 mrad/s: within 1 mrad/s here). A yaw rate of zero while the
    vehicle turns at 20 deg/s (a stale or wrong ATTITUDE): the image overrules it about
    the optical axis."""
    rng = np.random.default_rng(22)
    v, w = np.array([0.25, 0.05, 0.0]), np.array([0.02, -0.03, np.radians(20.0)])
    pairs, plane = _synthetic_pairs(rng, v, w, (0.0, 0.0, 0.8), n=20, noise=0.05)
    right = MotionEstimator(MotionParams(), CAM).update(pairs, DT, plane, 0.0, tuple(w))
    assert right.ok and not right.rates_from_image
    assert np.abs(np.array(right.rates) - w).max() < 1e-3
    assert np.hypot(right.u - v[0], right.v - v[1]) < 0.002
    wrong = MotionEstimator(MotionParams(), CAM).update(pairs, DT, plane, 0.0,
                                                        (w[0], w[1], 0.0))
    assert wrong.ok and wrong.rates_from_image
    assert wrong.rates[2] == pytest.approx(w[2], abs=0.01)
    assert np.hypot(wrong.u - v[0], wrong.v - v[1]) < 0.002


def test_camera_only_yaw_turns_against_dis():
    """The yaw_turns scene (20 deg/s peak), no attitude for anyone, DIS given the true
    altitude: the fused velocity is within 10 % of DIS median flow's error and shows no
    over-estimate of the speed beyond 5 % for more than 2 frames running (before the turn
    was solved: 24 mm/s against DIS 3.0, over-estimates of up to 16 % for 57 frames)."""
    from companion.bench.peers import DisFlow
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.sim import SyntheticScene
    from companion.types import Frame

    scene = SyntheticScene("yaw_turns", seed=0)
    pipeline, dis = Pipeline(scenario_config(scene)), DisFlow(scene.model)
    ours, peer, over = [], [], []
    for i in range(150):
        image, truth = scene.render(i)
        _, est = pipeline.process(Frame(i, i / scene.fps, image), None)
        out = dis.update(image, i / scene.fps, truth.altitude_m, None)
        if est.speed_ok and out.ok and i >= 10:  # after the filter's start
            ours.append(np.hypot(est.u - truth.u, est.v - truth.v))
            peer.append(np.hypot(out.u - truth.u, out.v - truth.v))
            over.append(np.hypot(est.u, est.v) > 1.05 * np.hypot(truth.u, truth.v))
    assert len(ours) >= 138
    assert np.sqrt(np.mean(np.square(ours))) <= 1.1 * np.sqrt(np.mean(np.square(peer)))
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate(([0], over, [0])))))[::2]
    assert runs.max(initial=0) <= 2


def test_one_wild_frame_does_not_widen_the_common_floor():
    """Tokens locked onto drifting snow for one frame (all 20 moved 0.3 m/s too fast,
    coherently: the fit cannot tell) put one huge second difference into the floor; it is
    shrunk to three times the running RMS, so five frames later the covariance is back
    under 3 mm/s (taken whole, it was still 5 cm/s)."""
    rng = np.random.default_rng(27)
    v = np.array([0.3, -0.1, 0.0])
    me = MotionEstimator(MotionParams(), CAM)
    for k in range(46):
        wild = k == 40
        pairs, plane = _synthetic_pairs(rng, v + (0.3, 0.0, 0.0) if wild else v, np.zeros(3),
                                        (0.0, 0.0, 0.8), n=20, noise=0.05)
        tv = me.update(pairs, DT, plane, 0.0, (0.0, 0.0, 0.0))
        if k == 39:
            before = np.sqrt(np.linalg.eigvalsh(tv.cov).max())
    assert before < 0.002
    assert np.sqrt(np.linalg.eigvalsh(tv.cov).max()) < 0.003


def _token_window_errors(name, life, n, window=8):
    """RMS error (m/s) of the token velocity averaged over ``window`` frames against the
    truth's, each frame's scaled to the true altitude (the lasers' share left out)."""
    scene = SyntheticScene(name, seed=0)
    pipeline = Pipeline(scenario_config(scene).replace("tokens", template_life=life))
    rows = []
    for i in range(n):
        image, truth = scene.render(i)
        m, _ = pipeline.process(Frame(i, i / scene.fps, image), scene.attitude(truth.t))
        s = truth.altitude_m / m.altimeter.plane[2] if m.altimeter.ok else np.nan
        rows.append((m.tokens.u * s, m.tokens.v * s, truth.u, truth.v))
    r = np.array(rows)
    # A pair measures the interval's mean velocity: against the mean of its ends' truth.
    err = r[1:, :2] - 0.5 * (r[1:, 2:] + r[:-1, 2:])
    err = err[10:][np.all(np.isfinite(err[10:]), axis=1)]
    means = [err[j:j + window].mean(axis=0) for j in range(len(err) - window)]
    return float(np.sqrt(np.mean(np.sum(np.square(means), axis=1))))


def test_a_template_kept_two_frames_cancels_its_own_error():
    """MJPEG at quality 30: a template cut from one frame carries that frame's blocks. Kept
    for two frames, its error enters one pair with + and the next with -: the tokens'
    velocity over 8 frames errs by 0.7 mm/s, against 1.3 cut each frame."""
    once = _token_window_errors("brick_mjpeg", 1, 100)
    kept = _token_window_errors("brick_mjpeg", 2, 100)
    assert kept < 0.7 * once and kept < 0.001


def test_the_heave_gives_the_altitude_rate_over_a_slope():
    """slope (10 degrees across the track): the plane's depth changes with the horizontal
    motion as well as with the heave (dc/dt = a u + b v - w); the tokens' altitude rate
    follows the truth's to a few mm/s, where minus the heave alone is 14 mm/s off."""
    scene = SyntheticScene("slope", seed=0)
    pipe, rate, heave, dh = Pipeline(scenario_config(scene)), [], [], []
    prev = None
    for i in range(120):
        image, truth = scene.render(i)
        m, _ = pipe.process(Frame(i, i / scene.fps, image), scene.attitude(i / scene.fps))
        if prev is not None and i >= 10 and m.tokens.ok:
            rate.append(m.tokens.altitude_rate)
            heave.append(-m.tokens.w)
            dh.append((truth.altitude_m - prev.altitude_m) * scene.fps)
        prev = truth
    rms = np.sqrt(np.mean(np.square(np.subtract(rate, dh))))
    rms_heave = np.sqrt(np.mean(np.square(np.subtract(heave, dh))))
    assert len(rate) > 100 and rms < 0.005 and rms_heave > 2 * rms


def test_the_altitude_rate_is_the_tokens_own_not_the_prior_fed_back():
    """Descending at 0.3 m/s at 2.5 m while the prior (the filter's lagging rate) still
    says level: eq. 17's heave is held by the prior (w near 0), but the altitude's rate
    the fusion gets is what the tokens' divergence alone gives, with its own variance.
    Fed the prior back, the altitude filter followed itself through ArduSub's descents
    (14 cm off in SITL)."""
    rng = np.random.default_rng(6)
    me = MotionEstimator(MotionParams(), CAM)
    v = np.array([0.0, 0.0, 0.3])
    rates, held, sds = [], [], []
    for _ in range(30):
        pairs, plane = _synthetic_pairs(rng, v, np.zeros(3), (0.0, 0.0, 2.5), n=20,
                                        noise=0.05)
        tv = me.update(pairs, DT, plane, 0.0, (0.0, 0.0, 0.0))
        rates.append(tv.altitude_rate)
        held.append(tv.w)
        sds.append(np.sqrt(tv.altitude_rate_var))
    assert abs(np.mean(held)) < 0.05  # the prior holds the fit's heave
    assert np.mean(rates) == pytest.approx(-0.3, abs=0.01)
    assert 0.5 < np.std(rates) / np.mean(sds) < 2.0  # its variance is about right
