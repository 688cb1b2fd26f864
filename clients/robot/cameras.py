"""Optional OpenCV cameras. OpenCV is imported only when a camera is configured.

Each camera grabs on its own thread and keeps only the latest frame, so a slow or stalled camera
never delays a control tick: the tick takes whatever frame is newest (or none).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from clients.robot.config import CameraConfig
from rewind.observation import ImageArray

log = logging.getLogger(__name__)


class CameraError(RuntimeError):
    """A camera could not be opened, or OpenCV is not installed."""


def _import_cv2() -> Any:
    try:
        import cv2  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        raise CameraError(
            "cameras need OpenCV, which is not installed: pip install opencv-python-headless "
            "(or remove the cameras section from the robot config)"
        ) from None
    return cv2


class OpenCVCamera:
    """A V4L2/USB camera read with OpenCV, delivering (H, W, 3) uint8 RGB frames."""

    def __init__(self, config: CameraConfig, *, max_age_s: float = 0.2) -> None:
        self._cv2 = _import_cv2()
        self.name = config.name
        self._max_age_s = max_age_s
        cap = self._cv2.VideoCapture(config.device)
        if not cap.isOpened():
            raise CameraError(f"camera {config.name!r}: cannot open device {config.device!r}")
        cap.set(self._cv2.CAP_PROP_FRAME_WIDTH, config.width)
        cap.set(self._cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        self._cap = cap
        self._lock = threading.Lock()
        self._frame: ImageArray | None = None
        self._stamp = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name=f"camera-{config.name}", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok:
                log.warning("camera %s: read failed", self.name)
                self._stop.wait(0.1)
                continue
            rgb = np.ascontiguousarray(bgr[:, :, ::-1], dtype=np.uint8)
            with self._lock:
                self._frame, self._stamp = rgb, time.monotonic()

    def latest(self) -> ImageArray | None:
        """The newest frame, or None if there is none younger than ``max_age_s``."""
        with self._lock:
            if self._frame is None or time.monotonic() - self._stamp > self._max_age_s:
                return None
            return self._frame

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._cap.release()


class SimulatedCamera:
    """A camera for ``--simulate``: a (height, width, 3) uint8 test pattern at the configured
    capture size that changes every frame, so the crop/resize path runs without hardware."""

    def __init__(self, config: CameraConfig) -> None:
        self.name = config.name
        rows = np.arange(config.height, dtype=np.uint16)[:, None]
        cols = np.arange(config.width, dtype=np.uint16)[None, :]
        self._base = np.stack(
            [(rows + cols) % 256, np.broadcast_to(rows % 256, (config.height, config.width)),
             np.broadcast_to(cols % 256, (config.height, config.width))],
            axis=-1,
        ).astype(np.uint8)  # fmt: skip
        self._count = 0

    def latest(self) -> ImageArray:
        self._count += 1
        return np.roll(self._base, self._count, axis=1)

    def close(self) -> None:
        pass
