"""Cameras for the runner: RealSense (pyrealsense2), any UVC camera (OpenCV) and the simulator's renderer.

Every camera publishes `Frame`s: the image, the host time it was received, the camera's own
timestamp when it has one, and the capture time the runner pairs with robot state. The capture
time follows the latency model used in training (``capture = receive - latency``, the pipeline's
``camera.latency``), so at run time an observation is as old as it was in the data. Publishing
never waits for a consumer: the runner reads the latest frame, the recorder gets a callback that
only enqueues.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import LtdataError
from .timebase import now_ns

DEFAULT_LATENCY_S = 0.08  # the training pipelines' camera.latency (pipelines/*.toml)


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    index: int  # frames published by this camera before this one
    receive_ns: int  # monotonic host time the frame reached us
    capture_ns: int  # estimated moment the image was taken
    hardware_ns: int | None = None  # the camera's own clock (RealSense sensor timestamp), if any


class FrameHub:
    """Holds the latest frame and fans frames out to subscribers (who must not block)."""

    def __init__(self, name: str, latency_s: float):
        self.name = name
        self.latency_ns = round(latency_s * 1e9)
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._count = 0
        self._subscribers: list[Callable[[Frame], None]] = []

    def subscribe(self, fn: Callable[[Frame], None]) -> None:
        with self._lock:
            self._subscribers.append(fn)

    def unsubscribe(self, fn: Callable[[Frame], None]) -> None:
        with self._lock:
            if fn in self._subscribers:
                self._subscribers.remove(fn)

    def latest(self) -> Frame | None:
        return self._latest

    def publish(self, rgb: np.ndarray, receive_ns: int, hardware_ns: int | None = None,
                capture_ns: int | None = None) -> Frame:
        with self._lock:
            frame = Frame(rgb, self._count, receive_ns,
                          receive_ns - self.latency_ns if capture_ns is None else capture_ns, hardware_ns)
            self._count += 1
            self._latest = frame
            subscribers = list(self._subscribers)
        for fn in subscribers:
            fn(frame)
        return frame


class ThreadedCamera(FrameHub):
    """A device camera: a capture thread blocks on the device and publishes each frame on arrival."""

    width: int
    height: int
    fps: float

    def __init__(self, name: str, latency_s: float):
        super().__init__(name, latency_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None  # the reason capture ended, shown on the console

    def _open(self) -> None:
        raise NotImplementedError

    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        """Block for the next frame: (rgb, hardware_ns or None), or None at the end of a recording."""
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def start(self) -> None:
        self._open()
        self._thread = threading.Thread(target=self._loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                got = self._grab()
                if got is None:
                    self.error = "end of stream"
                    return
                self.publish(got[0], now_ns(), got[1])
        except Exception as exc:  # noqa: BLE001 - a dead camera must surface on the console, not kill the run
            self.error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close()


class RealSenseCamera(ThreadedCamera):
    """Intel RealSense colour stream (the paper's D415: 640x360 RGB at 30 Hz), live or from a `.bag`.

    Records the sensor timestamp (frame metadata, microseconds on the camera clock) as the
    hardware time; ingest fits the frame clock on it.
    """

    def __init__(self, name: str, serial: str = "", width: int = 640, height: int = 360, fps: float = 30.0,
                 latency_s: float = DEFAULT_LATENCY_S, bag: str | None = None):
        super().__init__(name, latency_s)
        self.serial, self.width, self.height, self.fps, self.bag = serial, width, height, fps, bag
        self._rs = None
        self._pipe = None

    def _open(self) -> None:
        from ..extras import require_extra

        rs = require_extra("pyrealsense2", "robot", "--camera realsense")
        self._rs = rs
        config = rs.config()
        if self.bag:
            config.enable_device_from_file(self.bag, repeat_playback=False)
        elif self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, int(self.fps))
        self._pipe = rs.pipeline()
        try:
            self._pipe.start(config)
        except RuntimeError as exc:
            raise LtdataError(f"RealSense {self.serial or self.bag or '(first device)'}: {exc}") from None

    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        rs = self._rs
        ok, frames = self._pipe.try_wait_for_frames(2000)
        if not ok:
            if self.bag:
                return None
            raise LtdataError(f"RealSense {self.serial or '(first device)'}: no frame for 2 s")
        color = frames.get_color_frame()
        rgb = np.asanyarray(color.get_data()).copy()
        hw = None
        if color.supports_frame_metadata(rs.frame_metadata_value.sensor_timestamp):
            hw = int(color.get_frame_metadata(rs.frame_metadata_value.sensor_timestamp)) * 1000
        return rgb, hw

    def _close(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None


class OpenCVCamera(ThreadedCamera):
    """Any UVC camera through OpenCV's VideoCapture (no hardware timestamps: receive time only)."""

    def __init__(self, name: str, index: int, width: int = 640, height: int = 360, fps: float = 30.0,
                 latency_s: float = DEFAULT_LATENCY_S):
        super().__init__(name, latency_s)
        self.index, self.width, self.height, self.fps = index, width, height, fps
        self._cap = None

    def _open(self) -> None:
        from ..extras import require_extra

        cv2 = require_extra("cv2", "robot", "--camera opencv:N")
        self._cv2 = cv2
        cap = cv2.VideoCapture(self.index)
        if not cap.isOpened():
            raise LtdataError(f"OpenCV camera {self.index} did not open")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._cap = cap

    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        ok, bgr = self._cap.read()
        if not ok:
            raise LtdataError(f"OpenCV camera {self.index}: read failed")
        return self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB), None

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def resize_for_policy(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Area-downscale by an integer factor (as publish's AREA filter does); other sizes pass through
    unchanged for the policy to resize."""
    h, w = size
    H, W = rgb.shape[:2]
    if (H, W) == (h, w) or H % h or W % w or H // h != W // w:
        return rgb
    f = H // h
    return rgb.reshape(h, f, w, f, 3).mean(axis=(1, 3)).round().astype(np.uint8)
