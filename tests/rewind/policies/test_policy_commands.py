"""`rewind rollout` and `rewind calibrate` end to end on a tiny policy in the real sim."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from policy_helpers import sim_policy_parts

from rewind.cli import main
from rewind.conformal import Calibration
from rewind.policies.base import PolicyKind
from rewind.policies.checkpoint import save_checkpoint
from rewind.policies.rollout import read_rollouts
from rewind.policies.spec import read_spec

sim_env = pytest.importorskip("rewind.sim.env")


@pytest.fixture
def tiny_sim_policy(tmp_path: Path) -> Path:
    with sim_env.make_env("pick_place") as env:
        spec = env.spec
    model, norm, meta = sim_policy_parts(spec, PolicyKind.ACT_FLOW, flow_steps=2)
    save_checkpoint(tmp_path / "policy", model, norm, meta, policy_id="tiny/fm")
    return tmp_path / "policy"


def _rollout(policy: Path, out: Path, *, episodes: int, max_steps: int, seed_start: int | None = None) -> int:
    argv = ["rollout", "--task", "pick_place", "--policy", str(policy), "--out", str(out)]
    argv += ["--episodes", str(episodes), "--max-steps", str(max_steps)]
    if seed_start is not None:
        argv += ["--seed-start", str(seed_start)]
    return main(argv)


def test_rollout_then_calibrate(
    tmp_path: Path, tiny_sim_policy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = tmp_path / "runs"
    assert _rollout(tiny_sim_policy, runs, episodes=2, max_steps=40) == 0
    summary = json.loads((runs / "summary.json").read_text())
    assert summary["episodes"] == 2
    assert summary["policy_digest"] == read_spec(tiny_sim_policy).digest
    records = list(read_rollouts(runs))
    assert [r.meta.seed for r in records] == [100_000, 100_001]
    assert all(r.meta.steps == 40 for r in records)

    # A random policy fails; calibration uses successes only, so mark these as successful.
    for r in records:
        meta_path = runs / f"episode_{r.meta.episode_index:06d}.json"
        meta = json.loads(meta_path.read_text())
        meta["success"] = True
        meta_path.write_text(json.dumps(meta))
    out = tmp_path / "cal"
    argv = ["calibrate", "--rollouts", str(runs), "--policy", str(tiny_sim_policy), "--alpha", "0.1"]
    argv += ["--trim", "5", "--out", str(out)]
    # episode_max has 2 scores, which cannot support alpha 0.1: a threshold of +inf would never
    # alarm, so nothing is written and one line says why.
    assert main(argv) == 2
    message = capsys.readouterr().err
    assert message.startswith("rewind calibrate: error: ")
    assert message.count("\n") == 1
    assert "too few calibration scores" in message
    assert "episode_max (2 scores)" in message
    assert not out.exists()
    assert main([*argv, "--modes", "pooled"]) == 0
    pooled = Calibration.load(out / "pooled.json")
    assert pooled.policy_digest == read_spec(tiny_sim_policy).digest
    assert pooled.n_scores == 2 * (40 - 10)
    assert np.isfinite(pooled.threshold)
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json", "pooled.json", "summary.json"]
    # The directory is a calibration as the safeguard's artifacts directory and the admin take it.
    assert (out / "calibration.json").read_bytes() == (out / "pooled.json").read_bytes()


def test_rollout_replaces_the_records_of_a_longer_earlier_run(tmp_path: Path, tiny_sim_policy: Path) -> None:
    runs = tmp_path / "runs"
    assert _rollout(tiny_sim_policy, runs, episodes=2, max_steps=3) == 0
    assert _rollout(tiny_sim_policy, runs, episodes=1, max_steps=3, seed_start=7) == 0
    assert [r.meta.seed for r in read_rollouts(runs)] == [7]
    assert sorted(p.name for p in runs.iterdir()) == [
        "episode_000000.json",
        "episode_000000.npz",
        "summary.json",
    ]


def test_calibrate_refuses_records_of_another_policy(tmp_path: Path, tiny_sim_policy: Path) -> None:
    runs = tmp_path / "runs"
    assert _rollout(tiny_sim_policy, runs, episodes=1, max_steps=5) == 0
    meta_path = runs / "episode_000000.json"
    meta = json.loads(meta_path.read_text())
    meta["policy_digest"] = "c" * 64
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(SystemExit, match="another policy"):  # --debug: the error itself, not one line
        main(
            [
                "--debug",
                "calibrate",
                "--rollouts",
                str(runs),
                "--policy",
                str(tiny_sim_policy),
                "--out",
                str(tmp_path / "c"),
            ]
        )


def test_train_command_on_a_recorded_dataset(tmp_path: Path) -> None:
    data = tmp_path / "demos"
    assert main(["demos", "--task", "pick_place", "--episodes", "3", "--out", str(data), "--no-cameras"]) == 0
    out = tmp_path / "models" / "pick_place" / "act"
    args = ["train", "--dataset", str(data), "--policy", "act", "--out", str(out), "--steps", "12"]
    tiny = ["--d-model", "16", "--dim-feedforward", "32", "--n-encoder-layers", "1", "--chunk-size", "8"]
    assert main([*args, *tiny, "--checkpoint-every", "6", "--log-every", "3", "--val-fraction", "0.34"]) == 0
    spec = read_spec(out)
    assert spec.policy_id == "pick_place/act"
    assert spec.kind is PolicyKind.ACT_CVAE
    assert spec.environment_state_size == 9  # state-only mode reads the object state by default
    assert spec.control_hz == 30.0
    assert spec.position_indices == tuple(range(7))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["provenance"]["train_steps"] == 12
    assert manifest["provenance"]["val_episodes"] == 2
    # Resume with a larger budget continues from step 12.
    assert (
        main(
            [
                *args[:-1],
                "18",
                *tiny,
                "--checkpoint-every",
                "6",
                "--log-every",
                "3",
                "--val-fraction",
                "0.34",
                "--resume",
            ]
        )
        == 0
    )
    assert json.loads((out / "manifest.json").read_text())["provenance"]["train_steps"] == 18


def test_train_evaluates_in_closed_loop_every_n_steps(tmp_path: Path) -> None:
    data = tmp_path / "demos"
    assert main(["demos", "--task", "pick_place", "--episodes", "2", "--out", str(data), "--no-cameras"]) == 0
    out = tmp_path / "model"
    tiny = ["--d-model", "16", "--dim-feedforward", "32", "--n-encoder-layers", "1", "--chunk-size", "8"]
    argv = ["train", "--dataset", str(data), "--policy", "act", "--out", str(out), "--steps", "6", *tiny]
    assert main([*argv, "--eval-every", "3", "--eval-episodes", "1", "--val-fraction", "0"]) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    evals = [e for e in log if "eval_success_rate" in e]
    assert [e["step"] for e in evals] == [3, 6]
    assert all(e["eval_success_rate"] in (0.0, 1.0) for e in evals)  # one episode: a success or not


def test_build_db_from_demonstrations(tmp_path: Path, tiny_sim_policy: Path) -> None:
    from rewind.templates import CheckpointDB

    data = tmp_path / "demos"
    assert main(["demos", "--task", "pick_place", "--episodes", "3", "--out", str(data), "--no-cameras"]) == 0
    out = tmp_path / "db"
    rc = main(
        [
            "build-db",
            "--dataset",
            str(data),
            "--policy",
            str(tiny_sim_policy),
            "--keyframes",
            "heuristic",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    db = CheckpointDB.load(out)
    assert db.slot_names == ("grasped", "placed")
    assert db.policy_digest == read_spec(tiny_sim_policy).digest
    assert db.templates.shape == (2, 16)
    rec = tmp_path / "recovery_db"
    argv = ["build-db", "--dataset", str(data), "--policy", str(tiny_sim_policy), "--keyframes", "recovery"]
    assert main([*argv, "--out", str(rec)]) == 0
    rdb = CheckpointDB.load(rec)
    assert rdb.slot_names == ("pre_grasp_1", "grasped_1", "released_1")
    with pytest.raises(SystemExit, match="not a list of integers"):
        main(["--debug", *argv, "--gripper-dims", "six", "--out", str(rec)])
    with pytest.raises(SystemExit, match="needs --annotations"):
        main(
            [
                "--debug",
                "build-db",
                "--dataset",
                str(data),
                "--policy",
                str(tiny_sim_policy),
                "--keyframes",
                "manual",
                "--out",
                str(out),
            ]
        )


def test_demo_refuses_missing_artifacts_before_starting_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A calibration the model does not ship: one line, exit 2, no run directory, no services."""
    argv = [
        "demo",
        "--task",
        "pick_place",
        "--calibration",
        "calibration/none.json",
        "--out",
        str(tmp_path / "run"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("rewind demo: error: ")
    assert "ships no calibration 'calibration/none.json'" in err[0]
    assert not (tmp_path / "run").exists()
