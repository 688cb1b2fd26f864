"""`ACTPolicy`: an `ACTModel` plus its normalization behind the `ChunkPolicy` interface."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy, PolicyKind, PolicySpec
from rewind.policies.checkpoint import PolicyMetadata, load_checkpoint
from rewind.policies.configuration_act import ACTConfig
from rewind.policies.inference_act import ACTInferencePlan, weights_version
from rewind.policies.modeling_act import ACTInputs, ACTModel
from rewind.policies.normalization import Normalization
from rewind.policies.threads import intra_op_threads


def flow_noise(cfg: ACTConfig) -> torch.Tensor:
    """(K, D) the fixed initial flow sample at inference, from ``cfg.flow_noise_seed``."""
    gen = torch.Generator().manual_seed(cfg.flow_noise_seed)
    return torch.randn(cfg.chunk_size, cfg.action_dim, generator=gen)


class ACTPolicy(ChunkPolicy):
    """Inference wrapper. Thread-compatible (its only state is the inference plan, rebuilt when the
    weights are written), not thread-safe across devices."""

    def __init__(
        self,
        model: ACTModel,
        norm: Normalization,
        meta: PolicyMetadata,
        *,
        policy_id: str,
        digest: str,
        device: str | torch.device = "cpu",
    ) -> None:
        cfg = model.cfg
        self._device = torch.device(device)
        self._model = model.to(self._device).eval()
        self._cfg = cfg
        self._spec = PolicySpec(
            policy_id=policy_id,
            kind=cfg.kind,
            state_names=meta.state_names,
            action_names=meta.action_names,
            environment_state_size=cfg.environment_state_dim,
            cameras=cfg.cameras,
            chunk_size=cfg.chunk_size,
            feature_dim=cfg.feature_dim,
            control_hz=meta.control_hz,
            digest=digest,
            position_indices=meta.position_indices,
            action_scale=norm.action.std,
        )
        self.normalization = norm

        def t(x: npt.NDArray[np.float32]) -> torch.Tensor:
            return torch.as_tensor(np.array(x, dtype=np.float32), device=self._device)

        self._state_mean, self._state_std = t(norm.state.mean), t(norm.state.std)
        self._action_mean, self._action_std = t(norm.action.mean), t(norm.action.std)
        env = norm.environment_state
        self._env_mean = t(env.mean) if env is not None else None
        self._env_std = t(env.std) if env is not None else None
        self._noise = flow_noise(cfg).to(self._device) if cfg.kind is PolicyKind.ACT_FLOW else None
        self._params = list(self._model.parameters())
        self._plan_version = weights_version(self._params)
        self._plan = ACTInferencePlan(self._model)

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> ACTPolicy:
        ckpt = load_checkpoint(path, device=device)
        return cls(
            ckpt.model,
            ckpt.normalization,
            ckpt.metadata,
            policy_id=ckpt.policy_id,
            digest=ckpt.digest,
            device=device,
        )

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    @property
    def model(self) -> ACTModel:
        return self._model

    def _inputs(self, batch: Sequence[Observation]) -> ACTInputs:
        if not batch:
            raise ValueError("predict_chunks needs at least one observation")
        for obs in batch:
            self._spec.validate_observation(obs)
        dev = self._device
        state = torch.from_numpy(np.stack([o.state for o in batch]).astype(np.float32, copy=False)).to(dev)
        state = (state - self._state_mean) / self._state_std
        env = None
        if self._env_mean is not None and self._env_std is not None:
            raw = np.stack([o.environment_state for o in batch if o.environment_state is not None])
            env = (
                torch.from_numpy(raw.astype(np.float32, copy=False)).to(dev) - self._env_mean
            ) / self._env_std
        images = None
        if self._cfg.cameras:
            # (B, C, H, W, 3) -> (B, C, 3, H, W); the backbone normalizes the uint8 values.
            stacked = np.stack([np.stack([o.images[c.name] for c in self._cfg.cameras]) for o in batch])
            images = torch.from_numpy(stacked).to(dev).permute(0, 1, 4, 2, 3)
        return ACTInputs(state=state, environment_state=env, images=images)

    def predict_chunks(
        self, batch: Sequence[Observation]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Chunks (B, K, D) float32 in real action units and features (B, d) float32."""
        inputs = self._inputs(batch)
        version = weights_version(self._params)
        if version != self._plan_version:  # someone wrote the weights: the folded copy is stale
            self._plan, self._plan_version = ACTInferencePlan(self._model), version
        threads = self.single_call_threads if len(batch) == 1 else None
        with torch.inference_mode(), intra_op_threads(threads):
            chunk, feature = self._plan(inputs, self._noise)
            chunk = chunk * self._action_std + self._action_mean
        return (
            chunk.to("cpu", torch.float32).numpy(),
            feature.to("cpu", torch.float32).numpy(),
        )
