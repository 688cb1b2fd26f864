"""`rewind import-lerobot`: parity with LeRobot's own outputs on committed LeRobot checkpoints.

The fixtures under tests/artifacts/lerobot/ were written by LeRobot 0.6 itself
(tools/make_lerobot_fixtures.py, beside LeRobot); these tests run without LeRobot. Set
REWIND_LEROBOT_FIXTURES=<dir> to also check cases made with ``--unseen``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import grpc.aio
import numpy as np
import pytest
from lerobot_fixtures import FIXTURES, cases, materialize
from safetensors.numpy import load_file

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.cli import main
from rewind.observation import Observation
from rewind.policies import CheckpointError, load_policy, read_spec
from rewind.policies.lerobot_act import LeRobotACTPolicy
from rewind.policies.lerobot_format import NormMode
from rewind.policies.lerobot_import import LeRobotImportError, Names, import_lerobot
from services.common.channel import aio_channel
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor
from services.inference.server import create_server
from services.inference.settings import InferenceSettings

REPO = Path(__file__).resolve().parents[3]
EXTRA = os.environ.get("REWIND_LEROBOT_FIXTURES")
ALL_CASES = cases() + (cases(Path(EXTRA)) if EXTRA else [])
# Parity bar of the issue: every action within 1e-4 of that dimension's action std.
CHUNK_TOL = 1e-4
FEATURE_TOL = 1e-4


def _meta(case: Path) -> dict:
    return json.loads((case / "reference.json").read_text())


def _observations(case: Path) -> tuple[list[Observation], dict[str, np.ndarray]]:
    ref = load_file(case / "reference.safetensors")
    cams = _meta(case)["cameras"]
    env = ref.get("environment_state")
    obs = [
        Observation(
            state=ref["state"][i],
            environment_state=None if env is None else env[i],
            images={c: ref[f"image.{c}"][i] for c in cams},
        )
        for i in range(ref["state"].shape[0])
    ]
    return obs, ref


def _import(case: Path, tmp: Path) -> Path:
    meta = _meta(case)
    src = materialize(case, tmp / "src")
    dst = tmp / "imported" / case.name
    names = Names(tuple(meta["state_names"]), tuple(meta["action_names"]), 30.0)
    import_lerobot(src, dst, names=names, policy_id=f"lerobot/{case.name}")
    return dst


def test_the_committed_fixtures_cover_the_issue() -> None:
    metas = [_meta(c) for c in cases()]
    assert any(not m["cameras"] and m["state_names"] for m in metas)  # state + environment_state
    assert any(len(m["cameras"]) == 1 for m in metas)
    assert any(len(m["cameras"]) == 2 for m in metas)
    assert {m["chunk_size"] for m in metas} >= {30, 100}
    assert any(m["act"]["n_decoder_layers"] > 1 and m["act"].get("pre_norm") for m in metas)
    size = sum(f.stat().st_size for f in FIXTURES.rglob("*") if f.is_file())
    assert size < 3 * 2**20, f"LeRobot fixtures grew to {size / 2**20:.1f} MiB"


@pytest.mark.parametrize("case", ALL_CASES, ids=lambda p: p.name)
def test_predict_chunk_matches_lerobot(case: Path, tmp_path: Path) -> None:
    policy = load_policy(_import(case, tmp_path))
    assert isinstance(policy, LeRobotACTPolicy)
    obs, ref = _observations(case)
    std = np.asarray(_meta(case)["action_std"], np.float32)
    for i, o in enumerate(obs):
        chunk, feature = policy.predict_chunk(o)
        assert chunk.shape == ref["chunk"][i].shape
        assert chunk.dtype == np.float32
        err = np.abs(chunk - ref["chunk"][i]) / std
        assert err.max() <= CHUNK_TOL, f"{case.name} obs {i}: chunk error {err.max():.2e} of the action std"
        assert np.abs(feature - ref["feature"][i]).max() <= FEATURE_TOL
    chunks, features = policy.predict_chunks(obs)  # one batch through the network
    assert (np.abs(chunks - ref["chunk"]) / std).max() <= CHUNK_TOL
    assert np.abs(features - ref["feature"]).max() <= FEATURE_TOL


def test_the_imported_spec_describes_the_lerobot_policy(tmp_path: Path) -> None:
    case = FIXTURES / "state_two_cameras"
    meta = _meta(case)
    spec = read_spec(_import(case, tmp_path))
    assert spec.state_names == tuple(meta["state_names"])
    assert spec.action_names == tuple(meta["action_names"])
    assert spec.position_indices == tuple(range(len(meta["action_names"])))
    assert [(c.name, c.height, c.width) for c in spec.cameras] == [("top", 48, 64), ("wrist", 48, 64)]
    assert spec.chunk_size == meta["chunk_size"]
    assert spec.feature_dim == meta["act"]["dim_model"]
    np.testing.assert_allclose(spec.action_scale, meta["action_std"], rtol=1e-6)
    assert spec.environment_state_size == 0


def test_import_is_deterministic_and_the_digest_pins_the_weights(tmp_path: Path) -> None:
    case = FIXTURES / "state_env"
    a = _import(case, tmp_path / "a")
    policy = load_policy(a)
    assert isinstance(policy, LeRobotACTPolicy)
    # LeRobot's default ACT map leaves environment_state unnormalized although its stats are saved.
    assert policy.normalization.environment_state is not None
    assert policy.normalization.environment_state.mode is NormMode.IDENTITY
    assert policy.normalization.state.mode is NormMode.MEAN_STD
    b = _import(case, tmp_path / "b")
    assert read_spec(a).digest == read_spec(b).digest
    weights = bytearray((a / "model.safetensors").read_bytes())
    weights[-1] ^= 1
    (a / "model.safetensors").write_bytes(bytes(weights))
    with pytest.raises(CheckpointError, match="digest mismatch"):
        load_policy(a)


def test_a_lerobot_directory_given_as_a_policy_points_to_the_importer(tmp_path: Path) -> None:
    src = materialize(FIXTURES / "state_env", tmp_path)
    for load in (load_policy, read_spec):
        with pytest.raises(CheckpointError, match=r"LeRobot pretrained_model.*rewind import-lerobot") as err:
            load(src)
        assert "missing manifest.json" not in str(err.value)


def test_the_inference_service_refuses_a_lerobot_directory_in_one_line(tmp_path: Path) -> None:
    src = materialize(FIXTURES / "state_env", tmp_path)
    env = {**os.environ, "REWIND_INFERENCE_POLICIES": str(src), "REWIND_INFERENCE_PORT": "0"}
    proc = subprocess.run(
        [sys.executable, "-m", "services.inference"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "rewind import-lerobot" in lines[0]


async def test_the_inference_service_serves_an_imported_policy(tmp_path: Path) -> None:
    case = FIXTURES / "state_camera"
    path = _import(case, tmp_path)
    server = create_server(InferenceSettings(port=0, policies=str(path), max_batch=4, max_wait_ms=10))
    await server.start()
    channel = aio_channel(server.address)
    try:
        stub = inf_grpc.InferenceServiceStub(channel)
        info = (await stub.GetPolicyInfo(inf_pb2.GetPolicyInfoRequest())).policy
        assert info.policy_id == "lerobot/state_camera"
        assert info.digest == read_spec(path).digest
        obs, ref = _observations(case)
        std = np.asarray(_meta(case)["action_std"], np.float32)
        for i, o in enumerate(obs):
            resp = await stub.PredictChunk(inf_pb2.PredictChunkRequest(observation=encode_observation(o)))
            assert (np.abs(decode_tensor(resp.chunk) - ref["chunk"][i]) / std).max() <= CHUNK_TOL
            assert np.abs(decode_tensor(resp.feature) - ref["feature"][i]).max() <= FEATURE_TOL
        bad = encode_observation(Observation(state=obs[0].state))  # the camera is missing
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await stub.PredictChunk(inf_pb2.PredictChunkRequest(observation=bad))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        await channel.close()
        await server.stop(0)


def test_the_command_imports_with_dataset_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = materialize(FIXTURES / "state_env", tmp_path)
    names = [f"joint{i}.pos" for i in range(6)]
    dataset = tmp_path / "dataset"
    (dataset / "meta").mkdir(parents=True)
    info = {
        "fps": 15,
        "features": {
            "observation.state": {"dtype": "float32", "shape": [6], "names": names},
            "action": {"dtype": "float32", "shape": [6], "names": names[::-1]},
        },
    }
    (dataset / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "models" / "piper" / "act"
    assert main(["import-lerobot", str(src), "--dataset", str(dataset), "--out", str(out)]) == 0
    assert "imported" in capsys.readouterr().out
    spec = read_spec(out)
    assert spec.policy_id == "piper/act"
    assert spec.control_hz == 15.0
    assert spec.action_names == tuple(names[::-1])
    assert spec.position_indices == (5, 4, 3, 2, 1, 0)  # matched by name
    with pytest.raises(SystemExit, match="not empty"):
        main(["--debug", "import-lerobot", str(src), "--out", str(out)])
    assert main(["import-lerobot", str(src), "--out", str(out), "--force"]) == 0
    assert read_spec(out).state_names == tuple(f"state_{i}" for i in range(6))


def test_bad_sources_get_one_clear_error_and_write_nothing(tmp_path: Path) -> None:
    src = materialize(FIXTURES / "state_env", tmp_path)
    out = tmp_path / "out"
    state, action = ",".join(f"s{i}" for i in range(6)), ",".join(f"a{i}" for i in range(6))
    argv = ["import-lerobot", str(src), "--out", str(out), "--state-names", state, "--action-names", action]
    with pytest.raises(SystemExit, match=r"action names .* are not all in the state names"):
        main(["--debug", *argv])
    assert not out.exists()
    cfg = json.loads((src / "config.json").read_text())
    (src / "config.json").write_text(json.dumps({**cfg, "type": "diffusion"}))
    with pytest.raises(LeRobotImportError, match="only ACT"):
        import_lerobot(src, out)
    (src / "config.json").write_text(json.dumps({**cfg, "dim_model": 64}))
    with pytest.raises(LeRobotImportError, match="does not match LeRobot's ACT"):
        import_lerobot(src, out)
    (src / "config.json").write_text(json.dumps(cfg))
    (src / "policy_preprocessor.json").unlink()
    with pytest.raises(LeRobotImportError, match=r"before 0\.4"):
        import_lerobot(src, out)
    assert not out.exists()


def test_commands_given_a_lerobot_directory_say_so_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = materialize(FIXTURES / "state_env", tmp_path)
    argv = [
        "build-db",
        "--dataset",
        str(tmp_path / "none"),
        "--policy",
        str(src),
        "--out",
        str(tmp_path / "db"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(r"rewind build-db: error: .*rewind import-lerobot.*\n", err), err
