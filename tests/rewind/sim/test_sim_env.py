"""The env API: spec, determinism, validation, snapshot/restore, cameras."""

import numpy as np
import pytest

from rewind.sim import TASKS, make_env, task_for_description
from rewind.sim.experts import make_expert


@pytest.mark.parametrize(("task", "arms"), [("pick_place", 1), ("drawer", 1), ("handover", 2)])
def test_spec_layout(task, arms):
    env = make_env(task)
    spec = env.spec
    assert spec.task == task
    assert spec.num_arms == arms
    assert spec.state_dim == 21 * arms
    assert spec.action_dim == 7 * arms
    assert spec.control_hz == 30
    obs = env.reset(0)
    assert obs.state.shape == (spec.state_dim,)
    assert obs.state.dtype == np.float32
    assert obs.environment_state is not None
    assert obs.environment_state.shape == (spec.env_state_dim,)
    # position_indices pick exactly the measured counterpart of each action entry.
    for i, j in enumerate(spec.position_indices):
        assert spec.state_names[j] == spec.action_names[i]
    assert set(TASKS) == {"pick_place", "drawer", "handover"}


def test_reset_is_seeded():
    env = make_env("pick_place")
    a = env.reset(3).environment_state
    b = env.reset(3).environment_state
    c = env.reset(4).environment_state
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_bad_actions_raise_and_change_nothing():
    env = make_env("pick_place")
    with pytest.raises(RuntimeError):
        env.step(np.zeros(7, np.float32))
    obs = env.reset(0)
    before = env.snapshot()
    with pytest.raises(ValueError, match="action must be"):
        env.step(np.zeros(14, np.float32))
    bad = obs.state[:7].copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    np.testing.assert_array_equal(env.snapshot().physics, before.physics)
    assert env.step_index == 0


def test_unknown_names_are_rejected():
    with pytest.raises(ValueError, match="unknown task"):
        make_env("stack")
    with pytest.raises(ValueError, match="not defined"):
        make_env("pick_place", perturbation="drop_block")
    with pytest.raises(ValueError, match="seed"):
        make_env("pick_place").reset(-1)


def test_control_step_is_fifteen_physics_steps():
    env = make_env("pick_place")
    obs0 = env.reset(0)
    obs1, *_ = env.step(obs0.state[:7])
    assert obs1.timestamp_ns - obs0.timestamp_ns == 30_000_000
    assert obs1.step_index == 1


@pytest.mark.parametrize("task", ["pick_place", "handover"])
def test_snapshot_restore_replays_exactly(task):
    env = make_env(task, perturbation="knock_cube" if task == "pick_place" else "drop_block")
    obs = env.reset(1)
    expert = make_expert(task, env)
    expert.reset(obs)
    for _ in range(40):
        obs, *_ = env.step(expert.act(obs))
    snap = env.snapshot()
    actions = [expert.act(obs)]
    first = []
    for _ in range(40):
        obs, _, _, _, info = env.step(actions[-1])
        first.append((obs.state, obs.environment_state, info))
        actions.append(expert.act(obs))
    env.restore(snap)
    for k in range(40):
        obs, _, _, _, info = env.step(actions[k])
        np.testing.assert_array_equal(obs.state, first[k][0])
        np.testing.assert_array_equal(obs.environment_state, first[k][1])
        assert info == first[k][2]


def test_restore_rejects_another_tasks_snapshot():
    a, b = make_env("pick_place"), make_env("drawer")
    a.reset(0)
    b.reset(0)
    with pytest.raises(ValueError, match="does not fit"):
        b.restore(a.snapshot())


def test_cameras_render_named_uint8_frames():
    with make_env("handover", cameras=True, image_size=(48, 64)) as env:
        obs = env.reset(0)
        assert [c.name for c in env.spec.cameras] == ["scene", "wrist_left", "wrist_right"]
        assert set(obs.images) == {"scene", "wrist_left", "wrist_right"}
        for frame in obs.images.values():
            assert frame.shape == (48, 64, 3)
            assert frame.dtype == np.uint8
            assert frame.std() > 5  # an actual picture, not a blank buffer
        obs2, *_ = env.step(obs.state[env.spec.position_indices,])
        assert obs2.images["scene"] is not obs.images["scene"]


def test_without_cameras_there_are_no_images():
    env = make_env("pick_place")
    assert env.spec.cameras == ()
    assert dict(env.reset(0).images) == {}


def test_dataset_task_strings_map_back_to_task_names():
    for task in TASKS:
        assert task_for_description(make_env(task).spec.description) == task
    with pytest.raises(ValueError, match="no simulated task"):
        task_for_description("juggle")
