"""Checkpoint layout, the policy digest, and a torch-free spec reader.

A policy checkpoint is a directory:

    config.json        {"format": "rewind-policy", "format_version": 1,
                        "policy": ACTConfig JSON, "normalization": Normalization JSON,
                        "state_names": [...], "action_names": [...], "position_indices": [...],
                        "control_hz": float}
    model.safetensors  the nn.Module state dict (float32 or float16 floats); no pickle
    manifest.json      {"policy_id": str, "digest": sha-256 hex, "provenance": {...}}

config.json may also say ``"architecture": "lerobot_act"``: an ACT imported from LeRobot
(`rewind.policies.lerobot_import`), whose ``policy`` and ``normalization`` follow
`rewind.policies.lerobot_format` and whose weights keep LeRobot's parameter names. Without the
key the checkpoint is Rewind's own ACT (`rewind.policies.configuration_act`).

The digest identifies the policy everywhere (checkpoint DBs and calibrations pin it):

    digest = sha256( canonical_json(config.json) || b"\\n" || bytes(model.safetensors) )

where ``canonical_json`` is ``json.dumps(obj, sort_keys=True, separators=(",", ":"),
ensure_ascii=True, allow_nan=False)`` encoded as UTF-8 of the parsed config.json. So the
digest covers architecture, normalization, names, control rate and every weight byte, and does
not change with the file's whitespace, with ``policy_id`` or with training provenance (which
say where a policy came from, not what it computes).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rewind.policies.base import CameraSpec, PolicyKind, PolicySpec

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"
FORMAT = "rewind-policy"
FORMAT_VERSION = 1
_CONFIG_KEYS = {
    "format",
    "format_version",
    "policy",
    "normalization",
    "state_names",
    "action_names",
    "position_indices",
    "control_hz",
}
# Present only in checkpoints of another network layout (absent = Rewind's own ACT, so the digests
# of every checkpoint written before it existed are unchanged).
ARCHITECTURE_KEY = "architecture"
ARCHITECTURES = ("lerobot_act",)


class CheckpointError(ValueError):
    """A checkpoint directory is missing, malformed or does not match its digest."""


def canonical_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def compute_digest(config: object, weights: bytes) -> str:
    """The policy digest (module docstring) of a parsed config.json and the weights file bytes."""
    h = hashlib.sha256(canonical_json(config))
    h.update(b"\n")
    h.update(weights)
    return h.hexdigest()


def _read_json(path: Path) -> dict[str, object]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path.parent}: missing {path.name}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object")
    return data


@dataclass(frozen=True, slots=True)
class CheckpointFiles:
    """A checkpoint read and verified: parsed config and manifest, the raw weights bytes, the spec."""

    config: dict[str, object]
    manifest: dict[str, object]
    weights: bytes
    spec: PolicySpec


def read_checkpoint_files(path: str | Path) -> CheckpointFiles:
    """Read a checkpoint directory, recompute its digest and check it against the manifest.

    Raises CheckpointError when a file is missing or malformed or the digest does not match.
    Torch-free: weights are returned as bytes, parsed later by whoever has torch.
    """
    root = Path(path)
    if not root.is_dir():
        raise CheckpointError(f"{root}: not a checkpoint directory")
    if is_lerobot_pretrained_model(root):
        raise CheckpointError(
            f"{root} is a LeRobot pretrained_model directory, not a Rewind policy: "
            f"convert it once with `rewind import-lerobot {root} --out DIR` and use DIR"
        )
    config = _read_json(root / CONFIG_FILE)
    manifest = _read_json(root / MANIFEST_FILE)
    try:
        weights = (root / WEIGHTS_FILE).read_bytes()
    except FileNotFoundError as exc:
        raise CheckpointError(f"{root}: missing {WEIGHTS_FILE}") from exc
    if config.get("format") != FORMAT or config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{root}: not a {FORMAT} v{FORMAT_VERSION} checkpoint "
            f"(format={config.get('format')!r}, version={config.get('format_version')!r})"
        )
    keys = set(config) - {ARCHITECTURE_KEY}
    if keys != _CONFIG_KEYS:
        raise CheckpointError(f"{root}: config.json keys {sorted(keys)} != {sorted(_CONFIG_KEYS)}")
    if ARCHITECTURE_KEY in config and config[ARCHITECTURE_KEY] not in ARCHITECTURES:
        raise CheckpointError(
            f"{root}: unknown architecture {config[ARCHITECTURE_KEY]!r} (known: {list(ARCHITECTURES)})"
        )
    digest = compute_digest(config, weights)
    if manifest.get("digest") != digest:
        raise CheckpointError(
            f"{root}: digest mismatch (manifest {manifest.get('digest')!r}, files {digest}); "
            "the checkpoint was modified or is corrupt"
        )
    policy_id = manifest.get("policy_id")
    if not isinstance(policy_id, str):
        raise CheckpointError(f"{root}: manifest.json needs a string policy_id")
    try:
        spec = _spec_from_config(config, policy_id, digest)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{root}: malformed config.json ({exc})") from exc
    return CheckpointFiles(config=config, manifest=manifest, weights=weights, spec=spec)


def _spec_from_config(config: dict[str, object], policy_id: str, digest: str) -> PolicySpec:
    policy = config["policy"]
    norm = config["normalization"]
    if not isinstance(policy, dict) or not isinstance(norm, dict):
        raise ValueError("policy and normalization must be objects")
    state_names = tuple(str(n) for n in _list(config["state_names"]))
    action_names = tuple(str(n) for n in _list(config["action_names"]))
    if len(state_names) != policy["state_dim"] or len(action_names) != policy["action_dim"]:
        raise ValueError("state/action names do not match the policy's state_dim/action_dim")
    cameras = tuple(
        CameraSpec(name=str(c["name"]), height=_int(c["height"]), width=_int(c["width"]))
        for c in _list(policy.get("cameras", []))
        if isinstance(c, dict)
    )
    hz = config["control_hz"]
    if not isinstance(hz, int | float):
        raise TypeError("control_hz must be a number")
    return PolicySpec(
        policy_id=policy_id,
        kind=PolicyKind(policy["kind"]),
        state_names=state_names,
        action_names=action_names,
        environment_state_size=_int(policy.get("environment_state_dim", 0)),
        cameras=cameras,
        chunk_size=_int(policy["chunk_size"]),
        feature_dim=_int(policy["d_model"]),
        control_hz=float(hz),
        digest=digest,
        position_indices=tuple(_int(i) for i in _list(config["position_indices"])),
        action_scale=_action_scale(config, norm, len(action_names)),
    )


def _action_scale(config: dict[str, object], norm: dict[str, object], action_dim: int) -> np.ndarray:
    """(D,) float32 per-dimension spread of the action, TIDE's normalizer."""
    if config.get(ARCHITECTURE_KEY) == "lerobot_act":
        from rewind.policies.lerobot_format import FeatureNorm

        return FeatureNorm.from_json(norm["action"]).scale(action_dim)
    action_norm = norm["action"]
    if not isinstance(action_norm, dict):
        raise ValueError("normalization.action must be an object")
    return np.asarray(action_norm["std"], dtype=np.float32)


def is_lerobot_pretrained_model(root: Path) -> bool:
    """A LeRobot ``pretrained_model/`` directory: config.json with a policy ``type``, no manifest."""
    if (root / MANIFEST_FILE).exists() or not (root / CONFIG_FILE).is_file():
        return False
    try:
        data = json.loads((root / CONFIG_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and "type" in data and "format" not in data


def _int(value: object) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"expected an integer, got {value!r}")
    return value


def _list(value: object) -> list[object]:
    if not isinstance(value, list):
        raise TypeError(f"expected a list, got {type(value).__name__}")
    return value


def read_spec(path: str | Path) -> PolicySpec:
    """The verified `PolicySpec` of a checkpoint directory, without importing torch."""
    return read_checkpoint_files(path).spec
