"""docs/lerobot.md's path from a LeRobot ACT checkpoint to a calibrated safeguard, run on the sim.

The page's "The same path on the simulator" block is run by bash as written, in a directory
holding the LeRobot checkpoint where `lerobot-train` would have left it: a random-weight LeRobot
ACT in the sim's pick_place layout, written by LeRobot itself
(tests/artifacts/lerobot/sim_pick_place, tools/make_lerobot_fixtures.py). The processes are the
real ones: inference serving the imported policy, the admin, a safeguard resolving artifacts
from the admin by alias, the sim client with MuJoCo.

Only SUBSTITUTIONS change the text: free ports for the fixed ones, and fewer, shorter episodes
(2 demonstrations instead of 50, 3 recorded episodes of 40 steps instead of 20 of 300; with so
few steps per episode the calibration trims 5 frames, not 30, at alpha 0.2), run without
real-time pacing and with a 2 s decision deadline, so that a loaded two-core machine answers
every step (at the page's 30 Hz a missed deadline holds the arm, as it should, and the step has
no prediction to calibrate on).

The page's Piper block is checked against the sim block: the same `rewind` commands with the
same options, the same services, the same aliases, the robot client where the sim client runs.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import sys
import urllib.request
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from doc_blocks import bash_block, run_block, substitute

from rewind.commands.localstack import free_port
from rewind.conformal import Calibration
from rewind.policies.rollout import read_rollouts
from rewind.policies.spec import read_spec
from services.common.artifacts import ArtifactKind, artifact_digest

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "lerobot.md"
FIXTURE = REPO / "tests" / "artifacts" / "lerobot" / "sim_pick_place" / "pretrained_model"
TOKEN = "lerobot-path-token"
STEPS = 40
EPISODES = 3
FAST = f"--max-steps {STEPS} --as-fast-as-possible --deadline-ms 2000 --quiet"


def shape(command: str) -> tuple[str, ...]:
    """What a command does, without its paths and names: program, subcommand, option names,
    the kind of artifact pushed and the alias moved; a service by its module."""
    argv = shlex.split(command)
    if " -m services." in command:
        return ("service", argv[argv.index("-m") + 1])
    if argv[:2] == ["python", "-m"]:
        return ("client",)
    assert argv[0] == "rewind", command
    out = [argv[1], *sorted(a for a in argv[2:] if a.startswith("--"))]
    if argv[1] == "push":
        out += [argv[2], argv[argv.index("--alias") + 1]]
    if argv[1] == "label":
        out += argv[3:]
    return tuple(out)


def test_the_piper_path_is_the_sim_path() -> None:
    piper = bash_block(DOC, "## The path")
    sim = bash_block(DOC, "## The same path on the simulator")
    assert sim[0].startswith("rewind demos --task pick_place")  # stands in for your dataset
    assert [shape(c) for c in piper] == [shape(c) for c in sim[1:]]
    assert [c.split()[2] for c in piper if shape(c) == ("client",)] == ["clients.robot"] * 2
    assert [c.split()[2] for c in sim if shape(c) == ("client",)] == ["clients.sim"] * 2
    assert sum("--monitor" in c for c in sim) == 1


def test_actions_named_apart_from_the_state_take_position_indices(tmp_path: Path) -> None:
    """The page's advice for datasets whose targets are `joint1`, readings `joint1.pos`."""
    from rewind.cli import main

    state = [
        f"{j}.{q}" for q in ("pos", "vel", "effort") for j in (*(f"joint{i}" for i in range(1, 7)), "gripper")
    ]
    action = [n.removesuffix(".pos") for n in state[:7]]
    features = {"observation.state": {"names": state}, "action": {"names": action}}
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"features": features, "fps": 30}))
    argv = ["import-lerobot", str(FIXTURE), "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "p")]
    with pytest.raises(
        SystemExit, match=r"action names \['joint1', .*not all in the state names \['joint1.pos'"
    ):
        main(["--debug", *argv])
    assert main([*argv, "--position-indices", "0,1,2,3,4,5,6"]) == 0
    spec = read_spec(tmp_path / "p")
    assert (spec.action_names, spec.position_indices) == (tuple(action), tuple(range(7)))


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_lerobot_checkpoint_to_a_guarded_sim_session_as_documented(tmp_path: Path) -> None:
    ports = {p: str(free_port()) for p in ("50051", "50052", "8000")}
    substitutions = {
        **ports,
        "--episodes 50": "--episodes 2",
        "--episodes 20 --max-steps 300": f"--episodes {EPISODES} {FAST}",
        "--alpha 0.01 --trim 30": "--alpha 0.2 --trim 5",
        "--out runs/guarded": f"--out runs/guarded {FAST}",
    }
    commands = bash_block(DOC, "## The same path on the simulator")
    assert len(commands) == 14, commands
    expanded = [substitute(c, substitutions) for c in commands]
    for old in substitutions:  # every substitution applies somewhere
        assert any(substitute(c, {old: "\0"}) != c for c in commands), old
    ckpt = tmp_path / "outputs" / "train" / "act_pick_place" / "checkpoints" / "last" / "pretrained_model"
    shutil.copytree(FIXTURE, ckpt)
    venv_bin = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{venv_bin}:{os.environ['PATH']}", "REWIND_TOKEN": TOKEN}
    env.pop("REWIND_SAFEGUARD_TARGET", None)

    with ExitStack() as stack:
        run_block(expanded, tmp_path, env, stack)

        # The imported policy is what every record and artifact pins.
        spec = read_spec(tmp_path / "models" / "pick_place" / "act")
        assert (spec.state_size, spec.environment_state_size, spec.action_size) == (21, 9, 7)
        assert spec.chunk_size == 30

        # Monitor-mode episodes through inference and the safeguard, labelled by `rewind label`.
        records = list(read_rollouts(tmp_path / "runs" / "pick_place"))
        assert len(records) == EPISODES
        for r in records:
            assert (r.meta.steps, r.meta.success, r.meta.labelled) == (STEPS, True, True)
            assert r.meta.policy_digest == spec.digest
            assert bool(r.queried.all())
            assert r.chunks.shape == (STEPS, spec.chunk_size, spec.action_size)

        # The admin holds what was built, under the aliases the sessions asked for.
        art = tmp_path / "artifacts"
        cal_path = art / "calibrations" / "pick_place" / "calibration.json"
        cal = Calibration.load(cal_path)
        assert cal.policy_digest == spec.digest
        assert cal.n_scores == EPISODES * (STEPS - 10)
        assert np.isfinite(cal.threshold)
        placeholder = art / "calibrations" / "pick_place_first" / "calibration.json"
        db_dir = art / "checkpoint-dbs" / "pick_place"
        expected = {
            ("calibrations", "production"): {"calibration.json": cal_path.read_bytes()},
            ("calibrations", "monitor"): {"calibration.json": placeholder.read_bytes()},
            ("checkpoint-dbs", "production"): {
                f: (db_dir / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files
            },
        }
        admin = f"http://127.0.0.1:{ports['8000']}"
        for (kind, alias), files in expected.items():
            with urllib.request.urlopen(f"{admin}/v1/{kind}/pick_place/versions/{alias}") as resp:
                assert json.load(resp)["version"] == artifact_digest(files), (kind, alias)

        # The guarded session opened by alias ran on the new calibration, every step.
        guarded = tmp_path / "runs" / "guarded"
        (episode,) = json.loads((guarded / "summary.json").read_text())["episodes"]
        assert (episode["guard"], episode["steps"], episode["link_failures"]) == (True, STEPS, 0)
        (npz,) = guarded.glob("episode_*.npz")
        with np.load(npz) as arrays:
            np.testing.assert_allclose(arrays["threshold"], cal.threshold)
