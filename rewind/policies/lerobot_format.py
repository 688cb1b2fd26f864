"""The configuration and normalization of an ACT policy imported from LeRobot. Torch-free.

`rewind import-lerobot` turns a LeRobot ``pretrained_model/`` directory into a Rewind policy
checkpoint (`rewind.policies.spec` layout) whose ``config.json`` carries
``"architecture": "lerobot_act"``, the `LeRobotACTConfig` below as ``policy`` and the
`LeRobotNormalization` below as ``normalization``. The network itself is
`rewind.policies.lerobot_act`; its weights keep LeRobot's parameter names.

Normalization follows LeRobot's normalizer processor: per feature kind (state, environment
state, each camera, action) a mode, MEAN_STD ``(x - mean) / (std + eps)`` (inverse
``x * std + mean``), MIN_MAX ``2 (x - min) / (max - min) - 1`` (a zero range replaced by eps) and
its percentile variants QUANTILES / QUANTILE10, or IDENTITY. Camera statistics are per RGB channel, applied to pixels scaled to [0, 1].
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import ClassVar, Self

import numpy as np
import numpy.typing as npt

from rewind.policies.base import CameraSpec, PolicyKind

ARCHITECTURE = "lerobot_act"
BACKBONES: dict[str, tuple[int, int, int, int]] = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}
ACTIVATIONS = ("relu", "gelu")
# A dimension whose statistics say it never moved gets this TIDE scale (the spec needs a positive one).
_SCALE_FLOOR = 1e-3

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class LeRobotACTConfig:
    """LeRobot's ACT hyperparameters that inference depends on.

    state_dim S (``observation.state``), environment_state_dim E (0 = absent), action_dim D.
    cameras: the images read, in LeRobot's ``image_features`` order (their token order); each
        camera may have its own size. vision_backbone: ``resnet18`` / ``resnet34`` with cameras,
        "" without. n_decoder_layers: as LeRobot builds it (every listed layer runs; LeRobot's
        default is 1 because the original ACT code's 7-layer decoder used only its first layer).
    The latent token is always in the encoder input (LeRobot feeds a zero latent at inference,
    with or without ``use_vae``).
    """

    kind: ClassVar[PolicyKind] = PolicyKind.ACT_CVAE

    state_dim: int
    action_dim: int
    environment_state_dim: int
    cameras: tuple[CameraSpec, ...]
    chunk_size: int
    d_model: int
    n_heads: int
    dim_feedforward: int
    feedforward_activation: str
    n_encoder_layers: int
    n_decoder_layers: int
    pre_norm: bool
    latent_dim: int
    vision_backbone: str

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "chunk_size", "d_model", "n_heads", "dim_feedforward"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.environment_state_dim < 0 or self.latent_dim < 1:
            raise ValueError("environment_state_dim must be >= 0 and latent_dim >= 1")
        if self.n_encoder_layers < 1 or self.n_decoder_layers < 1:
            raise ValueError("need at least one encoder and one decoder layer")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}")
        if self.feedforward_activation not in ACTIVATIONS:
            raise ValueError(f"feedforward_activation must be one of {ACTIVATIONS}")
        if self.cameras:
            if self.vision_backbone not in BACKBONES:
                raise ValueError(f"vision_backbone must be one of {sorted(BACKBONES)}")
            if self.d_model % 4:
                raise ValueError("d_model must be divisible by 4 for the 2-D sinusoidal image embedding")
        elif self.vision_backbone:
            raise ValueError("vision_backbone is set but no camera is read")
        if len({c.name for c in self.cameras}) != len(self.cameras):
            raise ValueError("camera names must be unique")

    @property
    def feature_dim(self) -> int:
        return self.d_model

    def to_json(self) -> dict[str, object]:
        return {
            "kind": self.kind.value,
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "environment_state_dim": self.environment_state_dim,
            "cameras": [{"name": c.name, "height": c.height, "width": c.width} for c in self.cameras],
            "chunk_size": self.chunk_size,
            "d_model": self.d_model,
            "n_heads": self.n_heads,
            "dim_feedforward": self.dim_feedforward,
            "feedforward_activation": self.feedforward_activation,
            "n_encoder_layers": self.n_encoder_layers,
            "n_decoder_layers": self.n_decoder_layers,
            "pre_norm": self.pre_norm,
            "latent_dim": self.latent_dim,
            "vision_backbone": self.vision_backbone,
        }

    @classmethod
    def from_json(cls, data: object) -> Self:
        if not isinstance(data, dict):
            raise ValueError("policy config must be a JSON object")
        expected = set(cls.__dataclass_fields__) | {"kind"}
        if set(data) != expected:
            raise ValueError(f"policy config keys {sorted(data)} != {sorted(expected)}")
        if data["kind"] != cls.kind.value:
            raise ValueError(f"an imported LeRobot ACT has kind {cls.kind.value!r}, got {data['kind']!r}")
        kw = {k: v for k, v in data.items() if k != "kind"}
        try:
            kw["cameras"] = tuple(CameraSpec(**c) for c in kw["cameras"])
            return cls(**kw)
        except TypeError as exc:
            raise ValueError(f"malformed policy config: {exc}") from exc


class NormMode(enum.StrEnum):
    """LeRobot's normalization modes that an ACT checkpoint may name."""

    MEAN_STD = "MEAN_STD"
    MIN_MAX = "MIN_MAX"
    QUANTILES = "QUANTILES"  # MIN_MAX's map between the 1st and 99th percentiles
    QUANTILE10 = "QUANTILE10"  # ... between the 10th and 90th
    IDENTITY = "IDENTITY"

    @property
    def stat_names(self) -> tuple[str, str] | None:
        """The two statistics LeRobot stores for this mode (None for IDENTITY)."""
        return _STAT_NAMES.get(self)


_STAT_NAMES = {
    NormMode.MEAN_STD: ("mean", "std"),
    NormMode.MIN_MAX: ("min", "max"),
    NormMode.QUANTILES: ("q01", "q99"),
    NormMode.QUANTILE10: ("q10", "q90"),
}


def _vec(values: object, name: str) -> F32:
    arr = np.asarray(values, dtype=np.float32).reshape(-1)
    if arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a non-empty finite vector")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class FeatureNorm:
    """How one feature is normalized: IDENTITY (no stats), MEAN_STD (mean, std), or a range mode
    (MIN_MAX: min, max; QUANTILES: q01, q99; QUANTILE10: q10, q90).

    low/high: (n,) float32, the mode's two statistics in that order (empty for IDENTITY).
    """

    mode: NormMode
    low: F32
    high: F32

    def __post_init__(self) -> None:
        if not isinstance(self.mode, NormMode):
            raise TypeError(f"mode must be a NormMode, got {self.mode!r}")
        if self.mode is NormMode.IDENTITY:
            empty = np.zeros(0, np.float32)
            object.__setattr__(self, "low", empty)
            object.__setattr__(self, "high", empty)
            return
        low, high = _vec(self.low, "stats"), _vec(self.high, "stats")
        if low.shape != high.shape:
            raise ValueError(f"stats of shapes {low.shape} and {high.shape} differ")
        if self.mode is NormMode.MEAN_STD and np.any(high < 0):
            raise ValueError("std must be >= 0")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def size(self) -> int | None:
        return None if self.mode is NormMode.IDENTITY else int(self.low.shape[0])

    def scale(self, n: int) -> F32:
        """(n,) the per-dimension spread of this feature in real units (TIDE's action scale)."""
        if self.mode is NormMode.MEAN_STD:
            s = self.high.copy()
        elif self.mode is NormMode.IDENTITY:
            s = np.ones(n, np.float32)
        else:
            s = ((self.high - self.low) / 2).astype(np.float32)
        return np.maximum(s, _SCALE_FLOOR).astype(np.float32)

    def to_json(self) -> dict[str, object]:
        keys = self.mode.stat_names
        if keys is None:
            return {"mode": self.mode.value}
        return {
            "mode": self.mode.value,
            keys[0]: [float(x) for x in self.low],
            keys[1]: [float(x) for x in self.high],
        }

    @classmethod
    def from_json(cls, data: object) -> Self:
        if not isinstance(data, dict) or "mode" not in data:
            raise ValueError("feature normalization must be an object with a 'mode'")
        mode = NormMode(data["mode"])
        empty = np.zeros(0, np.float32)
        keys = mode.stat_names
        if keys is None:
            if set(data) != {"mode"}:
                raise ValueError("IDENTITY normalization has no statistics")
            return cls(mode, empty, empty)
        if set(data) != {"mode", *keys}:
            raise ValueError(f"{mode.value} normalization needs exactly {list(keys)}")
        return cls(mode, np.asarray(data[keys[0]], np.float32), np.asarray(data[keys[1]], np.float32))


@dataclass(frozen=True, slots=True)
class LeRobotNormalization:
    """Normalization of every input and of the action, with LeRobot's epsilon.

    images: camera name -> per-channel (3,) statistics, or IDENTITY.
    """

    eps: float
    state: FeatureNorm
    action: FeatureNorm
    environment_state: FeatureNorm | None
    images: dict[str, FeatureNorm]

    def __post_init__(self) -> None:
        if not (self.eps >= 0 and np.isfinite(self.eps)):
            raise ValueError("eps must be finite and >= 0")
        for name, norm in self.images.items():
            if norm.size not in (None, 3):
                raise ValueError(f"camera {name!r}: image statistics must be per RGB channel (3 values)")

    def check(self, cfg: LeRobotACTConfig) -> None:
        """Raise ValueError when the statistics do not fit the config's feature sizes."""
        for what, norm, n in (
            ("state", self.state, cfg.state_dim),
            ("action", self.action, cfg.action_dim),
        ):
            if norm.size not in (None, n):
                raise ValueError(f"{what} statistics have {norm.size} values, the policy has {n}")
        if (self.environment_state is None) != (cfg.environment_state_dim == 0):
            raise ValueError("environment_state normalization does not match the config")
        if self.environment_state is not None and self.environment_state.size not in (
            None,
            cfg.environment_state_dim,
        ):
            raise ValueError("environment_state statistics do not match environment_state_dim")
        if set(self.images) != {c.name for c in cfg.cameras}:
            raise ValueError(
                f"image statistics for {sorted(self.images)} but cameras {[c.name for c in cfg.cameras]}"
            )

    def action_scale(self, action_dim: int) -> F32:
        return self.action.scale(action_dim)

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "eps": float(self.eps),
            "state": self.state.to_json(),
            "action": self.action.to_json(),
            "images": {k: v.to_json() for k, v in sorted(self.images.items())},
        }
        if self.environment_state is not None:
            out["environment_state"] = self.environment_state.to_json()
        return out

    @classmethod
    def from_json(cls, data: object) -> Self:
        if not isinstance(data, dict):
            raise ValueError("normalization must be an object")
        required = {"eps", "state", "action", "images"}
        if not required <= set(data) <= required | {"environment_state"}:
            raise ValueError(
                f"normalization keys {sorted(data)}: need {sorted(required)} (+ environment_state)"
            )
        images = data["images"]
        if not isinstance(images, dict):
            raise ValueError("normalization.images must be an object")
        eps = data["eps"]
        if not isinstance(eps, int | float) or isinstance(eps, bool):
            raise ValueError("normalization.eps must be a number")
        env = data.get("environment_state")
        return cls(
            eps=float(eps),
            state=FeatureNorm.from_json(data["state"]),
            action=FeatureNorm.from_json(data["action"]),
            environment_state=None if env is None else FeatureNorm.from_json(env),
            images={str(k): FeatureNorm.from_json(v) for k, v in images.items()},
        )
