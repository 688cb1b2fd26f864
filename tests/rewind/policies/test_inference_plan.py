"""The folded inference plan computes what the reference `ACTModel.predict` computes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from policy_helpers import tiny_metadata

from rewind.observation import Observation
from rewind.policies.act_policy import ACTPolicy, flow_noise
from rewind.policies.base import CameraSpec, PolicyKind
from rewind.policies.configuration_act import ACTConfig, Backbone
from rewind.policies.inference_act import ACTInferencePlan
from rewind.policies.modeling_act import ACTInputs, ACTModel
from rewind.policies.normalization import Normalization, Stats

# state 5 and action 3: tiny_metadata's sizes
_BASE = ACTConfig(
    kind=PolicyKind.ACT_CVAE,
    state_dim=5,
    action_dim=3,
    d_model=32,
    n_heads=4,
    dim_feedforward=64,
    chunk_size=12,
)
_CAMS = (CameraSpec("a", 48, 64), CameraSpec("b", 48, 64))
CONFIGS = {
    "cvae_state": _BASE,
    "cvae_env": replace(_BASE, environment_state_dim=4),
    "cvae_three_decoder_layers": replace(_BASE, n_decoder_layers=3, environment_state_dim=2),
    "flow_state": replace(_BASE, kind=PolicyKind.ACT_FLOW),
    "flow_env_two_decoder_layers": replace(
        _BASE, kind=PolicyKind.ACT_FLOW, n_decoder_layers=2, environment_state_dim=2
    ),
    "cvae_resnet18_two_cameras": replace(_BASE, backbone=Backbone.RESNET18, cameras=_CAMS),
    "flow_small_cnn": replace(
        _BASE, kind=PolicyKind.ACT_FLOW, backbone=Backbone.SMALL_CNN, cameras=(CameraSpec("a", 32, 48),)
    ),
}


def _model(cfg: ACTConfig) -> ACTModel:
    torch.manual_seed(0)
    model = ACTModel(cfg)
    with torch.no_grad():  # non-trivial biases and batch-norm statistics, so the folding is exercised
        for name, buf in model.named_buffers():
            if name.endswith("running_mean"):
                buf.copy_(torch.randn_like(buf) * 0.1)
            elif name.endswith("running_var"):
                buf.copy_(torch.rand_like(buf) + 0.5)
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.copy_(torch.randn_like(p) * 0.1)
    return model.eval()


def _inputs(cfg: ACTConfig, b: int) -> ACTInputs:
    g = torch.Generator().manual_seed(b)
    env = torch.randn(b, cfg.environment_state_dim, generator=g) if cfg.environment_state_dim else None
    images = None
    if cfg.cameras:
        cam = cfg.cameras[0]
        images = torch.randint(0, 256, (b, len(cfg.cameras), 3, cam.height, cam.width), generator=g).to(
            torch.uint8
        )
    return ACTInputs(torch.randn(b, cfg.state_dim, generator=g), env, images)


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("batch", [1, 3])
def test_plan_matches_reference(name: str, batch: int) -> None:
    cfg = CONFIGS[name]
    model = _model(cfg)
    plan = ACTInferencePlan(model)
    inputs = _inputs(cfg, batch)
    noise = flow_noise(cfg) if cfg.kind is PolicyKind.ACT_FLOW else None
    with torch.inference_mode():
        ref_chunk, ref_feature = model.predict(inputs, noise)
        chunk, feature = plan(inputs, noise)
    assert chunk.shape == ref_chunk.shape == (batch, cfg.chunk_size, cfg.action_dim)
    assert feature.shape == ref_feature.shape == (batch, cfg.d_model)
    np.testing.assert_allclose(chunk.numpy(), ref_chunk.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(feature.numpy(), ref_feature.numpy(), rtol=1e-4, atol=1e-5)


def test_plan_needs_eval_mode() -> None:
    with pytest.raises(ValueError, match="eval mode"):
        ACTInferencePlan(ACTModel(_BASE).train())


def _policy(cfg: ACTConfig) -> ACTPolicy:
    ones = np.ones
    norm = Normalization(
        state=Stats(np.zeros(cfg.state_dim, np.float32), ones(cfg.state_dim, np.float32)),
        action=Stats(np.zeros(cfg.action_dim, np.float32), ones(cfg.action_dim, np.float32)),
    )
    return ACTPolicy(_model(cfg), norm, tiny_metadata(), policy_id="tiny", digest="b" * 64)


def test_policy_follows_weights_written_after_construction() -> None:
    policy = _policy(_BASE)
    obs = Observation(state=np.linspace(-1, 1, 5).astype(np.float32))
    before, _ = policy.predict_chunk(obs)
    with torch.no_grad():
        policy.model.action_head.bias.add_(1.0)
    after, _ = policy.predict_chunk(obs)
    np.testing.assert_allclose(after, before + 1.0, rtol=1e-5, atol=1e-5)
