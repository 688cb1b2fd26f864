"""A recorded episode as typed arrays (the unit datasets, training and calibration share)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class Episode:
    """One demonstration or rollout.

    states: (T, S) float32 ``observation.state`` per frame.
    actions: (T, D) float32 ``action`` executed at each frame.
    environment_states: (T, E) float32 privileged object state, or None.
    images: camera name -> (T, H, W, 3) uint8.
    phases: (T,) int64 subtask phase label per frame (-1 when unknown).
    success: whether the episode met the task's success predicate (None when unknown).
    """

    index: int
    task: str
    fps: float
    states: npt.NDArray[np.float32]
    actions: npt.NDArray[np.float32]
    environment_states: npt.NDArray[np.float32] | None = None
    images: Mapping[str, npt.NDArray[np.uint8]] = field(default_factory=lambda: MappingProxyType({}))
    phases: npt.NDArray[np.int64] | None = None
    success: bool | None = None

    def __post_init__(self) -> None:
        n = self.states.shape[0]
        if self.states.ndim != 2 or self.actions.ndim != 2 or self.actions.shape[0] != n:
            raise ValueError(
                f"states (T, S) and actions (T, D) must share T; got {self.states.shape}, {self.actions.shape}"
            )
        if self.environment_states is not None and self.environment_states.shape[0] != n:
            raise ValueError("environment_states must have one row per frame")
        for cam, frames in self.images.items():
            if frames.ndim != 4 or frames.shape[0] != n or frames.shape[3] != 3:
                raise ValueError(f"images[{cam!r}] must be (T, H, W, 3), got {frames.shape}")
        if self.phases is not None and self.phases.shape != (n,):
            raise ValueError(f"phases must be (T,), got {self.phases.shape}")

    @property
    def length(self) -> int:
        return int(self.states.shape[0])
