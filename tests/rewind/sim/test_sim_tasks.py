"""Success predicates, expert rollouts, and perturbations per task."""

import numpy as np
import pytest

from rewind.sim import make_env
from rewind.sim.rollout import record_episode
from rewind.sim.scene import TABLE_TOP

PERTURBATION = {"pick_place": "knock_cube", "drawer": "cube_out", "handover": "drop_block"}


def _settle(env, steps=30):
    """Hold the arms still for a while so placed objects come to rest; returns the last (obs, info)."""
    action = np.concatenate([env.data.ctrl[arm.actuators] for arm in env.task.arm_handles]).astype(np.float32)
    obs = info = None
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    return obs, info


def test_pick_place_success_predicate():
    env = make_env("pick_place")
    env.reset(0)
    task, d = env.task, env.data
    assert not task.success(d)  # cube starts on the table
    bx, by = task.bin_xy(d)
    task.cube.place(d, (bx, by, TABLE_TOP + 0.05), 0.3)
    _, info = _settle(env)
    assert info.success
    assert info.phase_name == "done"
    env.reset(0)
    bx, by = task.bin_xy(d)
    # Next to the bin, not in it.
    task.cube.place(d, (bx + 0.12, by, TABLE_TOP + task.CUBE_HALF), 0.0)
    _, info = _settle(env)
    assert not info.success
    assert info.phase_name == "pick"


def test_drawer_success_needs_cube_inside_and_drawer_closed():
    env = make_env("drawer")
    env.reset(0)
    task, d = env.task, env.data
    cx, cy = task.cabinet_xy(d)
    # Open drawer with the cube inside: placed, not yet closed.
    task.set_opening(d, 0.13)
    task.cube.place(d, (cx - 0.13 + 0.06, cy, 0.06), 0.0)
    _, info = _settle(env)
    assert info.phase_name == "close"
    assert not info.success
    # The same cube with the drawer shut: done.
    env.reset(0)
    task.set_opening(d, 0.13)
    task.cube.place(d, (cx - 0.13 + 0.06, cy, 0.06), 0.0)
    _settle(env, 10)
    task.set_opening(d, 0.0)
    task.cube.place(d, (cx + 0.06, cy, 0.06), 0.0)
    _, info = _settle(env, 10)
    assert info.success
    assert info.phase_name == "done"
    # Closed drawer, cube left on the table.
    env.reset(0)
    _, info = _settle(env, 5)
    assert not info.success
    assert info.phase_name == "open"


def test_handover_success_predicate():
    env = make_env("handover")
    env.reset(0)
    task, d = env.task, env.data
    assert not task.success(d)
    bx, by = task.bin_xy(d)
    task.block.place(d, (bx, by, TABLE_TOP + 0.05), 0.1)
    _, info = _settle(env)
    assert info.success
    assert info.phase_name == "done"
    env.reset(0)
    task.block.place(d, (bx, by + 0.2, TABLE_TOP + task.BLOCK_HALF[2]), 0.1)
    _, info = _settle(env)
    assert not info.success


@pytest.mark.parametrize("task", ["pick_place", "drawer", "handover"])
@pytest.mark.parametrize("seed", [0, 7])
def test_expert_succeeds_and_walks_through_every_phase(task, seed):
    env = make_env(task)
    rollout = record_episode(env, seed)
    ep = rollout.episode
    assert ep.success
    assert ep.length < env.spec.max_steps
    # Phases start at 0 and every subtask label shows up on the way.
    assert ep.phases[0] == 0
    assert set(np.unique(ep.phases)) == set(range(len(env.spec.phase_names) - 1))
    assert rollout.perturbed_at_step is None


@pytest.mark.parametrize("task", ["pick_place", "drawer", "handover"])
def test_perturbation_fails_the_task_when_nothing_recovers(task):
    # The expert's clean demonstration, replayed open loop (no recovery), under the disturbance.
    clean = record_episode(make_env(task), 2).episode
    assert clean.success
    env = make_env(task, perturbation=PERTURBATION[task])
    env.reset(2)
    info = None
    for action in clean.actions:
        _, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    for _ in range(60):  # let everything come to rest
        if term or trunc:
            break
        _, _, term, trunc, info = env.step(clean.actions[-1])
    assert info.perturbed_at_step is not None
    assert not info.success
    # Without the disturbance the same open-loop replay does succeed (so the failure is its doing).
    env2 = make_env(task)
    env2.reset(2)
    for action in clean.actions:
        _, _, term, trunc, info = env2.step(action)
        if term:
            break
    assert info.success


@pytest.mark.parametrize("task", ["pick_place", "drawer", "handover"])
def test_perturbation_undoes_a_subtask_and_the_closed_loop_expert_recovers(task):
    env = make_env(task, perturbation=PERTURBATION[task])
    rollout = record_episode(env, 5)
    k = rollout.perturbed_at_step
    assert k is not None
    phases = rollout.episode.phases
    # The phase label goes back after the disturbance, then the task still gets done.
    assert phases[k + 5 :].min() < phases[k - 1]
    assert rollout.episode.success
    # Seeded: the same seed fires at the same step.
    assert record_episode(env, 5).perturbed_at_step == k


@pytest.mark.parametrize("task", ["pick_place", "drawer", "handover"])
def test_expert_succeeds_on_twenty_consecutive_seeds(task):
    # The full 100-seed figure is benchmarks/sim_experts.py; this keeps regressions visible in CI.
    env = make_env(task)
    failed = [seed for seed in range(100, 120) if not record_episode(env, seed).episode.success]
    assert failed == []
