"""Tiny seeded configs and synthetic episodes shared by the policy tests."""

from __future__ import annotations

import numpy as np

from rewind.data.episode import Episode
from rewind.policies.base import CameraSpec, PolicyKind
from rewind.policies.checkpoint import PolicyMetadata
from rewind.policies.configuration_act import ACTConfig, Backbone

STATE_DIM, ACTION_DIM, ENV_DIM, CHUNK = 5, 3, 2, 6
CAMERA = CameraSpec("top", 32, 40)


def tiny_config(kind: PolicyKind, *, vision: bool = False, env: bool = False) -> ACTConfig:
    return ACTConfig(
        kind=kind,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        environment_state_dim=ENV_DIM if env else 0,
        cameras=(CAMERA,) if vision else (),
        backbone=Backbone.SMALL_CNN if vision else Backbone.NONE,
        chunk_size=CHUNK,
        d_model=16,
        n_heads=2,
        dim_feedforward=32,
        n_encoder_layers=2,
        n_vae_encoder_layers=1,
        latent_dim=4,
        flow_steps=3,
    )


def tiny_metadata() -> PolicyMetadata:
    return PolicyMetadata(
        state_names=tuple(f"s{i}" for i in range(STATE_DIM)),
        action_names=tuple(f"a{i}" for i in range(ACTION_DIM)),
        position_indices=tuple(range(ACTION_DIM)),
        control_hz=50.0,
    )


def synthetic_episodes(n: int = 4, length: int = 24, *, vision: bool = False, seed: int = 0) -> list[Episode]:
    """Smooth reaching-like episodes: actions lead the first ACTION_DIM state dims."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        goal = rng.uniform(-1, 1, ACTION_DIM)
        t = np.linspace(0, 1, length)[:, None]
        pos = (t * goal).astype(np.float32)
        states = np.concatenate([pos, rng.normal(0, 0.1, (length, STATE_DIM - ACTION_DIM))], 1).astype(
            np.float32
        )
        actions = np.clip(pos + goal / length, -2, 2).astype(np.float32)
        images = {CAMERA.name: rng.integers(0, 255, (length, CAMERA.height, CAMERA.width, 3), dtype=np.uint8)}
        out.append(
            Episode(
                index=i,
                task="synthetic",
                fps=50.0,
                states=states,
                actions=actions,
                environment_states=rng.normal(0, 1, (length, ENV_DIM)).astype(np.float32),
                images=images if vision else {},
                phases=np.zeros(length, dtype=np.int64),
                success=True,
            )
        )
    return out


def sim_policy_parts(spec, kind: PolicyKind, **config: object):  # type: ignore[no-untyped-def]
    """(model, normalization, metadata) of a tiny seeded policy for a sim env spec: a policy that
    runs in the real sim (its actions stay near the middle of the action range), not a good one.
    ``config`` adds ACTConfig fields (e.g. ``flow_steps``)."""
    import torch

    from rewind.policies.modeling_act import ACTModel
    from rewind.policies.normalization import Normalization, Stats

    cfg = ACTConfig(
        kind=kind,
        state_dim=spec.state_dim,
        action_dim=spec.action_dim,
        environment_state_dim=spec.env_state_dim,
        chunk_size=8,
        d_model=16,
        n_heads=2,
        dim_feedforward=32,
        n_encoder_layers=1,
        **config,  # type: ignore[arg-type]
    )
    torch.manual_seed(0)
    mid = ((spec.action_low + spec.action_high) / 2).astype(np.float32)
    s, e = spec.state_dim, spec.env_state_dim
    norm = Normalization(
        state=Stats(np.zeros(s, np.float32), np.ones(s, np.float32)),
        action=Stats(mid, np.full(spec.action_dim, 0.01, np.float32)),
        environment_state=Stats(np.zeros(e, np.float32), np.ones(e, np.float32)),
    )
    meta = PolicyMetadata(spec.state_names, spec.action_names, spec.position_indices, float(spec.control_hz))
    return ACTModel(cfg), norm, meta
