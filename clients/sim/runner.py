"""Runs sim episodes against the safeguard and records what happened at every control step."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from clients.recording import DatasetBuffer, EpisodeBuffer
from clients.sim.link import SafeguardLink
from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from rewind.sim import TaskEnv, TaskSpec
from services.common.convert import encode_observation
from services.common.tensors import TensorError, decode_tensor

KIND_ACT, KIND_RESPAWN, KIND_HOLD = (
    types_pb2.DECISION_KIND_ACT,
    types_pb2.DECISION_KIND_RESPAWN,
    types_pb2.DECISION_KIND_HOLD,
)


@dataclass(slots=True)
class EpisodeRecord:
    """Per-step record of one episode (T control steps).

    kinds: (T,) int8 decision kind per step (KIND_HOLD also when the link failed).
    tide, threshold: (T,) float64, NaN where no decision was made.
    similarities: (T, S) float32, NaN rows where no decision was made.
    tick_ms: (T,) float64 round-trip time of the Step call, NaN where none was made.
    phases: (T,) int64 task phase after the step.
    """

    seed: int
    guard: bool
    perturbation: str | None
    kinds: list[int] = field(default_factory=list)
    tide: list[float] = field(default_factory=list)
    threshold: list[float] = field(default_factory=list)
    failing: list[bool] = field(default_factory=list)
    similarities: list[list[float]] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    phases: list[int] = field(default_factory=list)
    progress_s: list[float] = field(default_factory=list)
    change: list[float] = field(default_factory=list)
    detectors: list[str] = field(default_factory=list)
    success: bool = False
    perturbed_at_step: int | None = None
    alarms: int = 0  # onsets of flagged stretches (a step flagged after one that was not)
    respawns: int = 0
    holds: int = 0
    link_failures: int = 0
    respawn_steps: list[int] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return len(self.kinds)

    def summary(self) -> dict[str, object]:
        ticks = np.asarray([t for t in self.tick_ms if t == t], dtype=np.float64)
        return {
            "seed": self.seed,
            "guard": self.guard,
            "perturbation": self.perturbation,
            "success": self.success,
            "steps": self.steps,
            "alarms": self.alarms,
            "respawns": self.respawns,
            "holds": self.holds,
            "link_failures": self.link_failures,
            "perturbed_at_step": self.perturbed_at_step,
            "respawn_steps": self.respawn_steps,
            "tick_p50_ms": float(np.percentile(ticks, 50)) if ticks.size else None,
            "tick_p99_ms": float(np.percentile(ticks, 99)) if ticks.size else None,
        }

    def arrays(self) -> dict[str, npt.NDArray[np.generic]]:
        width = max((len(s) for s in self.similarities), default=0)
        sims = np.full((self.steps, width), np.nan, dtype=np.float32)
        for i, s in enumerate(self.similarities):
            sims[i, : len(s)] = s
        return {
            "kinds": np.asarray(self.kinds, dtype=np.int8),
            "tide": np.asarray(self.tide, dtype=np.float64),
            "threshold": np.asarray(self.threshold, dtype=np.float64),
            "failing": np.asarray(self.failing, dtype=bool),
            "similarities": sims,
            "tick_ms": np.asarray(self.tick_ms, dtype=np.float64),
            "phases": np.asarray(self.phases, dtype=np.int64),
            "progress_s": np.asarray(self.progress_s, dtype=np.float64),
            "change": np.asarray(self.change, dtype=np.float64),
            # which detector fired, per step: 0 none, bit 1 change, 2 progress, 4 tide, 8 grip, 16 hold, 32 scene
            "detector_bits": np.asarray([_detector_bits(d) for d in self.detectors], dtype=np.int8),
        }

    def save(self, directory: Path, name: str) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(directory / f"{name}.npz", allow_pickle=False, **self.arrays())
        (directory / f"{name}.json").write_text(json.dumps(self.summary(), indent=2))


_DETECTOR_BITS = {"change": 1, "progress": 2, "tide": 4, "grip": 8, "hold": 16, "scene": 32}


def _detector_bits(names: str) -> int:
    return sum(_DETECTOR_BITS.get(n, 0) for n in names.split("+") if n)


@dataclass(frozen=True, slots=True)
class RunOptions:
    """cameras: the camera images to send (the policy's; the sim may render more), None: all.
    scene: the scene each step passes (StepRequest.scene) from the observation, for a session
    with scene_match_m or a scene detector (`rewind.scene.scene_points`); None passes none."""

    realtime: bool = True
    deadline_ms: int = 30
    max_steps: int | None = None
    cameras: tuple[str, ...] | None = None
    scene: Callable[[Observation], npt.NDArray[np.float32]] | None = None


StepCallback = Callable[[EpisodeRecord, types_pb2.Decision | None], None]


def policy_mismatch(spec: TaskSpec, policy: inf_pb2.PolicyInfo) -> list[str]:
    """How the sim task's observation and actions differ from what the policy reads and writes
    (empty: none). The sim renders every camera at one size, chosen from the policy."""
    obs = policy.observation_spec
    problems = []
    if tuple(obs.state_names) != tuple(spec.state_names):
        problems.append(
            f"the policy reads state {list(obs.state_names)[:4]}... ({obs.state_size} values), "
            f"task {spec.task!r} gives {list(spec.state_names)[:4]}... ({len(spec.state_names)})"
        )
    if tuple(policy.action_names) != tuple(spec.action_names):
        problems.append(
            f"the policy writes {policy.action_dim} actions, task {spec.task!r} takes {spec.action_dim}"
        )
    if obs.environment_state_size and obs.environment_state_size != spec.env_state_dim:
        problems.append(
            f"the policy reads {obs.environment_state_size} environment_state values, "
            f"task {spec.task!r} gives {spec.env_state_dim}"
        )
    wanted = {(c.name, c.height, c.width) for c in obs.cameras}
    have = {(c.name, c.height, c.width) for c in spec.cameras}
    if wanted - have:
        problems.append(
            f"the policy reads camera(s) {sorted(wanted - have)}, the sim renders {sorted(have) or 'none'}"
        )
    if abs(policy.control_hz - spec.control_hz) > 1e-6 * spec.control_hz:
        problems.append(
            f"the policy runs at {policy.control_hz:g} Hz, task {spec.task!r} at {spec.control_hz:g}"
        )
    return problems


def run_episode(
    env: TaskEnv,
    link: SafeguardLink,
    seed: int,
    *,
    guard: bool,
    options: RunOptions,
    on_step: StepCallback | None = None,
    recorder: EpisodeBuffer | None = None,
    dataset: DatasetBuffer | None = None,
) -> EpisodeRecord:
    """One episode: Step every tick and actuate the decision; HOLD (or no decision) stays put.

    recorder: also record every step in the rollout-record format (the link must have been made
    with ``include_prediction``); dataset: also keep the frames for a LeRobot dataset."""
    spec = env.spec
    period_s = 1.0 / spec.control_hz
    position_idx = np.asarray(spec.position_indices, dtype=np.intp)
    dim = spec.action_dim
    record = EpisodeRecord(
        seed=seed, guard=guard, perturbation=env.perturbation.name if env.perturbation else None
    )
    obs = env.reset(seed)
    phase = env.phase
    msg = types_pb2.Observation()
    max_steps = options.max_steps or spec.max_steps
    next_tick = time.monotonic()
    done = False
    while not done and record.steps < max_steps:
        if options.cameras is not None and set(obs.images) != set(options.cameras):
            obs = dataclasses.replace(
                obs, images={c: obs.images[c] for c in options.cameras if c in obs.images}
            )
        msg.Clear()  # encode_observation appends the images: a reused message starts empty
        encode_observation(obs, out=msg)
        t0 = time.perf_counter()
        decision = link.step(msg, options.deadline_ms, None if options.scene is None else options.scene(obs))
        tick_ms = (time.perf_counter() - t0) * 1e3
        position = obs.state[position_idx]
        action, kind = _execute(decision, position, dim)
        if recorder is not None:
            rp = recorder.policy
            pred = (
                link.prediction(rp.chunk_size, rp.action_dim, rp.feature_dim)
                if decision is not None
                else None
            )
            chunk, feature = pred if pred is not None else (None, None)
        if decision is None:
            record.link_failures += 1
        record.kinds.append(kind)
        record.tide.append(decision.tide if decision is not None else float("nan"))
        record.threshold.append(decision.threshold if decision is not None else float("nan"))
        record.failing.append(bool(decision.failing) if decision is not None else False)
        record.similarities.append(list(decision.slot_similarities) if decision is not None else [])
        record.progress_s.append(decision.progress_s if decision is not None else float("nan"))
        record.change.append(decision.change_score if decision is not None else float("nan"))
        record.detectors.append(decision.detector if decision is not None else "")
        record.tick_ms.append(tick_ms)
        # An alarm is the onset of a flagged stretch: a monitor session's stall stays flagged on
        # every step until it ends, which is one alarm, not one per step.
        failing = record.failing[-1]
        record.alarms += int(failing and not (len(record.failing) > 1 and record.failing[-2]))
        record.holds += int(kind == KIND_HOLD)
        if decision is not None and decision.HasField("respawn"):
            record.respawns += 1
            record.respawn_steps.append(record.steps - 1)
        if dataset is not None:
            dataset.add(obs, action, phase)
        obs, _reward, terminated, truncated, info = env.step(action)
        phase = info.phase
        if recorder is not None:
            recorder.add(chunk=chunk, feature=feature, action=action, position=position, phase=info.phase)
        record.phases.append(info.phase)
        record.success = info.success
        record.perturbed_at_step = info.perturbed_at_step
        done = terminated or truncated
        if on_step is not None:
            on_step(record, decision)
        if options.realtime:
            next_tick += period_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()
    return record


def _execute(
    decision: types_pb2.Decision | None, position: npt.NDArray[np.float32], dim: int
) -> tuple[npt.NDArray[np.float32], int]:
    """The action to execute now and the kind to record.

    ACT and RESPAWN both carry this step's joint command in ``decision.action`` (during a respawn
    the safeguard streams one trajectory row per step), so the client needs no plan of its own
    and has nothing stale to replay. position: (D,) measured joint position, the hold target
    whenever the decision is missing or unusable.
    """
    hold = np.array(position, dtype=np.float32)
    if decision is None or decision.kind not in (KIND_ACT, KIND_RESPAWN):
        return hold, KIND_HOLD
    try:
        action = decode_tensor(decision.action, name="action", dtype=np.float32, shape=(dim,))
    except TensorError:
        return hold, KIND_HOLD
    return np.array(action), int(decision.kind)
