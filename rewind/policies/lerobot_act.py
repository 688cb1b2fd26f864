"""LeRobot's ACT network in plain torch, with LeRobot's parameter names, behind `ChunkPolicy`.

The module tree mirrors LeRobot's ``ACTPolicy`` (``model.encoder.layers.0.self_attn...``,
``model.backbone.layer1.0.conv1.weight``), so the weights LeRobot saved load with
``strict=True`` and nothing is renamed. The image backbone is torchvision's ResNet (18 or 34)
with frozen batch norm up to ``layer4``, written here with torchvision's parameter names because
torchvision is not installed beside the pinned torch. What LeRobot does at inference, and so
this module too:

- encoder tokens ``[latent, state, environment state?, camera 1 pixels, camera 2 pixels, ...]``;
  the latent is zero (LeRobot's eval path never runs the VAE encoder), the 1-D tokens have learned
  position embeddings, each camera's ``layer4`` feature map goes through a 1x1 conv and gets a
  DETR 2-D sinusoidal embedding of its own size;
- post-norm (or pre-norm) transformer layers, sequence-first, positions added to queries and keys;
  the decoder's K queries are zeros plus learned positions; a final LayerNorm after the decoder,
  and after the encoder only with ``pre_norm``;
- the feature Rewind returns is the mean of the encoder output over every token except the latent.

The VAE encoder is only used in training; its weights are not imported.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from torch import Tensor, nn

from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy, PolicySpec
from rewind.policies.checkpoint import PolicyMetadata
from rewind.policies.lerobot_format import (
    ARCHITECTURE,
    BACKBONES,
    FeatureNorm,
    LeRobotACTConfig,
    LeRobotNormalization,
    NormMode,
)
from rewind.policies.spec import WEIGHTS_FILE, CheckpointError, read_checkpoint_files
from rewind.policies.threads import intra_op_threads


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (torchvision.ops.FrozenBatchNorm2d)."""

    weight: Tensor
    bias: Tensor
    running_mean: Tensor
    running_var: Tensor

    def __init__(self, n: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(n))
        self.register_buffer("bias", torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n))

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight.reshape(1, -1, 1, 1) * (self.running_var.reshape(1, -1, 1, 1) + self.eps).rsqrt()
        bias = self.bias.reshape(1, -1, 1, 1) - self.running_mean.reshape(1, -1, 1, 1) * scale
        return x * scale + bias


class BasicBlock(nn.Module):
    """torchvision's ResNet basic block (two 3x3 convs, optional 1x1 downsample)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = FrozenBatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = FrozenBatchNorm2d(cout)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), FrozenBatchNorm2d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNetBackbone(nn.Module):
    """torchvision's ResNet18/34 up to ``layer4`` (what LeRobot's IntermediateLayerGetter keeps)."""

    out_channels = 512

    def __init__(self, blocks: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = FrozenBatchNorm2d(64)
        cin = 64
        for i, (cout, stride, n) in enumerate(zip((64, 128, 256, 512), (1, 2, 2, 2), blocks, strict=True)):
            layer = [BasicBlock(cin, cout, stride)] + [BasicBlock(cout, cout, 1) for _ in range(n - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*layer))
            cin = cout

    def forward(self, x: Tensor) -> Tensor:
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        for name in ("layer1", "layer2", "layer3", "layer4"):
            x = getattr(self, name)(x)
        return x


def _activation(name: str) -> Callable[[Tensor], Tensor]:
    return F.gelu if name == "gelu" else F.relu


class EncoderLayer(nn.Module):
    def __init__(self, cfg: LeRobotACTConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads)
        self.linear1 = nn.Linear(d, cfg.dim_feedforward)
        self.linear2 = nn.Linear(cfg.dim_feedforward, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.activation = _activation(cfg.feedforward_activation)
        self.pre_norm = cfg.pre_norm

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """x (N, B, d), pos (N, 1, d)."""
        skip = x
        if self.pre_norm:
            x = self.norm1(x)
        qk = x + pos
        x = skip + self.self_attn(qk, qk, value=x, need_weights=False)[0]
        if self.pre_norm:
            skip = x
            x = self.norm2(x)
        else:
            x = self.norm1(x)
            skip = x
        x = skip + self.linear2(self.activation(self.linear1(x)))
        return x if self.pre_norm else self.norm2(x)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: LeRobotACTConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads)
        self.multihead_attn = nn.MultiheadAttention(d, cfg.n_heads)
        self.linear1 = nn.Linear(d, cfg.dim_feedforward)
        self.linear2 = nn.Linear(cfg.dim_feedforward, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.activation = _activation(cfg.feedforward_activation)
        self.pre_norm = cfg.pre_norm

    def forward(self, x: Tensor, memory: Tensor, query_pos: Tensor, memory_k: Tensor) -> Tensor:
        """x (K, B, d), memory (N, B, d), query_pos (K, 1, d), memory_k = memory + its positions."""
        skip = x
        if self.pre_norm:
            x = self.norm1(x)
        qk = x + query_pos
        x = skip + self.self_attn(qk, qk, value=x, need_weights=False)[0]
        if self.pre_norm:
            skip = x
            x = self.norm2(x)
        else:
            x = self.norm1(x)
            skip = x
        x = skip + self.multihead_attn(x + query_pos, memory_k, value=memory, need_weights=False)[0]
        if self.pre_norm:
            skip = x
            x = self.norm3(x)
        else:
            x = self.norm2(x)
            skip = x
        x = skip + self.linear2(self.activation(self.linear1(x)))
        return x if self.pre_norm else self.norm3(x)


class _Stack(nn.Module):
    """``layers`` then ``norm`` (LayerNorm or identity), as LeRobot's ACTEncoder/ACTDecoder."""

    def __init__(self, layers: Sequence[nn.Module], norm: nn.Module) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)
        self.norm = norm


def sinusoidal_2d(height: int, width: int, half: int) -> Tensor:
    """(height * width, 2 * half) DETR 2-D embedding with positions 1..n scaled to (0, 2 pi]; y then x."""
    two_pi, eps = 2 * np.pi, 1e-6
    ys = torch.arange(1, height + 1, dtype=torch.float32)
    xs = torch.arange(1, width + 1, dtype=torch.float32)
    ys = ys / (float(height) + eps) * two_pi
    xs = xs / (float(width) + eps) * two_pi
    inv_freq = 10000 ** (2 * (torch.arange(half, dtype=torch.float32) // 2) / half)

    def embed(v: Tensor) -> Tensor:
        p = v[:, None] / inv_freq
        return torch.stack((p[:, 0::2].sin(), p[:, 1::2].cos()), dim=-1).flatten(1)

    ey, ex = embed(ys), embed(xs)
    grid = torch.cat(
        (ey[:, None, :].expand(height, width, half), ex[None, :, :].expand(height, width, half)), dim=-1
    )
    return grid.reshape(height * width, 2 * half)


class _ACT(nn.Module):
    """LeRobot's ``ACT`` module at inference (its attribute names are the checkpoint's keys)."""

    def __init__(self, cfg: LeRobotACTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.backbone = ResNetBackbone(BACKBONES[cfg.vision_backbone]) if cfg.cameras else None
        self.encoder = _Stack(
            [EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers)],
            nn.LayerNorm(d) if cfg.pre_norm else nn.Identity(),
        )
        self.decoder = _Stack([DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers)], nn.LayerNorm(d))
        self.encoder_robot_state_input_proj = nn.Linear(cfg.state_dim, d)
        self.encoder_env_state_input_proj = (
            nn.Linear(cfg.environment_state_dim, d) if cfg.environment_state_dim else None
        )
        self.encoder_latent_input_proj = nn.Linear(cfg.latent_dim, d)
        self.encoder_img_feat_input_proj = (
            nn.Conv2d(ResNetBackbone.out_channels, d, kernel_size=1) if cfg.cameras else None
        )
        self.encoder_1d_feature_pos_embed = nn.Embedding(2 + (1 if cfg.environment_state_dim else 0), d)
        self.decoder_pos_embed = nn.Embedding(cfg.chunk_size, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        # Fixed per feature-map size (LeRobot recomputes it every call); made once per device.
        self._pos_2d: dict[tuple[int, int, str], Tensor] = {}

    def _camera_pos(self, h: int, w: int, device: torch.device) -> Tensor:
        key = (h, w, str(device))
        if key not in self._pos_2d:
            self._pos_2d[key] = sinusoidal_2d(h, w, self.cfg.d_model // 2).to(device)
        return self._pos_2d[key]

    def forward(self, state: Tensor, env: Tensor | None, images: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        """Normalized state (B, S), env (B, E) | None, images [(B, 3, H_c, W_c)] normalized floats ->
        chunk (B, K, D) normalized and feature (B, d)."""
        cfg = self.cfg
        b = state.shape[0]
        dev = state.device
        latent = torch.zeros(b, cfg.latent_dim, dtype=torch.float32, device=dev)
        tokens = [
            self.encoder_latent_input_proj(latent)[None],
            self.encoder_robot_state_input_proj(state)[None],
        ]
        if self.encoder_env_state_input_proj is not None:
            if env is None:
                raise ValueError("this policy reads environment_state")
            tokens.append(self.encoder_env_state_input_proj(env)[None])
        pos = [self.encoder_1d_feature_pos_embed.weight[:, None]]
        if self.backbone is not None and self.encoder_img_feat_input_proj is not None:
            for img in images:
                fmap = self.backbone(img)
                h, w = fmap.shape[-2:]
                cam = self.encoder_img_feat_input_proj(fmap)  # (B, d, h, w)
                tokens.append(cam.flatten(2).permute(2, 0, 1))  # (h*w, B, d)
                pos.append(self._camera_pos(int(h), int(w), dev)[:, None])
        x = torch.cat(tokens, dim=0)
        p = torch.cat(pos, dim=0)
        for layer in self.encoder.layers:
            x = layer(x, p)
        memory = self.encoder.norm(x)
        memory_k = memory + p
        query_pos = self.decoder_pos_embed.weight[:, None]
        y = torch.zeros(cfg.chunk_size, b, cfg.d_model, dtype=memory.dtype, device=dev)
        for layer in self.decoder.layers:
            y = layer(y, memory, query_pos, memory_k)
        chunk = self.action_head(self.decoder.norm(y).transpose(0, 1))
        return chunk, memory[1:].mean(dim=0)


class LeRobotACTModel(nn.Module):
    """Root module: ``model`` is LeRobot's ``ACT``, so keys read ``model.<...>`` as in its file."""

    def __init__(self, cfg: LeRobotACTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = _ACT(cfg)


def inference_keys(keys: Sequence[str]) -> list[str]:
    """The keys of a LeRobot ACT state dict that inference uses (the VAE encoder's are dropped)."""
    return [k for k in keys if not k.startswith("model.vae_encoder")]


class _Affine:
    """One feature's normalization in torch, with LeRobot's formulas and order of operations."""

    def __init__(self, norm: FeatureNorm, eps: float, shape: tuple[int, ...], device: torch.device) -> None:
        def t(a: npt.NDArray[np.float32]) -> Tensor:
            return torch.as_tensor(np.array(a, dtype=np.float32).reshape(shape), device=device)

        self.mode = norm.mode
        self.eps = eps
        if norm.mode is not NormMode.IDENTITY:
            self.low, self.high = t(norm.low), t(norm.high)
            if norm.mode is not NormMode.MEAN_STD:
                rng = self.high - self.low
                self.range = torch.where(rng == 0, torch.full_like(rng, eps), rng)

    def forward(self, x: Tensor) -> Tensor:
        if self.mode is NormMode.IDENTITY:
            return x
        if self.mode is NormMode.MEAN_STD:
            return (x - self.low) / (self.high + self.eps)
        if self.mode is NormMode.MIN_MAX:
            return 2 * (x - self.low) / self.range - 1
        return 2.0 * (x - self.low) / self.range - 1.0

    def inverse(self, x: Tensor) -> Tensor:
        if self.mode is NormMode.IDENTITY:
            return x
        if self.mode is NormMode.MEAN_STD:
            return x * self.high + self.low
        if self.mode is NormMode.MIN_MAX:
            return (x + 1) / 2 * self.range + self.low
        return (x + 1.0) * self.range / 2.0 + self.low


@dataclass(frozen=True, slots=True)
class LoadedLeRobotACT:
    model: LeRobotACTModel
    normalization: LeRobotNormalization
    metadata: PolicyMetadata
    policy_id: str
    digest: str
    provenance: dict[str, object]


def parse_config(config: dict[str, object]) -> tuple[LeRobotACTConfig, LeRobotNormalization]:
    """The policy config and normalization of an imported checkpoint's parsed config.json."""
    if config.get("architecture") != ARCHITECTURE:
        raise ValueError(f"architecture is {config.get('architecture')!r}, not {ARCHITECTURE!r}")
    cfg = LeRobotACTConfig.from_json(config["policy"])
    norm = LeRobotNormalization.from_json(config["normalization"])
    norm.check(cfg)
    return cfg, norm


def load_lerobot_act(path: str | Path, *, device: str | torch.device = "cpu") -> LoadedLeRobotACT:
    """Verify and load an imported checkpoint (raises CheckpointError)."""
    files = read_checkpoint_files(path)
    spec = files.spec
    try:
        cfg, norm = parse_config(files.config)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: malformed config.json ({exc})") from exc
    try:
        tensors = load_safetensors(files.weights)
    except (SafetensorError, ValueError) as exc:
        raise CheckpointError(f"{path}: {WEIGHTS_FILE} is not a valid safetensors file ({exc})") from exc
    model = LeRobotACTModel(cfg)
    try:
        model.load_state_dict({k: v.float() for k, v in tensors.items()}, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the config ({exc})") from exc
    if not all(torch.isfinite(t).all() for t in model.state_dict().values()):
        raise CheckpointError(f"{path}: weights contain NaN or inf")
    model.to(device).eval()
    meta = PolicyMetadata(spec.state_names, spec.action_names, spec.position_indices, spec.control_hz)
    prov = files.manifest.get("provenance", {})
    return LoadedLeRobotACT(
        model, norm, meta, spec.policy_id, spec.digest, dict(prov) if isinstance(prov, dict) else {}
    )


class LeRobotACTPolicy(ChunkPolicy):
    """An imported LeRobot ACT: LeRobot's preprocessor, ``predict_action_chunk`` and postprocessor.

    Images arrive as (H, W, 3) uint8 and are scaled to [0, 1] floats, channel-first, as LeRobot's
    robots and datasets hand them to its preprocessor.
    """

    def __init__(self, loaded: LoadedLeRobotACT, *, device: str | torch.device = "cpu") -> None:
        self._device = torch.device(device)
        self._model = loaded.model.to(self._device).eval()
        cfg = loaded.model.cfg
        self._cfg = cfg
        norm = loaded.normalization
        self.normalization = norm
        meta = loaded.metadata
        self._spec = PolicySpec(
            policy_id=loaded.policy_id,
            kind=cfg.kind,
            state_names=meta.state_names,
            action_names=meta.action_names,
            environment_state_size=cfg.environment_state_dim,
            cameras=cfg.cameras,
            chunk_size=cfg.chunk_size,
            feature_dim=cfg.feature_dim,
            control_hz=meta.control_hz,
            digest=loaded.digest,
            position_indices=meta.position_indices,
            action_scale=norm.action_scale(cfg.action_dim),
        )
        dev = self._device
        self._state = _Affine(norm.state, norm.eps, (1, -1), dev)
        self._action = _Affine(norm.action, norm.eps, (1, 1, -1), dev)
        self._env = (
            _Affine(norm.environment_state, norm.eps, (1, -1), dev)
            if norm.environment_state is not None
            else None
        )
        self._images = [_Affine(norm.images[c.name], norm.eps, (1, 3, 1, 1), dev) for c in cfg.cameras]

    @classmethod
    def load(cls, path: str | Path, *, device: str | torch.device = "cpu") -> LeRobotACTPolicy:
        return cls(load_lerobot_act(path, device=device), device=device)

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    @property
    def model(self) -> LeRobotACTModel:
        return self._model

    def predict_chunks(
        self, batch: Sequence[Observation]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Chunks (B, K, D) float32 in real action units and features (B, d) float32."""
        if not batch:
            raise ValueError("predict_chunks needs at least one observation")
        for obs in batch:
            self._spec.validate_observation(obs)
        dev = self._device
        threads = self.single_call_threads if len(batch) == 1 else None
        with torch.inference_mode(), intra_op_threads(threads):
            state = torch.from_numpy(np.stack([o.state for o in batch]).astype(np.float32, copy=False)).to(
                dev
            )
            env = None
            if self._env is not None:
                raw = np.stack([o.environment_state for o in batch if o.environment_state is not None])
                env = self._env.forward(torch.from_numpy(raw.astype(np.float32, copy=False)).to(dev))
            images = []
            for cam, affine in zip(self._cfg.cameras, self._images, strict=True):
                pix = torch.from_numpy(np.stack([o.images[cam.name] for o in batch])).to(dev)
                img = pix.permute(0, 3, 1, 2).to(torch.float32) / 255.0
                images.append(affine.forward(img))
            chunk, feature = self._model.model(self._state.forward(state), env, images)
            chunk = self._action.inverse(chunk)
        return chunk.to("cpu", torch.float32).numpy(), feature.to("cpu", torch.float32).numpy()


def is_imported_checkpoint(path: str | Path) -> bool:
    """Whether ``path``'s config.json says it is an imported LeRobot ACT (a peek, not a verification)."""
    try:
        data = json.loads((Path(path) / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("architecture") == ARCHITECTURE
