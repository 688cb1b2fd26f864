"""The policy interface the services, the safeguard and the evaluation code use.

Torch-free on purpose: the edge and the safeguard service know a policy by its `PolicySpec`
(read from a checkpoint's JSON by `rewind.policies.spec.read_spec`) without importing torch.
Implementations (`rewind.policies.act_policy.ACTPolicy`) live behind `ChunkPolicy`.
"""

from __future__ import annotations

import abc
import enum
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from rewind.observation import CameraSpec, Observation

__all__ = ["CameraSpec", "ChunkPolicy", "PolicyKind", "PolicySpec"]

_DIGEST_RE = re.compile(r"^[0-9a-f]{64}$")


class PolicyKind(enum.StrEnum):
    """Which action head a chunked policy has."""

    ACT_CVAE = "act_cvae"
    ACT_FLOW = "act_flow"


@dataclass(frozen=True, slots=True)
class PolicySpec:
    """What a policy consumes and produces, and the digest that pins it.

    state_names: (S,) names of ``observation.state``; ``state_size == len(state_names)``.
    action_names: (D,) names of the action vector; ``action_size == len(action_names)``.
    environment_state_size: E, 0 when the policy does not read privileged object state.
    cameras: the images the policy reads, in token order.
    chunk_size: K, actions per predicted chunk.
    feature_dim: d, size of the encoder feature returned with every chunk.
    control_hz: the rate the policy was trained at (one action per control step).
    digest: sha-256 hex of the checkpoint (see `rewind.policies.spec.compute_digest`).
    position_indices: (D,) indices into ``observation.state`` that form the current position in
        the action layout (the safeguard's respawn target and the rollout record's positions).
    action_scale: (D,) float32 per-dimension std of the action normalization; TIDE is computed
        on ``action / action_scale`` so that joints and grippers weigh alike.
    """

    policy_id: str
    kind: PolicyKind
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    environment_state_size: int
    cameras: tuple[CameraSpec, ...]
    chunk_size: int
    feature_dim: int
    control_hz: float
    digest: str
    position_indices: tuple[int, ...]
    action_scale: npt.NDArray[np.float32] = field(compare=False)

    def __post_init__(self) -> None:
        if not self.policy_id:
            raise ValueError("policy_id must be non-empty")
        if not isinstance(self.kind, PolicyKind):
            raise TypeError(f"kind must be a PolicyKind, got {self.kind!r}")
        if not self.state_names or not self.action_names:
            raise ValueError("state_names and action_names must be non-empty")
        if len(set(self.state_names)) != len(self.state_names):
            raise ValueError("state_names must be unique")
        if len(set(self.action_names)) != len(self.action_names):
            raise ValueError("action_names must be unique")
        if self.environment_state_size < 0:
            raise ValueError("environment_state_size must be >= 0")
        if len({c.name for c in self.cameras}) != len(self.cameras):
            raise ValueError("camera names must be unique")
        if self.chunk_size < 1 or self.feature_dim < 1:
            raise ValueError("chunk_size and feature_dim must be >= 1")
        if not (self.control_hz > 0 and np.isfinite(self.control_hz)):
            raise ValueError(f"control_hz must be positive, got {self.control_hz}")
        if not _DIGEST_RE.match(self.digest):
            raise ValueError(f"digest must be 64 lowercase hex characters, got {self.digest!r}")
        if len(self.position_indices) != self.action_size:
            raise ValueError(
                f"position_indices needs one index per action dim ({self.action_size}), "
                f"got {len(self.position_indices)}"
            )
        if any(not 0 <= i < self.state_size for i in self.position_indices):
            raise ValueError(f"position_indices must index state (size {self.state_size})")
        scale = np.asarray(self.action_scale, dtype=np.float32)
        if scale.shape != (self.action_size,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"action_scale must be ({self.action_size},) finite and positive")
        scale.setflags(write=False)
        object.__setattr__(self, "action_scale", scale)

    @property
    def state_size(self) -> int:
        return len(self.state_names)

    @property
    def action_size(self) -> int:
        return len(self.action_names)

    def validate_observation(self, obs: Observation) -> None:
        """Raise ValueError when ``obs`` does not match what this policy reads."""
        if obs.state.shape != (self.state_size,):
            raise ValueError(f"state must be ({self.state_size},), got {obs.state.shape}")
        if self.environment_state_size:
            env = obs.environment_state
            if env is None or env.shape != (self.environment_state_size,):
                got = None if env is None else env.shape
                raise ValueError(f"environment_state must be ({self.environment_state_size},), got {got}")
        for cam in self.cameras:
            image = obs.images.get(cam.name)
            if image is None:
                raise ValueError(f"missing image for camera {cam.name!r}")
            if image.shape != (cam.height, cam.width, 3):
                raise ValueError(
                    f"camera {cam.name!r} image must be ({cam.height}, {cam.width}, 3), got {image.shape}"
                )


class ChunkPolicy(abc.ABC):
    """An action-chunked policy: one observation in, K future actions and a feature out.

    Implementations are stateless between calls apart from what `reset` clears, so a server
    may batch observations from different sessions through `predict_chunks`.
    """

    @property
    @abc.abstractmethod
    def spec(self) -> PolicySpec: ...

    @abc.abstractmethod
    def predict_chunks(
        self, batch: Sequence[Observation]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Chunks (B, K, D) float32 in real action units and features (B, d) float32."""

    def predict_chunk(self, obs: Observation) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Chunk (K, D) float32 in real action units and feature (d,) float32 for one observation."""
        chunks, features = self.predict_chunks([obs])
        return chunks[0], features[0]

    def reset(self) -> None:  # noqa: B027 - a no-op default: ACT keeps no state across calls
        """Forget per-episode state (none for ACT; kept for recurrent implementations)."""

    #: torch intra-op threads for batch-1 calls (None: the process's setting); `tune_threads` sets it.
    single_call_threads: int | None = None

    def tune_threads(self, obs: Observation) -> int | None:
        """Measure batch-1 calls on ``obs`` with one thread and with the process's count, keep the
        faster for later batch-1 calls (`rewind.policies.threads`); returns the choice."""
        from rewind.policies.threads import tune_single_call_threads

        self.single_call_threads = None
        self.single_call_threads = tune_single_call_threads(lambda: self.predict_chunks([obs]))
        return self.single_call_threads
