"""Shapes, determinism and the feature definition of ACTModel / ACTPolicy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_helpers import ACTION_DIM, CAMERA, CHUNK, ENV_DIM, STATE_DIM, tiny_config, tiny_metadata

from rewind.observation import Observation
from rewind.policies.act_policy import ACTPolicy
from rewind.policies.base import PolicyKind
from rewind.policies.configuration_act import ACTConfig, Backbone
from rewind.policies.modeling_act import ACTInputs, ACTModel, ACTTargets
from rewind.policies.normalization import Normalization, Stats

KINDS = list(PolicyKind)


def _inputs(cfg: ACTConfig, b: int, seed: int = 0) -> ACTInputs:
    g = torch.Generator().manual_seed(seed)
    images = None
    if cfg.cameras:
        images = torch.randint(0, 256, (b, len(cfg.cameras), 3, CAMERA.height, CAMERA.width), generator=g)
        images = images.to(torch.uint8)
    env = torch.randn(b, cfg.environment_state_dim, generator=g) if cfg.environment_state_dim else None
    return ACTInputs(torch.randn(b, cfg.state_dim, generator=g), env, images)


def _policy(cfg: ACTConfig, seed: int = 0) -> ACTPolicy:
    torch.manual_seed(seed)
    norm = Normalization(
        state=Stats(np.zeros(STATE_DIM, np.float32), np.ones(STATE_DIM, np.float32)),
        action=Stats(np.full(ACTION_DIM, 0.5, np.float32), np.full(ACTION_DIM, 2.0, np.float32)),
        environment_state=(
            Stats(np.zeros(ENV_DIM, np.float32), np.ones(ENV_DIM, np.float32))
            if cfg.environment_state_dim
            else None
        ),
    )
    return ACTPolicy(ACTModel(cfg), norm, tiny_metadata(), policy_id="tiny", digest="a" * 64)


def _obs(cfg: ACTConfig, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    images = {CAMERA.name: rng.integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)}
    return Observation(
        state=rng.normal(size=STATE_DIM).astype(np.float32),
        environment_state=rng.normal(size=ENV_DIM).astype(np.float32) if cfg.environment_state_dim else None,
        images=images if cfg.cameras else {},
    )


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(("vision", "env"), [(False, False), (False, True), (True, False)])
def test_loss_and_predict_shapes(kind: PolicyKind, vision: bool, env: bool) -> None:
    cfg = tiny_config(kind, vision=vision, env=env)
    model = ACTModel(cfg)
    inputs = _inputs(cfg, 3)
    pad = torch.zeros(3, CHUNK, dtype=torch.bool)
    pad[0, -2:] = True
    loss = model.loss(inputs, ACTTargets(torch.randn(3, CHUNK, ACTION_DIM), pad))
    assert loss.total.shape == ()
    assert torch.isfinite(loss.total)
    loss.total.backward()
    assert model.state_proj.weight.grad is not None
    model.eval()
    with torch.inference_mode():
        chunk, feature = model.predict(inputs, torch.zeros(CHUNK, ACTION_DIM))
    assert chunk.shape == (3, CHUNK, ACTION_DIM)
    assert feature.shape == (3, cfg.d_model)


@pytest.mark.parametrize("kind", KINDS)
def test_feature_excludes_latent_and_matches_encoder_mean(kind: PolicyKind) -> None:
    cfg = tiny_config(kind, env=True)
    model = ACTModel(cfg).eval()
    inputs = _inputs(cfg, 2)
    latent = torch.zeros(2, cfg.latent_dim) if kind is PolicyKind.ACT_CVAE else None
    with torch.inference_mode():
        memory, _ = model.encode(inputs, latent)
        _, feature = model.predict(inputs, torch.zeros(CHUNK, ACTION_DIM))
    n_obs_tokens = 2  # state + environment state
    assert memory.shape[1] == n_obs_tokens + (1 if kind is PolicyKind.ACT_CVAE else 0)
    torch.testing.assert_close(feature, memory[:, -n_obs_tokens:].mean(1))


@pytest.mark.parametrize("kind", KINDS)
def test_policy_is_deterministic_and_batch_consistent(kind: PolicyKind) -> None:
    cfg = tiny_config(kind, vision=True)
    obs = [_obs(cfg, s) for s in range(4)]
    a, fa = _policy(cfg).predict_chunks(obs)
    b, fb = _policy(cfg).predict_chunks(obs)  # a fresh model from the same seed
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fa, fb)
    single, fsingle = _policy(cfg).predict_chunk(obs[2])
    np.testing.assert_allclose(single, a[2], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fsingle, fa[2], rtol=1e-5, atol=1e-5)
    assert a.dtype == np.float32
    assert fa.dtype == np.float32
    assert a.shape == (4, CHUNK, ACTION_DIM)


def test_flow_noise_seed_changes_chunk_but_not_feature() -> None:
    base = tiny_config(PolicyKind.ACT_FLOW)
    other = ACTConfig(**{**{f: getattr(base, f) for f in base.__dataclass_fields__}, "flow_noise_seed": 7})
    obs = _obs(base, 0)
    c0, f0 = _policy(base).predict_chunk(obs)
    c1, f1 = _policy(other).predict_chunk(obs)
    np.testing.assert_array_equal(f0, f1)
    assert not np.allclose(c0, c1)


def test_chunk_is_in_real_action_units() -> None:
    cfg = tiny_config(PolicyKind.ACT_CVAE)
    policy = _policy(cfg)
    obs = _obs(cfg, 0)
    chunk, _ = policy.predict_chunk(obs)
    inputs = policy._inputs([obs])
    with torch.inference_mode():
        normalized, _ = policy._plan(inputs)  # the network the policy runs (pinned to the reference in
        reference, _ = policy.model.predict(inputs)  # test_inference_plan.py)
    np.testing.assert_allclose(chunk, normalized[0].numpy() * 2.0 + 0.5, rtol=1e-6)
    np.testing.assert_allclose(chunk, reference[0].numpy() * 2.0 + 0.5, rtol=1e-4, atol=1e-5)


def test_bad_observation_is_rejected() -> None:
    cfg = tiny_config(PolicyKind.ACT_CVAE, vision=True)
    policy = _policy(cfg)
    with pytest.raises(ValueError, match="state must be"):
        policy.predict_chunk(Observation(state=np.zeros(STATE_DIM + 1, np.float32)))
    with pytest.raises(ValueError, match="missing image"):
        policy.predict_chunk(Observation(state=np.zeros(STATE_DIM, np.float32)))
    with pytest.raises(ValueError, match="at least one"):
        policy.predict_chunks([])


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"d_model": 15}, "divisible"),
        ({"backbone": Backbone.SMALL_CNN}, "cameras must be given"),
        ({"n_encoder_layers": 0}, "at least one"),
        ({"dropout": 1.0}, "dropout"),
        ({"kl_weight": -1.0}, "kl_weight"),
    ],
)
def test_config_rejects_bad_combinations(changes: dict[str, object], match: str) -> None:
    base = tiny_config(PolicyKind.ACT_CVAE)
    kw = {f: getattr(base, f) for f in base.__dataclass_fields__} | changes
    with pytest.raises(ValueError, match=match):
        ACTConfig(**kw)  # type: ignore[arg-type]


def test_config_json_roundtrip_and_unknown_keys() -> None:
    cfg = tiny_config(PolicyKind.ACT_FLOW, vision=True)
    assert ACTConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        ACTConfig.from_json({**cfg.to_json(), "extra": 1})
    gpu = cfg.gpu_reference()
    assert (gpu.d_model, gpu.chunk_size, gpu.backbone) == (512, 100, Backbone.RESNET18)
