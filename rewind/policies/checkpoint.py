"""Save and load policy checkpoints (layout and digest: `rewind.policies.spec`).

Weights travel as safetensors only; nothing is ever unpickled. Loading recomputes the digest
over the bytes it then parses, so a checkpoint cannot be swapped between check and use.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from rewind.policies.configuration_act import ACTConfig
from rewind.policies.modeling_act import ACTModel
from rewind.policies.normalization import Normalization
from rewind.policies.spec import (
    ARCHITECTURE_KEY,
    CONFIG_FILE,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    canonical_json,
    compute_digest,
    read_checkpoint_files,
)

JsonScalar = str | int | float | bool | None


@dataclass(frozen=True, slots=True)
class PolicyMetadata:
    """What a checkpoint records besides the network: names, rate and the position layout.

    state_names (S,), action_names (D,), position_indices (D,) into the state.
    """

    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    position_indices: tuple[int, ...]
    control_hz: float

    def __post_init__(self) -> None:
        if len(self.position_indices) != len(self.action_names):
            raise ValueError("position_indices needs one index per action dim")
        if any(not 0 <= i < len(self.state_names) for i in self.position_indices):
            raise ValueError("position_indices must index the state")
        if not self.control_hz > 0:
            raise ValueError("control_hz must be positive")


def build_config_json(cfg: ACTConfig, norm: Normalization, meta: PolicyMetadata) -> dict[str, object]:
    if len(meta.state_names) != cfg.state_dim or len(meta.action_names) != cfg.action_dim:
        raise ValueError("metadata names do not match the config's state_dim / action_dim")
    if norm.state.size != cfg.state_dim or norm.action.size != cfg.action_dim:
        raise ValueError("normalization sizes do not match the config")
    if (norm.environment_state is None) != (cfg.environment_state_dim == 0) or (
        norm.environment_state is not None and norm.environment_state.size != cfg.environment_state_dim
    ):
        raise ValueError("environment_state normalization does not match the config")
    # Round-trip through JSON so the digest is computed over exactly what a reader will parse.
    return json.loads(
        canonical_json(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "policy": cfg.to_json(),
                "normalization": norm.to_json(),
                "state_names": list(meta.state_names),
                "action_names": list(meta.action_names),
                "position_indices": list(meta.position_indices),
                "control_hz": float(meta.control_hz),
            }
        )
    )


def weights_bytes(model: ACTModel, *, dtype: torch.dtype = torch.float32) -> bytes:
    """The state dict as safetensors bytes, floating tensors cast to ``dtype``."""
    if dtype not in (torch.float32, torch.float16):
        raise ValueError(f"weights dtype must be float32 or float16, got {dtype}")
    tensors = {
        k: (v.detach().to("cpu", dtype) if v.is_floating_point() else v.detach().cpu()).contiguous()
        for k, v in model.state_dict().items()
    }
    return save_safetensors(tensors)


def write_dir_atomically(target: Path, files: Mapping[str, bytes]) -> None:
    """Write ``files`` into a fresh directory and move it onto ``target`` (replacing it)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        if target.exists():
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def save_checkpoint(
    path: str | Path,
    model: ACTModel,
    norm: Normalization,
    meta: PolicyMetadata,
    *,
    policy_id: str,
    provenance: Mapping[str, JsonScalar | Sequence[JsonScalar]] | None = None,
    dtype: torch.dtype = torch.float32,
) -> str:
    """Write a checkpoint directory atomically; returns its digest."""
    if not policy_id:
        raise ValueError("policy_id must be non-empty")
    config = build_config_json(model.cfg, norm, meta)
    weights = weights_bytes(model, dtype=dtype)
    digest = compute_digest(config, weights)
    manifest = {
        "policy_id": policy_id,
        "digest": digest,
        "weights_dtype": str(dtype).removeprefix("torch."),
        "provenance": dict(provenance or {}),
    }
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    # Other files may share the directory (a training run keeps its state next to the final
    # policy), so files are replaced one by one; the manifest goes last, and until it lands a
    # reader sees a digest mismatch rather than a half-written policy.
    _write_file_atomically(root / CONFIG_FILE, json.dumps(config, indent=2, sort_keys=True).encode() + b"\n")
    _write_file_atomically(root / WEIGHTS_FILE, weights)
    _write_file_atomically(
        root / MANIFEST_FILE, json.dumps(manifest, indent=2, sort_keys=True).encode() + b"\n"
    )
    return digest


def _write_file_atomically(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; checkpoints are shipped and shared read-only data
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass(frozen=True, slots=True)
class LoadedCheckpoint:
    model: ACTModel
    config: ACTConfig
    normalization: Normalization
    metadata: PolicyMetadata
    policy_id: str
    digest: str
    provenance: dict[str, object]


def load_checkpoint(path: str | Path, *, device: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Verify and load a checkpoint; the model comes back in eval mode on ``device``.

    Raises CheckpointError on a missing, malformed or tampered checkpoint.
    """
    files = read_checkpoint_files(path)
    if ARCHITECTURE_KEY in files.config:
        raise CheckpointError(
            f"{path}: a {files.config[ARCHITECTURE_KEY]} checkpoint, not Rewind's ACT (load it with load_policy)"
        )
    try:
        cfg = ACTConfig.from_json(files.config["policy"])
        norm = Normalization.from_json(files.config["normalization"])
        spec = files.spec
        meta = PolicyMetadata(spec.state_names, spec.action_names, spec.position_indices, spec.control_hz)
        build_config_json(cfg, norm, meta)  # cross-checks sizes
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: malformed config.json ({exc})") from exc
    try:
        tensors = load_safetensors(files.weights)
    except (SafetensorError, ValueError) as exc:
        raise CheckpointError(f"{path}: {WEIGHTS_FILE} is not a valid safetensors file ({exc})") from exc
    model = ACTModel(cfg)
    state = {k: v.float() if v.is_floating_point() else v for k, v in tensors.items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the config ({exc})") from exc
    if not all(torch.isfinite(p).all() for p in model.parameters()):
        raise CheckpointError(f"{path}: weights contain NaN or inf")
    model.to(device).eval()
    provenance = files.manifest.get("provenance", {})
    return LoadedCheckpoint(
        model=model,
        config=cfg,
        normalization=norm,
        metadata=meta,
        policy_id=spec.policy_id,
        digest=spec.digest,
        provenance=dict(provenance) if isinstance(provenance, dict) else {},
    )
