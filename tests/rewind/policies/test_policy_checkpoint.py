"""Checkpoint round trip, digest, tamper rejection, torch-free spec, and golden outputs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import ACTION_DIM, CAMERA, STATE_DIM, tiny_config, tiny_metadata
from safetensors.numpy import load_file, save_file

from rewind.observation import Observation
from rewind.policies import CheckpointError, load_policy, read_spec
from rewind.policies.base import PolicyKind
from rewind.policies.checkpoint import save_checkpoint
from rewind.policies.modeling_act import ACTModel
from rewind.policies.normalization import Normalization, Stats
from rewind.policies.spec import compute_digest

GOLDEN = Path(__file__).resolve().parents[2] / "artifacts" / "policies"


def _norm() -> Normalization:
    rng = np.random.default_rng(3)
    return Normalization(
        state=Stats(
            rng.normal(size=STATE_DIM).astype(np.float32), rng.uniform(0.5, 2, STATE_DIM).astype(np.float32)
        ),
        action=Stats(
            rng.normal(size=ACTION_DIM).astype(np.float32), rng.uniform(0.5, 2, ACTION_DIM).astype(np.float32)
        ),
    )


def _save(path: Path, kind: PolicyKind, *, vision: bool = False, dtype: torch.dtype = torch.float32) -> str:
    torch.manual_seed(0)
    model = ACTModel(tiny_config(kind, vision=vision)).eval()
    return save_checkpoint(
        path,
        model,
        _norm(),
        tiny_metadata(),
        policy_id=f"tiny/{kind.value}",
        provenance={"seed": 0},
        dtype=dtype,
    )


def _obs(seed: int, vision: bool) -> Observation:
    rng = np.random.default_rng(seed)
    images = {CAMERA.name: rng.integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)}
    return Observation(state=rng.normal(size=STATE_DIM).astype(np.float32), images=images if vision else {})


@pytest.mark.parametrize("kind", list(PolicyKind))
def test_roundtrip_reproduces_outputs_and_digest(tmp_path: Path, kind: PolicyKind) -> None:
    digest = _save(tmp_path / "p", kind, vision=True)
    torch.manual_seed(0)
    fresh = ACTModel(tiny_config(kind, vision=True)).eval()
    policy = load_policy(tmp_path / "p")
    assert policy.spec.digest == digest
    assert policy.spec.policy_id == f"tiny/{kind.value}"
    assert policy.spec.kind is kind
    np.testing.assert_allclose(policy.spec.action_scale, _norm().action.std)
    for a, b in zip(fresh.state_dict().values(), policy.model.state_dict().values(), strict=True):  # type: ignore[attr-defined]
        torch.testing.assert_close(a, b)
    # Saving the same policy again gives the same digest (provenance and id do not count).
    again = save_checkpoint(
        tmp_path / "q", fresh, _norm(), tiny_metadata(), policy_id="other", provenance={"x": 1}
    )
    assert again == digest


def test_fp16_export_close_to_fp32(tmp_path: Path) -> None:
    _save(tmp_path / "f32", PolicyKind.ACT_CVAE)
    _save(tmp_path / "f16", PolicyKind.ACT_CVAE, dtype=torch.float16)
    assert (tmp_path / "f16" / "model.safetensors").stat().st_size < (
        tmp_path / "f32" / "model.safetensors"
    ).stat().st_size
    obs = _obs(0, False)
    a, _ = load_policy(tmp_path / "f32").predict_chunk(obs)
    b, _ = load_policy(tmp_path / "f16").predict_chunk(obs)
    np.testing.assert_allclose(a, b, atol=2e-2)
    assert read_spec(tmp_path / "f32").digest != read_spec(tmp_path / "f16").digest


def _flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("what", ["weights", "config", "manifest"])
def test_tampered_checkpoint_rejected(tmp_path: Path, what: str) -> None:
    ckpt = tmp_path / "p"
    _save(ckpt, PolicyKind.ACT_CVAE)
    if what == "weights":
        _flip_byte(ckpt / "model.safetensors", -3)
    elif what == "config":
        cfg = json.loads((ckpt / "config.json").read_text())
        cfg["normalization"]["action"]["std"][0] *= 2
        (ckpt / "config.json").write_text(json.dumps(cfg))
    else:
        man = json.loads((ckpt / "manifest.json").read_text())
        man["digest"] = "0" * 64
        (ckpt / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match="digest mismatch"):
        load_policy(ckpt)
    with pytest.raises(CheckpointError, match="digest mismatch"):
        read_spec(ckpt)


def test_malformed_checkpoints_rejected(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_policy(tmp_path / "missing")
    ckpt = tmp_path / "p"
    _save(ckpt, PolicyKind.ACT_CVAE)
    (ckpt / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_policy(ckpt)

    # A consistent digest over garbage weights: rejected when parsed, not unpickled.
    ckpt2 = tmp_path / "q"
    _save(ckpt2, PolicyKind.ACT_CVAE)
    (ckpt2 / "model.safetensors").write_bytes(b"\x80\x04garbage-pickle-like-bytes")
    _refresh_digest(ckpt2)
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        load_policy(ckpt2)

    # Well-formed safetensors whose tensors do not fit the config.
    ckpt3 = tmp_path / "r"
    _save(ckpt3, PolicyKind.ACT_CVAE)
    tensors = load_file(ckpt3 / "model.safetensors")
    tensors["state_proj.weight"] = np.zeros((3, 3), np.float32)
    save_file(tensors, ckpt3 / "model.safetensors")
    _refresh_digest(ckpt3)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_policy(ckpt3)

    ckpt4 = tmp_path / "s"
    _save(ckpt4, PolicyKind.ACT_CVAE)
    cfg = json.loads((ckpt4 / "config.json").read_text())
    cfg["policy"]["d_model"] = 15
    (ckpt4 / "config.json").write_text(json.dumps(cfg))
    _refresh_digest(ckpt4)
    with pytest.raises(CheckpointError, match="malformed config"):
        load_policy(ckpt4)


def _refresh_digest(ckpt: Path) -> None:
    cfg = json.loads((ckpt / "config.json").read_text())
    man = json.loads((ckpt / "manifest.json").read_text())
    man["digest"] = compute_digest(cfg, (ckpt / "model.safetensors").read_bytes())
    (ckpt / "manifest.json").write_text(json.dumps(man))


def test_read_spec_does_not_import_torch(tmp_path: Path) -> None:
    _save(tmp_path / "p", PolicyKind.ACT_FLOW, vision=True)
    code = (
        "import sys; from rewind.policies import read_spec; s = read_spec(sys.argv[1]); "
        "assert 'torch' not in sys.modules, 'torch imported'; "
        "print(s.chunk_size, s.feature_dim, s.action_size, s.cameras[0].name, s.kind.value)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "p")], capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["6", "16", "3", "top", "act_flow"]


# ---- golden outputs --------------------------------------------------------------------------
# The committed tiny checkpoints and their expected chunk/feature pin the forward computation.
# Regenerate (only after an intended change): REWIND_UPDATE_GOLDEN=1 pytest -k golden


@pytest.mark.parametrize("kind", list(PolicyKind))
def test_golden_outputs(kind: PolicyKind) -> None:
    root = GOLDEN / f"{kind.value}_tiny"
    vision = kind is PolicyKind.ACT_CVAE  # one CNN golden is enough; the state-only one stays small
    obs = [_obs(s, vision) for s in range(2)]
    if os.environ.get("REWIND_UPDATE_GOLDEN") == "1":
        shutil.rmtree(root, ignore_errors=True)
        _save(root / "checkpoint", kind, vision=vision)
        chunks, feats = load_policy(root / "checkpoint").predict_chunks(obs)
        save_file({"chunks": chunks, "features": feats}, root / "expected.safetensors")
    expected = load_file(root / "expected.safetensors")
    chunks, feats = load_policy(root / "checkpoint").predict_chunks(obs)
    np.testing.assert_allclose(chunks, expected["chunks"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(feats, expected["features"], rtol=1e-4, atol=1e-5)
