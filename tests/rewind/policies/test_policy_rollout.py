"""Plain-policy rollouts in the real MuJoCo sim and the torch-free record format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from policy_helpers import sim_policy_parts

from rewind.policies.act_policy import ACTPolicy
from rewind.policies.base import PolicyKind
from rewind.policies.rollout import ExecutionMode, read_rollout, read_rollouts, run_episode, write_rollout

sim_env = pytest.importorskip("rewind.sim.env")


def _policy_for(spec) -> ACTPolicy:
    model, norm, meta = sim_policy_parts(spec, PolicyKind.ACT_CVAE, n_vae_encoder_layers=1)
    return ACTPolicy(model, norm, meta, policy_id="tiny/sim", digest="b" * 64)


@pytest.mark.parametrize(("mode", "n_execute"), [(ExecutionMode.ENSEMBLE, 1), (ExecutionMode.CHUNKED, 4)])
def test_rollout_records_every_step_and_roundtrips(
    tmp_path: Path, mode: ExecutionMode, n_execute: int
) -> None:
    env = sim_env.make_env("pick_place")
    try:
        policy = _policy_for(env.spec)
        rec = run_episode(
            env,
            policy,
            seed=3,
            episode_index=2,
            task="pick_place",
            max_steps=10,
            mode=mode,
            n_execute=n_execute,
        )
    finally:
        env.close()
    assert rec.meta.steps == 10
    assert rec.chunks.shape == (10, 8, 7)
    assert rec.features.shape == (10, 16)
    expected_queries = [True] * 10 if mode is ExecutionMode.ENSEMBLE else [i % 4 == 0 for i in range(10)]
    assert rec.queried.tolist() == expected_queries
    if mode is ExecutionMode.CHUNKED:
        # Open-loop execution: step 1 executes entry 1 of the chunk predicted at step 0.
        np.testing.assert_allclose(rec.actions[1], rec.chunks[0, 1], rtol=1e-6)
    else:
        np.testing.assert_allclose(rec.actions[0], rec.chunks[0, 0], rtol=1e-6)
    assert (rec.phases >= 0).all()
    assert rec.meta.policy_digest == "b" * 64
    write_rollout(tmp_path, rec)
    back = read_rollout(tmp_path / "episode_000002.npz")
    assert back.meta == rec.meta
    np.testing.assert_array_equal(back.chunks, rec.chunks)
    np.testing.assert_array_equal(back.positions, rec.positions)
    assert [r.meta.episode_index for r in read_rollouts(tmp_path)] == [2]


def test_rollout_is_deterministic_for_a_seed() -> None:
    env = sim_env.make_env("pick_place")
    try:
        policy = _policy_for(env.spec)
        a = run_episode(env, policy, seed=5, episode_index=0, task="pick_place", max_steps=6)
        b = run_episode(env, policy, seed=5, episode_index=0, task="pick_place", max_steps=6)
    finally:
        env.close()
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.features, b.features)


def test_read_rollouts_rejects_empty_dir(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no rollout records"):
        list(read_rollouts(tmp_path))
