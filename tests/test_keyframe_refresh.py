"""The frames an H.264 keyframe starves, told from the image (companion.vision.keyframe_refresh)."""

import cv2
import numpy as np
import pytest

from companion.vision.keyframe_refresh import RefreshDetector

rng = np.random.default_rng(5)
TEXTURE = cv2.GaussianBlur(rng.uniform(40, 200, (240, 320)).astype(np.float32), (0, 0), 1.0)


def _frame(sharp: bool, gain: float = 1.0) -> np.ndarray:
    """A P frame is the texture blurred a little (coded with few bits), a keyframe not."""
    img = TEXTURE if sharp else cv2.GaussianBlur(TEXTURE, (0, 0), 0.7)
    grey = np.clip(img * gain, 0, 255).astype(np.uint8)
    return cv2.merge([grey, grey, grey])


def _flags(sequence, detector=None):
    d = detector or RefreshDetector(1.15, 2)
    return [d.update(img, float(img.mean())) for img in sequence]


def test_the_two_frames_after_a_keyframe_are_flagged():
    seq = [_frame(False)] * 4 + [_frame(True)] + [_frame(False)] * 5
    assert _flags(seq) == [False] * 5 + [True, True] + [False] * 3
    d = RefreshDetector(1.15, 2)
    after = [(d.update(img, float(img.mean())), d.after_settling)[1] for img in seq]
    assert after == [False] * 7 + [True] + [False] * 2  # its pair holds a starved frame
    assert not any(_flags(seq, RefreshDetector(0.0, 2)))  # off


def test_a_stream_opens_with_a_keyframe_and_reopens_with_one_after_a_reset():
    """The first frame has no frame before it to rise from: it is a keyframe when the next
    is less sharp by the whole jump, at the start and again after a reset (a camera
    reconnected), but not when the first frames are alike."""
    seq = [_frame(True)] + [_frame(False)] * 4
    d = RefreshDetector(1.15, 2)
    assert _flags(seq, d) == [False, True, True, False, False]
    d.reset()
    assert _flags(seq, d) == [False, True, True, False, False]
    assert not any(_flags([_frame(False)] * 5))


def test_a_lasting_rise_or_a_lamp_is_no_keyframe():
    """A sharper scene that stays sharp (stones coming into view) and a lamp's step (the
    mean grey changes with the contrast) are not the encoder."""
    assert not any(_flags([_frame(False)] * 4 + [_frame(True)] * 5))
    assert not any(_flags([_frame(False, 0.8)] * 4 + [_frame(False, 1.2)]
                          + [_frame(False, 0.8)] * 4))


def _run(name, n, **supervisor):
    sim = pytest.importorskip("companion.sim")
    from companion.bench.run import scenario_config
    from companion.pipeline import Pipeline
    from companion.types import Frame

    scene = sim.SyntheticScene(name, seed=0)
    cfg = scenario_config(scene)
    if supervisor:
        cfg = cfg.replace("supervisor", **supervisor)
    pipeline = Pipeline(cfg)
    flagged, err = [], []
    for i in range(n):
        img, truth = scene.render(i)
        m, e = pipeline.process(Frame(i, truth.t, img), scene.attitude(truth.t))
        if m.verdict.settling:
            flagged.append(i)
        if e.speed_ok and i >= 20:
            err.append((e.u - truth.u, e.v - truth.v))
    return flagged, float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))


def test_h264_keyframes_are_found_and_their_aftermath_predicted_through():
    """grass_h264 (1.5 Mbit/s, a keyframe each second): the two frames after each keyframe
    carry 10-17 mm/s of token error and centimetres of laser altitude; predicted through
    instead of fused, the velocity's error is less than 0.6 of what it was."""
    flagged, rms = _run("grass_h264", 125)
    assert flagged == [1, 2, 31, 32, 61, 62, 91, 92, 121, 122]
    none, rms_fused = _run("grass_h264", 125, refresh_jump=0.0)
    assert none == []
    assert rms < 0.6 * rms_fused
