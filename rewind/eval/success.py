"""The success table: the plain policy versus the same policy under `SafeguardSession`.

In-process (no gRPC: the servers only move these same calls over the wire). Per episode and
seed, both arms start from the same initial scene (and, under perturbation, the same seeded
disturbance draw). The plain arm is ACT with temporal ensembling (`rewind.policies.rollout`);
the Rewind-IL arm queries the policy whenever the session needs a chunk and executes the
session's decision (ACT: the ensembled action; RESPAWN: a trajectory row; HOLD: the held pose).
An episode succeeds when the task's success predicate holds before the step limit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rewind.conformal import Calibration
from rewind.ensembler import TemporalEnsembler
from rewind.eval.metrics import wilson_interval
from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy
from rewind.policies.rollout import RolloutEnv, run_episode
from rewind.safeguard import (
    DecisionKind,
    SafeguardConfig,
    SafeguardSession,
    plan_trajectory,
    respawn_step_limits,
)
from rewind.templates import CheckpointDB

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SafeguardEpisode:
    """One safeguarded episode.

    tide: (T,) the alarmed statistic per step (NaN where undefined or not computed).
    threshold: (T,) the threshold in force. similarities: (T, S) cosine similarity per slot.
    kinds: (T,) int8 DecisionKind per step. respawn_steps: steps where a respawn started, with
    the target slot name of each and the detectors that fired it. first_alarm: the first step any
    detector fired (None if none did).
    """

    seed: int
    success: bool
    steps: int
    perturbation_step: int | None
    tide: F64
    threshold: F64
    similarities: F32
    kinds: npt.NDArray[np.int8]
    respawn_steps: tuple[int, ...]
    respawn_targets: tuple[str, ...]
    respawn_detectors: tuple[str, ...] = ()
    first_alarm: int | None = None

    @property
    def respawns(self) -> int:
        return len(self.respawn_steps)

    @property
    def held(self) -> bool:
        return bool((self.kinds == DecisionKind.HOLD).any())


def run_safeguarded(
    env: RolloutEnv,
    policy: ChunkPolicy,
    session: SafeguardSession,
    *,
    seed: int,
    max_steps: int,
    scene: Callable[[Observation], F32] | None = None,
) -> SafeguardEpisode:
    """One safeguarded episode. scene: the observation's scene vector to pass to the session
    every step (``scene_points``; read only with ``scene_match_m`` set); None passes none."""
    spec = policy.spec
    pos_idx = np.asarray(spec.position_indices)
    s = session.n_slots
    tide = np.full(max_steps, np.nan)
    thr = np.full(max_steps, np.nan)
    sims = np.full((max_steps, s), np.nan, np.float32)
    kinds = np.zeros(max_steps, np.int8)
    starts: list[int] = []
    targets: list[str] = []
    fired_by: list[str] = []
    first_alarm: int | None = None
    policy.reset()
    session.reset_episode()
    obs = env.reset(seed)
    success = False
    perturbation_step: int | None = None
    t = 0
    while t < max_steps:
        position = obs.state[pos_idx].astype(np.float32)
        chunk = feature = None
        if session.needs_chunk or session.wants_feature:  # features during trajectories too
            chunk, feature = policy.predict_chunk(obs)
        if scene is None:
            d = session.step(chunk, feature, position)
        else:
            d = session.step(chunk, feature, position, scene=scene(obs))
        tide[t], thr[t], kinds[t] = d.tide, d.threshold, int(d.kind)
        if d.similarities.size:
            sims[t] = d.similarities
        if d.failing and first_alarm is None:
            first_alarm = t
        if d.respawn is not None:
            starts.append(t)
            targets.append(d.respawn.slot_name)
            fired_by.append(d.detector)
        obs, _, terminated, truncated, info = env.step(d.action.astype(np.float32))
        success = bool(getattr(info, "success", False))
        if perturbation_step is None:
            perturbation_step = getattr(info, "perturbed_at_step", None)
        t += 1
        if terminated or truncated:
            break
    return SafeguardEpisode(
        seed=seed,
        success=success,
        steps=t,
        perturbation_step=perturbation_step,
        tide=tide[:t],
        threshold=thr[:t],
        similarities=sims[:t],
        kinds=kinds[:t],
        respawn_steps=tuple(starts),
        respawn_targets=tuple(targets),
        respawn_detectors=tuple(fired_by),
        first_alarm=first_alarm,
    )


def run_oracle_respawn(
    env: RolloutEnv,
    policy: ChunkPolicy,
    config: SafeguardConfig,
    *,
    seed: int,
    max_steps: int,
    delay_steps: int,
) -> tuple[bool, bool]:
    """The recovery half of Rewind-IL alone: an oracle that knows when the perturbation fired.

    The plain policy runs with temporal ensembling; ``delay_steps`` after the sim reports the
    perturbation, the arm returns to the episode's start pose along the session's speed-limited
    trajectory (``plan_trajectory``, then the config's settle rows), the stale plan is dropped and the policy resumes, as a
    start-pose respawn of `SafeguardSession` does. Returns (success, respawned). An upper bound
    on what a detector can buy with start-pose respawns: it separates "the detector did not
    fire" from "the respawn did not help".
    """
    spec = policy.spec
    pos_idx = np.asarray(spec.position_indices)
    max_step = respawn_step_limits(config, spec.action_size)
    agg = TemporalEnsembler(spec.chunk_size, spec.action_size)
    policy.reset()
    obs = env.reset(seed)
    start = obs.state[pos_idx].astype(np.float32)
    trajectory: list[F32] = []
    fired_at: int | None = None
    respawned = success = False
    for t in range(max_steps):
        position = obs.state[pos_idx].astype(np.float32)
        if fired_at is not None and not respawned and t >= fired_at + delay_steps:
            trajectory = list(plan_trajectory(position, start, max_step)) + [start] * config.settle_steps
            respawned = True
        if trajectory:
            action = trajectory.pop(0)
            if not trajectory:  # arrived: the plan that led to the failure is stale
                agg.reset()
                policy.reset()
        else:
            chunk, _ = policy.predict_chunk(obs)
            action = agg.update(chunk)
        obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
        success = bool(getattr(info, "success", False))
        if fired_at is None:
            fired_at = getattr(info, "perturbed_at_step", None)
        if terminated or truncated:
            break
    return success, respawned


def median_alarm_delay_s(episodes: Sequence[SafeguardEpisode], control_hz: float) -> float | None:
    """Median seconds from the perturbation to the first alarm at or after it, over the episodes
    with such an alarm (None when there is none)."""
    delays = [
        (e.first_alarm - e.perturbation_step) / control_hz
        for e in episodes
        if e.perturbation_step is not None
        and e.first_alarm is not None
        and e.first_alarm >= e.perturbation_step
    ]
    return float(np.median(delays)) if delays else None


@dataclass(frozen=True, slots=True)
class Rate:
    """A success rate over n episodes with its 95% Wilson interval."""

    successes: int
    n: int

    def __post_init__(self) -> None:
        if self.n < 1 or not 0 <= self.successes <= self.n:
            raise ValueError("need n >= 1 and 0 <= successes <= n")

    @property
    def rate(self) -> float:
        return self.successes / self.n

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    def to_dict(self) -> dict[str, float | int]:
        return {"success_rate": self.rate, "n": self.n}


def baseline_episodes(
    env: RolloutEnv, policy: ChunkPolicy, task: str, seeds: Sequence[int], *, max_steps: int
) -> list[bool]:
    """Plain policy (temporal ensembling) success per seed."""
    return [
        run_episode(env, policy, seed=s, episode_index=i, task=task, max_steps=max_steps).meta.success
        for i, s in enumerate(seeds)
    ]


def make_session(
    policy: ChunkPolicy, calibration: Calibration, db: CheckpointDB | None, config: SafeguardConfig
) -> SafeguardSession:
    """A session for this policy; refuses a calibration or DB pinned to another policy."""
    digest = policy.spec.digest
    if calibration.policy_digest != digest:
        raise ValueError("calibration was computed for another policy")
    if db is not None and db.policy_digest != digest:
        raise ValueError("checkpoint DB was built for another policy")
    return SafeguardSession(config, calibration, db)
