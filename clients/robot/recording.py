"""The robot client's ``--record``: every control step of a monitor-mode episode into a rollout
record (`clients.recording`), and the operator's success/failure label at its end."""

from __future__ import annotations

import logging
from typing import TextIO

import numpy as np

from clients.recording import DatasetBuffer, EpisodeBuffer, RecordedPolicy
from clients.robot.control import TickReport
from clients.robot.mapping import PolicyInputs

log = logging.getLogger(__name__)

ANSWERS = {"s": True, "success": True, "f": False, "failure": False, "": None, "u": None}


def recorded_policy(policy: PolicyInputs) -> RecordedPolicy:
    return RecordedPolicy(
        policy_id=policy.policy_id,
        digest=policy.digest,
        chunk_size=policy.chunk_size,
        action_dim=policy.action_dim,
        feature_dim=policy.feature_dim,
        control_hz=policy.control_hz,
    )


class TickRecorder:
    """An ``on_tick`` hook: each tick that sent an observation becomes one recorded step.

    The executed action is what was commanded to the arms (the policy's action, or the hold
    target), the position is the measured one in the action layout (6 joints + gripper per arm).
    Ticks that sent no observation (stale feedback, an arm fault, an e-stop) are not steps of the
    safeguard's session and are not recorded.
    """

    def __init__(self, buffer: EpisodeBuffer, n_arms: int, frames: DatasetBuffer | None = None) -> None:
        """frames: also keep each step's observation and action for a LeRobot dataset."""
        self.buffer = buffer
        self.frames = frames
        self._n_arms = n_arms
        self.skipped = 0

    def __call__(self, report: TickReport) -> None:
        if report.step_index is None:
            return
        if len(report.commands) != self._n_arms or len(report.feedback) != self._n_arms:
            self.skipped += 1  # an arm could not be commanded: no executed action to record
            return
        action = np.concatenate([np.append(c.joints_rad, c.gripper_m) for c in report.commands])
        position = np.concatenate([np.append(f.positions_rad, f.gripper_m) for f in report.feedback])
        d = report.decision
        self.buffer.add(
            chunk=None if d is None else d.chunk,
            feature=None if d is None else d.feature,
            action=action.astype(np.float32),
            position=position.astype(np.float32),
        )
        if self.frames is not None and report.observation is not None:
            self.frames.add(report.observation, action.astype(np.float32), -1)


class LabelPrompt:
    """Asks the operator for an episode's label on ``out``, reads one line from ``stdin``.

    "s"/"success" and "f"/"failure" label it, an empty line (or "u") leaves it unlabelled for
    `rewind label`, "q" leaves it unlabelled and ends the run; so does the end of the input.
    """

    def __init__(self, stdin: TextIO, out: TextIO) -> None:
        self._in = stdin
        self._out = out
        self.quit = False

    def __call__(self, episode: int, steps: int) -> bool | None:
        while True:
            self._out.write(
                f"episode {episode} ({steps} steps): [s]uccess, [f]ailure, Enter: leave unlabelled, [q]uit? "
            )
            self._out.flush()
            line = self._in.readline()
            if not line:
                self.quit = True
                return None
            answer = line.strip().lower()
            if answer in ("q", "quit"):
                self.quit = True
                return None
            if answer in ANSWERS:
                return ANSWERS[answer]
            self._out.write(f"not an answer: {answer!r}\n")
