"""Hyperparameters of ACT (CVAE) and ACT with a flow-matching head.

The defaults are sized for training on a 2-core CPU: d_model 128, 4 encoder layers, chunk 50
(a state-only training step at batch 8 took about 42 ms on 2 torch threads where we measured it,
a ResNet18 one about 0.7 s; inference latencies are in ``benchmarks/policy_bench.py``). The GPU-scale settings of the ACT paper and its reference implementations are
`ACTConfig.gpu_reference()`: d_model 512, 8 heads, FFN 3200, 4 encoder layers, chunk 100,
ResNet18 backbone, lr 1e-5, batch 8 (see `TrainConfig`).
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, replace
from typing import Self

from rewind.policies.base import CameraSpec, PolicyKind


class Backbone(enum.StrEnum):
    """Image encoder. NONE is state-only mode (no cameras)."""

    NONE = "none"
    SMALL_CNN = "small_cnn"  # 4 strided convs, ~0.3M params: trains on a CPU
    RESNET18 = "resnet18"  # ResNet18-shaped, randomly initialized (no weights can be fetched here)


@dataclass(frozen=True, slots=True)
class ACTConfig:
    """Architecture of an ACT policy (either head).

    state_dim: S, environment_state_dim: E (0 = not used), action_dim: D.
    cameras: images read, each (height, width, 3); empty iff backbone is NONE.
    chunk_size: K queries in the decoder / actions per chunk.
    latent_dim: CVAE latent size (ACT_CVAE only); kl_weight: beta in L1 + beta * KL.
    flow_steps: Euler steps from t=1 to t=0 (ACT_FLOW only); flow_noise_seed: the seed of the
        fixed noise used at inference, so consecutive chunks differ only because the policy's
        input changed (what TIDE measures), never because of sampling.
    """

    kind: PolicyKind
    state_dim: int
    action_dim: int
    environment_state_dim: int = 0
    cameras: tuple[CameraSpec, ...] = ()
    backbone: Backbone = Backbone.NONE
    chunk_size: int = 50
    d_model: int = 128
    n_heads: int = 8
    dim_feedforward: int = 512
    n_encoder_layers: int = 4
    # The original ACT code runs only its first decoder layer (noted in LeRobot's
    # policies/act/configuration_act.py; tonyzhaozh/act issue 25), so one layer is the faithful default.
    n_decoder_layers: int = 1
    dropout: float = 0.1
    # CVAE
    latent_dim: int = 32
    n_vae_encoder_layers: int = 2
    kl_weight: float = 10.0
    # flow matching
    flow_steps: int = 10
    flow_noise_seed: int = 0
    flow_time_alpha: float = 1.5  # t ~ Beta(alpha, 1), pi0's Beta(1.5, 1): more weight near the noise

    def __post_init__(self) -> None:
        if not isinstance(self.kind, PolicyKind):
            raise TypeError(f"kind must be a PolicyKind, got {self.kind!r}")
        if not isinstance(self.backbone, Backbone):
            raise TypeError(f"backbone must be a Backbone, got {self.backbone!r}")
        for name in ("state_dim", "action_dim", "chunk_size", "d_model", "n_heads", "dim_feedforward"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.environment_state_dim < 0:
            raise ValueError("environment_state_dim must be >= 0")
        if self.n_encoder_layers < 1 or self.n_decoder_layers < 1:
            raise ValueError("need at least one encoder and one decoder layer")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}")
        if self.d_model % 4 and self.backbone is not Backbone.NONE:
            raise ValueError("d_model must be divisible by 4 for the 2-D sinusoidal image embedding")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if (self.backbone is Backbone.NONE) != (not self.cameras):
            raise ValueError("cameras must be given iff a backbone is used (backbone NONE = state-only)")
        if len({c.name for c in self.cameras}) != len(self.cameras):
            raise ValueError("camera names must be unique")
        if self.cameras and len({(c.height, c.width) for c in self.cameras}) != 1:
            raise ValueError("all cameras must share one image size")
        if self.kind is PolicyKind.ACT_CVAE:
            if self.latent_dim < 1 or self.n_vae_encoder_layers < 1:
                raise ValueError("ACT_CVAE needs latent_dim >= 1 and n_vae_encoder_layers >= 1")
            if self.kl_weight < 0:
                raise ValueError("kl_weight must be >= 0")
        else:
            if self.flow_steps < 1:
                raise ValueError("flow_steps must be >= 1")
            if not self.flow_time_alpha > 0:
                raise ValueError("flow_time_alpha must be positive")

    @property
    def feature_dim(self) -> int:
        return self.d_model

    @property
    def uses_latent_token(self) -> bool:
        return self.kind is PolicyKind.ACT_CVAE

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict (enums as their values, cameras as dicts, tuples as lists)."""
        out = asdict(self)
        out["kind"] = self.kind.value
        out["backbone"] = self.backbone.value
        out["cameras"] = [{"name": c.name, "height": c.height, "width": c.width} for c in self.cameras]
        return out

    @classmethod
    def from_json(cls, data: object) -> Self:
        """Inverse of `to_json`; raises ValueError on unknown or missing keys."""
        if not isinstance(data, dict):
            raise ValueError("policy config must be a JSON object")
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown policy config keys: {sorted(unknown)}")
        kw = dict(data)
        try:
            kw["kind"] = PolicyKind(kw["kind"])
            kw["backbone"] = Backbone(kw.get("backbone", Backbone.NONE.value))
            kw["cameras"] = tuple(CameraSpec(**c) for c in kw.get("cameras", ()))
            return cls(**kw)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed policy config: {exc}") from exc

    def gpu_reference(self) -> Self:
        """This config at the ACT paper's GPU scale (ResNet18 when cameras are used)."""
        return replace(
            self,
            d_model=512,
            n_heads=8,
            dim_feedforward=3200,
            n_encoder_layers=4,
            n_decoder_layers=1,
            chunk_size=100,
            backbone=Backbone.RESNET18 if self.cameras else Backbone.NONE,
        )
