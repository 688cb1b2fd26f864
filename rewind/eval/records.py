"""Rollout sets for the evaluation tables: generated once, cached on disk, reused by seed.

Every table is computed from plain-policy rollout records (`rewind.policies.rollout`) or from
safeguarded episodes (`rewind.eval.success`). Rollouts are cached in a work directory keyed by
policy digest, perturbation and seed, so re-running a command (or running a second one on the
same sets) does not re-simulate, and a changed policy never silently reuses stale records.

Seed ranges (disjoint, and far from the demonstration seeds):

    CALIBRATION_SEEDS  300_000 + i   held-out successful rollouts for the thresholds
    FIT_SEEDS          400_000 + i   nominal successes for the baselines (``--fit-source rollouts``)
    TEST_SEEDS         100_000 + i   the detection test set and the success table
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from rewind.detectors import SuiteRecord
from rewind.policies.base import ChunkPolicy
from rewind.policies.rollout import ExecutionMode, RolloutRecord, read_rollout, run_episode, write_rollout
from rewind.tide import TideSettings, tide_series

F32 = npt.NDArray[np.float32]

TEST_SEEDS = 100_000
CALIBRATION_SEEDS = 300_000
FIT_SEEDS = 400_000


@dataclass(frozen=True, slots=True)
class RolloutSet:
    """Where one set of rollouts lives: ``root/<digest[:12]>/<perturbation or none>/<name>``."""

    root: Path
    digest: str
    perturbation: str | None
    name: str

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"bad rollout set name {self.name!r}")

    @property
    def directory(self) -> Path:
        return self.root / self.digest[:12] / (self.perturbation or "none") / self.name


def make_env_for(task: str, policy: ChunkPolicy, perturbation: str | None):  # type: ignore[no-untyped-def]
    """The sim env the policy was trained for (cameras only when it reads images)."""
    from rewind.sim.env import make_env

    spec = policy.spec
    cams = spec.cameras
    image_size = (cams[0].height, cams[0].width) if cams else (96, 128)
    env = make_env(task, cameras=bool(cams), image_size=image_size, perturbation=perturbation)
    if tuple(env.spec.state_names) != spec.state_names or tuple(env.spec.action_names) != spec.action_names:
        env.close()
        raise ValueError(f"policy {spec.policy_id} was not trained on task {task!r}")
    return env


def suite_record(
    record: RolloutRecord, tide: TideSettings, scene: tuple[Sequence[str], str] | None = None
) -> SuiteRecord:
    """What the detector suite scores of one plain rollout (`rewind.detectors.SuiteRecord`): its
    TIDE series under ``tide`` (`rewind.tide.TideSettings`), features, positions and actions,
    and, with ``scene`` (the environment state's names, the frame) and a record that kept its
    environment states, the scenes a step would have passed (`rewind.scene.scenes_of_states`)."""
    from rewind.scene import scenes_of_states

    env = record.environment_states
    scenes = None if scene is None or env is None else scenes_of_states(env, scene[0], scene[1])
    return SuiteRecord(
        tide_series(record.chunks, tide), record.features, record.positions, record.actions, scenes
    )


def _cached(
    directory: Path, index: int, seed: int, digest: str, environment: bool = False
) -> RolloutRecord | None:
    """The cached record of this seed and policy; None where there is none (or, with
    ``environment``, one written before records kept the environment state: simulated again)."""
    npz = directory / f"episode_{index:06d}.npz"
    meta = npz.with_suffix(".json")
    if not (npz.exists() and meta.exists()):
        return None
    doc = json.loads(meta.read_text())
    if doc.get("seed") != seed or doc.get("policy_digest") != digest or doc.get("mode") != "ensemble":
        return None
    rec = read_rollout(npz)
    if environment and rec.environment_states is None:
        return None
    return rec


def rollouts(
    policy: ChunkPolicy,
    task: str,
    where: RolloutSet,
    seeds: Sequence[int],
    *,
    progress: Callable[[RolloutRecord], None] | None = None,
    environment: bool = False,
) -> list[RolloutRecord]:
    """Plain-policy rollouts (temporal ensembling) for ``seeds``, from the cache or simulated.
    environment: the records must hold the environment state (the scene detector's input)."""
    out: list[RolloutRecord] = []
    env = None
    try:
        for i, seed in enumerate(seeds):
            rec = _cached(where.directory, i, seed, policy.spec.digest, environment)
            if rec is None:
                if env is None:
                    env = make_env_for(task, policy, where.perturbation)
                rec = run_episode(
                    env,
                    policy,
                    seed=seed,
                    episode_index=i,
                    task=task,
                    max_steps=env.spec.max_steps,
                    mode=ExecutionMode.ENSEMBLE,
                )
                write_rollout(where.directory, rec)
            out.append(rec)
            if progress is not None:
                progress(rec)
    finally:
        if env is not None:
            env.close()
    return out


def successful_rollouts(
    policy: ChunkPolicy,
    task: str,
    where: RolloutSet,
    *,
    seed_start: int,
    n_success: int,
    max_tries: int,
    environment: bool = False,
) -> list[RolloutRecord]:
    """Roll out seeds seed_start, seed_start + 1, ... until ``n_success`` succeed (or max_tries).

    The calibration set must hold successes only (the paper: no failure data); failures met on
    the way are simply skipped, so the set is the first n successes in seed order.
    environment: as for `rollouts`.
    """
    ok: list[RolloutRecord] = []
    env = None
    try:
        for i in range(max_tries):
            if len(ok) >= n_success:
                break
            seed = seed_start + i
            rec = _cached(where.directory, i, seed, policy.spec.digest, environment)
            if rec is None:
                if env is None:
                    env = make_env_for(task, policy, where.perturbation)
                rec = run_episode(
                    env, policy, seed=seed, episode_index=i, task=task, max_steps=env.spec.max_steps
                )
                write_rollout(where.directory, rec)
            if rec.meta.success:
                ok.append(rec)
    finally:
        if env is not None:
            env.close()
    if len(ok) < n_success:
        raise RuntimeError(
            f"only {len(ok)} of {n_success} successes in {max_tries} tries ({where.directory})"
        )
    return ok


def demonstration_features(policy: ChunkPolicy, dataset: Path, *, batch: int = 256) -> list[F32]:
    """Every frame of every demonstration through the policy encoder: one (T_e, d) array per episode.

    The baselines' "nominal data" (FAIL-Detect fits on the training set's embeddings).
    """
    from rewind.data.lerobot import read_dataset
    from rewind.policies.features import frame_features

    ds = read_dataset(dataset)
    out: list[F32] = []
    for i in range(ds.num_episodes):
        e = ds.episode(i)
        out.append(frame_features(policy, e, range(e.length), batch=batch).astype(np.float32))
    return out
