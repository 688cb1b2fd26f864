"""Datasets whose action names differ from their state names: `rewind train` maps them (or says
how in one line), `rewind build-db` refuses demonstrations of another layout, `rewind demos --video`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rewind.cli import main
from rewind.data.lerobot import read_dataset
from rewind.policies.spec import read_spec

sim_env = pytest.importorskip("rewind.sim.env")

LEROBOT_DATASET = Path(__file__).resolve().parents[2] / "artifacts" / "lerobot_datasets" / "piper_names"
TINY = ["--d-model", "16", "--dim-feedforward", "32", "--n-encoder-layers", "1", "--chunk-size", "8"]


def _rename(dataset: Path, key: str, names: list[str]) -> None:
    info_path = dataset / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"][key]["names"] = names
    info_path.write_text(json.dumps(info, indent=2))


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "pick_place"
    assert main(["demos", "--task", "pick_place", "--episodes", "2", "--out", str(out), "--no-cameras"]) == 0
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _train(data: Path, out: Path, *extra: str) -> int:
    argv = ["train", "--dataset", str(data), "--policy", "act", "--out", str(out), "--steps", "2", *TINY]
    return main([*argv, "--val-fraction", "0", "--checkpoint-every", "2", "--log-every", "1", *extra])


def test_train_names_both_lists_when_actions_do_not_match_state(
    demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _copy(demos, tmp_path / "renamed")
    state = read_dataset(data).info.features["observation.state"].names
    assert state is not None
    actions = [f"a{i}" for i in range(7)]
    _rename(data, "action", actions)
    assert _train(data, tmp_path / "model") == 2
    msg = capsys.readouterr().err
    assert msg.startswith("rewind train: error: "), msg
    assert msg.count("\n") == 1, msg
    assert str(actions) in msg
    assert str(list(state)) in msg
    assert "--action-names-map" in msg
    assert _train(data, tmp_path / "positional", "--action-names-map", "positional") == 0
    assert read_spec(tmp_path / "positional").position_indices == tuple(range(7))
    mapping = ",".join(f"a{i}={state[6 - i]}" for i in range(7))
    assert _train(data, tmp_path / "mapped", "--action-names-map", mapping) == 0
    assert read_spec(tmp_path / "mapped").position_indices == tuple(range(6, -1, -1))
    with pytest.raises(ValueError, match="does not have"):
        _train(data, tmp_path / "bad", "--action-names-map", "a0=nope", "--debug")


@pytest.mark.skipif(not LEROBOT_DATASET.is_dir(), reason="the LeRobot-written dataset is not committed")
def test_train_on_a_dataset_lerobot_wrote(tmp_path: Path) -> None:
    ds = read_dataset(LEROBOT_DATASET)
    assert ds.info.features["action"].names != ds.info.features["observation.state"].names
    with pytest.raises(ValueError, match=r"action entries .*joint_1.*observation\.state.*joint_1\.pos"):
        _train(LEROBOT_DATASET, tmp_path / "m", "--debug")
    assert _train(LEROBOT_DATASET, tmp_path / "m", "--action-names-map", "positional") == 0
    spec = read_spec(tmp_path / "m")
    assert spec.action_names[0] == "joint_1"
    assert spec.position_indices == tuple(range(7))


def test_build_db_refuses_demonstrations_with_other_names(demos: Path, tmp_path: Path) -> None:
    from policy_helpers import sim_policy_parts

    from rewind.policies.base import PolicyKind
    from rewind.policies.checkpoint import save_checkpoint

    with sim_env.make_env("pick_place") as env:
        model, norm, meta = sim_policy_parts(env.spec, PolicyKind.ACT_CVAE)
    policy = tmp_path / "policy"
    save_checkpoint(policy, model, norm, meta, policy_id="tiny/act")
    data = _copy(demos, tmp_path / "renamed")
    _rename(data, "action", [f"a{i}" for i in range(7)])
    argv = ["build-db", "--dataset", str(data), "--policy", str(policy), "--out", str(tmp_path / "db")]
    with pytest.raises(SystemExit, match=r"action names \['a0'.*are not the policy's \['joint1"):
        main(["--debug", *argv])
    assert not (tmp_path / "db").exists()
    _rename(data, "action", list(meta.action_names))
    _rename(data, "observation.state", [f"s{i}" for i in range(len(meta.state_names))])
    with pytest.raises(SystemExit, match=r"observation\.state names"):
        main(["--debug", *argv])


def test_demos_video_writes_video_features(tmp_path: Path) -> None:
    out = tmp_path / "video"
    argv = ["demos", "--task", "pick_place", "--episodes", "1", "--out", str(out), "--image-size", "24x32"]
    assert main([*argv, "--video", "mpeg4"]) == 0
    ds = read_dataset(out)
    for cam in ("scene", "wrist"):
        feat = ds.info.features[f"observation.images.{cam}"]
        assert feat.dtype == "video"
        assert (out / "videos" / f"observation.images.{cam}" / "chunk-000" / "file-000.mp4").is_file()
    ep = ds.episode(0)
    assert ep.images["scene"].shape == (ep.length, 24, 32, 3)
    assert ep.images["scene"].dtype == np.uint8
    base = ["demos", "--task", "pick_place", "--episodes", "1", "--out", str(tmp_path / "x")]
    with pytest.raises(SystemExit, match="drop --no-cameras"):
        main(["--debug", *base, "--no-cameras", "--video"])
    with pytest.raises(SystemExit, match="even --image-size"):
        main(["--debug", *base, "--image-size", "25x32", "--video"])
    with pytest.raises(SystemExit, match="not available"):
        main(["--debug", *base, "--video", "nope"])
    assert not (tmp_path / "x").exists()
