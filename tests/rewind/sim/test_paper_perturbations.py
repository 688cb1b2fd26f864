"""The paper-protocol perturbation suite: each fires once, is seeded, and undoes what it says."""

import numpy as np
import pytest

from rewind.sim import make_env
from rewind.sim.experts import make_expert
from rewind.sim.perturbations import PERTURBATIONS, SUITES, perturbations_for, suite_perturbation
from rewind.sim.scene import TABLE_TOP
from rewind.sim.tasks import any_pad_touching, grasped

SEEDS = (0, 1, 2, 3)
TASK_OF = {name: task for task, names in SUITES["paper"].items() for name in names}


def _object(task):
    return task.block if task.name == "handover" else task.cube


def _run(name, seed):
    """One expert episode under ``name``; what the world looked like around the firing step."""
    env = make_env(TASK_OF[name], perturbation=name)
    task, d = env.task, env.data
    obs = env.reset(seed)
    expert = make_expert(env.spec.task, env)
    expert.reset(obs)
    obj = _object(task)
    out = {"start": obj.pos(d).copy(), "fired": None, "phases": [env.phase], "success": False}
    before = obj.pos(d).copy()
    for _ in range(env.spec.max_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        out["phases"].append(info.phase)
        if out["fired"] is None and info.perturbed_at_step is not None:
            assert info.perturbed_at_step == info.step_index  # reported on the step it fires
            out.update(
                fired=info.perturbed_at_step,
                before=before,
                pos=obj.pos(d).copy(),
                quat=obj.quat(d).copy(),
                phase=info.phase,
                fire_success=info.success,
                touching=[any_pad_touching(d, arm, obj) for arm in task.arm_handles],
                grasped=[grasped(d, arm, obj) for arm in task.arm_handles],
            )
            if task.name == "drawer":
                out.update(opening=task.opening(d), in_drawer=task.cube_in_drawer(d))
        before = obj.pos(d).copy()
        if term or trunc:
            out["success"] = info.success
            break
    return out


@pytest.fixture(scope="module")
def runs():
    """(name, seed) -> episode summary, each run twice to check the seeding."""
    return {(n, s): (_run(n, s), _run(n, s)) for n in TASK_OF for s in SEEDS}


def test_registry_keeps_the_hard_suite_first_and_knows_every_suite_name():
    for task, (hard,) in SUITES["hard"].items():
        names = perturbations_for(task)
        assert names[0] == hard  # the default perturbation is unchanged
        assert set(names) == {hard, *SUITES["paper"][task]}
    for suite in SUITES.values():
        for task, names in suite.items():
            assert all(PERTURBATIONS[n].task == task for n in names)


def test_suite_perturbation_alternates_by_seed():
    assert [suite_perturbation("pick_place", "paper", s) for s in range(4)] == [
        "reset_cube",
        "nudge_cube",
        "reset_cube",
        "nudge_cube",
    ]
    assert [suite_perturbation("drawer", "paper", s) for s in (10, 11)] == [
        "reopen_drawer",
        "nudge_drawer_cube",
    ]
    assert {suite_perturbation("handover", "paper", s) for s in range(5)} == {"bar_back"}
    assert suite_perturbation("drawer", "hard", 3) == "cube_out"
    with pytest.raises(ValueError, match="unknown suite"):
        suite_perturbation("drawer", "easy", 0)
    with pytest.raises(ValueError, match="no perturbation"):
        suite_perturbation("stack", "paper", 0)


@pytest.mark.parametrize("name", sorted(TASK_OF))
def test_fires_once_per_episode_is_seeded_and_the_expert_recovers(runs, name):
    for seed in SEEDS:
        a, b = runs[name, seed]
        assert a["fired"] is not None, f"{name} did not fire on seed {seed}"
        assert a["success"], f"the expert did not recover from {name} on seed {seed}"
        # Seeded: the same seed fires at the same step and leaves the object in the same pose.
        assert b["fired"] == a["fired"]
        np.testing.assert_array_equal(b["pos"], a["pos"])
        np.testing.assert_array_equal(b["quat"], a["quat"])
    # Different seeds draw different disturbances.
    assert len({tuple(runs[name, s][0]["pos"].round(4)) for s in SEEDS}) == len(SEEDS)


def test_reset_cube_puts_the_lifted_cube_back_near_its_start(runs):
    for seed in SEEDS:
        r = runs["reset_cube", seed][0]
        k = r["fired"]
        assert r["phases"][k - 1] == 1  # it was carrying the cube
        assert np.hypot(*(r["pos"][:2] - r["start"][:2])) < 0.025
        assert r["pos"][2] == pytest.approx(TABLE_TOP + 0.02)
        assert r["before"][2] > TABLE_TOP + 0.02 + 0.04  # taken from the air, lifted >= 4 cm
        assert not any(r["touching"])
        assert r["phase"] == 0  # back to "pick"


@pytest.mark.parametrize("name", ["nudge_cube", "nudge_drawer_cube"])
def test_nudges_slide_the_cube_4_to_7_cm_before_it_is_grasped(runs, name):
    env = make_env(TASK_OF[name])
    for seed in SEEDS:
        r = runs[name, seed][0]
        k = r["fired"]
        moved = float(np.hypot(*(r["pos"][:2] - r["before"][:2])))
        assert 0.04 - 1e-3 <= moved <= 0.07 + 1e-3
        assert r["pos"][2] == pytest.approx(r["before"][2], abs=1e-3)  # still on the table
        assert not any(r["touching"])
        region = env.task.CUBE_REGION
        assert region.x[0] - 0.03 <= r["pos"][0] <= region.x[1] + 0.03
        assert region.y[0] - 0.03 <= r["pos"][1] <= region.y[1] + 0.03
        if name == "nudge_cube":
            assert max(r["phases"][:k]) == 0  # nothing had been grasped yet
        else:
            assert r["phases"][k - 1] == 1  # drawer open, cube not yet placed
            # Clear of the cabinet (the open drawer reaches about 15 cm toward the robot from it).
            assert r["pos"][1] > -0.08 + 0.11 + 0.02


def test_reopen_drawer_pulls_the_drawer_open_with_the_cube_inside(runs):
    for seed in SEEDS:
        r = runs["reopen_drawer", seed][0]
        k = r["fired"]
        assert r["phases"][k - 1] == 2  # the cube was in and the drawer being closed
        assert 0.10 <= r["opening"] <= 0.13
        assert r["in_drawer"]
        assert not r["fire_success"]
        assert r["phase"] != 3
        # It had to be closed again: the episode ends "done" after the disturbance.
        assert r["phases"][-1] == 3


def test_bar_back_returns_the_bar_to_the_table_from_the_receiving_arm(runs):
    for seed in SEEDS:
        r = runs["bar_back", seed][0]
        k = r["fired"]
        assert r["phases"][k - 1] == 2  # the right arm held it
        assert np.hypot(*(r["pos"][:2] - r["start"][:2])) < 0.025
        assert r["pos"][2] == pytest.approx(TABLE_TOP + 0.015)
        assert not any(r["grasped"])
        assert not any(r["touching"])
        assert r["phase"] == 0  # the left arm has to pick it again


def test_snapshot_restore_replays_a_recorded_origin():
    env = make_env("pick_place", perturbation="reset_cube")
    obs = env.reset(4)
    expert = make_expert("pick_place", env)
    expert.reset(obs)
    for _ in range(20):
        obs, *_ = env.step(expert.act(obs))
    snap = env.snapshot()
    assert snap.perturbation is not None
    assert snap.perturbation.origin is not None
    actions, fired, pos = [], None, None
    for _ in range(150):
        actions.append(expert.act(obs))
        obs, _, term, trunc, info = env.step(actions[-1])
        if fired is None and info.perturbed_at_step is not None:
            fired, pos = info.perturbed_at_step, env.task.cube.pos(env.data).copy()
        if term or trunc:
            break
    assert fired is not None
    env.restore(snap)
    for a in actions:
        _, _, term, trunc, info = env.step(a)
        if info.perturbed_at_step is not None:
            break
    assert info.perturbed_at_step == fired
    np.testing.assert_array_equal(env.task.cube.pos(env.data), pos)
