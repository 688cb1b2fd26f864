"""Bad input at the `rewind` command: one line `rewind <cmd>: error: <path>: <reason>`, exit 2,
the traceback only with --debug, hints that name the command's flags."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pyarrow.parquet as pq
import pytest

from rewind.cli import main
from rewind.data.episode import Episode
from rewind.data.lerobot import DatasetError, DatasetFeatures, write_dataset

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "rewind" / "artifacts" / "pick_place" / "act"
S, D = 21, 7
DATA_FILE = Path("data/chunk-000/file-000.parquet")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """A two-episode state-only LeRobot v3.0 dataset."""
    rng = np.random.default_rng(0)
    episodes = [
        Episode(
            index=i,
            task="synthetic",
            fps=30.0,
            states=rng.standard_normal((12, S)).astype(np.float32),
            actions=rng.standard_normal((12, D)).astype(np.float32),
            environment_states=None,
            images=MappingProxyType({}),
            phases=np.zeros(12, dtype=np.int64),
            success=True,
        )
        for i in range(2)
    ]
    features = DatasetFeatures(
        # The policy metadata pairs each action entry with the same-named state entry.
        state_names=tuple(f"a{i}" for i in range(D)) + tuple(f"s{i}" for i in range(S - D)),
        action_names=tuple(f"a{i}" for i in range(D)),
        env_state_names=None,
        cameras=MappingProxyType({}),
    )
    root = tmp_path / "ds"
    write_dataset(root, episodes, fps=30.0, robot_type="piper", features=features)
    return root


def error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the command; it must exit 2 with exactly one line on stderr, returned."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def train(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--dataset", str(dataset), "--out", str(out), "--steps", "1", "--threads", "1", *extra]


def test_missing_dataset(tmp_path, capsys):
    missing = tmp_path / "nope"
    assert error_line(capsys, train(missing, tmp_path / "run")) == (
        f"rewind train: error: {missing}: no such dataset directory"
    )
    assert not (tmp_path / "run").exists()  # nothing was created


def test_not_a_dataset(tmp_path, capsys):
    assert error_line(capsys, train(tmp_path, tmp_path / "run")) == (
        f"rewind train: error: {tmp_path}: not a LeRobot dataset (no meta/info.json)"
    )


def test_missing_rollouts(tmp_path, capsys):
    missing = tmp_path / "rollouts"
    argv = ["calibrate", "--rollouts", str(missing), "--policy", str(SHIPPED), "--out", str(tmp_path / "c")]
    assert error_line(capsys, argv) == f"rewind calibrate: error: {missing}: No such file or directory"


def test_dataset_without_its_action_column(dataset, tmp_path, capsys):
    data = dataset / DATA_FILE
    pq.write_table(pq.read_table(data).drop(["action"]), data)
    line = error_line(capsys, train(dataset, tmp_path / "run"))
    assert line == f"rewind train: error: {data}: no 'action' column (meta/info.json lists it as a feature)"


def test_truncated_parquet(dataset, tmp_path, capsys):
    data = dataset / DATA_FILE
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    line = error_line(capsys, train(dataset, tmp_path / "run"))
    assert line.startswith(f"rewind train: error: {data}: not a readable parquet file (")


def test_truncated_episodes_metadata(dataset, tmp_path, capsys):
    meta = dataset / "meta/episodes/chunk-000/file-000.parquet"
    meta.write_bytes(meta.read_bytes()[:100])
    line = error_line(capsys, train(dataset, tmp_path / "run"))
    assert line.startswith(f"rewind train: error: {meta}: not a readable parquet file (")


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (
            '{"codebase_version": "v3.0", ',
            "not valid JSON (Expecting property name enclosed in double quotes",
        ),
        ('{"codebase_version": "v3.0"}', "no 'fps' entry"),
        ("[1, 2]", "expected a JSON object, got list"),
    ],
)
def test_broken_info_json(dataset, tmp_path, capsys, text, reason):
    info = dataset / "meta/info.json"
    info.write_text(text)
    assert error_line(capsys, train(dataset, tmp_path / "run")).startswith(
        f"rewind train: error: {info}: {reason}"
    )


def test_unknown_task_is_refused_by_train_before_any_work(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(train(dataset, tmp_path / "run", "--task", "foo"))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "rewind train: error: argument --task: unknown task 'foo'; choose from pick_place" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["rollout", "eval detection"])
def test_unknown_task_elsewhere(tmp_path, capsys, command):
    argv = [*command.split(), "--task", "foo", "--policy", str(SHIPPED), "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "argument --task: unknown task 'foo'" in capsys.readouterr().err


def test_tampered_checkpoint(tmp_path, capsys):
    policy = tmp_path / "act"
    shutil.copytree(SHIPPED, policy)
    weights = policy / "model.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-10] ^= 0xFF
    weights.write_bytes(bytes(blob))
    argv = ["rollout", "--task", "pick_place", "--policy", str(policy), "--episodes", "1"]
    line = error_line(capsys, argv)
    assert line.startswith(f"rewind rollout: error: {policy}: digest mismatch")
    assert line.endswith("the checkpoint was modified or is corrupt")


def test_hints_name_the_flag_not_the_python_argument(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    (run / "training_state").mkdir(parents=True)  # an earlier run's state
    line = error_line(capsys, train(dataset, run))
    assert line == (
        f"rewind train: error: {run}: already holds a training run; pass --resume to continue it "
        "or choose another --out"
    )
    occupied = tmp_path / "demos"
    occupied.mkdir()
    (occupied / "x").write_text("keep me")
    line = error_line(capsys, ["demos", "--task", "pick_place", "--episodes", "1", "--out", str(occupied)])
    assert line == f"rewind demos: error: {occupied}: exists and is not empty; pass --overwrite to replace it"
    assert "=True" not in line
    assert (occupied / "x").read_text() == "keep me"


def test_debug_shows_the_traceback(dataset, tmp_path):
    (dataset / "meta/info.json").write_text("{")
    with pytest.raises(DatasetError, match=r"info\.json: not valid JSON"):
        main(["--debug", *train(dataset, tmp_path / "run")])
    with pytest.raises(DatasetError):
        main([*train(dataset, tmp_path / "run"), "--debug"])  # after the command too


def test_the_installed_command_prints_one_line(tmp_path):
    missing = tmp_path / "nope"
    proc = subprocess.run(
        [sys.executable, "-m", "rewind.cli", "build-db", "--dataset", str(missing), "--policy", str(SHIPPED),
         "--out", str(tmp_path / "db")],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"rewind build-db: error: {missing}: no such dataset directory"
    proc = subprocess.run(
        [sys.executable, "-m", "rewind.cli", "build-db", "--dataset", str(missing), "--policy", str(SHIPPED),
         "--out", str(tmp_path / "db"), "--debug"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "Traceback (most recent call last)" in proc.stderr


def test_a_dataset_error_names_the_file_for_library_callers(dataset):
    from rewind.data.lerobot import read_dataset

    (dataset / "meta/stats.json").write_text(json.dumps([1]))
    with pytest.raises(DatasetError) as exc:
        read_dataset(dataset)
    assert exc.value.path == dataset / "meta/stats.json"


def test_debug_after_a_nested_command(tmp_path, capsys):
    from rewind.policies.spec import CheckpointError

    missing = tmp_path / "no-policy"
    argv = ["eval", "success", "--task", "pick_place", "--policy", str(missing), "--out", str(tmp_path / "r")]
    assert error_line(capsys, argv) == f"rewind eval: error: {missing}: not a checkpoint directory"
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        main([*argv, "--debug"])


def test_calibrate_refuses_a_detector_without_any_score(tmp_path, capsys):
    """`--detectors change` on successes whose gripper moved on every step: the change score was
    blinded throughout, so there is nothing to calibrate it on; one line, nothing written (no
    threshold of 0 that would alarm on any score)."""
    from rewind.policies.rollout import ExecutionMode, RolloutMeta, RolloutRecord, write_rollout
    from rewind.policies.spec import read_spec
    from rewind.templates import CheckpointDB, normalize_rows

    spec = read_spec(SHIPPED)
    k, d, fd, n = spec.chunk_size, spec.action_size, spec.feature_dim, 12
    rng = np.random.default_rng(1)
    CheckpointDB(("a", "b"), normalize_rows(rng.normal(size=(2, fd))), spec.digest).save(tmp_path / "db")
    for i in range(4):
        actions = np.zeros((n, d), np.float32)
        actions[:, 6] = 0.01 * np.arange(n)  # the gripper command moves every step: the gate stays shut
        meta = RolloutMeta(
            episode_index=i, task="t", seed=i, success=True, policy_id=spec.policy_id, policy_digest=spec.digest,
            mode=ExecutionMode.ENSEMBLE, n_execute=1, control_hz=spec.control_hz, steps=n,
        )  # fmt: skip
        write_rollout(
            tmp_path / "rollouts",
            RolloutRecord(
                meta=meta, chunks=rng.normal(size=(n, k, d)).astype(np.float32),
                features=rng.normal(size=(n, fd)).astype(np.float32), actions=actions, positions=actions.copy(),
                phases=np.full(n, -1, np.int64), queried=np.ones(n, bool),
            ),
        )  # fmt: skip
    out = tmp_path / "cal"
    argv = ["calibrate", "--rollouts", str(tmp_path / "rollouts"), "--policy", str(SHIPPED), "--trim", "2",
            "--detectors", "change", "--db", str(tmp_path / "db"), "--alpha-total", "0.5", "--out", str(out)]  # fmt: skip
    line = error_line(capsys, argv)
    assert line.startswith("rewind calibrate: error: change: no successful episode has a change score")
    assert "leave change out of the detectors" in line
    assert not out.exists()
    # The scene detector needs each step's object state, which recorded episodes do not carry:
    # one line, nothing written.
    argv[argv.index("change")] = "progress,scene"
    line = error_line(capsys, argv)
    assert line.startswith(
        "rewind calibrate: error: --detectors scene: the scene detector calibrates on each"
    )
    assert not out.exists()
