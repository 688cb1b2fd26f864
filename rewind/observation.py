"""The observation value that flows from a robot or the sim into a policy.

One frozen type shared by the sim, the robot client (after decoding), the policies and the
services, so that no string-keyed batch crosses a module boundary.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]
ImageArray = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class CameraSpec:
    """A camera: its frames are (height, width, 3) uint8 RGB (the sim's, a robot's, a policy's)."""

    name: str
    height: int
    width: int

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"camera name must be a non-empty identifier, got {self.name!r}")
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"camera {self.name!r} size must be positive, got {self.height}x{self.width}")


@dataclass(frozen=True, slots=True)
class Observation:
    """One control-step observation.

    state: (S,) float32, proprioception in the LeRobot ``observation.state`` layout
        (per arm: 6 joint positions [rad], gripper opening [m], 7 velocities, 7 efforts).
    environment_state: (E,) float32 object state (the sim's, or a tracker's on a robot), or None.
    images: camera name -> (H, W, 3) uint8 RGB, possibly empty.
    timestamp_ns: capture time on the producer's monotonic clock.
    step_index: 0-based control step within the episode.
    """

    state: FloatArray
    environment_state: FloatArray | None = None
    images: Mapping[str, ImageArray] = field(default_factory=lambda: MappingProxyType({}))
    timestamp_ns: int = 0
    step_index: int = 0

    def __post_init__(self) -> None:
        if self.state.ndim != 1:
            raise ValueError(f"state must be 1-D, got shape {self.state.shape}")
        if self.environment_state is not None and self.environment_state.ndim != 1:
            raise ValueError(f"environment_state must be 1-D, got shape {self.environment_state.shape}")
        for name, image in self.images.items():
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"image {name!r} must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
