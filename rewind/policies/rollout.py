"""Plain-policy rollouts (no safeguard) and their on-disk record format.

Torch-free: calibration, checkpoint-DB building and evaluation read records with numpy only.

Record format, one pair of files per episode in a rollout directory:

    episode_000007.npz   numpy ``savez`` (read with allow_pickle=False), arrays:
        chunks     (T, K, D) float32  chunk predicted at step t, real action units
                                      (zeros where ``queried`` is False)
        features   (T, d)    float32  encoder feature from the same forward pass (the last
                                      queried one where ``queried`` is False)
        actions    (T, D)    float32  action executed at step t
        positions  (T, D)    float32  observation.state[position_indices] at step t
        phases     (T,)      int64    task phase label at step t (info.phase; -1 unknown)
        queried    (T,)      bool     the policy was queried at t (always True with ensembling)
        environment_states (T, E) float32, optional: observation.environment_state at step t
                                      (the sim's object state), where the observation had one;
                                      records written before it was kept have none
    episode_000007.json  {"format": "rewind-rollout", "format_version": 1, "episode_index",
        "task", "seed", "success", "policy_id", "policy_digest", "mode" ("ensemble" | "chunked"),
        "n_execute", "control_hz", "perturbation_step" (int or null), "steps"}

``success`` is null in an episode recorded on a robot (or a sim client) that nobody has labelled
yet (`rewind label`); such a record reads as ``labelled=False, success=False``, so a reader that
only asks for successes never takes it for one.
"""

from __future__ import annotations

import enum
import json
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from rewind.ensembler import ActionQueue, TemporalEnsembler
from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy

FORMAT = "rewind-rollout"
FORMAT_VERSION = 1
_NAME = re.compile(r"^episode_(\d{6})\.npz$")
F32 = npt.NDArray[np.float32]


class ExecutionMode(enum.StrEnum):
    """ENSEMBLE: query every step, execute ACT's temporal ensemble (what TIDE needs).
    CHUNKED: query every ``n_execute`` steps and execute the chunk open-loop."""

    ENSEMBLE = "ensemble"
    CHUNKED = "chunked"


@dataclass(frozen=True, slots=True)
class RolloutMeta:
    episode_index: int
    task: str
    seed: int
    success: bool
    policy_id: str
    policy_digest: str
    mode: ExecutionMode
    n_execute: int
    control_hz: float
    steps: int
    perturbation_step: int | None = None
    labelled: bool = True  # False: success is unknown until someone labels the episode

    def __post_init__(self) -> None:
        if not self.labelled and self.success:
            raise ValueError("an unlabelled episode cannot be a success")

    def to_json(self) -> dict[str, object]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "episode_index": self.episode_index,
            "task": self.task,
            "seed": self.seed,
            "success": self.success if self.labelled else None,
            "policy_id": self.policy_id,
            "policy_digest": self.policy_digest,
            "mode": self.mode.value,
            "n_execute": self.n_execute,
            "control_hz": self.control_hz,
            "steps": self.steps,
            "perturbation_step": self.perturbation_step,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RolloutMeta:
        if data.get("format") != FORMAT or data.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"not a {FORMAT} v{FORMAT_VERSION} record")
        ps = data.get("perturbation_step")
        success = data["success"]
        if success is not None and not isinstance(success, bool):
            raise ValueError(f"success must be true, false or null, got {success!r}")
        return cls(
            episode_index=int(data["episode_index"]),
            task=str(data["task"]),
            seed=int(data["seed"]),
            success=bool(success),
            labelled=success is not None,
            policy_id=str(data["policy_id"]),
            policy_digest=str(data["policy_digest"]),
            mode=ExecutionMode(data["mode"]),
            n_execute=int(data["n_execute"]),
            control_hz=float(data["control_hz"]),
            steps=int(data["steps"]),
            perturbation_step=None if ps is None else int(ps),
        )


@dataclass(frozen=True, slots=True)
class RolloutRecord:
    """One rollout (shapes in the module docstring)."""

    meta: RolloutMeta
    chunks: F32
    features: F32
    actions: F32
    positions: F32
    phases: npt.NDArray[np.int64]
    queried: npt.NDArray[np.bool_]
    environment_states: F32 | None = None

    def __post_init__(self) -> None:
        t = self.meta.steps
        if self.chunks.ndim != 3 or self.chunks.shape[0] != t:
            raise ValueError(f"chunks must be (T={t}, K, D), got {self.chunks.shape}")
        d = self.chunks.shape[2]
        if self.actions.shape != (t, d) or self.positions.shape != (t, d):
            raise ValueError("actions and positions must be (T, D)")
        if self.features.ndim != 2 or self.features.shape[0] != t:
            raise ValueError("features must be (T, d)")
        if self.phases.shape != (t,) or self.queried.shape != (t,):
            raise ValueError("phases and queried must be (T,)")
        e = self.environment_states
        if e is not None and (e.ndim != 2 or e.shape[0] != t):
            raise ValueError(f"environment_states must be (T={t}, E), got {e.shape}")


def record_paths(directory: Path, index: int) -> tuple[Path, Path]:
    return directory / f"episode_{index:06d}.npz", directory / f"episode_{index:06d}.json"


def write_rollout(directory: str | Path, record: RolloutRecord) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    npz, meta = record_paths(directory, record.meta.episode_index)
    arrays: dict[str, npt.NDArray[np.generic]] = {
        "chunks": record.chunks.astype(np.float32, copy=False),
        "features": record.features.astype(np.float32, copy=False),
        "actions": record.actions.astype(np.float32, copy=False),
        "positions": record.positions.astype(np.float32, copy=False),
        "phases": record.phases.astype(np.int64, copy=False),
        "queried": record.queried.astype(np.bool_, copy=False),
    }
    if record.environment_states is not None:
        arrays["environment_states"] = record.environment_states.astype(np.float32, copy=False)
    with npz.open("wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    meta.write_text(json.dumps(record.meta.to_json(), indent=2) + "\n")


def clear_rollouts(directory: str | Path) -> int:
    """Remove the rollout records (and summary) in ``directory``; returns how many records went.

    A directory holds one run: records left from a longer earlier run would otherwise mix in.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    removed = 0
    for npz in [p for p in directory.iterdir() if _NAME.match(p.name)]:
        npz.unlink()
        npz.with_suffix(".json").unlink(missing_ok=True)
        removed += 1
    (directory / "summary.json").unlink(missing_ok=True)
    return removed


def read_rollout(npz_path: str | Path) -> RolloutRecord:
    """Read one record (raises ValueError on a malformed one; never unpickles)."""
    npz_path = Path(npz_path)
    meta = RolloutMeta.from_json(json.loads(npz_path.with_suffix(".json").read_text()))
    with np.load(npz_path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in ("chunks", "features", "actions", "positions", "phases", "queried")}
        env = z["environment_states"] if "environment_states" in z.files else None
    return RolloutRecord(meta=meta, **arrays, environment_states=env)


def read_rollouts(directory: str | Path) -> Iterator[RolloutRecord]:
    """Every record of a rollout directory, in episode order."""
    paths = sorted(p for p in Path(directory).iterdir() if _NAME.match(p.name))
    if not paths:
        raise FileNotFoundError(f"{directory}: no rollout records (episode_XXXXXX.npz)")
    for p in paths:
        yield read_rollout(p)


class StepInfo(Protocol):
    phase: int
    success: bool


class RolloutEnv(Protocol):
    """What a rollout needs from an environment (``rewind.sim`` environments satisfy it)."""

    def reset(self, seed: int) -> Observation: ...

    def step(self, action: F32) -> tuple[Observation, float, bool, bool, Any]: ...


def run_episode(
    env: RolloutEnv,
    policy: ChunkPolicy,
    *,
    seed: int,
    episode_index: int,
    task: str,
    max_steps: int,
    mode: ExecutionMode = ExecutionMode.ENSEMBLE,
    n_execute: int = 1,
    on_step: Callable[[int, Observation], Observation] | None = None,
) -> RolloutRecord:
    """Run the plain policy for one episode and record every step.

    on_step(t, obs) may replace the observation before the policy sees it (a test hook; the
    sim's own perturbations report their step through ``info.perturbed_at_step``).
    The episode ends when the environment terminates or truncates, or after ``max_steps``.
    """
    spec = policy.spec
    k, d = spec.chunk_size, spec.action_size
    if mode is ExecutionMode.ENSEMBLE:
        agg: TemporalEnsembler | ActionQueue = TemporalEnsembler(k, d)
    else:
        agg = ActionQueue(k, d, n_execute)
    pos_idx = np.asarray(spec.position_indices)
    chunks = np.zeros((max_steps, k, d), np.float32)
    feats = np.zeros((max_steps, spec.feature_dim), np.float32)
    actions = np.zeros((max_steps, d), np.float32)
    positions = np.zeros((max_steps, d), np.float32)
    phases = np.full(max_steps, -1, np.int64)
    queried = np.zeros(max_steps, np.bool_)
    policy.reset()
    obs = env.reset(seed)
    env_states = (
        None
        if obs.environment_state is None
        else np.zeros((max_steps, obs.environment_state.size), np.float32)
    )
    success = False
    perturbation_step: int | None = None
    t = 0
    while t < max_steps:
        if on_step is not None:
            obs = on_step(t, obs)
        positions[t] = obs.state[pos_idx]
        if env_states is not None and obs.environment_state is not None:
            env_states[t] = obs.environment_state
        if isinstance(agg, TemporalEnsembler) or agg.needs_chunk:
            chunk, feature = policy.predict_chunk(obs)
            chunks[t], feats[t], queried[t] = chunk, feature, True
            action = agg.update(chunk)
        else:
            action = agg.pop()
            feats[t] = feats[t - 1]
        actions[t] = action
        obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
        phases[t] = int(getattr(info, "phase", -1))
        success = bool(getattr(info, "success", False))
        perturbation_step = (
            getattr(info, "perturbed_at_step", None) if perturbation_step is None else perturbation_step
        )
        t += 1
        if terminated or truncated:
            break
    meta = RolloutMeta(
        episode_index=episode_index,
        task=task,
        seed=seed,
        success=success,
        policy_id=spec.policy_id,
        policy_digest=spec.digest,
        mode=mode,
        n_execute=n_execute,
        control_hz=spec.control_hz,
        steps=t,
        perturbation_step=perturbation_step,
    )
    return RolloutRecord(
        meta, chunks[:t], feats[:t], actions[:t], positions[:t], phases[:t], queried[:t],
        None if env_states is None else env_states[:t],
    )  # fmt: skip
