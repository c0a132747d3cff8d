"""Camera streams as LeRobot stores them: one mp4 per camera and file, many episodes in a row.

Encoding and decoding go through PyAV (FFmpeg's libraries, bundled in its wheel): AV1 by
SVT-AV1 as LeRobot writes by default, H.264 for speed, and a lossless RGB H.264 (qp 0 in
RGB, no chroma subsampling) for bit-exact round trips (docs/lerobot.md, "Videos"). The
default is H.264 in 4:4:4 at crf 5: on the station's 32×32 frames AV1 in 4:2:0 at LeRobot's
crf 30 keeps about 32 dB PSNR, this about 42 (docs/experiments/2026-12-lerobot.md).
Frames are decoded once, in order, straight to the training resolution (swscale), so that
no full-size frame is kept.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Tuple

import numpy as np

from robottt.data.lerobot.layout import LeRobotFormatError
from robottt.sched import restore_thread_scheduling, thread_scheduling

#: Codec name → (encoder, pixel format, encoder options, the codec LeRobot's info names).
CODECS = {
    # LeRobot's default: AV1, yuv420p, a key frame every 2 frames (fast seeking), crf 30.
    "av1": ("libsvtav1", "yuv420p", {"g": "2", "crf": "30", "preset": "8"}, "av1"),
    # The default: no chroma subsampling (small frames lose most there), near-transparent.
    "h264": ("libx264", "yuv444p", {"g": "2", "crf": "5", "preset": "veryfast"}, "h264"),
    # Lossless: H.264 in RGB at qp 0 decodes to the exact input bytes.
    "lossless": ("libx264rgb", "rgb24", {"qp": "0", "g": "2", "preset": "veryfast"}, "h264"),
}
#: How a frame of another size is brought to the policy's square input.
RESIZE_MODES = ("squash", "crop")


def _quiet_svt() -> None:
    # SVT-AV1 prints its configuration to stderr unless told otherwise.
    os.environ.setdefault("SVT_LOG", "1")


def video_encoder(codec: str) -> tuple:
    """The encoder settings of a codec name of :data:`CODECS`, checked against this PyAV."""
    import av

    if codec not in CODECS:
        raise ValueError(f"video codec must be one of {sorted(CODECS)}, got {codec!r}")
    encoder = CODECS[codec][0]
    if encoder not in av.codecs_available:
        raise RuntimeError(f"this PyAV build has no {encoder} encoder (needed for {codec!r})")
    return CODECS[codec]


class VideoWriter:
    """Appends RGB frames ``[H, W, 3]`` uint8 to one mp4 at ``fps``; episodes follow each other."""

    def __init__(self, path: Path, width: int, height: int, fps: float, codec: str):
        import av

        _quiet_svt()
        encoder, pix_fmt, options, _ = video_encoder(codec)
        if codec != "lossless" and (width % 2 or height % 2):
            raise ValueError(f"{codec} needs even frame sizes, got {width}×{height}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.frames = 0
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream(encoder, rate=_rate(fps))
        self._stream.width, self._stream.height = int(width), int(height)
        self._stream.pix_fmt = pix_fmt
        self._stream.options = dict(options)
        self._shape = (int(height), int(width), 3)
        # SVT-AV1 run as root makes the thread that starts its encoder SCHED_FIFO at priority
        # 99 (docs/lerobot.md, "Videos"): a writer must not leave its caller real-time.
        self._sched = thread_scheduling()

    def write(self, frames: Iterable[np.ndarray]) -> None:
        import av

        for frame in frames:
            if frame.shape != self._shape or frame.dtype != np.uint8:
                raise ValueError(
                    f"{self.path}: frame {self.frames} is {frame.dtype} {frame.shape}, "
                    f"the stream takes uint8 {self._shape}"
                )
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            vf.pts = self.frames
            packets = self._stream.encode(vf)
            restore_thread_scheduling(self._sched)
            for packet in packets:
                self._container.mux(packet)
            self.frames += 1

    def close(self) -> None:
        packets = self._stream.encode()
        restore_thread_scheduling(self._sched)
        for packet in packets:
            self._container.mux(packet)
        self._container.close()


def _rate(fps: float):
    from fractions import Fraction

    return Fraction(fps).limit_denominator(1001)


def decode_video(path: Path, size: int, mode: str = "squash") -> Tuple[np.ndarray, np.ndarray]:
    """Every frame of an mp4 at ``size × size`` RGB, and each frame's timestamp in seconds.

    ``mode``: ``"squash"`` scales the whole frame to the square (the aspect ratio changes
    when the frame is not square); ``"crop"`` takes the centred square first, then scales.
    Returns ``(frames uint8 [N, size, size, 3], timestamps float64 [N])``.
    """
    import av

    if mode not in RESIZE_MODES:
        raise ValueError(f"resize mode must be one of {RESIZE_MODES}, got {mode!r}")
    if not path.is_file():
        raise LeRobotFormatError(f"video file {path} is missing")
    try:
        container = av.open(str(path))
    except av.error.FFmpegError as e:
        raise LeRobotFormatError(f"{path}: not a readable video ({e})") from e
    with container:
        if not container.streams.video:
            raise LeRobotFormatError(f"{path}: has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        frames, stamps = [], []
        try:
            for frame in container.decode(stream):
                frames.append(_resized(frame, size, mode))
                stamps.append(float(frame.time) if frame.time is not None else np.nan)
        except av.error.FFmpegError as e:
            raise LeRobotFormatError(
                f"{path}: decoding failed after {len(frames)} frames: {e}"
            ) from e
    if not frames:
        return np.zeros((0, size, size, 3), np.uint8), np.zeros(0)
    return np.stack(frames), np.asarray(stamps, dtype=np.float64)


def _resized(frame, size: int, mode: str) -> np.ndarray:
    w, h = frame.width, frame.height
    if mode == "crop" and w != h:
        side = min(w, h)
        rgb = frame.to_ndarray(format="rgb24")
        y0, x0 = (h - side) // 2, (w - side) // 2
        rgb = np.ascontiguousarray(rgb[y0 : y0 + side, x0 : x0 + side])
        if side == size:
            return rgb
        import av

        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
    if frame.width == size and frame.height == size:
        return frame.to_ndarray(format="rgb24")
    return frame.to_ndarray(width=size, height=size, format="rgb24", interpolation="AREA")
