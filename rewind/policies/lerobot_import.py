"""Import a LeRobot ACT ``pretrained_model/`` directory as a Rewind policy checkpoint.

LeRobot (0.4 and later, 0.6 checked) saves a trained policy as

    config.json                    the policy config (``"type": "act"``, input/output features
                                   with their shapes, normalization_mapping, ACT hyperparameters)
    model.safetensors              the ACTPolicy state dict (``model.<...>`` keys)
    policy_preprocessor.json       the processor pipeline; its ``normalizer_processor`` step names
    policy_preprocessor_step_<i>_normalizer_processor.safetensors      the input statistics
    policy_postprocessor.json      ... and its ``unnormalizer_processor`` step
    policy_postprocessor_step_<i>_unnormalizer_processor.safetensors   the action statistics

`import_lerobot` reads those (nothing is unpickled; the statistics files are safetensors),
checks that the network is one `rewind.policies.lerobot_act` computes, and writes a checkpoint
in the `rewind.policies.spec` layout with ``"architecture": "lerobot_act"``. LeRobot's config
does not name the entries of ``observation.state`` or ``action`` nor say the control rate: they
come from the LeRobot dataset the policy was trained on (``meta/info.json``) or are given.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as load_numpy

from rewind.observation import CameraSpec
from rewind.policies.checkpoint import PolicyMetadata, write_dir_atomically
from rewind.policies.lerobot_format import (
    ACTIVATIONS,
    ARCHITECTURE,
    BACKBONES,
    FeatureNorm,
    LeRobotACTConfig,
    LeRobotNormalization,
    NormMode,
)
from rewind.policies.spec import (
    CONFIG_FILE,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_FILE,
    WEIGHTS_FILE,
    canonical_json,
    compute_digest,
)

STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
SINGLE_IMAGE_KEY = "observation.image"
PREPROCESSOR = "policy_preprocessor.json"
POSTPROCESSOR = "policy_postprocessor.json"
DEFAULT_CONTROL_HZ = 30.0  # LeRobot's default recording rate


class LeRobotImportError(ValueError):
    """The source is not a LeRobot ACT checkpoint this importer can reproduce exactly."""


def _json(path: Path) -> dict[str, object]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LeRobotImportError(f"{path.parent}: missing {path.name}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LeRobotImportError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise LeRobotImportError(f"{path}: expected a JSON object")
    return data


def camera_name(key: str) -> str:
    """The Rewind camera name of a LeRobot image feature key."""
    name = key[len(IMAGE_PREFIX) :] if key.startswith(IMAGE_PREFIX) else "image"
    if not name.isidentifier():
        raise LeRobotImportError(f"image feature {key!r}: camera name {name!r} is not an identifier")
    return name


def _shape(feature: object, key: str) -> list[int]:
    if not isinstance(feature, dict) or not isinstance(feature.get("shape"), list):
        raise LeRobotImportError(f"config.json: feature {key!r} has no shape")
    return [int(x) for x in feature["shape"]]


def parse_lerobot_config(config: Mapping[str, object]) -> tuple[LeRobotACTConfig, dict[str, str], list[str]]:
    """(config, feature key -> type, camera keys in token order) of a LeRobot ACT config.json."""
    if config.get("type") != "act":
        raise LeRobotImportError(f"only ACT policies can be imported; this one is {config.get('type')!r}")
    inputs = config.get("input_features")
    outputs = config.get("output_features")
    if not isinstance(inputs, dict) or not isinstance(outputs, dict):
        raise LeRobotImportError("config.json lacks input_features / output_features")
    types = {k: str(v.get("type")) if isinstance(v, dict) else "" for k, v in {**inputs, **outputs}.items()}
    if STATE_KEY not in inputs:
        raise LeRobotImportError(f"the policy reads no {STATE_KEY}; Rewind needs the robot state")
    unknown = [k for k in inputs if k not in (STATE_KEY, ENV_KEY) and types[k] != "VISUAL"]
    if unknown:
        raise LeRobotImportError(f"unsupported input features {unknown}")
    if ACTION_KEY not in outputs:
        raise LeRobotImportError("config.json: output_features has no 'action'")
    cam_keys = [k for k in inputs if types[k] == "VISUAL"]
    cameras = []
    for k in cam_keys:
        shape = _shape(inputs[k], k)
        if len(shape) != 3 or shape[0] != 3:
            raise LeRobotImportError(f"image feature {k!r} must be (3, H, W), got {shape}")
        cameras.append(CameraSpec(camera_name(k), shape[1], shape[2]))
    if int(config.get("n_obs_steps", 1) or 1) != 1:  # type: ignore[call-overload]
        raise LeRobotImportError("ACT with n_obs_steps != 1 is not supported")
    if config.get("replace_final_stride_with_dilation"):
        raise LeRobotImportError("replace_final_stride_with_dilation is not supported")
    backbone = str(config.get("vision_backbone", "resnet18")) if cameras else ""
    if cameras and backbone not in BACKBONES:
        raise LeRobotImportError(f"vision_backbone {backbone!r} is not supported (have {sorted(BACKBONES)})")
    activation = str(config.get("feedforward_activation", "relu"))
    if activation not in ACTIVATIONS:
        raise LeRobotImportError(f"feedforward_activation {activation!r} is not supported ({ACTIVATIONS})")

    def num(name: str) -> int:
        value = config.get(name)
        if not isinstance(value, int) or isinstance(value, bool):
            raise LeRobotImportError(f"config.json: {name} must be an integer, got {value!r}")
        return value

    try:
        cfg = LeRobotACTConfig(
            state_dim=_shape(inputs[STATE_KEY], STATE_KEY)[0],
            action_dim=_shape(outputs[ACTION_KEY], ACTION_KEY)[0],
            environment_state_dim=_shape(inputs[ENV_KEY], ENV_KEY)[0] if ENV_KEY in inputs else 0,
            cameras=tuple(cameras),
            chunk_size=num("chunk_size"),
            d_model=num("dim_model"),
            n_heads=num("n_heads"),
            dim_feedforward=num("dim_feedforward"),
            feedforward_activation=activation,
            n_encoder_layers=num("n_encoder_layers"),
            n_decoder_layers=num("n_decoder_layers"),
            pre_norm=bool(config.get("pre_norm", False)),
            latent_dim=num("latent_dim"),
            vision_backbone=backbone,
        )
    except ValueError as exc:
        raise LeRobotImportError(f"config.json: {exc}") from None
    return cfg, types, cam_keys


def _processor_step(
    root: Path, file: str, registry_name: str
) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """(config, statistics) of the named step of a saved LeRobot processor pipeline."""
    pipeline = _json(root / file)
    steps = pipeline.get("steps")
    if not isinstance(steps, list):
        raise LeRobotImportError(f"{root / file}: no 'steps' list")
    found = [s for s in steps if isinstance(s, dict) and s.get("registry_name") == registry_name]
    if len(found) != 1:
        raise LeRobotImportError(f"{root / file}: expected one {registry_name} step, found {len(found)}")
    step = found[0]
    cfg = step.get("config", {})
    state_file = step.get("state_file")
    stats: dict[str, np.ndarray] = {}
    if isinstance(state_file, str):
        if Path(state_file).name != state_file:
            raise LeRobotImportError(f"{root / file}: state_file {state_file!r} must be a file name")
        try:
            stats = load_numpy((root / state_file).read_bytes())
        except FileNotFoundError:
            raise LeRobotImportError(f"{root}: missing {state_file}") from None
        except (SafetensorError, ValueError) as exc:
            raise LeRobotImportError(f"{root / state_file}: not a valid safetensors file ({exc})") from None
    return (cfg if isinstance(cfg, dict) else {}), stats


def _feature_norm(key: str, mode: str, stats: Mapping[str, np.ndarray], size: int) -> FeatureNorm:
    try:
        m = NormMode(mode)
    except ValueError:
        raise LeRobotImportError(
            f"{key}: normalization mode {mode!r} is not supported ({[x.value for x in NormMode]})"
        ) from None
    empty = np.zeros(0, np.float32)
    names = m.stat_names
    if names is None or not any(k.startswith(f"{key}.") for k in stats):
        # LeRobot's normalizer passes a feature without statistics through unchanged.
        return FeatureNorm(NormMode.IDENTITY, empty, empty)
    if not all(f"{key}.{n}" in stats for n in names):
        raise LeRobotImportError(f"{key}: {m.value} normalization needs statistics {list(names)}")
    low, high = (np.asarray(stats[f"{key}.{n}"], np.float32).reshape(-1) for n in names)
    if low.size != size:
        raise LeRobotImportError(f"{key}: {low.size} statistics for {size} values")
    return FeatureNorm(m, low, high)


def read_normalization(
    root: Path, cfg: LeRobotACTConfig, types: Mapping[str, str], cam_keys: Sequence[str]
) -> LeRobotNormalization:
    if not (root / PREPROCESSOR).is_file():
        raise LeRobotImportError(
            f"{root}: no {PREPROCESSOR}; checkpoints from LeRobot before 0.4 (statistics inside "
            "model.safetensors) are not supported: re-save it with a current LeRobot"
        )
    pre_cfg, pre_stats = _processor_step(root, PREPROCESSOR, "normalizer_processor")
    post_cfg, post_stats = _processor_step(root, POSTPROCESSOR, "unnormalizer_processor")

    def mode_of(cfg_: Mapping[str, object], key: str) -> str:
        norm_map = cfg_.get("norm_map", {})
        if not isinstance(norm_map, dict):
            raise LeRobotImportError("normalizer norm_map must be an object")
        feats = cfg_.get("features", {})
        ftype = types[key]
        if isinstance(feats, dict) and isinstance(feats.get(key), dict):
            ftype = str(feats[key].get("type", ftype))
        if isinstance(feats, dict) and feats and key not in feats:
            return NormMode.IDENTITY.value
        only = cfg_.get("normalize_observation_keys")
        if isinstance(only, list) and key != ACTION_KEY and key not in only:
            return NormMode.IDENTITY.value
        return str(norm_map.get(ftype, NormMode.IDENTITY.value))

    eps = pre_cfg.get("eps", 1e-8)
    post_eps = post_cfg.get("eps", 1e-8)
    if not isinstance(eps, int | float) or eps != post_eps:
        raise LeRobotImportError(
            f"normalizer eps {eps!r} and unnormalizer eps {post_eps!r} must be one number"
        )
    state = _feature_norm(STATE_KEY, mode_of(pre_cfg, STATE_KEY), pre_stats, cfg.state_dim)
    env = (
        _feature_norm(ENV_KEY, mode_of(pre_cfg, ENV_KEY), pre_stats, cfg.environment_state_dim)
        if cfg.environment_state_dim
        else None
    )
    images = {camera_name(k): _feature_norm(k, mode_of(pre_cfg, k), pre_stats, 3) for k in cam_keys}
    action = _feature_norm(ACTION_KEY, mode_of(post_cfg, ACTION_KEY), post_stats, cfg.action_dim)
    return LeRobotNormalization(
        eps=float(eps), state=state, action=action, environment_state=env, images=images
    )


@dataclass(frozen=True, slots=True)
class Names:
    """Names and rate a checkpoint records: from a LeRobot dataset, given, or generic."""

    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None
    control_hz: float | None = None
    position_indices: tuple[int, ...] | None = None

    @classmethod
    def from_dataset(cls, path: str | Path) -> Names:
        """The names and fps a LeRobot v2/v3 dataset's ``meta/info.json`` records."""
        info = _json(Path(path) / "meta" / "info.json")
        feats = info.get("features")
        if not isinstance(feats, dict):
            raise LeRobotImportError(f"{path}: meta/info.json has no features")

        def names(key: str) -> tuple[str, ...] | None:
            f = feats.get(key)
            raw = f.get("names") if isinstance(f, dict) else None
            if isinstance(raw, dict):  # the older {"motors": [...]} form
                raw = next(iter(raw.values()), None)
            return tuple(str(n) for n in raw) if isinstance(raw, list) and raw else None

        fps = info.get("fps")
        return cls(names(STATE_KEY), names(ACTION_KEY), float(fps) if isinstance(fps, int | float) else None)


def resolve_metadata(cfg: LeRobotACTConfig, names: Names) -> PolicyMetadata:
    """State/action names, the action -> state position layout and the rate, checked against cfg."""
    state = names.state_names or tuple(f"state_{i}" for i in range(cfg.state_dim))
    action = names.action_names or tuple(f"action_{i}" for i in range(cfg.action_dim))
    if len(state) != cfg.state_dim:
        raise LeRobotImportError(f"{len(state)} state names for a {cfg.state_dim}-value observation.state")
    if len(action) != cfg.action_dim:
        raise LeRobotImportError(f"{len(action)} action names for a {cfg.action_dim}-value action")
    if names.position_indices is not None:
        positions = names.position_indices
    elif names.state_names is None and names.action_names is None:
        if cfg.action_dim > cfg.state_dim:
            raise LeRobotImportError(
                f"action ({cfg.action_dim}) is wider than the state ({cfg.state_dim}): give --position-indices"
            )
        positions = tuple(range(cfg.action_dim))
    else:
        index = {n: i for i, n in enumerate(state)}
        missing = [n for n in action if n not in index]
        if missing:
            raise LeRobotImportError(
                f"action names {list(action)} are not all in the state names {list(state)} "
                f"(missing {missing}): give --position-indices"
            )
        positions = tuple(index[n] for n in action)
    hz = names.control_hz or DEFAULT_CONTROL_HZ
    try:
        return PolicyMetadata(tuple(state), tuple(action), tuple(positions), float(hz))
    except ValueError as exc:
        raise LeRobotImportError(str(exc)) from None


def _weights(root: Path, cfg: LeRobotACTConfig) -> tuple[bytes, str]:
    """The inference weights as safetensors bytes (LeRobot's names, float32) and the source's sha-256."""
    import torch
    from safetensors.torch import load as load_torch
    from safetensors.torch import save as save_torch

    from rewind.policies.lerobot_act import LeRobotACTModel, inference_keys

    try:
        raw = (root / WEIGHTS_FILE).read_bytes()
    except FileNotFoundError:
        raise LeRobotImportError(f"{root}: missing {WEIGHTS_FILE}") from None
    try:
        tensors = load_torch(raw)
    except (SafetensorError, ValueError) as exc:
        raise LeRobotImportError(f"{root / WEIGHTS_FILE}: not a valid safetensors file ({exc})") from None
    keep = {k: tensors[k] for k in inference_keys(sorted(tensors))}
    model = LeRobotACTModel(cfg)
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(keep)), sorted(set(keep) - expected)
    if missing or unexpected:
        raise LeRobotImportError(
            f"{root / WEIGHTS_FILE} does not match LeRobot's ACT for this config: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    for k, v in keep.items():
        want = model.state_dict()[k].shape
        if v.shape != want:
            raise LeRobotImportError(
                f"{root / WEIGHTS_FILE} does not match LeRobot's ACT for this config: "
                f"{k} has shape {tuple(v.shape)}, expected {tuple(want)}"
            )
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise LeRobotImportError(f"{WEIGHTS_FILE}: {k} contains NaN or inf")
    out = {k: v.to(torch.float32).contiguous() for k, v in keep.items()}
    return save_torch(out), hashlib.sha256(raw).hexdigest()


def import_lerobot(
    src: str | Path, dst: str | Path, *, names: Names = Names(), policy_id: str | None = None
) -> str:
    """Convert LeRobot's ``pretrained_model/`` at ``src`` into a Rewind checkpoint at ``dst``;
    returns the digest. Raises LeRobotImportError (nothing is written then)."""
    root = Path(src)
    if not root.is_dir():
        raise LeRobotImportError(f"{root}: not a directory")
    lr_config = _json(root / CONFIG_FILE)
    if "format" in lr_config and "type" not in lr_config:
        raise LeRobotImportError(f"{root}: already a Rewind policy checkpoint")
    cfg, types, cam_keys = parse_lerobot_config(lr_config)
    norm = read_normalization(root, cfg, types, cam_keys)
    meta = resolve_metadata(cfg, names)
    weights, source_sha = _weights(root, cfg)
    config = json.loads(
        canonical_json(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "architecture": ARCHITECTURE,
                "policy": cfg.to_json(),
                "normalization": norm.to_json(),
                "state_names": list(meta.state_names),
                "action_names": list(meta.action_names),
                "position_indices": list(meta.position_indices),
                "control_hz": float(meta.control_hz),
            }
        )
    )
    digest = compute_digest(config, weights)
    target = Path(dst)
    manifest = {
        "policy_id": policy_id or "/".join(target.resolve().parts[-2:]),
        "digest": digest,
        "weights_dtype": "float32",
        "provenance": {
            "imported_from": "lerobot",
            "source": str(root),
            "source_weights_sha256": source_sha,
            "lerobot_camera_keys": list(cam_keys),
        },
    }
    write_dir_atomically(
        target,
        {
            CONFIG_FILE: json.dumps(config, indent=2, sort_keys=True).encode() + b"\n",
            WEIGHTS_FILE: weights,
            MANIFEST_FILE: json.dumps(manifest, indent=2, sort_keys=True).encode() + b"\n",
        },
    )
    return digest
