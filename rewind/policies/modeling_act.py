"""ACT (Zhao et al. 2023) with a CVAE or a flow-matching action head, as an nn.Module.

Encoder tokens, in order: [latent (CVAE only), state, environment state (optional), image
tokens]. The 1-D tokens get learned position embeddings; image tokens (backbone feature map ->
1x1 conv -> flattened per camera) get fixed 2-D sinusoidal ones. Position embeddings are added
to queries and keys of every attention layer, never to values (DETR). The decoder is DETR-style:
K learned queries cross-attend to the encoder output; one decoder layer by default, because the
original ACT code only ever runs its first one (noted in LeRobot's ``policies/act/configuration_act.py``,
see tonyzhaozh/act issue 25).

This is Rewind's own layout (its parameter names are not LeRobot's): a LeRobot-trained ACT is
converted by `rewind import-lerobot` and runs as `rewind.policies.lerobot_act`.

CVAE head (ACT_CVAE): at training a transformer over [cls, state, a_1..a_K] gives the mean and
log-variance of the latent; at inference the latent is zero. Loss = masked L1 + kl_weight * KL.

Flow head (ACT_FLOW, pi0-style): the decoder queries are the embedded noisy chunk x_t plus a
time embedding; x_t = t * noise + (1 - t) * actions, the target velocity is noise - actions,
t ~ Beta(1.5, 1). Inference integrates Euler from t = 1 to t = 0 from a fixed noise.

The feature is the mean of the encoder output over all tokens except the latent token, taken
from the same forward pass that produces the chunk. All tensors here are in normalized units;
`rewind.policies.normalization` maps to and from real units.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rewind.policies.base import PolicyKind
from rewind.policies.configuration_act import ACTConfig, Backbone

# ImageNet statistics: what ACT's backbone normalization uses, kept so a user can swap in
# pretrained weights without changing the input pipeline.
_IMAGE_MEAN = (0.485, 0.456, 0.406)
_IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True, slots=True)
class ACTInputs:
    """One batch of normalized policy inputs.

    state: (B, S) float32.
    environment_state: (B, E) float32, or None when E == 0.
    images: (B, C, 3, H, W) uint8 in `ACTConfig.cameras` order, or None without cameras.
    """

    state: Tensor
    environment_state: Tensor | None = None
    images: Tensor | None = None


@dataclass(frozen=True, slots=True)
class ACTTargets:
    """Training targets: actions (B, K, D) normalized; action_is_pad (B, K) bool (past the episode end)."""

    actions: Tensor
    action_is_pad: Tensor


@dataclass(frozen=True, slots=True)
class ACTLoss:
    """Scalar losses: total (what is optimized), reconstruction (L1 or flow MSE) and KL (0 for flow)."""

    total: Tensor
    reconstruction: Tensor
    kl: Tensor


def sinusoidal_1d(n: int, dim: int) -> Tensor:
    """(n, dim) fixed sinusoidal table (Vaswani et al.)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return table


def sinusoidal_2d(height: int, width: int, dim: int) -> Tensor:
    """(height * width, dim) DETR-style 2-D embedding: half the channels encode y, half x."""
    half = dim // 2
    scale = 2 * math.pi
    ys = (torch.arange(height, dtype=torch.float32) + 1) / (height + 1e-6) * scale
    xs = (torch.arange(width, dtype=torch.float32) + 1) / (width + 1e-6) * scale
    dim_t = 10000.0 ** (2 * (torch.arange(half) // 2).float() / half)

    def embed(v: Tensor) -> Tensor:
        p = v[:, None] / dim_t
        return torch.stack((p[:, 0::2].sin(), p[:, 1::2].cos()), dim=2).flatten(1)

    ey, ex = embed(ys), embed(xs)  # (h, half), (w, half)
    grid = torch.cat(
        (ey[:, None, :].expand(height, width, half), ex[None, :, :].expand(height, width, half)), -1
    )
    return grid.reshape(height * width, dim)


class _Attention(nn.Module):
    """Multi-head attention with positions on queries and keys only, via fused SDPA."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.in_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def _heads(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.n_heads, d // self.n_heads).transpose(1, 2)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None = None) -> Tensor:
        """query (B, Nq, d), key/value (B, Nk, d), mask (B, 1, 1, Nk) bool True=attend -> (B, Nq, d)."""
        w, b = self.in_proj.weight, self.in_proj.bias
        d = w.shape[1]
        if query is key:
            q, k = F.linear(query, w[: 2 * d], b[: 2 * d]).chunk(2, dim=-1)
        else:
            q = F.linear(query, w[:d], b[:d])
            k = F.linear(key, w[d : 2 * d], b[d : 2 * d])
        v = F.linear(value, w[2 * d :], b[2 * d :])
        out = F.scaled_dot_product_attention(
            self._heads(q),
            self._heads(k),
            self._heads(v),
            attn_mask=mask,
            dropout_p=self.dropout if self.training else 0.0,
        )
        bsz, _, nq, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(bsz, nq, d))


class _FeedForward(nn.Module):
    def __init__(self, d_model: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_model, dim_feedforward)
        self.fc2 = nn.Linear(dim_feedforward, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.dropout(F.relu(self.fc1(x))))


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer (ACT's default ``pre_norm=False``)."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.attn = _Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.ffn = _FeedForward(cfg.d_model, cfg.dim_feedforward, cfg.dropout)
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, pos: Tensor, mask: Tensor | None = None) -> Tensor:
        qk = x + pos
        x = self.norm1(x + self.dropout(self.attn(qk, qk, x, mask)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class DecoderLayer(nn.Module):
    """Post-norm DETR decoder layer: self-attention over queries, cross-attention to memory."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.self_attn = _Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.cross_attn = _Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.ffn = _FeedForward(cfg.d_model, cfg.dim_feedforward, cfg.dropout)
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.norm3 = nn.LayerNorm(cfg.d_model)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, query_pos: Tensor, memory_k: Tensor, memory: Tensor) -> Tensor:
        """x (B, K, d); query_pos (1|B, K, d); memory_k = memory + pos, memory (B, N, d)."""
        qk = x + query_pos
        x = self.norm1(x + self.dropout(self.self_attn(qk, qk, x)))
        x = self.norm2(x + self.dropout(self.cross_attn(x + query_pos, memory_k, memory)))
        return self.norm3(x + self.dropout(self.ffn(x)))


class SmallCNN(nn.Module):
    """Four stride-2 3x3 convs with GroupNorm: stride 16, 128 channels; CPU-trainable."""

    out_channels = 128

    def __init__(self) -> None:
        super().__init__()
        chans = (3, 32, 64, 128, 128)
        layers: list[nn.Module] = []
        for cin, cout in itertools.pairwise(chans):
            layers += [
                nn.Conv2d(cin, cout, 3, stride=2, padding=1),
                nn.GroupNorm(8, cout),
                nn.ReLU(inplace=True),
            ]
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class _BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.down(x))


class ResNet18(nn.Module):
    """ResNet18's layout (stem, 4 stages of 2 basic blocks) up to layer4: stride 32, 512 channels."""

    out_channels = 512

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages: list[nn.Module] = []
        cin = 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages += [_BasicBlock(cin, cout, stride), _BasicBlock(cout, cout, 1)]
            cin = cout
        self.stages = nn.Sequential(*stages)

    def forward(self, x: Tensor) -> Tensor:
        return self.stages(self.stem(x))


class ACTModel(nn.Module):
    """The network for both heads. Inputs and outputs are normalized (see module docstring)."""

    image_mean: Tensor
    image_std: Tensor
    pos_2d: Tensor
    vae_pos: Tensor
    time_periods: Tensor

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.env_proj = nn.Linear(cfg.environment_state_dim, d) if cfg.environment_state_dim else None
        n_1d = 1 + (1 if cfg.environment_state_dim else 0) + (1 if cfg.uses_latent_token else 0)
        self.pos_1d = nn.Parameter(torch.randn(1, n_1d, d) * 0.02)

        self.backbone: nn.Module | None = None
        self.image_proj: nn.Conv2d | None = None
        self.register_buffer("image_mean", torch.tensor(_IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(_IMAGE_STD).view(1, 3, 1, 1), persistent=False)
        n_image_tokens = 0
        pos_2d = torch.zeros(0, d)
        if cfg.backbone is not Backbone.NONE:
            self.backbone = SmallCNN() if cfg.backbone is Backbone.SMALL_CNN else ResNet18()
            self.image_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
            cam = cfg.cameras[0]
            with torch.no_grad():
                fh, fw = self.backbone(torch.zeros(1, 3, cam.height, cam.width)).shape[-2:]
            pos_2d = sinusoidal_2d(int(fh), int(fw), d).repeat(len(cfg.cameras), 1)
            n_image_tokens = pos_2d.shape[0]
        self.n_image_tokens = n_image_tokens
        self.register_buffer("pos_2d", pos_2d[None], persistent=False)

        self.encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers))
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.query_pos = nn.Parameter(torch.randn(1, cfg.chunk_size, d) * 0.02)
        self.action_head = nn.Linear(d, cfg.action_dim)

        if cfg.kind is PolicyKind.ACT_CVAE:
            self.latent_proj = nn.Linear(cfg.latent_dim, d)
            self.vae_cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
            self.vae_state_proj = nn.Linear(cfg.state_dim, d)
            self.vae_action_proj = nn.Linear(cfg.action_dim, d)
            self.vae_encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_vae_encoder_layers))
            self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
            self.register_buffer("vae_pos", sinusoidal_1d(2 + cfg.chunk_size, d)[None], persistent=False)
        else:
            self.action_in = nn.Linear(cfg.action_dim, d)
            self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
            self.register_buffer(
                "time_periods", torch.logspace(math.log10(4e-3), math.log10(4.0), d // 2), persistent=False
            )
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        for name, p in self.named_parameters():
            if p.dim() > 1 and "pos" not in name and "cls" not in name and "backbone" not in name:
                nn.init.xavier_uniform_(p)

    # ---- encoder -------------------------------------------------------------------------
    def _image_tokens(self, images: Tensor) -> Tensor:
        """(B, C, 3, H, W) uint8 -> (B, C * h * w, d)."""
        assert self.backbone is not None
        assert self.image_proj is not None
        b, c = images.shape[:2]
        x = images.flatten(0, 1).float().div_(255.0)
        x = (x - self.image_mean) / self.image_std
        fmap = self.image_proj(self.backbone(x))  # (B*C, d, h, w)
        tokens = fmap.flatten(2).transpose(1, 2)  # (B*C, h*w, d)
        return tokens.reshape(b, c * tokens.shape[1], tokens.shape[2])

    def encode(self, inputs: ACTInputs, latent: Tensor | None) -> tuple[Tensor, Tensor]:
        """Encoder output (B, N, d) and its position embedding (1, N, d).

        latent: (B, latent_dim) for ACT_CVAE (zeros at inference), None for ACT_FLOW.
        """
        cfg = self.cfg
        tokens = []
        if cfg.uses_latent_token:
            if latent is None:
                raise ValueError("ACT_CVAE needs a latent")
            tokens.append(self.latent_proj(latent)[:, None])
        tokens.append(self.state_proj(inputs.state)[:, None])
        if self.env_proj is not None:
            if inputs.environment_state is None:
                raise ValueError("this policy reads environment_state")
            tokens.append(self.env_proj(inputs.environment_state)[:, None])
        if self.backbone is not None:
            if inputs.images is None:
                raise ValueError("this policy reads images")
            tokens.append(self._image_tokens(inputs.images))
        x = torch.cat(tokens, dim=1)
        pos = torch.cat((self.pos_1d, self.pos_2d), dim=1)
        for layer in self.encoder:
            x = layer(x, pos)
        return x, pos

    def feature(self, memory: Tensor) -> Tensor:
        """(B, N, d) -> (B, d): mean over observation tokens; the latent token is excluded."""
        start = 1 if self.cfg.uses_latent_token else 0
        return memory[:, start:].mean(dim=1)

    # ---- heads ---------------------------------------------------------------------------
    def _decode(self, tgt: Tensor, memory: Tensor, pos: Tensor) -> Tensor:
        """tgt (B, K, d) -> (B, K, D)."""
        memory_k = memory + pos
        for layer in self.decoder:
            tgt = layer(tgt, self.query_pos, memory_k, memory)
        return self.action_head(self.decoder_norm(tgt))

    def _time_embedding(self, t: Tensor) -> Tensor:
        """t (B,) in [0, 1] -> (B, 1, d)."""
        angle = 2 * math.pi * t[:, None] / self.time_periods[None]
        return self.time_mlp(torch.cat((angle.sin(), angle.cos()), dim=-1))[:, None]

    def velocity(self, x_t: Tensor, t: Tensor, memory: Tensor, pos: Tensor) -> Tensor:
        """Flow head: noisy chunk (B, K, D) at time t (B,) -> velocity (B, K, D)."""
        return self._decode(self.action_in(x_t) + self._time_embedding(t), memory, pos)

    def _vae_posterior(self, state: Tensor, targets: ACTTargets) -> tuple[Tensor, Tensor]:
        b = state.shape[0]
        x = torch.cat(
            (
                self.vae_cls.expand(b, -1, -1),
                self.vae_state_proj(state)[:, None],
                self.vae_action_proj(targets.actions),
            ),
            dim=1,
        )
        keep = torch.cat((torch.ones(b, 2, dtype=torch.bool, device=x.device), ~targets.action_is_pad), dim=1)
        mask = keep[:, None, None, :]
        for layer in self.vae_encoder:
            x = layer(x, self.vae_pos, mask)
        mu, logvar = self.vae_out(x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    # ---- public --------------------------------------------------------------------------
    def loss(
        self, inputs: ACTInputs, targets: ACTTargets, generator: torch.Generator | None = None
    ) -> ACTLoss:
        """Training loss on one batch (call in train mode)."""
        cfg = self.cfg
        valid = (~targets.action_is_pad).unsqueeze(-1).float()  # (B, K, 1)
        denom = valid.sum().clamp_min(1.0) * cfg.action_dim
        if cfg.kind is PolicyKind.ACT_CVAE:
            mu, logvar = self._vae_posterior(inputs.state, targets)
            eps = torch.randn(mu.shape, generator=generator, device=mu.device)
            latent = mu + (0.5 * logvar).exp() * eps
            memory, pos = self.encode(inputs, latent)
            b = memory.shape[0]
            pred = self._decode(
                torch.zeros(b, cfg.chunk_size, cfg.d_model, device=memory.device), memory, pos
            )
            recon = ((pred - targets.actions).abs() * valid).sum() / denom
            kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
            return ACTLoss(total=recon + cfg.kl_weight * kl, reconstruction=recon, kl=kl)
        memory, pos = self.encode(inputs, None)
        b = memory.shape[0]
        # Beta(alpha, 1) by inverting its CDF t**alpha: keeps sampling on the seeded generator.
        u = torch.rand(b, generator=generator, device=memory.device)
        t = u.pow(1.0 / cfg.flow_time_alpha) * 0.999 + 0.001
        noise = torch.randn(targets.actions.shape, generator=generator, device=memory.device)
        tt = t[:, None, None]
        x_t = tt * noise + (1 - tt) * targets.actions
        v = self.velocity(x_t, t, memory, pos)
        recon = ((v - (noise - targets.actions)).pow(2) * valid).sum() / denom
        zero = torch.zeros((), device=memory.device)
        return ACTLoss(total=recon, reconstruction=recon, kl=zero)

    def predict(self, inputs: ACTInputs, noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Chunk (B, K, D) and feature (B, d), both normalized/encoder-space (call in eval mode).

        noise: (K, D) or (B, K, D) initial flow sample (ACT_FLOW only; required there).
        """
        cfg = self.cfg
        b = inputs.state.shape[0]
        device = inputs.state.device
        if cfg.kind is PolicyKind.ACT_CVAE:
            memory, pos = self.encode(inputs, torch.zeros(b, cfg.latent_dim, device=device))
            chunk = self._decode(torch.zeros(b, cfg.chunk_size, cfg.d_model, device=device), memory, pos)
            return chunk, self.feature(memory)
        if noise is None:
            raise ValueError("ACT_FLOW inference needs a noise tensor")
        memory, pos = self.encode(inputs, None)
        x = noise.expand(b, cfg.chunk_size, cfg.action_dim)
        dt = 1.0 / cfg.flow_steps
        for i in range(cfg.flow_steps):
            t = torch.full((b,), 1.0 - i * dt, device=device)
            x = x - dt * self.velocity(x, t, memory, pos)
        return x, self.feature(memory)
