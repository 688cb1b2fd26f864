"""`rewind demos` end to end: expert episodes with cameras -> a readable LeRobot v3.0 dataset."""

import numpy as np

from rewind.cli import main
from rewind.data.lerobot import read_dataset
from rewind.sim import make_env


def test_demos_writes_expert_episodes_that_read_back(tmp_path):
    out = tmp_path / "pick_place"
    rc = main(
        [
            "demos",
            "--task",
            "pick_place",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--seed",
            "3",
            "--image-size",
            "24x32",
        ]
    )
    assert rc == 0
    ds = read_dataset(out)
    spec = make_env("pick_place").spec
    assert ds.num_episodes == 2
    assert ds.info.fps == 30
    assert ds.info.robot_type == "piper"
    assert ds.info.features["observation.state"].names == spec.state_names
    assert ds.info.features["action"].names == spec.action_names
    assert ds.camera_names == ("scene", "wrist")
    ep = ds.episode(1)
    assert ep.success is True
    assert ep.images["wrist"].shape == (ep.length, 24, 32, 3)
    assert ds.record(1).metadata.seed == 4
    # The recorded actions are joint targets within the arm's limits, and phases advance.
    assert np.all(ep.actions >= spec.action_low - 1e-6)
    assert np.all(ep.actions <= spec.action_high + 1e-6)
    assert ep.phases[0] == 0
    assert ep.phases.max() >= 1


def test_demos_without_cameras(tmp_path):
    out = tmp_path / "drawer"
    assert main(["demos", "--task", "drawer", "--episodes", "1", "--out", str(out), "--no-cameras"]) == 0
    ds = read_dataset(out)
    assert ds.camera_names == ()
    assert ds.episode(0).environment_states.shape[1] == 10
