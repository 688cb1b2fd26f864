"""Golden LeRobot ACT checkpoints and LeRobot's own outputs on them, for the import parity tests.

Run inside the side environment that tools/lerobot_env.sh builds (LeRobot is never a dependency
of Rewind itself):

    .lerobot-venv/bin/python tools/make_lerobot_fixtures.py --out tests/artifacts/lerobot
    .lerobot-venv/bin/python tools/make_lerobot_fixtures.py --unseen --out /tmp/lerobot-unseen

Each case is a tiny seeded LeRobot ACT (LeRobot's ``ACTConfig`` / ``ACTPolicy``), saved with
LeRobot's own functions exactly as training saves ``pretrained_model/`` (``policy.save_pretrained``,
``preprocessor.save_pretrained``, ``postprocessor.save_pretrained``), then run on fixed raw
observations through LeRobot's preprocessor, ``predict_action_chunk`` (eval mode) and
postprocessor. The reference feature is the transformer encoder's output averaged over every
token except the first (the latent). Outputs go to ``reference.safetensors`` + ``reference.json``.
A raw image is (H, W, 3) uint8 handed to LeRobot as LeRobot's robots and datasets do: channel
first, float32 in [0, 1].

The committed cases (the default) cover: state + environment_state (LeRobot's default
normalization, which leaves environment_state unnormalized), a LeRobot layer-count and
norm variant (3 encoder and 3 decoder layers, all of which LeRobot runs; pre-norm, so the encoder
ends in a LayerNorm; GELU; a VAE encoder of another depth; MIN_MAX normalization; chunk 100),
no VAE at all, one and two cameras with the ResNet18 backbone (chunk 30), and the sim's pick_place
layout for the end-to-end test of docs/lerobot.md (``--case NAME`` writes one case). ``--unseen`` makes
configurations the tests were not written against (two cameras of different sizes with
environment state at chunk 100, QUANTILES statistics, a wider transformer, LeRobot's default
size with two cameras of 240x320 and 120x160; about 200 MB, never committed), for
``REWIND_LEROBOT_FIXTURES=<dir> pytest tests/rewind/policies/test_lerobot_import.py``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "rewind" / "policies"))
import lerobot
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.act.processor_act import make_act_pre_post_processors
from lerobot_fixtures import backbone_tensor, compact, is_backbone

N_OBS = 3
TINY = {
    "dim_model": 32,
    "n_heads": 4,
    "dim_feedforward": 64,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "n_vae_encoder_layers": 1,
    "latent_dim": 8,
}

CASES: dict[str, dict[str, object]] = {
    "state_env": {"state": 6, "action": 6, "env": 4, "cameras": {}, "chunk": 30},
    "state_env_layers": {
        "state": 7,
        "action": 5,
        "env": 3,
        "cameras": {},
        "chunk": 100,
        "act": {
            "n_encoder_layers": 3,
            "n_decoder_layers": 3,
            "n_vae_encoder_layers": 2,
            "pre_norm": True,
            "feedforward_activation": "gelu",
        },
        "norm": {"STATE": "MIN_MAX", "ACTION": "MIN_MAX", "ENV": "MEAN_STD"},
    },
    "state_env_no_vae": {
        "state": 5,
        "action": 5,
        "env": 2,
        "cameras": {},
        "chunk": 30,
        "act": {"use_vae": False},
    },
    "state_camera": {"state": 6, "action": 6, "env": 0, "cameras": {"top": (48, 64)}, "chunk": 30},
    "state_two_cameras": {
        "state": 6,
        "action": 6,
        "env": 0,
        "cameras": {"top": (48, 64), "wrist": (48, 64)},
        "chunk": 30,
    },
    # The sim's pick_place layout (rewind.sim: 7 positions, 7 velocities, 7 efforts; 9 values of
    # environment_state; 7 joint-position targets), for the end-to-end test of docs/lerobot.md.
    # Random weights: the path is tested, not the task. Its action statistics centre the targets
    # on a mid pose of the arm with a small spread so that the random policy moves it gently.
    "sim_pick_place": {"state": 21, "action": 7, "env": 9, "cameras": {}, "chunk": 30, "sim": True},
}

SIM_JOINTS = [f"joint{i}" for i in range(1, 7)] + ["gripper"]
SIM_STATE_NAMES = [f"{j}.{q}" for q in ("pos", "vel", "effort") for j in SIM_JOINTS]
SIM_MID_POSE = [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02]

UNSEEN: dict[str, dict[str, object]] = {
    "unseen_two_sizes_chunk100": {
        "state": 7,
        "action": 7,
        "env": 3,
        "cameras": {"front": (56, 72), "wrist": (40, 48)},
        "chunk": 100,
    },
    "unseen_wide_quantiles": {
        "state": 14,
        "action": 14,
        "env": 6,
        "cameras": {},
        "chunk": 100,
        "act": {
            "dim_model": 64,
            "n_heads": 8,
            "dim_feedforward": 128,
            "n_encoder_layers": 4,
            "n_decoder_layers": 2,
        },
        "norm": {"STATE": "QUANTILES", "ACTION": "QUANTILE10", "ENV": "MIN_MAX"},
    },
    # LeRobot's default ACT size (dim 512, FFN 3200, 4 + 1 layers, 4 VAE layers, chunk 100), two arms.
    "unseen_default_size_bimanual": {
        "state": 14,
        "action": 14,
        "env": 0,
        "cameras": {"cam_high": (240, 320), "cam_left_wrist": (120, 160)},
        "chunk": 100,
        "full_size": True,
    },
    "unseen_camera_min_max_chunk100": {
        "state": 6,
        "action": 6,
        "env": 0,
        "cameras": {"scene": (64, 96)},
        "chunk": 100,
        "norm": {"STATE": "MEAN_STD", "ACTION": "MIN_MAX", "VISUAL": "MEAN_STD"},
    },
}


def _stats(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    mean = rng.normal(0, 1, n).astype(np.float32)
    std = rng.uniform(0.3, 2.0, n).astype(np.float32)
    lo = (mean - 2 * std).astype(np.float32)
    hi = (mean + 2.5 * std).astype(np.float32)
    return {
        "mean": mean,
        "std": std,
        "min": lo,
        "max": hi,
        "q01": (lo + 0.1 * std).astype(np.float32),
        "q99": (hi - 0.1 * std).astype(np.float32),
        "q10": (lo + 0.5 * std).astype(np.float32),
        "q90": (hi - 0.5 * std).astype(np.float32),
    }


def build_case(name: str, spec: dict[str, object], out: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    cams: dict[str, tuple[int, int]] = spec["cameras"]
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(int(spec["state"]),))}
    if spec["env"]:
        inputs["observation.environment_state"] = PolicyFeature(
            type=FeatureType.ENV, shape=(int(spec["env"]),)
        )
    for cam, (h, w) in cams.items():
        inputs[f"observation.images.{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(int(spec["action"]),))}
    # LeRobot's ACT default maps VISUAL, STATE and ACTION to MEAN_STD and leaves ENV out, so
    # environment_state goes in unnormalized although its statistics are saved; cases may override.
    overrides: dict[str, str] = spec.get("norm", {})
    chunk = int(spec["chunk"])
    kwargs = {**({} if spec.get("full_size") else TINY), **spec.get("act", {})}
    cfg = ACTConfig(
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        chunk_size=chunk,
        n_action_steps=chunk,
        vision_backbone="resnet18",
        pretrained_backbone_weights=None,
        **kwargs,
    )
    if overrides:
        cfg.normalization_mapping = {
            **cfg.normalization_mapping,
            **{k: NormalizationMode(v) for k, v in overrides.items()},
        }
    norm = {k: v.value for k, v in cfg.normalization_mapping.items()}
    policy = ACTPolicy(cfg)
    with torch.no_grad():
        for pname, p in list(policy.named_parameters()) + list(policy.named_buffers()):
            if is_backbone(pname):
                p.copy_(torch.from_numpy(backbone_tensor(pname, tuple(p.shape), seed)))
            elif pname.endswith("bias"):
                p.copy_(torch.randn_like(p) * 0.05)
            elif "norm" in pname and pname.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn_like(p))
    stats: dict[str, dict[str, np.ndarray]] = {
        "observation.state": _stats(rng, int(spec["state"])),
        "action": _stats(rng, int(spec["action"])),
    }
    if spec["env"]:
        stats["observation.environment_state"] = _stats(rng, int(spec["env"]))
    if spec.get("sim"):
        mid = np.asarray(SIM_MID_POSE, np.float32)
        std = np.asarray([0.02] * 6 + [0.002], np.float32)
        stats["action"] = _stats(rng, 7) | {
            "mean": mid, "std": std, "min": mid - 3 * std, "max": mid + 3 * std,
        }  # fmt: skip
    for cam in cams:
        m = rng.uniform(0.3, 0.6, 3).astype(np.float32).reshape(3, 1, 1)
        s = rng.uniform(0.15, 0.3, 3).astype(np.float32).reshape(3, 1, 1)
        stats[f"observation.images.{cam}"] = {
            "mean": m,
            "std": s,
            "min": np.zeros((3, 1, 1), np.float32),
            "max": np.ones((3, 1, 1), np.float32),
        }
    pre, post = make_act_pre_post_processors(cfg, dataset_stats=stats)

    case_dir = out / name
    shutil.rmtree(case_dir, ignore_errors=True)
    pretrained = case_dir / "pretrained_model"
    policy.save_pretrained(pretrained)
    pre.save_pretrained(pretrained)
    post.save_pretrained(pretrained)

    # Fixed raw observations.
    raw_state = (
        stats["observation.state"]["mean"]
        + stats["observation.state"]["std"] * rng.normal(0, 1, (N_OBS, int(spec["state"])))
    ).astype(np.float32)
    raw_env = None
    if spec["env"]:
        st = stats["observation.environment_state"]
        raw_env = (st["mean"] + st["std"] * rng.normal(0, 1, (N_OBS, int(spec["env"])))).astype(np.float32)
    raw_images = {cam: rng.integers(0, 256, (N_OBS, h, w, 3), dtype=np.uint8) for cam, (h, w) in cams.items()}

    captured: list[torch.Tensor] = []
    hook = policy.model.encoder.register_forward_hook(lambda _m, _i, o: captured.append(o.detach().clone()))
    policy.eval()

    def observation(i: int | slice) -> dict[str, torch.Tensor]:
        obs = {"observation.state": torch.from_numpy(raw_state[i])}
        if raw_env is not None:
            obs["observation.environment_state"] = torch.from_numpy(raw_env[i])
        for cam, imgs in raw_images.items():
            t = torch.from_numpy(imgs[i])
            t = t.permute(2, 0, 1) if t.ndim == 3 else t.permute(0, 3, 1, 2)
            obs[f"observation.images.{cam}"] = t.to(torch.float32) / 255.0
        return obs

    chunks, features = [], []
    with torch.no_grad():
        for i in range(N_OBS):
            batch = pre(observation(i))
            actions = post(policy.predict_action_chunk(batch))
            chunks.append(actions[0].numpy())
            features.append(captured[-1][1:].mean(dim=0)[0].numpy())
        batched = post(policy.predict_action_chunk(pre(observation(slice(0, N_OBS))))).numpy()
    hook.remove()

    tensors = {
        "state": raw_state,
        "chunk": np.stack(chunks).astype(np.float32),
        "feature": np.stack(features).astype(np.float32),
        "chunk_batched": batched.astype(np.float32),
    }
    if raw_env is not None:
        tensors["environment_state"] = raw_env
    for cam, imgs in raw_images.items():
        tensors[f"image.{cam}"] = imgs
    save_file(tensors, str(case_dir / "reference.safetensors"))
    recipe = compact(pretrained, seed) if cams else None
    state_names = SIM_STATE_NAMES if spec.get("sim") else [f"joint{i}.pos" for i in range(int(spec["state"]))]
    meta = {
        "case": name,
        "seed": seed,
        "lerobot_version": lerobot.__version__,
        "torch_version": torch.__version__,
        "state_names": state_names,
        "action_names": state_names[: int(spec["action"])],
        "cameras": {cam: list(hw) for cam, hw in cams.items()},
        "chunk_size": chunk,
        "normalization": norm,
        "act": kwargs,
        "backbone_compacted": recipe is not None,
        "action_std": [float(x) for x in stats["action"]["std"]],
    }
    (case_dir / "reference.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    size = sum(f.stat().st_size for f in case_dir.rglob("*") if f.is_file())
    print(f"{name}: {size / 1024:.0f} KiB")  # noqa: T201 - a tool


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument(
        "--unseen", action="store_true", help="the configurations the tests were not written for"
    )
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--case", default=None, help="write only this case (its seed is unchanged)")
    parser.add_argument(
        "--dataset-out",
        type=Path,
        default=None,
        help="also write the LeRobot-written dataset with renamed actions",
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.dataset_out is not None:
        build_dataset(args.dataset_out, args.seed)
    cases = UNSEEN if args.unseen else CASES
    for i, (name, spec) in enumerate(cases.items()):
        if args.case is not None and name != args.case:
            continue
        build_case(name, spec, args.out, args.seed + i)
    return 0


def build_dataset(root: Path, seed: int) -> None:
    """A tiny LeRobot v3 dataset written by LeRobot itself whose action names differ from its state
    names (``joint_i`` targets, ``joint_i.pos`` readings), as a Piper recorded through LeRobot has."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    state_names = [f"joint_{i}.pos" for i in range(1, 7)] + ["gripper.pos"]
    action_names = [f"joint_{i}" for i in range(1, 7)] + ["gripper"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (7,), "names": state_names},
        "observation.environment_state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (7,), "names": action_names},
    }
    shutil.rmtree(root, ignore_errors=True)
    ds = LeRobotDataset.create(
        repo_id="rewind/piper_names",
        fps=30,
        features=features,
        root=root,
        robot_type="piper",
        use_videos=False,
    )
    for _ in range(2):
        for t in range(40):
            pos = np.sin(np.linspace(0, 1, 7) + t / 20).astype(np.float32)
            ds.add_frame(
                {
                    "observation.state": pos,
                    "observation.environment_state": rng.normal(0, 0.1, 3).astype(np.float32),
                    "action": (pos + 0.01).astype(np.float32),
                    "task": "pick the cube",
                }
            )
        ds.save_episode()
    ds.finalize()
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    print(f"dataset {root.name}: {size / 1024:.0f} KiB")  # noqa: T201 - a tool


if __name__ == "__main__":
    raise SystemExit(main())
