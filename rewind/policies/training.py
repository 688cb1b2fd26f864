"""Training ACT / ACT-FM on recorded episodes: sampling, validation, checkpoints, resume.

Output directory layout (``out``):

    config.json model.safetensors manifest.json   the final policy (loadable by `load_policy`)
    checkpoints/step_XXXXXXX/                      periodic policy checkpoints (last few kept)
    training_state/                                optimizer moments + RNG states for resume
        state.safetensors  state.json
    train_log.jsonl                                one JSON object per log / validation / eval

CPU-feasible defaults (2 threads): d_model 128, chunk 50, batch 8, lr 1e-4. GPU-scale settings
of the ACT paper: ``ACTConfig.gpu_reference()`` (d_model 512, FFN 3200, chunk 100, ResNet18)
with ``TrainConfig(batch_size=8, lr=1e-5, lr_backbone=1e-5, steps=100_000)``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from rewind.data.episode import Episode
from rewind.policies.act_policy import ACTPolicy
from rewind.policies.checkpoint import PolicyMetadata, load_checkpoint, save_checkpoint, write_dir_atomically
from rewind.policies.configuration_act import ACTConfig
from rewind.policies.modeling_act import ACTInputs, ACTModel, ACTTargets
from rewind.policies.normalization import Normalization

log = logging.getLogger(__name__)

STATE_DIR = "training_state"
CHECKPOINT_DIR = "checkpoints"
LOG_FILE = "train_log.jsonl"


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Optimization and bookkeeping. ``eval_every = 0`` disables closed-loop evaluation."""

    steps: int = 20_000
    batch_size: int = 8
    lr: float = 1e-4
    lr_backbone: float = 1e-4  # ACT uses 1e-5 for a pretrained backbone; ours start from scratch
    weight_decay: float = 1e-4
    grad_clip_norm: float = 10.0
    seed: int = 0
    val_fraction: float = 0.1
    val_batches: int = 8
    log_every: int = 100
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    eval_every: int = 0
    num_threads: int = 2
    export_dtype: str = "float32"  # "float16" halves the shipped file
    image_shift: int = 0  # random-shift augmentation of camera images, in pixels (0: off)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "val_batches", "log_every", "checkpoint_every", "num_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.keep_checkpoints < 1 or self.eval_every < 0:
            raise ValueError("keep_checkpoints must be >= 1 and eval_every >= 0")
        if not (self.lr > 0 and self.lr_backbone > 0 and self.weight_decay >= 0 and self.grad_clip_norm > 0):
            raise ValueError("lr, lr_backbone and grad_clip_norm must be > 0, weight_decay >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("val_fraction must be in [0, 1)")
        if self.image_shift < 0:
            raise ValueError("image_shift must be >= 0")
        if self.export_dtype not in ("float32", "float16"):
            raise ValueError("export_dtype must be 'float32' or 'float16'")


class ChunkDataset:
    """Every (episode, frame) of some episodes as a training sample with its K-action window.

    Actions past an episode's end are padded with its last action and flagged in action_is_pad
    (excluded from the loss), as ACT does.
    """

    def __init__(self, episodes: Sequence[Episode], cfg: ACTConfig, norm: Normalization) -> None:
        if not episodes:
            raise ValueError("ChunkDataset needs at least one episode")
        k = cfg.chunk_size
        self.cfg = cfg
        states, envs, actions, starts, index = [], [], [], [], []
        offset = 0
        for e in episodes:
            if e.states.shape[1] != cfg.state_dim or e.actions.shape[1] != cfg.action_dim:
                raise ValueError(f"episode {e.index}: state/action sizes do not match the policy")
            states.append((e.states - norm.state.mean) / norm.state.std)
            if cfg.environment_state_dim:
                if e.environment_states is None or norm.environment_state is None:
                    raise ValueError(f"episode {e.index} has no environment_states")
                es = norm.environment_state
                envs.append((e.environment_states - es.mean) / es.std)
            a = (e.actions - norm.action.mean) / norm.action.std
            actions.append(np.concatenate([a, np.repeat(a[-1:], k - 1, axis=0)]))
            starts.append(offset)
            index.append(np.stack([np.full(e.length, len(starts) - 1), np.arange(e.length)], 1))
            offset += e.length + k - 1
        for cam in cfg.cameras:
            for e in episodes:
                got = e.images.get(cam.name)
                if got is None or got.shape[1:] != (cam.height, cam.width, 3):
                    raise ValueError(f"episode {e.index}: camera {cam.name!r} missing or wrong size")
        self._states = np.concatenate(states).astype(np.float32)
        self._envs = np.concatenate(envs).astype(np.float32) if envs else None
        self._actions = np.concatenate(actions).astype(np.float32)
        self._action_start = np.asarray(starts, dtype=np.int64)
        self._frame_start = np.cumsum([0] + [e.length for e in episodes[:-1]]).astype(np.int64)
        self._lengths = np.asarray([e.length for e in episodes], dtype=np.int64)
        self._images = [np.concatenate([e.images[c.name] for e in episodes]) for c in cfg.cameras]
        self.index = np.concatenate(index).astype(np.int64)  # (N, 2): episode, frame

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def batch(self, rows: npt.NDArray[np.int64], device: torch.device) -> tuple[ACTInputs, ACTTargets]:
        ep, t = self.index[rows, 0], self.index[rows, 1]
        k = self.cfg.chunk_size
        flat = self._frame_start[ep] + t
        steps = np.arange(k)
        win = self._action_start[ep][:, None] + t[:, None] + steps[None]
        pad = (t[:, None] + steps[None]) >= self._lengths[ep][:, None]
        images = None
        if self._images:
            images = torch.from_numpy(np.stack([im[flat] for im in self._images], 1)).permute(0, 1, 4, 2, 3)
            images = images.to(device)
        inputs = ACTInputs(
            state=torch.from_numpy(self._states[flat]).to(device),
            environment_state=None if self._envs is None else torch.from_numpy(self._envs[flat]).to(device),
            images=images,
        )
        targets = ACTTargets(
            actions=torch.from_numpy(self._actions[win]).to(device),
            action_is_pad=torch.from_numpy(pad).to(device),
        )
        return inputs, targets


def random_shift(images: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """DrQ's random shift: each image moves by up to ``pad`` pixels, the border replicated.

    ``images`` is (B, C, 3, H, W) uint8; the result has the same shape and dtype. Equivalent to
    replicate-padding by ``pad`` and cropping back at a random offset, done as one gather.
    """
    if pad == 0:
        return images
    b, c, ch, h, w = images.shape
    x = images.reshape(b * c, ch, h, w)
    n = x.shape[0]
    off = torch.randint(-pad, pad + 1, (n, 2), generator=gen, device=x.device)
    rows = (torch.arange(h, device=x.device)[None] + off[:, :1]).clamp_(0, h - 1)  # (N, H)
    cols = (torch.arange(w, device=x.device)[None] + off[:, 1:]).clamp_(0, w - 1)  # (N, W)
    idx = torch.arange(n, device=x.device)[:, None, None]
    shifted = x.permute(0, 2, 3, 1)[idx, rows[:, :, None], cols[:, None, :]]  # (N, H, W, 3)
    return shifted.permute(0, 3, 1, 2).reshape(b, c, ch, h, w)


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Episode indices (train, val); at least one training episode, val empty if fraction is 0."""
    order = np.random.default_rng(seed).permutation(n)
    n_val = min(n - 1, math.ceil(n * val_fraction)) if val_fraction > 0 else 0
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


@dataclass(frozen=True, slots=True)
class TrainResult:
    """What a finished run reports (also written into the manifest's provenance)."""

    out: Path
    digest: str
    steps: int
    train_minutes: float
    final_train_loss: float
    final_val_loss: float | None
    params: int


Evaluator = Callable[[ACTPolicy], float]


def _optimizer(model: ACTModel, tc: TrainConfig) -> torch.optim.AdamW:
    backbone = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    groups: list[dict[str, object]] = [{"params": rest, "lr": tc.lr}]
    if backbone:
        groups.append({"params": backbone, "lr": tc.lr_backbone})
    return torch.optim.AdamW(groups, lr=tc.lr, weight_decay=tc.weight_decay)


def _save_state(
    out: Path,
    opt: torch.optim.Optimizer,
    step: int,
    rng: np.random.Generator,
    gen: torch.Generator,
    fingerprint: str,
    elapsed_s: float,
) -> None:
    sd = opt.state_dict()
    tensors = {
        f"opt.{pid}.{key}": val.detach().cpu().contiguous()
        for pid, st in sd["state"].items()
        for key, val in st.items()
        if isinstance(val, torch.Tensor)
    }
    tensors["torch_rng"] = torch.get_rng_state()
    tensors["gen_rng"] = gen.get_state()
    meta = {
        "step": step,
        "fingerprint": fingerprint,
        "elapsed_s": elapsed_s,
        "param_groups": sd["param_groups"],
        "numpy_rng": rng.bit_generator.state,
    }
    write_dir_atomically(
        out / STATE_DIR,
        {"state.safetensors": save_safetensors(tensors), "state.json": json.dumps(meta).encode()},
    )


def _load_state(
    out: Path, opt: torch.optim.Optimizer, rng: np.random.Generator, gen: torch.Generator, fingerprint: str
) -> tuple[int, float]:
    root = out / STATE_DIR
    meta = json.loads((root / "state.json").read_text())
    if not _same_run(meta["fingerprint"], fingerprint):
        raise ValueError(f"{out}: cannot resume, the policy/training config differs from the saved run")
    tensors = load_safetensors((root / "state.safetensors").read_bytes())
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, val in tensors.items():
        if name.startswith("opt."):
            _, pid, key = name.split(".", 2)
            state.setdefault(int(pid), {})[key] = val
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    torch.set_rng_state(tensors["torch_rng"])
    gen.set_state(tensors["gen_rng"])
    rng.bit_generator.state = meta["numpy_rng"]
    return int(meta["step"]), float(meta["elapsed_s"])


# Settings a resumed run may change: the step budget, evaluation, threads, and how the result is stored.
_RESUMABLE_CHANGES = ("steps", "eval_every", "export_dtype", "num_threads")


def _fingerprint(cfg: ACTConfig, tc: TrainConfig, n_episodes: int) -> str:
    return json.dumps({"policy": cfg.to_json(), "train": asdict(tc), "episodes": n_episodes}, sort_keys=True)


def _same_run(a: str, b: str) -> bool:
    da, db = json.loads(a), json.loads(b)
    for d in (da, db):
        d["train"] = {**asdict(TrainConfig()), **d["train"]}  # runs from before a field existed
        for key in _RESUMABLE_CHANGES:
            d["train"].pop(key, None)
    return bool(da == db)


def _validation_loss(model: ACTModel, data: ChunkDataset, tc: TrainConfig, device: torch.device) -> float:
    """Mean loss over fixed batches with fixed noise: comparable across steps and runs."""
    rng = np.random.default_rng(tc.seed + 1)
    gen = torch.Generator(device=device).manual_seed(tc.seed + 1)
    was_training = model.training
    model.eval()
    total = 0.0
    with torch.no_grad():
        for _ in range(tc.val_batches):
            rows = rng.integers(0, len(data), tc.batch_size)
            inputs, targets = data.batch(rows, device)
            total += float(model.loss(inputs, targets, gen).total)
    model.train(was_training)
    return total / tc.val_batches


def train_policy(
    episodes: Sequence[Episode],
    cfg: ACTConfig,
    meta: PolicyMetadata,
    tc: TrainConfig,
    out: str | Path,
    *,
    policy_id: str,
    resume: bool = False,
    evaluator: Evaluator | None = None,
    device: str | torch.device = "cpu",
    show_progress: bool = True,
    provenance: dict[str, str | int | float] | None = None,
) -> TrainResult:
    """Train from scratch (or resume) and write the final policy into ``out``."""
    out = Path(out)
    dev = torch.device(device)
    torch.set_num_threads(tc.num_threads)
    fingerprint = _fingerprint(cfg, tc, len(episodes))
    if not resume and (out / STATE_DIR).exists():
        raise FileExistsError(f"{out} already holds a training run; pass resume=True or choose another out")
    train_ids, val_ids = split_episodes(len(episodes), tc.val_fraction, tc.seed)
    train_eps = [episodes[i] for i in train_ids]
    norm = Normalization.from_episodes(train_eps, use_environment_state=cfg.environment_state_dim > 0)
    train_data = ChunkDataset(train_eps, cfg, norm)
    val_data = ChunkDataset([episodes[i] for i in val_ids], cfg, norm) if val_ids else None

    torch.manual_seed(tc.seed)
    model = ACTModel(cfg).to(dev)
    opt = _optimizer(model, tc)
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator(device=dev).manual_seed(tc.seed)
    step, elapsed = 0, 0.0
    if resume and (out / STATE_DIR).exists():
        ckpts = sorted((out / CHECKPOINT_DIR).glob("step_*"))
        if not ckpts:
            raise FileNotFoundError(f"{out}: training state without a checkpoint")
        loaded = load_checkpoint(ckpts[-1], device=dev)
        model.load_state_dict(loaded.model.state_dict())
        step, elapsed = _load_state(out, opt, rng, gen, fingerprint)
        log.info("resumed %s at step %d", out, step)
    out.mkdir(parents=True, exist_ok=True)
    params = sum(p.numel() for p in model.parameters())
    log.info(
        "training %s: %d params, %d train / %d val episodes", policy_id, params, len(train_ids), len(val_ids)
    )

    def record(entry: dict[str, object]) -> None:
        with (out / LOG_FILE).open("a") as f:
            f.write(json.dumps(entry) + "\n")

    def save_periodic(s: int) -> None:
        save_checkpoint(out / CHECKPOINT_DIR / f"step_{s:07d}", model, norm, meta, policy_id=policy_id)
        for old in sorted((out / CHECKPOINT_DIR).glob("step_*"))[: -tc.keep_checkpoints]:
            shutil.rmtree(old)
        _save_state(out, opt, s, rng, gen, fingerprint, elapsed + time.monotonic() - t0)

    model.train()
    t0 = time.monotonic()
    running, n_running, last_train, last_val = 0.0, 0, float("nan"), None
    progress = Progress(
        TextColumn("[bold]train[/] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TimeRemainingColumn(),
        disable=not show_progress,
    )
    with progress:
        task = progress.add_task(policy_id, total=tc.steps, completed=step, loss=float("nan"))
        while step < tc.steps:
            rows = rng.integers(0, len(train_data), tc.batch_size)
            inputs, targets = train_data.batch(rows, dev)
            if tc.image_shift and inputs.images is not None:
                inputs = dataclasses.replace(inputs, images=random_shift(inputs.images, tc.image_shift, gen))
            loss = model.loss(inputs, targets, gen)
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip_norm)
            opt.step()
            step += 1
            running += float(loss.total.detach())
            n_running += 1
            if step % tc.log_every == 0 or step == tc.steps:
                last_train = running / n_running
                running, n_running = 0.0, 0
                progress.update(task, completed=step, loss=last_train)
                record({"step": step, "train_loss": last_train, "kl": float(loss.kl.detach())})
            if step % tc.checkpoint_every == 0 or step == tc.steps:
                if val_data is not None:
                    last_val = _validation_loss(model, val_data, tc, dev)
                    record({"step": step, "val_loss": last_val})
                    log.info("step %d train %.4f val %.4f", step, last_train, last_val)
                save_periodic(step)
            if evaluator is not None and tc.eval_every and step % tc.eval_every == 0:
                model.eval()
                policy = ACTPolicy(model, norm, meta, policy_id=policy_id, digest="0" * 64, device=dev)
                success = evaluator(policy)
                model.train()
                record({"step": step, "eval_success_rate": success})
                log.info("step %d closed-loop success %.2f", step, success)

    minutes = (elapsed + time.monotonic() - t0) / 60.0
    model.eval()
    prov: dict[str, str | int | float | None] = {
        "train_steps": step,
        "train_minutes": round(minutes, 2),
        "seed": tc.seed,
        "batch_size": tc.batch_size,
        "lr": tc.lr,
        "train_episodes": len(train_ids),
        "val_episodes": len(val_ids),
        "final_train_loss": None if math.isnan(last_train) else last_train,  # NaN: no step ran
        "final_val_loss": last_val,
        "params": params,
        "torch": torch.__version__,
    }
    prov.update(provenance or {})
    dtype = torch.float16 if tc.export_dtype == "float16" else torch.float32
    digest = save_checkpoint(out, model, norm, meta, policy_id=policy_id, provenance=prov, dtype=dtype)
    return TrainResult(out, digest, step, minutes, last_train, last_val, params)
