"""The shipped policies still do their task in the simulator they were trained in.

Every result in ``results/`` rests on the shipped policies acting in this sim. A change of the
physics under them (a MuJoCo release, a task's model) would leave every unit test green and
every result stale, so this runs each shipped policy, plain (temporal ensembling, as evaluated),
on calibration seeds where it succeeded when the results were made, and checks that it still
does. Under MuJoCo 4.2.0 (the reason the project pins 4.1.0) these fail: drawer/act stalls on
every episode.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("torch")

ARTIFACTS = Path(__file__).resolve().parents[3] / "rewind" / "artifacts"

# Calibration seeds (300000+) the plain policy succeeded on, with MuJoCo 4.0.1 and 4.1.0 alike.
SUCCEEDED = {
    "pick_place/act": (300000, 300001),
    "pick_place/act_fm": (300000, 300001),
    "pick_place/act_vision": (300000, 300001),
    "handover/act": (300000, 300001),
    "handover/act_fm": (300000, 300001),
    "drawer/act": (300000, 300001),
    "drawer/act_fm": (300005, 300007),
}


@pytest.mark.parametrize("model", sorted(SUCCEEDED))
def test_shipped_policy_still_succeeds(model: str) -> None:
    import torch

    from rewind.eval.records import make_env_for
    from rewind.policies import load_policy
    from rewind.policies.rollout import ExecutionMode, run_episode

    torch.set_num_threads(1)
    policy = load_policy(ARTIFACTS / model)
    task = model.split("/")[0]
    env = make_env_for(task, policy, None)
    try:
        outcomes = {
            s: run_episode(
                env,
                policy,
                seed=s,
                episode_index=i,
                task=task,
                max_steps=env.spec.max_steps,
                mode=ExecutionMode.ENSEMBLE,
            ).meta.success
            for i, s in enumerate(SUCCEEDED[model])
        }
    finally:
        env.close()
    assert all(outcomes.values()), (
        f"{model}: the plain policy no longer succeeds on {outcomes}; has the simulator changed "
        "(pyproject pins MuJoCo)?"
    )
