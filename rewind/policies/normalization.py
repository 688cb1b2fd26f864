"""Mean/std normalization of state, environment state and action, stored with the checkpoint.

Kept as JSON (a few hundred floats) so the torch-free spec reader can expose the action scale
and the digest covers it through the canonical config JSON.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

import numpy as np
import numpy.typing as npt

from rewind.data.episode import Episode

F32 = npt.NDArray[np.float32]

# A dimension that never moves in the demonstrations (e.g. an unused effort channel) would get
# std 0 and blow up the slightest deviation at inference; flooring keeps it at ~0 instead.
STD_FLOOR = 1e-3


def _vec(values: object, name: str) -> F32:
    arr = np.asarray(values, dtype=np.float32)
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a non-empty finite 1-D vector")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class Stats:
    """Per-dimension mean (n,) and std (n,) float32; std >= STD_FLOOR."""

    mean: F32
    std: F32

    def __post_init__(self) -> None:
        mean, std = _vec(self.mean, "mean"), _vec(self.std, "std")
        if mean.shape != std.shape:
            raise ValueError(f"mean {mean.shape} and std {std.shape} differ in shape")
        if np.any(std < STD_FLOOR):
            raise ValueError(f"std must be >= {STD_FLOOR}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def size(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def of(cls, values: npt.NDArray[np.floating]) -> Self:
        """Stats of (N, n) samples."""
        v = np.asarray(values, dtype=np.float64)
        return cls(v.mean(0).astype(np.float32), np.maximum(v.std(0), STD_FLOOR).astype(np.float32))

    def to_json(self) -> dict[str, list[float]]:
        return {"mean": [float(x) for x in self.mean], "std": [float(x) for x in self.std]}

    @classmethod
    def from_json(cls, data: object) -> Self:
        if not isinstance(data, dict) or set(data) != {"mean", "std"}:
            raise ValueError("normalization stats must be {'mean': [...], 'std': [...]}")
        return cls(np.asarray(data["mean"], np.float32), np.asarray(data["std"], np.float32))


@dataclass(frozen=True, slots=True)
class Normalization:
    """How raw observation.state / environment_state / action map to the network's units."""

    state: Stats
    action: Stats
    environment_state: Stats | None = None

    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode], *, use_environment_state: bool) -> Self:
        """Exact statistics over every frame of ``episodes``."""
        if not episodes:
            raise ValueError("need at least one episode to compute normalization")
        env = None
        if use_environment_state:
            if any(e.environment_states is None for e in episodes):
                raise ValueError("every episode needs environment_states for an env-state policy")
            env = Stats.of(
                np.concatenate([e.environment_states for e in episodes if e.environment_states is not None])
            )
        return cls(
            state=Stats.of(np.concatenate([e.states for e in episodes])),
            action=Stats.of(np.concatenate([e.actions for e in episodes])),
            environment_state=env,
        )

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {"state": self.state.to_json(), "action": self.action.to_json()}
        if self.environment_state is not None:
            out["environment_state"] = self.environment_state.to_json()
        return out

    @classmethod
    def from_json(cls, data: object) -> Self:
        if not isinstance(data, dict) or not {"state", "action"} <= set(data) <= {
            "state",
            "action",
            "environment_state",
        }:
            raise ValueError("normalization must have 'state', 'action' and optionally 'environment_state'")
        env = data.get("environment_state")
        return cls(
            state=Stats.from_json(data["state"]),
            action=Stats.from_json(data["action"]),
            environment_state=None if env is None else Stats.from_json(env),
        )
