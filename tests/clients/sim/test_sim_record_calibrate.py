"""End to end through the real services: the sim client records monitor-mode episodes, they are
labelled, `rewind calibrate` and `rewind build-db` take them as they are, and the new calibration
and checkpoint DB open a guarded session the sim client steps."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from stack_helpers import make_policy, running_services, stage_session_artifacts

from clients.sim.__main__ import main as sim_main
from clients.sim.link import SafeguardLink, SessionRefs
from rewind.cli import main as rewind_main
from rewind.conformal import Calibration
from rewind.data.lerobot import read_dataset
from rewind.policies.rollout import read_rollouts
from rewind.policies.spec import read_spec
from services.common.artifacts import ArtifactKind
from services.common.convert import encode_observation

sim_env = pytest.importorskip("rewind.sim.env")
STEPS = 40


@pytest.fixture
def sim_policy(tmp_path):
    with sim_env.make_env("pick_place") as env:
        spec = env.spec
    mid = (spec.action_low + spec.action_high) / 2
    path = make_policy(
        tmp_path / "policy", state_names=spec.state_names, action_names=spec.action_names,
        position_indices=spec.position_indices, environment_state_dim=spec.env_state_dim,
        control_hz=float(spec.control_hz), action_mean=mid, policy_id="tiny/sim",
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", path)
    return path


def sim(target, *extra):
    argv = ["--safeguard", target, "--token-env", "", "--task", "pick_place", "--as-fast-as-possible"]
    argv += ["--deadline-ms", "2000", "--max-steps", str(STEPS), "--quiet", *extra]
    return sim_main(argv)


def stage(artifacts, kind, name, source):
    """Put a built artifact where the safeguard's local artifact directory expects it."""
    target = artifacts / kind.value / name
    target.mkdir(parents=True)
    if source.is_dir():
        shutil.copytree(source, target, dirs_exist_ok=True)
    else:
        shutil.copy(source, target / "calibration.json")


def test_a_new_robot_records_labels_calibrates_and_is_guarded(tmp_path, sim_policy):
    """The path for a policy with no calibration yet, each step one command."""
    runs, artifacts = tmp_path / "runs", tmp_path / "served"
    spec = read_spec(sim_policy)

    # 1. The checkpoint DB from the demonstrations, and a placeholder calibration that never
    # alarms: what a monitor-mode session needs to open before there is anything to calibrate on.
    demos, db_out, first = tmp_path / "demos", tmp_path / "db", tmp_path / "first"
    argv = ["demos", "--task", "pick_place", "--episodes", "2", "--out", str(demos), "--no-cameras"]
    assert rewind_main(argv) == 0
    argv = ["build-db", "--dataset", str(demos), "--policy", str(sim_policy), "--out", str(db_out)]
    assert rewind_main([*argv, "--threads", "1"]) == 0
    assert rewind_main(["calibrate", "--policy", str(sim_policy), "--placeholder", "--out", str(first)]) == 0
    stage(artifacts, ArtifactKind.CHECKPOINT_DB, "db", db_out)
    stage(artifacts, ArtifactKind.CALIBRATION, "first", first / "placeholder.json")

    with running_services(sim_policy, artifacts) as services:
        # 2. Record monitor-mode episodes through inference and the safeguard.
        rc = sim(services.safeguard, "--monitor", "--checkpoint-db", "db", "--calibration", "first",
                 "--episodes", "3", "--seed", "5000", "--record", str(runs),
                 "--dataset", str(tmp_path / "dataset"))  # fmt: skip
        assert rc == 0
        records = list(read_rollouts(runs))
        # The same episodes as a LeRobot v3 dataset: frame t is the observation sent at step t and
        # the action executed from it.
        ds = read_dataset(tmp_path / "dataset")
        assert ds.num_episodes == 3
        for i, r in enumerate(records):
            e = ds.episode(i)
            assert (e.length, e.success) == (STEPS, None)
            np.testing.assert_array_equal(e.actions, r.actions)
            np.testing.assert_array_equal(e.states[:, list(spec.position_indices)], r.positions)
        assert [r.meta.seed for r in records] == [5000, 5001, 5002]
        assert all(not r.meta.labelled for r in records)
        for r in records:
            assert r.meta.steps == STEPS
            assert r.meta.policy_digest == spec.digest
            assert bool(r.queried.all())  # a 2 s deadline: every step answered
            assert r.chunks.shape == (STEPS, spec.chunk_size, spec.action_size)

        # The same seed rolled out by `rewind rollout` (the plain policy, no services): the record
        # the client wrote through inference and the monitor session is the same record.
        plain = tmp_path / "plain"
        argv = ["rollout", "--task", "pick_place", "--policy", str(sim_policy), "--out", str(plain)]
        assert rewind_main([*argv, "--episodes", "1", "--max-steps", str(STEPS), "--seed-start", "5000"]) == 0
        (ref,) = read_rollouts(plain)
        rec = records[0]
        assert (ref.meta.mode, ref.meta.n_execute, ref.meta.control_hz) == (
            rec.meta.mode,
            rec.meta.n_execute,
            rec.meta.control_hz,
        )
        for name in ("chunks", "features", "actions", "positions"):
            np.testing.assert_allclose(getattr(rec, name), getattr(ref, name), atol=1e-4, err_msg=name)
        np.testing.assert_array_equal(rec.phases, ref.phases)

        # 3. Label; calibrate refuses until every episode is labelled.
        cal_out = tmp_path / "calibration"
        cal_args = ["calibrate", "--rollouts", str(runs), "--policy", str(sim_policy), "--trim", "5"]
        cal_args += ["--alpha", "0.2", "--modes", "pooled", "--out", str(cal_out)]
        with pytest.raises(SystemExit, match=r"episode\(s\) \[0, 1, 2\] are not labelled"):
            rewind_main(["--debug", *cal_args])
        assert rewind_main(["label", str(runs), "show"]) == 0
        assert rewind_main(["label", str(runs), "success"]) == 0  # every unlabelled episode
        assert rewind_main(["label", str(runs), "--episode", "1", "failure"]) == 0  # relabel one
        with pytest.raises(SystemExit, match="no unlabelled episodes"):
            rewind_main(["--debug", "label", str(runs), "success"])
        with pytest.raises(SystemExit, match=r"no episode \[7\]"):
            rewind_main(["--debug", "label", str(runs), "--episode", "7", "success"])
        assert [r.meta.success for r in read_rollouts(runs)] == [True, False, True]

        # 4. Calibrate on the successes, unchanged.
        assert rewind_main(cal_args) == 0
        pooled = Calibration.load(cal_out / "pooled.json")
        assert pooled.policy_digest == spec.digest
        assert pooled.n_scores == 2 * (STEPS - 10)
        assert pooled.source_episodes == (0, 2)
        assert np.isfinite(pooled.threshold)
        summary = json.loads((cal_out / "summary.json").read_text())
        assert (summary["episodes"], summary["failed_excluded"]) == (2, 1)

        # 5. The calibration and the DB serve a guarded session as they are.
        stage(artifacts, ArtifactKind.CALIBRATION, "robot", cal_out / "pooled.json")
        out = tmp_path / "guarded"
        rc = sim(services.safeguard, "--checkpoint-db", "db", "--calibration", "robot",
                 "--seed", "5003", "--out", str(out))  # fmt: skip
        assert rc == 0
        (episode,) = json.loads((out / "summary.json").read_text())["episodes"]
        assert episode["steps"] == STEPS
        assert episode["link_failures"] == 0


def test_a_task_the_policy_was_not_trained_on_is_refused_before_the_first_step(tmp_path, sim_policy, capsys):
    with running_services(sim_policy, tmp_path / "artifacts") as services:
        rc = sim(services.safeguard, "--task", "handover", "--monitor", "--checkpoint-db", "db",
                 "--calibration", "cal", "--out", str(tmp_path / "out"))  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "task 'handover' does not match policy tiny/sim" in err
    assert "the policy reads state ['joint1.pos'" in err
    assert not (tmp_path / "out").exists()


def test_record_needs_monitor(tmp_path, capsys):
    assert sim("127.0.0.1:1", "--record", str(tmp_path / "runs")) == 2
    assert "add --monitor" in capsys.readouterr().err
    assert sim("127.0.0.1:1", "--dataset", str(tmp_path / "ds")) == 2
    assert "add --monitor" in capsys.readouterr().err
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "x").write_text("")
    assert sim("127.0.0.1:1", "--monitor", "--dataset", str(tmp_path / "ds")) == 2
    assert "exists and is not empty" in capsys.readouterr().err


def test_calibrate_takes_rollouts_or_writes_a_placeholder(tmp_path, sim_policy):
    base = ["calibrate", "--policy", str(sim_policy), "--out", str(tmp_path / "c")]
    with pytest.raises(SystemExit, match="--rollouts DIR is required"):
        rewind_main(["--debug", *base])
    with pytest.raises(SystemExit, match="leave out --rollouts"):
        rewind_main(["--debug", *base, "--placeholder", "--rollouts", str(tmp_path)])
    assert rewind_main([*base, "--placeholder"]) == 0
    cal = Calibration.load(tmp_path / "c" / "placeholder.json")
    assert (cal.n_scores, cal.threshold, cal.policy_digest) == (0, float("inf"), read_spec(sim_policy).digest)
    # the directory is a calibration artifact as it is (what the safeguard and `rewind push` read)
    out = tmp_path / "c"
    assert (out / "calibration.json").read_bytes() == (out / "placeholder.json").read_bytes()


def test_the_sim_renders_the_cameras_at_the_policys_size(tmp_path):
    from rewind.observation import CameraSpec

    with sim_env.make_env("pick_place") as env:
        spec = env.spec
    policy = make_policy(
        tmp_path / "policy_cam", state_names=spec.state_names, action_names=spec.action_names,
        position_indices=spec.position_indices, environment_state_dim=spec.env_state_dim,
        cameras=[CameraSpec("scene", 36, 48)], control_hz=float(spec.control_hz),
        action_mean=(spec.action_low + spec.action_high) / 2,
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", policy)
    with running_services(policy, tmp_path / "artifacts") as services:
        rc = sim(services.safeguard, "--monitor", "--checkpoint-db", "db", "--calibration", "cal",
                 "--max-steps", "5", "--record", str(tmp_path / "runs"), "--label-sim",
                 "--dataset", str(tmp_path / "dataset"))  # fmt: skip
    assert rc == 0
    (rec,) = read_rollouts(tmp_path / "runs")
    episode = read_dataset(tmp_path / "dataset").episode(0)
    assert set(episode.images) == {"scene"}  # only what the policy reads, at its size
    assert episode.images["scene"].shape == (5, 36, 48, 3)
    assert episode.success is rec.meta.success
    assert rec.meta.labelled  # --label-sim: the sim's own success check
    assert (rec.meta.steps, bool(rec.queried.all())) == (5, True)


def test_a_models_settings_open_the_session_and_every_step_passes_its_scene(
    tmp_path, sim_policy, capsys, caplog
):
    """--settings: the file's overrides open the session (the scene-matched ladder) and each Step
    carries the environment state's object points; the safeguard takes every one."""
    settings = tmp_path / "safeguard.json"
    settings.write_text(json.dumps({
        "format": "rewind.safeguard_settings/1", "overrides": {"respawn_target": "ladder", "scene_match_m": 0.035},
        "scene_frame": "objects",
    }))  # fmt: skip
    out = tmp_path / "out"
    with running_services(sim_policy, tmp_path / "artifacts") as services:
        rc = sim(services.safeguard, "--checkpoint-db", "db", "--calibration", "cal", "--settings", str(settings),
                 "--seed", "5004", "--out", str(out))  # fmt: skip
        assert rc == 0, capsys.readouterr().err
        (episode,) = json.loads((out / "summary.json").read_text())["episodes"]
        assert episode["steps"] == STEPS
        assert episode["link_failures"] == 0
        # The Step path reads the scene: a malformed one is refused (the link holds), a good one taken;
        # a session without scene_match_m would ignore both.
        link = SafeguardLink(services.safeguard)
        try:
            link.open(SessionRefs("r", "", "db", "cal", config_overrides=(("scene_match_m", 0.035),)))
            with sim_env.make_env("pick_place") as env:
                obs = env.reset(5005)
            msg = encode_observation(obs)
            assert link.step(msg, 2000, np.zeros(4, np.float32)) is None  # not 3P values
            assert "INVALID_ARGUMENT" in caplog.text
            assert "scene must be a (3P,) vector" in caplog.text
            assert link.step(msg, 2000, np.zeros(6, np.float32)) is not None
        finally:
            link.close()
        # A settings file a session would refuse is refused before one opens, in one line.
        settings.write_text(json.dumps({"format": "rewind.safeguard_settings/1", "overrides": {"bogus": 1}}))
        assert (
            sim(
                services.safeguard,
                "--checkpoint-db",
                "db",
                "--calibration",
                "cal",
                "--settings",
                str(settings),
            )
            == 2
        )
        assert "unknown safeguard setting" in capsys.readouterr().err


def test_the_sessions_scene_detector_gets_the_scene_in_the_frame_it_names(tmp_path, sim_policy, capsys):
    """No settings: OpenSession names the frame the calibration's scene detector reads, and the sim
    client passes the environment state's points in it every step (a bound below any move: the
    detector fires on its first scored step, and the record says it was the scene)."""
    from stack_helpers import write_artifact

    from rewind.detectors import Detector, DetectorSet, DetectorThreshold
    from rewind.tide import TideSettings

    spec = read_spec(sim_policy)
    dets = DetectorSet(
        (DetectorThreshold(Detector.PROGRESS, 1e6, 0.02, 40, 0.02), DetectorThreshold(Detector.SCENE, -1.0, 0.02, 40, 0.02)),
        0.04, control_hz=float(spec.control_hz), scene_frame="world",
    )  # fmt: skip
    cal = Calibration(
        "episode_max", 0.05, 40, 1e6, 0, TideSettings(action_scale=spec.action_scale), spec.chunk_size, spec.digest,
        detectors=dets,
    )  # fmt: skip
    files = {"calibration.json": (cal.to_json() + "\n").encode()}
    write_artifact(tmp_path / "artifacts", ArtifactKind.CALIBRATION, "scene_cal", files)
    out = tmp_path / "out"
    with running_services(sim_policy, tmp_path / "artifacts") as services:
        rc = sim(services.safeguard, "--checkpoint-db", "db", "--calibration", "scene_cal", "--seed", "5004",
                 "--out", str(out))  # fmt: skip
        assert rc == 0, capsys.readouterr().err
    (episode,) = json.loads((out / "summary.json").read_text())["episodes"]
    assert episode["respawns"] >= 1
    with np.load(next(out.glob("*.npz")), allow_pickle=False) as rec:
        bits = rec["detector_bits"]
    assert (bits & 32).any()  # the scene detector fired
