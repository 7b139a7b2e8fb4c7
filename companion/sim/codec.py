"""H.264 as an ROV camera streams it: the rendered frames through libx264 and back (PyAV).

Baseline-like settings of a camera's hardware encoder: no B-frames, a keyframe every
``gop`` frames and none elsewhere (no scene-cut detection), constant bit rate with a one
second VBV buffer (``vbv-maxrate`` = ``vbv-bufsize`` = the bit rate), x264's ``veryfast``
preset with ``zerolatency`` (one packet out per frame in), decoded by FFmpeg's h264
decoder to BGR. The encoder holds state (reference frames, rate control), so each group
of pictures is encoded by a fresh encoder from its keyframe: in-order rendering encodes
each frame once; a skip forward within the group encodes the skipped frames; any other
jump re-encodes from the keyframe at or before ``i``. Either way frame ``i`` comes out
identical (x264 on one thread is deterministic), so the scene's render(i) stays a pure
function of (seed, i).
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction

import numpy as np


class H264Stream:
    """Frames ``index`` (BGR uint8) through an H.264 encoder at ``kbps`` and back."""

    def __init__(self, width: int, height: int, fps: float, kbps: int, gop: int) -> None:
        import av  # the optional extra "scenes"

        self._av = av
        self.size = (int(width), int(height))
        self.fps = Fraction(fps).limit_denominator(1001)
        self.kbps = int(kbps)
        self.gop = int(gop)
        self._next: int | None = None  # the index the open encoder expects next
        self._encoder = self._decoder = None
        self.bytes_out = 0  # compressed bytes produced, for the measured bit rate

    def _open(self) -> None:
        av = self._av
        enc = av.CodecContext.create("libx264", "w")
        enc.width, enc.height = self.size
        enc.pix_fmt = "yuv420p"
        enc.time_base = 1 / self.fps
        enc.framerate = self.fps
        enc.bit_rate = 1000 * self.kbps
        enc.gop_size = self.gop
        enc.thread_count = 1
        enc.options = {
            "preset": "veryfast", "tune": "zerolatency",
            "x264-params": (f"keyint={self.gop}:min-keyint={self.gop}:scenecut=0:bframes=0:"
                            f"threads=1:vbv-maxrate={self.kbps}:vbv-bufsize={self.kbps}"),
        }
        dec = av.CodecContext.create("h264", "r")
        dec.thread_count = 1
        self._encoder, self._decoder = enc, dec

    def _code(self, index: int, image: np.ndarray) -> np.ndarray | None:
        frame = self._av.VideoFrame.from_ndarray(image, format="bgr24").reformat(
            format="yuv420p")
        frame.pts = index
        out = None
        for packet in self._encoder.encode(frame):
            self.bytes_out += packet.size
            for decoded in self._decoder.decode(packet):
                out = decoded.to_ndarray(format="bgr24")
        self._next = index + 1
        return out

    def frame(self, index: int, image: np.ndarray,
              raw: Callable[[int], np.ndarray]) -> np.ndarray:
        """Frame ``index`` as decoded; ``image`` is it before the codec, ``raw(j)`` gives
        frame ``j`` before the codec when the group has to be encoded from its keyframe."""
        start = index - index % self.gop
        if self._next is not None and start < self._next <= index:
            first = self._next  # the open encoder is in this group, not past the frame
        else:
            self._open()
            first = start
        for j in range(first, index):
            self._code(j, raw(j))
        out = self._code(index, image)
        if out is None:
            raise RuntimeError("the H.264 decoder returned no frame for its packet")
        return out
