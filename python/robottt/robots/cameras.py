"""Camera sources of the bridge: each gives one RGB frame (uint8 ``[H, W, 3]``) per read.

- :class:`OpenCVCamera`: a V4L2 device or a video URL through OpenCV (imported when the
  camera is opened; ``pip install opencv-python-headless``);
- :class:`FilesCamera`: the image files of a folder (``.png``, ``.jpg``, ``.npy``) in name
  order, one per read, looping; for tests and dry runs;
- :class:`SimCamera`: the frames the MuJoCo station renders, from a
  :mod:`robottt.robots.sim_follower` camera server over portal.

:func:`fit` brings a frame to the policy's square ``size`` (``squash`` the whole frame, or
``crop`` the centred square first). Every failure is a :class:`CameraError` naming the camera.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Optional

import numpy as np

from robottt.robots.errors import CameraError, ConfigError, FollowerError
from robottt.robots.follower import PortalPeer

RESIZE_MODES = ("squash", "crop")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".npy")


def check_frame(frame, name: str) -> np.ndarray:
    """``frame`` as a contiguous uint8 ``[H, W, 3]`` array, or a :class:`CameraError`."""
    if frame is None:
        raise CameraError(f"camera {name}: no frame")
    a = np.asarray(frame)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
        raise CameraError(f"camera {name}: frame is {a.dtype} {a.shape}, not uint8 [H, W, 3]")
    return np.ascontiguousarray(a)


def _resize(frame: np.ndarray, size: int) -> np.ndarray:
    """Area-average resampling to ``size × size`` (separable box weights; no OpenCV needed)."""
    h, w = frame.shape[:2]
    out = frame.astype(np.float32)
    for axis, n in ((0, h), (1, w)):
        edges = np.linspace(0.0, n, size + 1)
        lo, hi = edges[:-1], edges[1:]
        pix = np.arange(n)
        # weight of source pixel p in output cell i: its overlap with [lo_i, hi_i)
        wgt = np.clip(np.minimum(hi[:, None], pix + 1) - np.maximum(lo[:, None], pix), 0, None)
        wgt /= wgt.sum(axis=1, keepdims=True)
        out = np.tensordot(wgt, out, axes=([1], [axis]))
        if axis == 1:
            out = np.moveaxis(out, 0, 1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def fit(frame: np.ndarray, size: int, mode: str = "squash") -> np.ndarray:
    """``frame`` (uint8 ``[H, W, 3]``) as ``size × size``: ``squash`` scales the whole frame
    (the aspect ratio changes if it is not square), ``crop`` takes the centred square first."""
    if mode not in RESIZE_MODES:
        raise ConfigError(f"resize must be one of {RESIZE_MODES}, got {mode!r}")
    h, w = frame.shape[:2]
    if mode == "crop" and h != w:
        side = min(h, w)
        y0, x0 = (h - side) // 2, (w - side) // 2
        frame = frame[y0 : y0 + side, x0 : x0 + side]
    if frame.shape[:2] == (size, size):
        return np.ascontiguousarray(frame)
    return _resize(frame, size)


class Camera:
    """A camera source: :meth:`open`, :meth:`start` (ask for a frame), :meth:`read` (the frame:
    uint8 ``[H, W, 3]``), :meth:`close`; timeouts in s."""

    name = "camera"

    def open(self, timeout_s: float = 10.0) -> None:
        pass

    def start(self) -> None:
        """Asks for the next frame, so that several sources work at once (default: nothing)."""

    def read(self, timeout_s: float) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        pass


class OpenCVCamera(Camera):
    """``cv2.VideoCapture(device)``: a device index (``0`` for ``/dev/video0``), a device
    path or a URL; ``width``, ``height``, ``fps`` are asked of the device when given. A thread
    reads the device continuously; :meth:`read` gives the newest frame (RGB), or a
    :class:`CameraError` when there is none younger than ``max_age_s`` on ``clock`` (s)."""

    def __init__(
        self, name: str, device, width=None, height=None, fps=None, max_age_s=0.1, clock=None
    ):
        import time

        self.name, self.device = name, device
        self.width, self.height, self.fps = width, height, fps
        self.max_age_s, self.clock = float(max_age_s), clock or time.monotonic
        self._cap = self._cv2 = self._thread = None
        self._frame, self._stamp, self._error = None, None, None
        self._running = False
        self._cond = threading.Condition()

    def open(self, timeout_s: float = 10.0) -> None:
        try:
            import cv2
        except ImportError as e:
            raise CameraError(
                f"camera {self.name}: OpenCV is not installed ({e}): "
                "pip install opencv-python-headless"
            ) from None
        self._cv2 = cv2
        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            raise CameraError(f"camera {self.name}: cannot open OpenCV device {self.device!r}")
        for prop, v in (
            (cv2.CAP_PROP_FRAME_WIDTH, self.width),
            (cv2.CAP_PROP_FRAME_HEIGHT, self.height),
            (cv2.CAP_PROP_FPS, self.fps),
        ):
            if v is not None:
                cap.set(prop, float(v))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        self._cap, self._running = cap, True
        self._thread = threading.Thread(target=self._loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while self._running:
            ok, frame = self._cap.read()
            with self._cond:
                if ok and frame is not None:
                    self._frame, self._stamp, self._error = frame, self.clock(), None
                else:
                    self._error = f"OpenCV device {self.device!r} gave no frame"
                self._cond.notify_all()
            if not ok:
                self._cond_wait(0.01)  # a device that fails at once must not spin

    def _cond_wait(self, s: float) -> None:
        with self._cond:
            self._cond.wait(s)

    def read(self, timeout_s: float) -> np.ndarray:
        if self._cap is None:
            raise CameraError(f"camera {self.name}: not open")
        with self._cond:
            if self._frame is None:
                self._cond.wait(max(0.0, timeout_s))
            frame, stamp, error = self._frame, self._stamp, self._error
        if frame is None:
            raise CameraError(f"camera {self.name}: {error or 'no frame yet'}")
        age = self.clock() - stamp
        if age > self.max_age_s:
            why = f" ({error})" if error else ""
            raise CameraError(f"camera {self.name}: newest frame is {age * 1e3:.0f} ms old{why}")
        return self._cv2.cvtColor(check_frame(frame, self.name), self._cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class FilesCamera(Camera):
    """The image files of folder ``path`` in name order, one per read, from the first again
    after the last (``loop``, default) or a :class:`CameraError` (``loop=False``)."""

    def __init__(self, name: str, path, loop: bool = True):
        self.name, self.path, self.loop = name, Path(path), bool(loop)
        self._files: list = []
        self._i = 0

    def open(self, timeout_s: float = 10.0) -> None:
        if not self.path.is_dir():
            raise CameraError(f"camera {self.name}: folder {self.path} does not exist")
        self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise CameraError(
                f"camera {self.name}: no image files ({', '.join(IMAGE_SUFFIXES)}) in {self.path}"
            )
        self._i = 0

    def read(self, timeout_s: float) -> np.ndarray:
        if not self._files:
            raise CameraError(f"camera {self.name}: not open")
        if self._i >= len(self._files):
            if not self.loop:
                raise CameraError(f"camera {self.name}: no more files in {self.path}")
            self._i = 0
        f = self._files[self._i]
        self._i += 1
        try:
            if f.suffix.lower() == ".npy":
                frame = np.load(f, allow_pickle=False)  # a frame file is data, never code
            else:
                import imageio.v3 as iio

                frame = iio.imread(f)
                if frame.ndim == 3 and frame.shape[2] == 4:
                    frame = frame[..., :3]
        except Exception as e:  # unreadable or corrupt file: imageio's and numpy's errors vary
            raise CameraError(f"camera {self.name}: cannot read {f} ({e})") from None
        return check_frame(frame, self.name)


class SimCamera(Camera):
    """Camera ``camera`` (default: ``name``) of the MuJoCo station, from the
    :mod:`robottt.robots.sim_follower` camera server at ``address`` (its portal method
    ``get_frame(name)``)."""

    def __init__(self, name: str, address: str, camera: Optional[str] = None):
        self.name, self.address = name, address
        self.camera = camera or name
        self._peer = PortalPeer(f"camera {name}", address)
        self._asked = False

    def open(self, timeout_s: float = 10.0) -> None:
        if not self._peer.open(timeout_s):
            raise CameraError(
                f"camera {self.name}: the station's camera server at {self.address} did not "
                f"accept a connection within {timeout_s:g} s"
            )

    def start(self) -> None:
        self._peer.start_call("get_frame", self.camera)
        self._asked = True

    def read(self, timeout_s: float) -> np.ndarray:
        if not self._asked:
            self.start()
        self._asked = False
        try:
            frame = self._peer.finish_call("get_frame", timeout_s)
        except FollowerError as e:
            raise CameraError(f"camera {self.name}: {e}") from None
        return check_frame(frame, self.name)

    def close(self) -> None:
        self._peer.close()
