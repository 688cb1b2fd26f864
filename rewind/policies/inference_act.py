"""`ACTInferencePlan`: an eval-mode `ACTModel`'s forward pass with its input-independent parts folded.

The same equations as `ACTModel.predict` (the reference, used for training and by the tests that
pin this one to it), arranged for the 30 Hz step at batch 1 on a few CPU threads, where the
network is small enough that the number of kernels and threaded regions costs as much as the
arithmetic:

- Position embeddings enter every attention layer through its query and key projections; their
  projections (``pos @ W_q^T + b_q``, ``pos @ W_k^T + b_k``) are constants, so each layer's Q, K and V
  come from one matrix product of the tokens plus a per-token constant.
- At inference the CVAE's latent is zero and its decoder starts from zero queries, so the latent
  token is ``latent_proj``'s bias and the first decoder layer's self-attention returns the same
  vector for every query (the value projection of zero is its bias, and attention weights sum to
  one); that layer's normalized output and its cross-attention queries are constants too.
- The flow head's time embeddings at its fixed Euler steps are constants, and the encoder
  memory's cross-attention keys and values are computed once per call, not once per step.
- Linear layers with large weights (at least 512 x 512) run on oneDNN with their weights
  reordered once (``torch.ops.mkldnn``, what PyTorch's own inductor uses for frozen CPU graphs),
  with the FFN's ReLU and the residual adds fused into the products; smaller ones run on the
  default BLAS path (``F.linear``). Measured on this project's CPU (torch 2.13, batch 1): a
  oneDNN product costs about 25 us whatever its size, so it wins where the weights are large and
  the tokens few (3 tokens, 512 -> 3200: 0.21 against 0.48 ms on one thread; 512 -> 512: 59
  against 78 us) and loses on d_model 128 (3 tokens, 128 -> 128: 30 against 8 us; 50 tokens,
  128 -> 512: 106 against 95 us). Without oneDNN (or off the CPU) ``F.linear`` does them all.
- Attention, softmax and layer norm over a few tokens are written as matrix products and
  elementwise ops, which stay on the calling thread; ATen's softmax and layer norm kernels, and
  its fused attention kernel (dozens of times per call), open a parallel region even for three
  rows, and each region can wait a scheduler slice for its other thread when the cores are
  shared (tools/omp_regions.py counts them).
- The ResNet's batch norms (fixed statistics in eval mode) are folded into the convolutions, and
  its ReLUs run in place.

Results match the reference to float32 rounding (the tests hold them to rtol 1e-4). A plan is
a snapshot of the weights: `ACTPolicy` rebuilds it when a parameter changes (`weights_version`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rewind.policies.base import PolicyKind
from rewind.policies.configuration_act import ACTConfig
from rewind.policies.modeling_act import (
    ACTInputs,
    ACTModel,
    DecoderLayer,
    EncoderLayer,
    ResNet18,
    _Attention,
    _BasicBlock,
)


def weights_version(params: list[nn.Parameter]) -> int:
    """Sum of the parameters' in-place write counters: changes whenever one of them is written."""
    return sum(p._version for p in params)


# The smallest weight matrix (in elements) whose product runs on oneDNN; smaller ones use BLAS.
_ONEDNN_MIN_WEIGHTS = 512 * 512


def _onednn_ok(device: torch.device) -> bool:
    return (
        device.type == "cpu"
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_linear_pointwise")
        and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
    )


class _Linear:
    """y = x @ W^T + b with W reordered once for oneDNN; ``relu`` and ``add`` fuse the next op."""

    def __init__(self, weight: Tensor, bias: Tensor | None, onednn: bool) -> None:
        # oneDNN's fixed cost per call only pays off on large weights (module docstring).
        self.onednn = onednn and weight.numel() >= _ONEDNN_MIN_WEIGHTS
        self.bias = None if bias is None else bias.detach().clone().contiguous()
        w = weight.detach().clone().contiguous()
        self.weight = torch.ops.mkldnn._reorder_linear_weight(w, None) if self.onednn else w

    def __call__(self, x: Tensor) -> Tensor:
        if self.onednn:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, "none", [], "")
        return F.linear(x, self.weight, self.bias)

    def relu(self, x: Tensor) -> Tensor:
        if self.onednn:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, "relu", [], "")
        return F.linear(x, self.weight, self.bias).relu_()

    def add(self, x: Tensor, other: Tensor) -> Tensor:
        """x @ W^T + b + other; ``other`` has the output's shape."""
        if self.onednn:
            return torch.ops.mkldnn._linear_pointwise.binary(x, other, self.weight, self.bias, "add")
        return F.linear(x, self.weight, self.bias).add_(other)


def _linear(layer: nn.Linear, onednn: bool) -> _Linear:
    return _Linear(layer.weight, layer.bias, onednn)


class _LayerNorm:
    def __init__(self, norm: nn.LayerNorm) -> None:
        self.shape = norm.normalized_shape
        self.weight = norm.weight.detach().clone()
        self.bias = norm.bias.detach().clone()
        self.eps = norm.eps

    def __call__(self, x: Tensor) -> Tensor:
        # On one thread ATen's kernel opens no parallel region and is several times faster than
        # the composition below (3 x 128: about 4 against 18 us; 50 x 128: 8 against 66 us).
        if x.numel() > _INLINE_NUMEL or torch.get_num_threads() == 1:
            return F.layer_norm(x, self.shape, self.weight, self.bias, self.eps)
        var, mean = torch.var_mean(x, -1, correction=0, keepdim=True)
        return torch.addcmul(self.bias, (x - mean) * (var + self.eps).rsqrt_(), self.weight)


# Below this many elements an elementwise or reduction kernel runs on the calling thread (ATen's
# grain size); layer norm and softmax kernels split even a few rows across threads, so small ones
# are composed of elementwise ops here instead.
_INLINE_NUMEL = 32768


def _softmax(s: Tensor) -> Tensor:
    """Softmax over the last dim."""
    if s.numel() > _INLINE_NUMEL:
        return s.softmax(-1)
    e = (s - s.amax(-1, keepdim=True)).exp_()
    return e.div_(e.sum(-1, keepdim=True))


def _attend(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """softmax(q k^T) v for heads (B, H, N, dh); q comes pre-scaled by 1/sqrt(dh).

    Written out rather than ``F.scaled_dot_product_attention``: at these sizes (a few keys) its CPU
    kernel opens dozens of threaded regions per call where these matrix products open one or none.
    """
    return torch.matmul(_softmax(torch.matmul(q, k.transpose(-1, -2))), v)


def _scaled_in_proj(attn: _Attention) -> tuple[Tensor, Tensor]:
    """The packed Q/K/V projection with the query rows scaled by 1/sqrt(head dim) (SDPA's scale)."""
    w, b = attn.in_proj.weight.detach().clone(), attn.in_proj.bias.detach().clone()
    d = w.shape[1]
    scale = (d // attn.n_heads) ** -0.5
    w[:d] *= scale
    b[:d] *= scale
    return w, b


def _heads(x: Tensor, n_heads: int) -> Tensor:
    """(B, N, d) -> (B, H, N, d / H), a view."""
    b, n, d = x.shape
    return x.view(b, n, n_heads, d // n_heads).transpose(1, 2)


def _merge(x: Tensor) -> Tensor:
    """(B, H, N, dh) -> (B, N, H * dh)."""
    b, h, n, dh = x.shape
    return x.transpose(1, 2).reshape(b, n, h * dh)


class _SelfAttentionBlock:
    """One post-norm encoder layer (or a decoder layer's self-attention) with positions folded in.

    pos: (1, N, d) the fixed position embedding of the N tokens it attends over.
    """

    def __init__(self, attn: _Attention, norm: nn.LayerNorm, pos: Tensor, onednn: bool) -> None:
        w, b = _scaled_in_proj(attn)
        d = w.shape[1]
        self.n_heads = attn.n_heads
        self.d = d
        self.qkv = _Linear(w, None, onednn)
        # per-token constant: [pos W_q^T + b_q, pos W_k^T + b_k, b_v]
        qk_pos = F.linear(pos, w[: 2 * d], b[: 2 * d])
        self.qkv_const = torch.cat((qk_pos, b[2 * d :].expand(*qk_pos.shape[:-1], d)), dim=-1).contiguous()
        self.out = _linear(attn.out_proj, onednn)
        self.norm = _LayerNorm(norm)

    def __call__(self, x: Tensor) -> Tensor:
        """x (B, N, d) -> norm(x + attention(x)) (B, N, d)."""
        qkv = self.qkv(x) + self.qkv_const
        q, k, v = qkv.split(self.d, dim=-1)
        h = self.n_heads
        att = _attend(_heads(q, h), _heads(k, h), _heads(v, h))
        return self.norm(self.out.add(_merge(att), x))


class _FeedForwardBlock:
    def __init__(self, fc1: nn.Linear, fc2: nn.Linear, norm: nn.LayerNorm, onednn: bool) -> None:
        self.fc1 = _linear(fc1, onednn)
        self.fc2 = _linear(fc2, onednn)
        self.norm = _LayerNorm(norm)

    def __call__(self, x: Tensor) -> Tensor:
        return self.norm(self.fc2.add(self.fc1.relu(x), x))


class _CrossAttention:
    """A decoder layer's cross-attention: queries x + query_pos, keys memory + pos, values memory."""

    def __init__(
        self, attn: _Attention, norm: nn.LayerNorm, query_pos: Tensor, pos: Tensor, onednn: bool
    ) -> None:
        w, b = _scaled_in_proj(attn)
        d = w.shape[1]
        self.n_heads = attn.n_heads
        self.d = d
        self.q = _Linear(w[:d], None, onednn)
        self.q_const = F.linear(query_pos, w[:d], b[:d]).contiguous()  # (1, K, d)
        self.kv = _Linear(w[d:], None, onednn)
        k_pos = F.linear(pos, w[d : 2 * d], b[d : 2 * d])
        self.kv_const = torch.cat((k_pos, b[2 * d :].expand(*k_pos.shape[:-1], d)), dim=-1).contiguous()
        self.out = _linear(attn.out_proj, onednn)
        self.norm = _LayerNorm(norm)

    def keys_values(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """memory (B, N, d) -> keys and values (B, H, N, dh), reusable across calls on that memory."""
        k, v = (self.kv(memory) + self.kv_const).split(self.d, dim=-1)
        return _heads(k, self.n_heads), _heads(v, self.n_heads)

    def queries(self, x: Tensor) -> Tensor:
        """x (B, K, d) -> (B, H, K, dh) of x + query_pos."""
        return _heads(self.q(x) + self.q_const, self.n_heads)

    def __call__(self, x: Tensor, q: Tensor, kv: tuple[Tensor, Tensor]) -> Tensor:
        """norm(x + attention(q, k, v)) for x (B, K, d) and the heads of q and kv."""
        att = _attend(q, kv[0], kv[1])
        return self.norm(self.out.add(_merge(att), x))


class _DecoderBlock:
    def __init__(self, layer: DecoderLayer, query_pos: Tensor, pos: Tensor, onednn: bool) -> None:
        self.self_attn = _SelfAttentionBlock(layer.self_attn, layer.norm1, query_pos, onednn)
        self.cross = _CrossAttention(layer.cross_attn, layer.norm2, query_pos, pos, onednn)
        self.ffn = _FeedForwardBlock(layer.ffn.fc1, layer.ffn.fc2, layer.norm3, onednn)

    def __call__(self, x: Tensor, kv: tuple[Tensor, Tensor]) -> Tensor:
        x = self.self_attn(x)
        x = self.cross(x, self.cross.queries(x), kv)
        return self.ffn(x)


class _ZeroQueryDecoderBlock:
    """The first decoder layer of the CVAE head, whose input is all zeros at inference."""

    def __init__(self, layer: DecoderLayer, query_pos: Tensor, pos: Tensor, onednn: bool) -> None:
        sa = layer.self_attn
        d = sa.in_proj.weight.shape[1]
        # Attention over values that all equal b_v returns b_v; then out_proj, residual 0, norm1.
        attended = F.linear(sa.in_proj.bias.detach()[2 * d :], sa.out_proj.weight, sa.out_proj.bias)
        x1 = layer.norm1(attended)  # (d,)
        self.x1 = x1.expand(1, query_pos.shape[1], d).contiguous()  # (1, K, d)
        self.cross = _CrossAttention(layer.cross_attn, layer.norm2, query_pos, pos, onednn)
        self.q = self.cross.queries(self.x1).contiguous()  # (1, H, K, dh)
        self.ffn = _FeedForwardBlock(layer.ffn.fc1, layer.ffn.fc2, layer.norm3, onednn)

    def __call__(self, batch: int, kv: tuple[Tensor, Tensor]) -> Tensor:
        x1 = self.x1.expand(batch, -1, -1)
        x = self.cross(x1, self.q.expand(batch, -1, -1, -1), kv)
        return self.ffn(x)


def _fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """Weight and bias of conv followed by eval-mode bn as one convolution."""
    assert bn.running_mean is not None
    assert bn.running_var is not None
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight.detach() * scale[:, None, None, None]
    bias = bn.bias.detach() - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias.detach() * scale
    return weight.contiguous(), bias.contiguous()


class _FoldedConv:
    """A convolution with its batch norm folded in; ``relu`` applies the ReLU in place.

    (Running it on a oneDNN-reordered weight was measured slower here than ``F.conv2d``.)
    """

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> None:
        if bn is None:
            self.weight = conv.weight.detach().clone()
            self.bias = None if conv.bias is None else conv.bias.detach().clone()
        else:
            self.weight, self.bias = _fold_bn(conv, bn)
        self.stride = conv.stride
        self.padding = _pair(conv.padding)
        self.dilation = conv.dilation

    def __call__(self, x: Tensor, relu: bool = False) -> Tensor:
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation)
        return F.relu_(y) if relu else y


def _pair(v: object) -> tuple[int, int]:
    if isinstance(v, tuple) and len(v) == 2 and all(isinstance(i, int) for i in v):
        return v
    raise ValueError(f"unsupported convolution padding {v!r}")


class _FoldedResNet18:
    """`ResNet18` in eval mode with every batch norm folded into its convolution."""

    def __init__(self, net: ResNet18) -> None:
        stem = net.stem
        assert isinstance(stem[0], nn.Conv2d)
        assert isinstance(stem[1], nn.BatchNorm2d)
        self.stem = _FoldedConv(stem[0], stem[1])
        self.blocks: list[tuple[_FoldedConv, _FoldedConv, _FoldedConv | None]] = []
        for block in net.stages:
            assert isinstance(block, _BasicBlock)
            down = None
            if isinstance(block.down, nn.Sequential):
                conv, bn = block.down[0], block.down[1]
                assert isinstance(conv, nn.Conv2d)
                assert isinstance(bn, nn.BatchNorm2d)
                down = _FoldedConv(conv, bn)
            self.blocks.append(
                (_FoldedConv(block.conv1, block.bn1), _FoldedConv(block.conv2, block.bn2), down)
            )

    def __call__(self, x: Tensor) -> Tensor:
        """x (B, 3, H, W) float -> (B, 512, H / 32, W / 32)."""
        x = F.max_pool2d(self.stem(x, relu=True), 3, 2, 1)
        for conv1, conv2, down in self.blocks:
            skip = x if down is None else down(x)
            x = conv2(conv1(x, relu=True)).add_(skip).relu_()
        return x


class ACTInferencePlan:
    """`ACTModel.predict` of a frozen model in fewer, fused kernels (see the module docstring).

    Build it from an eval-mode model; call it under ``torch.inference_mode()``.
    """

    def __init__(self, model: ACTModel) -> None:
        if model.training:
            raise ValueError("an inference plan is built from a model in eval mode")
        cfg: ACTConfig = model.cfg
        self.cfg = cfg
        device = model.query_pos.device
        onednn = _onednn_ok(device) and model.query_pos.dtype == torch.float32
        with torch.inference_mode():
            self._build(model, cfg, device, onednn)

    def _build(self, model: ACTModel, cfg: ACTConfig, device: torch.device, onednn: bool) -> None:
        d = cfg.d_model
        self.device = device
        self.onednn = onednn
        pos = torch.cat((model.pos_1d.detach(), model.pos_2d), dim=1)  # (1, N, d)
        self.latent_token = (
            model.latent_proj.bias.detach().view(1, 1, d).clone() if cfg.uses_latent_token else None
        )
        self.state_proj = _linear(model.state_proj, onednn)
        self.env_proj = _linear(model.env_proj, onednn) if model.env_proj is not None else None
        self.backbone: Callable[[Tensor], Tensor] | None = None
        self.image_proj: _FoldedConv | None = None
        if model.backbone is not None:
            assert model.image_proj is not None
            self.backbone = (
                _FoldedResNet18(model.backbone) if isinstance(model.backbone, ResNet18) else model.backbone
            )
            self.image_proj = _FoldedConv(model.image_proj, None)
            # (x / 255 - mean) / std as one multiply-add
            self.image_scale = (1.0 / (255.0 * model.image_std)).clone()
            self.image_shift = (-model.image_mean / model.image_std).clone()
        self.encoder = [
            (_SelfAttentionBlock(layer.attn, layer.norm1, pos, onednn),
             _FeedForwardBlock(layer.ffn.fc1, layer.ffn.fc2, layer.norm2, onednn))
            for layer in model.encoder
            if isinstance(layer, EncoderLayer)
        ]  # fmt: skip
        decoders = [layer for layer in model.decoder if isinstance(layer, DecoderLayer)]
        query_pos = model.query_pos.detach()
        self.first: _ZeroQueryDecoderBlock | None = None
        if cfg.kind is PolicyKind.ACT_CVAE:
            self.first = _ZeroQueryDecoderBlock(decoders[0], query_pos, pos, onednn)
            rest = decoders[1:]
        else:
            rest = decoders
        self.decoder = [_DecoderBlock(layer, query_pos, pos, onednn) for layer in rest]
        self.decoder_norm = _LayerNorm(model.decoder_norm)
        self.action_head = _linear(model.action_head, onednn)
        if cfg.kind is PolicyKind.ACT_FLOW:
            self.action_in = _Linear(model.action_in.weight, None, onednn)
            dt = 1.0 / cfg.flow_steps
            ts = torch.tensor([1.0 - i * dt for i in range(cfg.flow_steps)], device=device)
            temb = model._time_embedding(ts)  # (steps, 1, d)
            self.step_const = (temb + model.action_in.bias.detach()).contiguous()  # (steps, 1, d)
            self.dt = dt

    def _image_tokens(self, images: Tensor) -> Tensor:
        assert self.backbone is not None
        assert self.image_proj is not None
        b, c = images.shape[:2]
        x = torch.addcmul(self.image_shift, images.flatten(0, 1), self.image_scale).contiguous()
        fmap = self.image_proj(self.backbone(x))
        tokens = fmap.flatten(2).transpose(1, 2)
        return tokens.reshape(b, c * tokens.shape[1], tokens.shape[2])

    def encode(self, inputs: ACTInputs) -> Tensor:
        """Encoder output (B, N, d)."""
        b = inputs.state.shape[0]
        tokens = []
        if self.latent_token is not None:
            tokens.append(self.latent_token.expand(b, 1, -1))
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
        for attn, ffn in self.encoder:
            x = ffn(attn(x))
        return x

    def _decode(self, x: Tensor, kvs: list[tuple[Tensor, Tensor]]) -> Tensor:
        for block, kv in zip(self.decoder, kvs, strict=True):
            x = block(x, kv)
        return self.action_head(self.decoder_norm(x))

    def __call__(self, inputs: ACTInputs, noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Chunk (B, K, D) and feature (B, d), normalized, as `ACTModel.predict` returns them."""
        cfg = self.cfg
        memory = self.encode(inputs)
        b = memory.shape[0]
        feature = memory[:, 1:].mean(dim=1) if cfg.uses_latent_token else memory.mean(dim=1)
        kvs = [block.cross.keys_values(memory) for block in self.decoder]
        if self.first is not None:
            x = self.first(b, self.first.cross.keys_values(memory))
            return self._decode(x, kvs), feature
        if noise is None:
            raise ValueError("ACT_FLOW inference needs a noise tensor")
        x = noise.expand(b, cfg.chunk_size, cfg.action_dim)
        for i in range(cfg.flow_steps):
            v = self._decode(self.action_in.add(x, self.step_const[i].expand(b, cfg.chunk_size, -1)), kvs)
            x = x - self.dt * v
        return x, feature
