"""Monitor-mode episodes recorded by a client, in the rollout-record format calibration reads.

A client that runs its policy under a monitor-mode session sees, every step, what the plain
policy does: the safeguard executes ACT's temporal ensemble and never intervenes. With
``include_prediction`` each Step also returns the chunk and feature the decision came from, so
the client can write the same record `rewind rollout` writes in sim (`rewind.policies.rollout`)
and `rewind calibrate --rollouts DIR` reads it unchanged. A step whose decision did not arrive
(a missed deadline, a lost link) has no prediction: it is recorded with ``queried`` False and
calibration leaves such episodes out. Episodes are written unlabelled unless a label is known;
`rewind label DIR` labels them later. `DatasetBuffer` keeps the same episode's observations for
a LeRobot v3 dataset as well.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from rewind.data.episode import Episode
from rewind.observation import Observation
from rewind.policies.rollout import ExecutionMode, RolloutMeta, RolloutRecord, write_rollout

if TYPE_CHECKING:
    from rewind.data.lerobot import LeRobotWriter

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class RecordedPolicy:
    """What a record pins about the policy: K, D, d and its identity."""

    policy_id: str
    digest: str
    chunk_size: int
    action_dim: int
    feature_dim: int
    control_hz: float


class EpisodeBuffer:
    """The steps of one episode, appended in order, then written as one rollout record."""

    def __init__(self, policy: RecordedPolicy) -> None:
        self.policy = policy
        self._chunks: list[F32] = []
        self._features: list[F32] = []
        self._actions: list[F32] = []
        self._positions: list[F32] = []
        self._phases: list[int] = []
        self._queried: list[bool] = []

    @property
    def steps(self) -> int:
        return len(self._actions)

    @property
    def missing_predictions(self) -> int:
        return self._queried.count(False)

    def add(
        self,
        *,
        chunk: F32 | None,
        feature: F32 | None,
        action: F32,
        position: F32,
        phase: int = -1,
    ) -> None:
        """One step. chunk: (K, D) and feature: (d,) the policy returned (None: not queried);
        action: (D,) executed; position: (D,) measured, in the action layout."""
        p = self.policy
        queried = chunk is not None and feature is not None
        if chunk is not None and feature is not None:
            if chunk.shape != (p.chunk_size, p.action_dim) or feature.shape != (p.feature_dim,):
                raise ValueError(
                    f"prediction of shape {chunk.shape}/{feature.shape}, the policy's is "
                    f"({p.chunk_size}, {p.action_dim})/({p.feature_dim},)"
                )
            self._chunks.append(np.asarray(chunk, np.float32))
            self._features.append(np.asarray(feature, np.float32))
        else:
            self._chunks.append(np.zeros((p.chunk_size, p.action_dim), np.float32))
            last = self._features[-1] if self._features else np.zeros(p.feature_dim, np.float32)
            self._features.append(last)
        if action.shape != (p.action_dim,) or position.shape != (p.action_dim,):
            raise ValueError(f"action and position must be ({p.action_dim},)")
        self._actions.append(np.asarray(action, np.float32))
        self._positions.append(np.asarray(position, np.float32))
        self._phases.append(int(phase))
        self._queried.append(queried)

    def record(self, *, episode_index: int, task: str, seed: int, success: bool | None) -> RolloutRecord:
        """The episode as a rollout record; ``success`` None leaves it unlabelled."""
        p = self.policy
        t = self.steps
        meta = RolloutMeta(
            episode_index=episode_index,
            task=task,
            seed=seed,
            success=bool(success),
            policy_id=p.policy_id,
            policy_digest=p.digest,
            mode=ExecutionMode.ENSEMBLE,
            n_execute=1,
            control_hz=p.control_hz,
            steps=t,
            labelled=success is not None,
        )

        def stack(rows: list[F32], shape: tuple[int, ...]) -> F32:
            return np.stack(rows).astype(np.float32) if rows else np.zeros((0, *shape), np.float32)

        return RolloutRecord(
            meta=meta,
            chunks=stack(self._chunks, (p.chunk_size, p.action_dim)),
            features=stack(self._features, (p.feature_dim,)),
            actions=stack(self._actions, (p.action_dim,)),
            positions=stack(self._positions, (p.action_dim,)),
            phases=np.asarray(self._phases, dtype=np.int64),
            queried=np.asarray(self._queried, dtype=np.bool_),
        )


def next_episode_index(directory: Path) -> int:
    """The first index after every episode already in ``directory`` (a new run appends)."""
    indices = (
        [
            int(p.stem.split("_")[1])
            for p in directory.glob("episode_*.npz")
            if p.stem.split("_")[1].isdigit() and len(p.stem.split("_")[1]) == 6
        ]
        if directory.is_dir()
        else []
    )
    return max(indices, default=-1) + 1


def save_episode(
    directory: Path, buffer: EpisodeBuffer, *, episode_index: int, task: str, seed: int, success: bool | None
) -> RolloutRecord:
    record = buffer.record(episode_index=episode_index, task=task, seed=seed, success=success)
    write_rollout(directory, record)
    return record


class DatasetBuffer:
    """The frames of one episode for a LeRobot v3 dataset (`rewind.data.lerobot`): frame t holds
    the observation sent at step t and the action executed from it (LeRobot's convention), the
    phase the task was in when it was observed, and only the cameras the policy reads.

    cameras: the camera names every frame must have; a step whose observation lacks one (a
    stalled camera) is left out of the dataset (``skipped``), not stored with a hole.
    """

    def __init__(self, cameras: tuple[str, ...] = ()) -> None:
        self.cameras = cameras
        self.states: list[F32] = []
        self.environment_states: list[F32] = []
        self.images: dict[str, list[npt.NDArray[np.uint8]]] = {c: [] for c in cameras}
        self.actions: list[F32] = []
        self.phases: list[int] = []
        self.skipped = 0

    def add(self, observation: Observation, action: F32, phase: int) -> None:
        if any(c not in observation.images for c in self.cameras):
            self.skipped += 1
            return
        self.states.append(np.asarray(observation.state, np.float32))
        if observation.environment_state is not None:
            self.environment_states.append(np.asarray(observation.environment_state, np.float32))
        for name in self.cameras:
            self.images[name].append(observation.images[name])
        self.actions.append(np.asarray(action, np.float32))
        self.phases.append(int(phase))

    def episode(self, *, index: int, task: str, fps: float, success: bool | None) -> Episode:
        if not self.actions:
            raise ValueError("an episode needs at least one frame")
        env = self.environment_states
        return Episode(
            index=index,
            task=task,
            fps=fps,
            states=np.stack(self.states),
            actions=np.stack(self.actions),
            environment_states=np.stack(env) if len(env) == len(self.actions) else None,
            images={k: np.stack(v) for k, v in self.images.items()},
            phases=np.asarray(self.phases, dtype=np.int64),
            success=success,
        )


def finish_dataset(writer: LeRobotWriter) -> None:
    """Publish the episodes written so far (an interrupted run keeps them); none: drop the files."""
    if writer.num_episodes > 0:
        writer.close()
    else:
        writer.abort()
