"""The robot client against the real inference and safeguard services (port 0) on simulated Pipers
(python-can's virtual bus): the observation check at session open, and monitor-mode recording
with labels that `rewind calibrate` takes."""

from __future__ import annotations

import io
import json
import logging

import numpy as np
import pytest
from stack_helpers import MID_POSE, arm_names, make_policy, running_services, stage_session_artifacts

from clients.robot.__main__ import main, run
from clients.robot.config import ConfigError, config_from_mapping
from rewind.cli import main as rewind_main
from rewind.conformal import Calibration
from rewind.data.lerobot import read_dataset
from rewind.policies.rollout import read_rollouts
from rewind.policies.spec import read_spec

HZ = 4.0  # a slow loop leaves a loaded test machine room to answer every step within its deadline


def robot_file(tmp_path, target, **extra):
    config = {
        "robot_id": "piper-test",
        "arms": [{"name": "left", "channel": "can0", "speed_percent": 20}],
        "control": {"rate_hz": HZ, "decision_deadline_ms": 240, "feedback_timeout_ms": 500},
        "safeguard": {"target": target, "token_env": "", "checkpoint_db": "db", "calibration": "cal"},
        **extra,
    }
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(config))
    return path


@pytest.fixture
def positions_policy(tmp_path):
    """A policy trained on the usual 7 values per arm (positions only)."""
    path = make_policy(
        tmp_path / "policy7", state_names=arm_names(["pos"]), action_names=arm_names(["pos"]),
        position_indices=range(7), control_hz=HZ, action_mean=MID_POSE,
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", path)
    with running_services(path, tmp_path / "artifacts") as services:
        yield services, path


def test_a_seven_per_arm_policy_stops_the_client_before_the_first_tick(tmp_path, positions_policy, caplog):
    services, _ = positions_policy
    path = robot_file(tmp_path, services.safeguard)  # no observation section: 21 values per arm
    with caplog.at_level(logging.INFO):
        rc = main(["--config", str(path), "--simulate", "--max-steps", "30"])
    assert rc == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1
    assert (
        "the policy reads 7 state values [joint1.pos, joint2.pos, joint3.pos, joint4.pos, ...]" in errors[0]
    )
    assert "robot.yaml maps 21 (left: positions_velocities_efforts (21))" in errors[0]
    assert not [r for r in caplog.records if "stopped after" in r.getMessage()]  # the loop never ran
    assert not [r for r in caplog.records if "hold (" in r.getMessage()]


def test_a_policy_that_needs_environment_state_is_refused(tmp_path, caplog):
    policy = make_policy(
        tmp_path / "policy_env", state_names=arm_names(["pos", "vel", "effort"]),
        action_names=arm_names(["pos"]), position_indices=range(7), environment_state_dim=9,
        control_hz=HZ, action_mean=MID_POSE,
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", policy)
    with running_services(policy, tmp_path / "artifacts") as services:
        path = robot_file(tmp_path, services.safeguard)
        with caplog.at_level(logging.INFO):
            rc = main(["--config", str(path), "--simulate", "--max-steps", "30"])
    assert rc == 2
    (error,) = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert "the policy reads environment_state (9 values" in error
    assert "add an objects section, the tracker that sends them" in error
    assert not [r for r in caplog.records if "stopped after" in r.getMessage()]


def test_mapped_positions_record_labelled_monitor_episodes_that_calibrate(tmp_path, positions_policy):
    services, policy = positions_policy
    path = robot_file(
        tmp_path, services.safeguard, observation={"state": "positions"},
        safeguard={"target": services.safeguard, "token_env": "", "checkpoint_db": "db",
                   "calibration": "cal", "mode": "monitor"},
    )  # fmt: skip
    config = config_from_mapping(json.loads(path.read_text()))
    runs = tmp_path / "runs"
    prompts = io.StringIO()
    rc = run(
        config, simulate=True, max_steps=30, record=runs, episodes=2, label_prompt=True,
        stdin=io.StringIO("maybe\ns\nf\n"), prompt_out=prompts,
    )  # fmt: skip
    assert rc == 0
    assert "not an answer: 'maybe'" in prompts.getvalue()
    records = list(read_rollouts(runs))
    spec = read_spec(policy)
    assert [(r.meta.episode_index, r.meta.labelled, r.meta.success) for r in records] == [
        (0, True, True),
        (1, True, False),
    ]
    for r in records:
        assert r.meta.steps == 30
        assert r.meta.policy_digest == spec.digest
        assert r.chunks.shape == (30, spec.chunk_size, 7)
        assert r.features.shape == (30, spec.feature_dim)
        assert r.queried.any()
        # A queried step's executed action is the safeguard's ensemble of the chunks so far: the
        # first step's is the first chunk's first row (the gripper clamped to the arm's range).
        if r.queried[0]:
            np.testing.assert_allclose(r.actions[0][:6], r.chunks[0, 0, :6], atol=1e-5)
        assert np.all(np.abs(r.positions[:, :6] - np.asarray(MID_POSE[:6])) < 0.5)

    # A third, unlabelled episode appended to the same directory stops calibration until labelled.
    assert run(config, simulate=True, max_steps=20, record=runs) == 0
    cal_args = ["calibrate", "--rollouts", str(runs), "--policy", str(policy), "--trim", "2"]
    cal_args += ["--alpha", "0.2", "--modes", "pooled", "--out", str(tmp_path / "cal")]
    with pytest.raises(SystemExit, match=r"episode\(s\) \[2\] are not labelled"):
        rewind_main(["--debug", *cal_args])
    assert rewind_main(["label", str(runs), "--episode", "2", "success"]) == 0
    # Successes with a step the safeguard did not answer in time are left out (rare at 4 Hz).
    complete = [r for r in read_rollouts(runs) if r.meta.success and r.queried.all()]
    assert rewind_main(cal_args) == 0
    pooled = Calibration.load(tmp_path / "cal" / "pooled.json")
    assert pooled.policy_digest == spec.digest
    assert pooled.n_scores == sum(r.meta.steps - 4 for r in complete)  # the failure is left out


def test_record_needs_monitor_mode(tmp_path):
    path = robot_file(tmp_path, "127.0.0.1:1")
    config = config_from_mapping(json.loads(path.read_text()))
    with pytest.raises(ConfigError, match=r"set safeguard\.mode: monitor"):
        run(config, simulate=True, record=tmp_path / "runs")
    with pytest.raises(ConfigError, match="needs --record"):
        run(config, simulate=True, label_prompt=True)


def test_a_camera_is_cropped_and_resized_to_what_the_policy_reads(tmp_path):
    from rewind.observation import CameraSpec

    policy = make_policy(
        tmp_path / "policy_cam", state_names=arm_names(["pos"]), action_names=arm_names(["pos"]),
        position_indices=range(7), cameras=[CameraSpec("top", 24, 32)], control_hz=HZ, action_mean=MID_POSE,
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", policy)
    camera = {"name": "top", "width": 80, "height": 60, "crop": [6, 8, 48, 64], "resize": [24, 32]}
    with running_services(policy, tmp_path / "artifacts") as services:
        sg = {"target": services.safeguard, "token_env": "", "checkpoint_db": "db", "calibration": "cal"}
        path = robot_file(tmp_path, services.safeguard, observation={"state": "positions"},
                          cameras=[camera], safeguard={**sg, "mode": "monitor"})  # fmt: skip
        config = config_from_mapping(json.loads(path.read_text()))
        assert (
            run(config, simulate=True, max_steps=10, record=tmp_path / "runs", dataset=tmp_path / "ds") == 0
        )
        (rec,) = read_rollouts(tmp_path / "runs")
        assert rec.queried.any()  # the inference service took the 24x32 frames
        # The same episode as a LeRobot v3 dataset: the observations sent, the actions executed.
        ds = read_dataset(tmp_path / "ds")
        assert ds.info.robot_type == "piper"
        episode = ds.episode(0)
        assert episode.success is None  # unlabelled, as the record
        assert episode.images["top"].shape == (10, 24, 32, 3)
        np.testing.assert_array_equal(episode.actions, rec.actions)
        np.testing.assert_array_equal(episode.states, rec.positions)  # state: positions = the positions
        # Without the resize the frames are 48x64: refused before the first tick.
        path = robot_file(tmp_path, services.safeguard, observation={"state": "positions"},
                          cameras=[{**camera, "resize": None}], safeguard={**sg, "mode": "monitor"})  # fmt: skip
        assert main(["--config", str(path), "--simulate", "--max-steps", "10"]) == 2


def _errors(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


def test_the_config_overrides_reach_the_safeguard_which_refuses_a_bad_one(tmp_path, positions_policy, caplog):
    services, _ = positions_policy
    sg = {"target": services.safeguard, "token_env": "", "checkpoint_db": "db", "calibration": "cal"}
    obs = {"state": "positions"}
    good = robot_file(
        tmp_path, services.safeguard, observation=obs, safeguard={**sg, "overrides": {"preset": "paper"}}
    )
    assert main(["--config", str(good), "--simulate", "--max-steps", "5"]) == 0
    bad = robot_file(
        tmp_path, services.safeguard, observation=obs, safeguard={**sg, "overrides": {"no_such_knob": 1}}
    )
    with caplog.at_level(logging.INFO):
        assert main(["--config", str(bad), "--simulate", "--max-steps", "5"]) == 2
    (error,) = _errors(caplog)
    assert "OpenSession failed: INVALID_ARGUMENT" in error
    assert "no_such_knob" in error
    assert not [r for r in caplog.records if "stopped after" in r.getMessage()]  # the loop never ran


def test_settings_measured_on_another_policy_stop_the_client_before_the_first_tick(
    tmp_path, positions_policy, caplog
):
    from rewind.model_settings import ModelSettings

    services, policy = positions_policy
    ModelSettings(overrides={"respawn_target": "start"}, policy_digest="0" * 64).save(tmp_path / "other.json")
    sg = {"target": services.safeguard, "token_env": "", "checkpoint_db": "db", "calibration": "cal",
          "settings": str(tmp_path / "other.json")}  # fmt: skip
    path = robot_file(tmp_path, services.safeguard, observation={"state": "positions"}, safeguard=sg)
    with caplog.at_level(logging.INFO):
        assert main(["--config", str(path), "--simulate", "--max-steps", "5"]) == 2
    (error,) = _errors(caplog)
    assert "these settings were chosen for policy 000000000000" in error
    assert not [r for r in caplog.records if "stopped after" in r.getMessage()]
    # The same settings pinned to this policy run.
    ModelSettings(overrides={"respawn_target": "start"}, policy_digest=read_spec(policy).digest).save(
        tmp_path / "other.json"
    )
    assert main(["--config", str(path), "--simulate", "--max-steps", "5"]) == 0
