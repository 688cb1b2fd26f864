"""The online safeguard loop (paper Algorithm 1, and the product default) as one serializable
session per episode.

Per control step: TIDE between the fresh chunk and the plan (before the update), the chunk is
folded into the plan, the slot tracker records the step's feature and executed action, and the
detectors of the calibration (`rewind.detectors`: TIDE, the progress clock, the sudden-change
score) are checked against their thresholds. On an alarm the session respawns: it picks a
target (``respawn_target``: the paper's latest peaked slot, or the recovery ladder of valid,
gripper-open checkpoints, then the start pose), plans a speed-limited joint trajectory to its
snapshot action, clears the plan, streams the trajectory one row per step, and resumes the
policy. ``SafeguardConfig.paper()`` is exactly Algorithm 1; ``SafeguardConfig()`` is the product
default. docs/recovery.md walks through one alarm, step by step. With ``intervene=False`` (the
service's monitor mode) the session scores, tracks and flags exactly the same way but always
acts: the policy's own rollout, with every detector's score, is what calibration needs.

The whole mutable state serializes to a compact byte string (fixed header, raw little-endian
arrays, CRC-32) from which every future decision is bit-identical; no pickle.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, StrEnum

import numpy as np
import numpy.typing as npt

from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorState
from rewind.ensembler import ActionQueue, TemporalEnsembler, _check_chunk
from rewind.slots import SlotTracker
from rewind.templates import CheckpointDB
from rewind.tide import Aggregation, TideStatistic, tide_step

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class DecisionKind(IntEnum):
    """Matches the proto enum ``rewind.api.v1.DecisionKind``."""

    UNSPECIFIED = 0
    ACT = 1  # execute the policy's (ensembled) action
    RESPAWN = 2  # execute a row of a respawn trajectory
    HOLD = 3  # stay at the held position


class RespawnTarget(StrEnum):
    """Where a flagged failure respawns to."""

    LATEST_PEAKED = "latest_peaked"  # the paper: the peaked slot with the latest peak
    LADDER = "ladder"  # latest valid checkpoint; an alarm soon after a respawn goes one rung lower
    START = "start"  # always the episode's start pose


class NoPeakPolicy(StrEnum):
    """What a flagged failure does when no slot has peaked yet."""

    ACT = "act"  # the paper: keep acting
    RESPAWN_START = "respawn_start"  # return to the episode's first joint state
    HOLD = "hold"  # stop and wait for a person


@dataclass(frozen=True, slots=True)
class RespawnPlan:
    """A respawn, decided on one step.

    slot_index: target slot (-1 for the episode start pose). slot_name: its name ("start").
    target_action: (D,) float32 the snapshot action to return to.
    trajectory: (N, D) float32, one row per control step, ending exactly at target_action.
    reason: why the respawn fired.
    """

    slot_index: int
    slot_name: str
    target_action: F32
    trajectory: F32
    reason: str

    def __post_init__(self) -> None:
        d = self.target_action.shape
        if len(d) != 1 or self.trajectory.ndim != 2 or self.trajectory.shape[1:] != d:
            raise ValueError("trajectory must be (N, D) for a (D,) target")
        if self.trajectory.shape[0] < 1 or not np.array_equal(self.trajectory[-1], self.target_action):
            raise ValueError("trajectory must be non-empty and end at the target")


@dataclass(frozen=True, slots=True)
class Decision:
    """What to do at one control step.

    kind: ACT, RESPAWN or HOLD.
    action: (D,) float32 joint command (RESPAWN: this step's trajectory row; HOLD: the held pose).
    tide: the alarmed statistic this step (NaN when undefined: no overlap, or not computed).
    threshold: the threshold in force this step.
    failing: TIDE > threshold.
    similarities: (S,) float32 cosine similarity per slot (NaN if no feature; (0,) without a DB).
    step_index: 0-based control step within the episode.
    respawn: the plan, only on the step a respawn starts.
    reason: human-readable explanation ("" when nothing to say).
    detector: which detectors fired this step, "+"-joined in the order change, scene, grip,
        hold, progress, tide ("" when none did).
    progress_s: seconds since the last slot progress (NaN without a DB or during a trajectory).
    change: the sudden-change score 1 - cos(f_t, f_{t-1}) (NaN when undefined).
    steady: the change score's gripper gate was open this step (no gripper moved within the
        calibration's gate window), i.e. ``change`` could alarm; what calibrating the change
        detector from a session's trace needs (False where the gate was not evaluated).
    grip: the grip score, the largest one-step move of a gripper's measured position (m) while
        no gripper command moved within the grip gate's window (NaN otherwise, or without a
        previous position).
    hold: the hold score this step, minus the smallest gripper opening (m) while the grip gate is
        open (NaN otherwise, or without a gripper).
    scene: the scene score this step, the largest one-step move of any object point (m) of the
        scene the caller passed (NaN without this step's or the previous step's scene, or when
        the calibration has no scene detector).
    """

    kind: DecisionKind
    action: F32
    tide: float
    threshold: float
    failing: bool
    similarities: F32
    step_index: int
    respawn: RespawnPlan | None = None
    reason: str = ""
    detector: str = ""
    progress_s: float = math.nan
    change: float = math.nan
    steady: bool = False
    grip: float = math.nan
    hold: float = math.nan
    scene: float = math.nan

    def __post_init__(self) -> None:
        if self.kind is DecisionKind.UNSPECIFIED:
            raise ValueError("a decision must have a kind")
        if (self.respawn is not None) and self.kind is not DecisionKind.RESPAWN:
            raise ValueError("only RESPAWN decisions carry a respawn plan")


def piper_gripper_dims(action_dim: int) -> tuple[int, ...]:
    """Index 6 of every 7-dim arm (6 joints in rad + gripper in m); none if D is not a multiple of 7."""
    return tuple(range(6, action_dim, 7)) if action_dim % 7 == 0 else ()


@dataclass(frozen=True, slots=True)
class SafeguardConfig:
    """Runtime settings of a session (validated; per-session overrides via ``with_overrides``).

    control_hz: control rate; converts the *_s durations to steps.
    peak_gap_s: Delta_peak in seconds (the paper: 30 steps at 30 Hz).
    max_joint_speed_rad_s, max_gripper_speed_m_s: respawn trajectory speed limits.
    respawn_settle_s: after the trajectory's last row, the target is commanded this long more
        before the policy resumes, so the arm comes to rest there (the speed-limited line ends
        with the arm still moving: its measured joints lag the last row, and its velocities and
        efforts are not those of a start). Part of the RESPAWN trajectory (more rows, all the
        target). 0: the policy resumes on the step after the last row, as in the paper.
    gripper_dims: action indices that are grippers; None = Piper layout (index 6 of each 7-dim arm).
    cooldown_s: after a respawn trajectory, flagged failures do not respawn again for this long
        (0, the default, is Algorithm 1: every flagged failure acts).
    execution: "ensemble" (query every step) or "queue" (execute n_execute steps per chunk);
        must match the calibration's statistic.
    no_peak_policy: act | respawn_start | hold (latest_peaked only; the ladder always has the
        start pose).
    verify_after_respawn: after the trajectory, require the similarity to the target template
        to pass its gate (or verify_min_similarity without gates), else HOLD.
    use_similarity_gates: a slot counts as peaked only once its maximum passes the DB's gate.
    respawn_target: latest_peaked (paper) | ladder | start (default: in the simulator a respawn
        to a gripper-open checkpoint left the policy stalled where the start pose recovered it;
        docs/recovery.md has the measurement).
    valid_targets_only: a slot is a respawn target only when every gripper of its snapshot is
        open by at least ``gripper_open_min_m`` (holding nothing, the state fits any scene).
    forget_later_slots: after a respawn to a slot, slots that peaked after it (and, for the start
        pose, all slots) are forgotten, so the tracker follows the scene the robot returned to.
    ladder_window_s: an alarm within this long after a respawn ended means the recovery failed
        (progress did not resume within its bound, or the scene still differs): the next target
        is one rung lower.
    max_respawns: per-episode respawn budget; the next alarm holds for a person (0: no limit).
    track_during_respawn: slot tracking and the change score go on during trajectories.
    reset_statistic_on_respawn: restart TIDE's smoothing at a respawn (off: the calibrated
        statistic keeps its state).
    alarm_from_step: the first step that may alarm; -1 uses the calibration's trim (the steps
        the calibration never scored), and the change score's own calibrated start.
    retry_jitter_rad: a respawn to the start pose fired by the progress detector (a stall) adds
        a seeded offset of up to this much to every arm joint of the target, so a deterministic
        policy does not replay the same stall from the same state (0: exactly the start pose;
        at most pi).
    retry_n_execute: after a respawn trajectory ends, execute the policy's chunks open-loop,
        ``retry_n_execute`` steps of each before the next is taken, for the rest of the episode
        (0, the default and the paper: the ensembled action throughout). The policy is still
        queried every step and the ensembler still folds every chunk in, so TIDE and the
        detectors score what they were calibrated on; only the executed action changes. A policy
        that stalled under temporal ensembling need not stall the same way on its raw chunks
        (docs/recovery.md has the measurement). Ensemble execution only.
    max_respawn_s: the longest respawn trajectory the session will plan, at the speed limits. A
        respawn that would take longer (the reported position is implausibly far from the
        target, e.g. a corrupt proprio reading) is not planned: the session holds for a person
        instead, so a trajectory, and the state that carries it, stays bounded.
    intervene: False observes only (monitor mode): every alarm is reported as in a guarded
        session (failing, detector, reason, scores, similarities; slots tracked with the DB),
        but the decision stays ACT with the policy's action: no respawn, no hold, no respawn
        budget spent. What a session recording episodes for calibration needs: the policy's own
        rollout, scored by every detector.
    scene_match_m: None (the default, and the paper) or a distance in metres. When set and the
        caller passes ``scene`` to ``step`` (a (3P,) vector: P points in metres, e.g. object
        positions from the privileged environment state), each slot keeps the scene seen at its
        maximum, and the ladder skips a checkpoint whose recorded scene has a point more than
        this far from where it is now (the scene no longer matches the checkpoint), falling
        through to the next rung and finally the start pose. A checkpoint recorded without a
        scene counts as matching. Ladder only; other targets are unaffected.
    stay_when_open: with the ladder or the start pose as the target, an alarm of the instant
        detectors alone (change, scene, grip: something moved) that finds every gripper open by
        ``gripper_open_min_m`` (its measured position: holding nothing) first lets the policy
        re-plan from where the arm is: the plan made before the scene changed is dropped, as a
        respawn drops it, and the arm stays in a state that fits any scene, as a checkpoint's
        would (off, the default: every alarm respawns). A second alarm within
        ``ladder_window_s`` respawns (on the ladder, to its first rung).
    respawn_lift_m: 0 (the default, and the paper) plans a respawn as one straight joint line to
        its target. Above 0, a respawn first opens each gripper in place to the wider of its
        opening now and the target's, then lifts each arm's tool this far straight up (the
        Piper's kinematics, `rewind.kinematics`), then travels to the target: an arm leaves what
        it was touching vertically instead of dragging it along the line (a drawer whose tray
        came back around the gripper, a cube between the pads). An arm whose lift is out of
        reach, or past a joint limit, stays where it is for that leg. Piper action layout only
        (``gripper_dims`` None); at most 0.2 m.

    Every duration times ``control_hz`` must stay below 2**31 steps (the state's step counters).
    """

    control_hz: float = 30.0
    peak_gap_s: float = 1.0
    max_joint_speed_rad_s: float = 0.5
    max_gripper_speed_m_s: float = 0.05
    respawn_settle_s: float = 0.0
    gripper_dims: tuple[int, ...] | None = None
    cooldown_s: float = 0.0
    execution: Aggregation = Aggregation.ENSEMBLE
    n_execute: int = 1
    no_peak_policy: NoPeakPolicy = NoPeakPolicy.ACT
    verify_after_respawn: bool = False
    verify_min_similarity: float = 0.9
    use_similarity_gates: bool = False
    respawn_target: RespawnTarget = RespawnTarget.START
    valid_targets_only: bool = True
    gripper_open_min_m: float = 0.02
    forget_later_slots: bool = True
    ladder_window_s: float = 3.0
    max_respawns: int = 6
    track_during_respawn: bool = True
    reset_statistic_on_respawn: bool = False
    alarm_from_step: int = -1
    retry_jitter_rad: float = 0.0
    retry_n_execute: int = 0
    max_respawn_s: float = 15.0
    intervene: bool = True
    scene_match_m: float | None = None
    stay_when_open: bool = False
    respawn_lift_m: float = 0.0

    @classmethod
    def paper(cls, control_hz: float = 30.0, **kw: object) -> SafeguardConfig:
        """Exactly Algorithm 1: TIDE's alarm respawns to the latest peaked slot's snapshot, slot
        data is kept, no cooldown, no budget; pair it with the paper's calibration (raw TIDE)."""
        base: dict[str, object] = {
            "control_hz": control_hz, "respawn_target": RespawnTarget.LATEST_PEAKED, "valid_targets_only": False,
            "forget_later_slots": False, "max_respawns": 0, "cooldown_s": 0.0, "no_peak_policy": NoPeakPolicy.ACT,
            "retry_n_execute": 0, "respawn_settle_s": 0.0, "respawn_lift_m": 0.0,
        }  # fmt: skip
        base.update(kw)
        return cls(**base)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        object.__setattr__(self, "execution", Aggregation(self.execution))
        object.__setattr__(self, "no_peak_policy", NoPeakPolicy(self.no_peak_policy))
        object.__setattr__(self, "respawn_target", RespawnTarget(self.respawn_target))
        for name in ("gripper_open_min_m", "ladder_window_s", "retry_jitter_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.max_respawns < 0 or self.alarm_from_step < -1:
            raise ValueError("max_respawns must be >= 0 and alarm_from_step >= -1")
        for name in ("control_hz", "max_joint_speed_rad_s", "max_gripper_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("peak_gap_s", "cooldown_s", "respawn_settle_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.scene_match_m is not None:
            v = float(self.scene_match_m)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"scene_match_m must be None or finite and > 0, got {self.scene_match_m}")
            object.__setattr__(self, "scene_match_m", v)
        if not (math.isfinite(self.max_respawn_s) and self.max_respawn_s > 0):
            raise ValueError(f"max_respawn_s must be finite and > 0, got {self.max_respawn_s}")
        for name in ("peak_gap_s", "cooldown_s", "ladder_window_s", "max_respawn_s", "respawn_settle_s"):
            # round(inf) raises and the state packs step counts as int32: refuse here, not mid-episode.
            if getattr(self, name) * self.control_hz >= _MAX_STEPS:
                raise ValueError(
                    f"{name} * control_hz must be below {_MAX_STEPS} steps, got {getattr(self, name)}"
                )
        if self.retry_jitter_rad > math.pi:
            raise ValueError(f"retry_jitter_rad must be at most pi, got {self.retry_jitter_rad}")
        if self.n_execute < 1:
            raise ValueError(f"n_execute must be >= 1, got {self.n_execute}")
        if self.execution is Aggregation.ENSEMBLE and self.n_execute != 1:
            raise ValueError("n_execute applies to execution='queue' only")
        if self.retry_n_execute < 0 or (self.retry_n_execute and self.execution is not Aggregation.ENSEMBLE):
            raise ValueError(
                f"retry_n_execute must be >= 0 and applies to execution='ensemble' only, got {self.retry_n_execute}"
            )
        if self.gripper_dims is not None:
            dims = tuple(int(i) for i in self.gripper_dims)
            if any(i < 0 for i in dims) or len(set(dims)) != len(dims):
                raise ValueError(f"gripper_dims must be distinct non-negative indices, got {dims}")
            object.__setattr__(self, "gripper_dims", dims)
        if not (math.isfinite(self.respawn_lift_m) and 0.0 <= self.respawn_lift_m <= MAX_LIFT_M):
            raise ValueError(f"respawn_lift_m must be in [0, {MAX_LIFT_M}] m, got {self.respawn_lift_m}")
        if self.respawn_lift_m and self.gripper_dims is not None:
            raise ValueError(
                "respawn_lift_m lifts Piper arms: it needs the Piper layout (gripper_dims unset)"
            )
        if not -1.0 <= self.verify_min_similarity <= 1.0:
            raise ValueError(f"verify_min_similarity must be in [-1, 1], got {self.verify_min_similarity}")

    @property
    def peak_gap_steps(self) -> int:
        return round(self.peak_gap_s * self.control_hz)

    @property
    def cooldown_steps(self) -> int:
        return round(self.cooldown_s * self.control_hz)

    @property
    def settle_steps(self) -> int:
        return round(self.respawn_settle_s * self.control_hz)

    @property
    def ladder_window_steps(self) -> int:
        return round(self.ladder_window_s * self.control_hz)

    @property
    def max_respawn_steps(self) -> int:
        return max(1, math.floor(self.max_respawn_s * self.control_hz))

    def with_overrides(self, overrides: Mapping[str, str | float | int | bool]) -> SafeguardConfig:
        """A copy with wire-supplied overrides applied (strings are parsed); unknown keys raise."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - set(fields))
        if unknown:
            raise ValueError(f"unknown safeguard setting(s) {unknown}; valid: {sorted(fields)}")
        changes: dict[str, object] = {}
        for key, raw in overrides.items():
            current = getattr(self, key)
            try:
                changes[key] = _coerce(key, raw, current)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"setting {key!r}: {exc}") from None
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


_MAX_STEPS = 2**31 - 1
MAX_LIFT_M = 0.2  # respawn_lift_m's bound: a lift is a short move off what the arm touches
_BOOL_WORDS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
_FLOAT_FIELDS = {
    "control_hz", "peak_gap_s", "max_joint_speed_rad_s", "max_gripper_speed_m_s", "cooldown_s",
    "verify_min_similarity", "gripper_open_min_m", "ladder_window_s", "retry_jitter_rad", "max_respawn_s",
    "respawn_settle_s", "respawn_lift_m",
}  # fmt: skip
_INT_FIELDS = {"n_execute", "max_respawns", "alarm_from_step", "retry_n_execute"}


def _coerce(key: str, raw: str | float | int | bool, current: object) -> object:
    if key == "gripper_dims":
        if not isinstance(raw, str):
            raise TypeError("expects a comma-separated string of indices, 'piper' or ''")
        text = raw.strip().lower()
        if text == "piper":
            return None
        return tuple(int(p) for p in text.split(",") if p.strip())
    if key == "scene_match_m":
        if isinstance(raw, bool):
            raise TypeError(f"expects a distance in metres or 'none', got {raw!r}")
        if isinstance(raw, str) and raw.strip().lower() in ("", "none", "off"):
            return None
        return float(raw)
    if isinstance(current, bool):
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in _BOOL_WORDS:
            return _BOOL_WORDS[raw.strip().lower()]
        raise TypeError(f"expects a bool, got {raw!r}")
    if key in _FLOAT_FIELDS:
        if isinstance(raw, bool):
            raise TypeError(f"expects a number, got {raw!r}")
        return float(raw)
    if key in _INT_FIELDS:
        if isinstance(raw, bool):
            raise TypeError(f"expects an integer, got {raw!r}")
        value = float(raw)
        if not value.is_integer():
            raise ValueError(f"expects an integer, got {raw!r}")
        return int(value)
    if key == "execution":
        return Aggregation(str(raw))
    if key == "no_peak_policy":
        return NoPeakPolicy(str(raw))
    if key == "respawn_target":
        return RespawnTarget(str(raw))
    raise TypeError(f"cannot override {key}")  # pragma: no cover - every field is listed above


def respawn_step_limits(config: SafeguardConfig, action_dim: int) -> F64:
    """(D,) the largest per-step change of a respawn trajectory: each joint at
    ``max_joint_speed_rad_s``, each gripper at ``max_gripper_speed_m_s``, per control period."""
    gripper = piper_gripper_dims(action_dim) if config.gripper_dims is None else config.gripper_dims
    if any(i >= action_dim for i in gripper):
        raise ValueError(f"gripper_dims {gripper} out of range for action_dim {action_dim}")
    step = np.full(action_dim, config.max_joint_speed_rad_s / config.control_hz)
    step[list(gripper)] = config.max_gripper_speed_m_s / config.control_hz
    return step


def trajectory_steps(start: F32, target: F32, max_step: F64) -> float:
    """How many rows `plan_trajectory` needs (a float: +inf, or huge, for an absurd distance, so
    a caller can refuse before anything is allocated)."""
    with np.errstate(over="ignore"):
        worst = float(np.max(np.abs(target.astype(np.float64) - start.astype(np.float64)) / max_step))
    if not math.isfinite(worst):
        return math.inf
    return float(max(1, math.ceil(worst - 1e-9)))


def plan_trajectory(start: F32, target: F32, max_step: F64) -> F32:
    """A straight joint-space line from ``start`` to ``target``, (N, D) float32, ending at target.

    max_step: (D,) the largest per-step change allowed per dimension (speed / control_hz). All
    dimensions arrive together, so each moves at most its limit and none jumps. The first row is
    one step away from ``start``, not ``start`` itself.
    """
    n = trajectory_steps(start, target, max_step)
    if not n < _MAX_STEPS:
        raise ValueError(f"a trajectory of {n:.3g} steps is too long to plan")
    return line_trajectory(start, target, int(n))


def line_trajectory(start: F32, target: F32, n: int, settle: int = 0) -> F32:
    """(n + settle, D) float32: ``n`` evenly spaced rows from one step past ``start`` to exactly
    ``target``, then ``settle`` more rows of ``target`` (the arm comes to rest there).

    The session keeps only the two ends and the row count in its state and rebuilds the rows
    from them (the settle rows from its config), bit for bit.
    """
    delta = target.astype(np.float64) - start.astype(np.float64)
    frac = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
    traj = np.empty((n + settle, target.shape[0]), dtype=np.float32)
    traj[:n] = start.astype(np.float64) + frac * delta
    traj[n - 1 :] = target
    return traj


def via_trajectory(points: Sequence[F32], legs: Sequence[int], settle: int = 0) -> F32:
    """(sum(legs) + settle, D) float32: `line_trajectory` legs through ``points`` (leg i from
    points[i] to points[i + 1] in legs[i] rows; a leg of 0 rows is skipped), then ``settle`` rows
    of the last point. One leg is ``line_trajectory`` itself, row for row."""
    if len(points) != len(legs) + 1 or any(n < 0 for n in legs) or sum(legs) < 1:
        raise ValueError("via_trajectory needs one more point than legs, and at least one row")
    parts = [line_trajectory(points[i], points[i + 1], n) for i, n in enumerate(legs) if n]
    if settle:
        parts.append(np.repeat(np.asarray(points[-1], np.float32)[None], settle, axis=0))
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def lift_waypoints(origin: F32, target: F32, lift_m: float) -> tuple[F32, F32]:
    """(released, lifted): ``origin`` with each Piper arm's gripper (index 6 of each 7) opened to
    the wider of its opening there and in ``target``; then each arm's six joints moved so its tool
    is ``lift_m`` higher (`rewind.kinematics.lifted_joints`; an arm whose lift is out of reach
    keeps its joints)."""
    from rewind.kinematics import lifted_joints

    released = np.array(origin, dtype=np.float32)
    lifted = released.copy()
    for a in range(origin.shape[0] // 7):
        g = 7 * a + 6
        released[g] = lifted[g] = max(float(origin[g]), float(target[g]))
        q = lifted_joints(origin[7 * a : g].astype(np.float64), lift_m)
        if q is not None:
            lifted[7 * a : g] = q.astype(np.float32)
    return released, lifted


class _Phase(IntEnum):
    NORMAL = 0
    RESPAWNING = 1
    HOLD = 2


class _Hold(IntEnum):
    NONE = 0
    NO_PEAK = 1
    VERIFY_FAILED = 2
    BUDGET = 3
    TOO_FAR = 4


_MAGIC = b"RWSS"
# v3: a respawn trajectory is kept as its start, its target and its length (v2 stored every row,
# rewritten to the store on every step of the trajectory).
# v4: v3 followed by the open-loop retry (retry_n_execute): its flag, its position and, while it
# runs, the chunk being executed. v3 states still load (no retry running).
# v5: v4 followed by the scenes recorded at the slot maxima (scene_match_m): E, then (S, E) float32.
# Written only while scenes are recorded; otherwise the state is v4, byte for byte as before.
# v6: v4 followed by the scene detector's previous scene as well: E (the slots' scenes, 0 when
# not recorded), E' (the previous scene's size), its step, then (S, E) and (E',) float32. Written
# only while a scene detector holds a previous scene; otherwise v5 or v4 as before.
# v7: v6 with its scene section always present (E' 0 and step -2 when no previous scene is held)
# followed by a lifted respawn in flight (respawn_lift_m): its three legs' rows, then its released
# and lifted waypoints, (2, D) float32. Written only while such a trajectory runs.
_VERSION_VIA = 7
_VERSION = 6
_VERSION_SLOT_SCENES = 5
_VERSION_WITHOUT_SCENES = 4
_READS = (3, 4, 5, 6, 7)
# magic, version, K, D, S, d, aggregation, n_execute, step_index, agg_steps, queue_has_chunk,
# phase, has_start, hold_code, traj_len, traj_pos, cooldown_left, pending_verify, hold_slot,
# respawn_count, smoothed, hold_similarity, hold_gate,
# (v2) last_progress, prev_feature_step, has_prev_feature, rung, last_respawn_end, last_motion,
# has_prev_grip, stage
_HEADER = struct.Struct("<4sHIIIIBIqqBBBBIIiiiidddqqBiqqBi")
_RETRY = struct.Struct("<Bi")  # (v4) replaying, plan position
_SCENE = struct.Struct("<I")  # (v5) E, the scene dimension
_SCENES = struct.Struct("<IIq")  # (v6) E, E', the previous scene's step
_VIA = struct.Struct("<III")  # (v7) a lifted trajectory's legs: release, lift, travel
_CRC = struct.Struct("<I")
# The detectors that see something move in a step (``stay_when_open`` applies to them alone).
_INSTANT = frozenset({Detector.CHANGE.value, Detector.SCENE.value, Detector.GRIP.value})


class SafeguardSession:
    """One episode of the safeguard loop.

    config: runtime settings; calibration: threshold + statistic (+ the detector suite, when it
    holds one); db: templates (None disables slot tracking and the progress clock, so a flagged
    failure falls to ``no_peak_policy``, or to the start pose on the ladder).
    """

    def __init__(self, config: SafeguardConfig, calibration: Calibration, db: CheckpointDB | None) -> None:
        tide = calibration.tide
        if config.execution is not tide.aggregation or config.n_execute != tide.n_execute:
            raise ValueError(
                f"config executes {config.execution.value} (n_execute={config.n_execute}) but the calibration "
                f"was computed for {tide.aggregation.value} (n_execute={tide.n_execute}); TIDE would not match"
            )
        d = calibration.action_dim
        max_step = respawn_step_limits(config, d)  # raises on gripper_dims out of range
        if config.respawn_lift_m and d % 7:
            raise ValueError(f"respawn_lift_m lifts Piper arms (7 action dims each), the action has {d}")
        if config.use_similarity_gates and (db is None or db.gates is None):
            raise ValueError("use_similarity_gates needs a checkpoint DB with gates")
        self.config = config
        self.calibration = calibration
        self.db = db
        self.chunk_size = calibration.chunk_size
        self.action_dim = d
        self._agg: TemporalEnsembler | ActionQueue = tide.make_aggregator(self.chunk_size)
        self._stat = TideStatistic(tide, self.chunk_size)
        self._tracker: SlotTracker | None = None
        if db is not None:
            gates = db.gates if config.use_similarity_gates else None
            self._tracker = SlotTracker(db.templates, config.peak_gap_steps, d, gates)
        self.n_slots = 0 if db is None else db.n_slots
        self.feature_dim = 0 if db is None else db.feature_dim
        # Detector thresholds (legacy calibrations: TIDE alone at the calibration's threshold).
        dets = calibration.detectors
        self._tide_alarms = dets is None or Detector.TIDE.value in dets.names
        hz = config.control_hz
        s_count = max(1, self.n_slots)
        p_thr = math.inf if dets is None or self.n_slots == 0 else dets.threshold(Detector.PROGRESS)
        c_thr = math.inf if dets is None or self.n_slots == 0 else dets.threshold(Detector.CHANGE)
        # The grip score needs no checkpoint DB: only the gripper's position and command.
        self._grip_limit = math.inf if dets is None else dets.threshold(Detector.GRIP)
        self._hold_limit = math.inf if dets is None else dets.threshold(Detector.HOLD)
        # The scene score needs the caller's scene each step (and no checkpoint DB either).
        self._scene_watch = dets is not None and Detector.SCENE.value in dets.names
        self._scene_limit = math.inf if dets is None else dets.threshold(Detector.SCENE)
        p_scale = (
            np.ones(s_count) if dets is None or not dets.progress_scale else np.asarray(dets.progress_scale)
        )
        c_scale = np.ones(s_count) if dets is None or not dets.change_scale else np.asarray(dets.change_scale)
        if p_scale.size != s_count or c_scale.size != s_count:
            raise ValueError(
                f"the calibration's per-stage scales are for {p_scale.size} slots, the checkpoint DB has {s_count}"
            )
        # Per-stage limits (the stage: the slot of the latest progress), in steps and score units.
        self._progress_limit = [float(p_thr * x * hz) for x in p_scale]
        self._change_limit = [float(c_thr * x) for x in c_scale]
        self._det = DetectorState(self.feature_dim, 1e-3 if dets is None else dets.progress_margin)
        # The change score's gripper gate, as calibrated: blind while a gripper moves.
        self._gate_eps = 1e-3 if dets is None else dets.gate_eps
        self._gate_steps = 15 if dets is None else dets.gate_steps
        self._gate_position = False if dets is None else dets.gate_position
        self._grip_gate_steps = 4 if dets is None else dets.grip_gate_steps
        self._gate_from = -1 if dets is None else dets.gate_from
        self._alarm_from = calibration.trim if config.alarm_from_step < 0 else config.alarm_from_step
        self._change_from = self._alarm_from
        if config.alarm_from_step < 0 and dets is not None and dets.change_from >= 0:
            self._change_from = dets.change_from
        gripper = piper_gripper_dims(d) if config.gripper_dims is None else config.gripper_dims
        self._grip = [int(i) for i in gripper]  # a list: scalar loops and fancy indexing alike
        self._prev_grip_pos: F32 = np.zeros(len(self._grip), dtype=np.float32)
        self._prev_grip_act: F32 = np.zeros(len(self._grip), dtype=np.float32)
        self._grip_score = math.nan  # this step's, set by _note_motion
        self._hold_score = math.nan  # this step's: minus the smallest gripper opening (gate open)
        self._scene_score = math.nan  # this step's: the largest one-step move of a scene point
        self._prev_scene: F32 = np.zeros(0, dtype=np.float32)  # sized by the first scene
        self._max_step: F64 = max_step
        self._nan_sims: F32 = np.full(self.n_slots, np.nan, dtype=np.float32)
        self._nan_sims.setflags(write=False)
        self._action: F32 = np.empty(d, dtype=np.float32)
        self._start: F32 = np.zeros(d, dtype=np.float32)
        self._hold_pos: F32 = np.zeros(d, dtype=np.float32)
        self._traj: F32 = np.zeros((0, d), dtype=np.float32)
        self._traj_from: F32 = np.zeros(d, dtype=np.float32)  # where the trajectory was planned from
        # A lifted trajectory in flight (respawn_lift_m): its released and lifted waypoints and
        # its three legs' rows; None for a straight line.
        self._via: tuple[F32, F32, tuple[int, int, int]] | None = None
        if config.retry_n_execute > self.chunk_size:
            raise ValueError(
                f"retry_n_execute={config.retry_n_execute} exceeds the calibration's chunk size {self.chunk_size}"
            )
        # Open-loop chunk execution after a respawn (retry_n_execute): the chunk being executed.
        self._plan: F32 = np.zeros((self.chunk_size, d), dtype=np.float32)
        self._clear()

    def _clear(self) -> None:
        self._agg.reset()
        self._stat.reset()
        if self._tracker is not None:
            self._tracker.reset()
        self._det.reset()
        self.step_index = 0
        self._phase = _Phase.NORMAL
        self._has_start = False
        self._hold = _Hold.NONE
        self._traj = np.zeros((0, self.action_dim), dtype=np.float32)
        self._traj_from.fill(0.0)
        self._via = None
        self._traj_pos = 0
        self._cooldown_left = 0
        self._pending_verify = -2  # slot to verify after the trajectory; -1 start pose; -2 none
        self._hold_slot = -1
        self._hold_similarity = math.nan
        self._hold_gate = math.nan
        self.respawn_count = 0
        self._rung = 0
        self._last_respawn_end = -1
        self._last_motion = -(10**9)
        self._has_prev_grip = False
        self._replay = False  # executing chunks open-loop (retry_n_execute), since a respawn
        self._plan_pos = 0  # (the plan's rows are read only while replaying, after a fresh copy)
        self._start.fill(0.0)
        self._hold_pos.fill(0.0)
        self._prev_grip_pos.fill(0.0)
        self._prev_grip_act.fill(0.0)
        self._scene_dim = 0  # the size every scene of the session has, fixed by the first one read
        self._prev_scene = np.zeros(0, dtype=np.float32)
        self._prev_scene_step = -2  # the step of the scene in _prev_scene (-2: none)

    def reset_episode(self) -> None:
        """Start a new episode: everything, slot data included, is forgotten."""
        self._clear()

    @property
    def needs_chunk(self) -> bool:
        """Whether the next ``step`` reads its chunk (queue mode between queries, respawn, hold: no)."""
        if self._phase is not _Phase.NORMAL:
            return False
        return not isinstance(self._agg, ActionQueue) or self._agg.needs_chunk

    @property
    def lift_legs(self) -> tuple[int, int, int] | None:
        """The rows of the lifted respawn in flight (``respawn_lift_m``): opening the grippers,
        lifting the tools, travelling to the target; None when no lifted respawn runs."""
        return None if self._via is None else self._via[2]

    @property
    def ladder_rung(self) -> int:
        """The recovery ladder's rung of the latest respawn target (0: the latest valid
        checkpoint; each alarm soon after a respawn goes one lower; -1: the latest alarm let the
        policy go on, ``stay_when_open``). 0 off the ladder."""
        return self._rung

    @property
    def wants_feature(self) -> bool:
        """Whether the next ``step`` uses a feature even without a chunk (tracking during a
        respawn trajectory): a caller that can should query the policy then too."""
        if self._phase is _Phase.HOLD or self.n_slots == 0:
            return False
        return self.needs_chunk or (self._phase is _Phase.RESPAWNING and self.config.track_during_respawn)

    # --- the step ---------------------------------------------------------------------------
    def step(
        self,
        chunk: npt.NDArray[np.floating] | None,
        feature: F32 | None,
        position: F32,
        scene: F32 | None = None,
    ) -> Decision:
        """Decide control step ``step_index``.

        chunk: (K, D) float32 the policy's fresh chunk (None allowed when ``needs_chunk`` is False).
        feature: (d,) float32 encoder feature (eq. 6), or None (no slot update this step).
        position: (D,) float32 current joint state in the action layout.
        scene: optional (3P,) float32/64, P points in metres (object positions); read with
            ``config.scene_match_m`` set and a checkpoint DB, and by the calibration's scene
            detector (ignored otherwise). Its size is fixed by the first scene of the session.
        Raises ValueError/TypeError on bad input, leaving the session unchanged.
        """
        t = self.step_index
        # Validate everything before touching state.
        _check_vector(position, self.action_dim, "position")
        matches = self.config.scene_match_m is not None and self._tracker is not None
        if scene is not None and not (matches or self._scene_watch):
            scene = None  # neither the ladder's match nor a detector reads it: not read at all
        if scene is not None:
            e = self._scene_dim
            if not isinstance(scene, np.ndarray):
                raise TypeError(f"scene must be a numpy array, got {type(scene).__name__}")
            if e == 0 and (scene.ndim != 1 or scene.size == 0 or scene.size % 3):
                raise ValueError(f"scene must be a (3P,) vector of P >= 1 points, got shape {scene.shape}")
            _check_vector(scene, e or scene.size, "scene")
        needs = self.needs_chunk
        if chunk is not None:
            _check_chunk(chunk, self.chunk_size, self.action_dim)
        elif needs:
            raise ValueError("this step needs a fresh chunk")
        sims: F32 = self._nan_sims
        if feature is not None and self._tracker is not None:
            _check_vector(feature, self.feature_dim, "feature", finite=False)
            sims = self._tracker.similarities(feature)  # raises on a zero feature
        else:
            feature = None
        if not self._has_start:
            self._start[...] = position
            self._has_start = True
        self._scene_score = math.nan
        if scene is not None:
            if self._scene_dim == 0:
                self._scene_dim = scene.size
                self._prev_scene = np.zeros(scene.size, dtype=np.float32)
            if self._scene_watch:
                self._score_scene(t, scene)
        if matches and scene is not None:
            assert self._tracker is not None
            if self._tracker.scene_dim == 0:
                self._tracker.set_scene_dim(scene.size)
        else:
            scene = None  # the slots and the ladder see no scene
        self._grip_score = math.nan  # scored by _note_motion, on the steps that call it
        self._hold_score = math.nan

        if self._phase is _Phase.HOLD:
            return self._finish(
                DecisionKind.HOLD, self._hold_pos, math.nan, t, sims, None, self._hold_reason()
            )
        if self._phase is _Phase.RESPAWNING:
            row = self._traj[self._traj_pos]
            self._traj_pos += 1
            n = self._traj.shape[0]
            change = math.nan
            if feature is not None and self.config.track_during_respawn:
                assert self._tracker is not None
                self._tracker.record(sims, row, t, scene)
                change = self._det.change(t, feature, self._tracker.unit_feature, self._tracker.inv_norm)
            self._note_motion(t, position, row)
            if self._traj_pos == n:
                self._end_trajectory(t)
            return self._finish(
                DecisionKind.RESPAWN, row, math.nan, t, sims, None, f"respawn trajectory {self._traj_pos}/{n}",
                change=change,
            )  # fmt: skip
        if self._pending_verify >= -1:
            if self._pending_verify >= 0:
                if feature is None or self._tracker is None:
                    raise ValueError("a feature is required to verify the respawn")
                k = self._pending_verify
                gate = self._verify_gate(k)
                sim = float(sims[k])
                if not sim >= gate:
                    self._enter_hold(_Hold.VERIFY_FAILED, position, k, sim, gate)
                    return self._finish(
                        DecisionKind.HOLD, self._hold_pos, math.nan, t, sims, None, self._hold_reason()
                    )
            self._pending_verify = -2

        # Normal operation: TIDE before the update (eq. 4), then fold the chunk in.
        agg = self._agg
        if chunk is not None and needs:
            tide = tide_step(agg, self._stat, chunk, self._action)
            action = self._action
            if self._replay:  # after a respawn: the chunk's own actions, retry_n_execute per chunk
                if self._plan_pos >= self.config.retry_n_execute:
                    self._plan[...] = chunk
                    self._plan_pos = 0
                action = self._plan[self._plan_pos]  # a row view: the decision copies it
                self._plan_pos += 1
        else:
            assert isinstance(agg, ActionQueue)
            tide = math.nan
            action = agg.pop(self._action)
        progress_steps = -1
        change = math.nan
        if feature is not None:
            tracker = self._tracker
            assert tracker is not None
            gained, best = tracker.record_gain(sims, action, t, scene)
            progress_steps = self._det.progress(t, gained, best)
            change = self._det.change(t, feature, tracker.unit_feature, tracker.inv_norm)
        steady = self._note_motion(t, position, action)
        threshold = self.calibration.threshold_at(t)
        fired = ""
        stage = self._det.stage
        if t >= self._change_from and change > self._change_limit[stage] and steady:
            fired = Detector.CHANGE.value
        if t >= self._change_from and self._scene_score > self._scene_limit:  # NaN without scenes
            fired = f"{fired}+{Detector.SCENE.value}" if fired else Detector.SCENE.value
        if t >= self._change_from and self._grip_score > self._grip_limit:  # NaN unless steady
            fired = f"{fired}+{Detector.GRIP.value}" if fired else Detector.GRIP.value
        if t >= self._change_from and self._hold_score > self._hold_limit:  # NaN unless steady
            fired = f"{fired}+{Detector.HOLD.value}" if fired else Detector.HOLD.value
        if t >= self._alarm_from:
            if progress_steps > self._progress_limit[stage]:
                fired = f"{fired}+{Detector.PROGRESS.value}" if fired else Detector.PROGRESS.value
            if self._tide_alarms and tide > threshold:
                fired = f"{fired}+{Detector.TIDE.value}" if fired else Detector.TIDE.value
        progress_s = math.nan if progress_steps < 0 else progress_steps / self.config.control_hz
        if not fired:
            if self._cooldown_left > 0:
                self._cooldown_left -= 1
            return self._finish(
                DecisionKind.ACT, action, tide, t, sims, None, "", threshold, False, "", progress_s, change,
                steady,
            )  # fmt: skip
        if not self.config.intervene:
            why = self._why(fired, tide, threshold, progress_s, change, stage)
            return self._finish(
                DecisionKind.ACT, action, tide, t, sims, None, f"{why}; observing only (intervene=false): acting",
                threshold, True, fired, progress_s, change, steady,
            )  # fmt: skip
        if self._cooldown_left > 0:
            self._cooldown_left -= 1
            return self._finish(
                DecisionKind.ACT, action, tide, t, sims, None, "failure flagged during the post-respawn cooldown",
                threshold, True, fired, progress_s, change, steady,
            )  # fmt: skip
        why = self._why(fired, tide, threshold, progress_s, change, stage)
        if self.config.max_respawns and self.respawn_count >= self.config.max_respawns:
            self._enter_hold(_Hold.BUDGET, position, -1, math.nan, math.nan)
            return self._finish(
                DecisionKind.HOLD, self._hold_pos, tide, t, sims, None, f"{why}; {self._hold_reason()}",
                threshold, True, fired, progress_s, change,
            )  # fmt: skip
        if self._stays(t, fired, position):
            # The ladder's rung "stay": -1, so a second alarm within the window takes rung 0.
            self._rung = -1
            self._last_respawn_end = t
            self._agg.reset()  # the plan made before the scene changed is stale, as at a respawn
            return self._finish(
                DecisionKind.ACT, action, tide, t, sims, None,
                f"{why}; every gripper open, holding nothing: the policy re-plans from here (another "
                f"alarm within {self.config.ladder_window_s:g} s respawns)",
                threshold, True, fired, progress_s, change, steady,
            )  # fmt: skip
        k, skipped = self._pick_target(t, scene)
        if skipped:
            why += "; " + skipped
        extra = (fired, progress_s, change)
        if k >= 0:
            assert self._tracker is not None
            assert self.db is not None
            target = self._tracker.snapshots[k].copy()
            return self._respawn(
                k, self.db.slot_names[k], target, position, tide, threshold, t, sims, why, extra
            )
        if k == -1:
            return self._respawn(
                -1, "start", self._start_target(t, fired), position, tide, threshold, t, sims, why, extra
            )
        policy = self.config.no_peak_policy
        if policy is NoPeakPolicy.RESPAWN_START:
            return self._respawn(
                -1, "start", self._start.copy(), position, tide, threshold, t, sims, why, extra
            )
        if policy is NoPeakPolicy.HOLD:
            self._enter_hold(_Hold.NO_PEAK, position, -1, math.nan, math.nan)
            return self._finish(
                DecisionKind.HOLD, self._hold_pos, tide, t, sims, None, f"{why}; {self._hold_reason()}",
                threshold, True, fired, progress_s, change,
            )  # fmt: skip
        return self._finish(
            DecisionKind.ACT, action, tide, t, sims, None, f"{why} but no slot has peaked; acting",
            threshold, True, fired, progress_s, change, steady,
        )  # fmt: skip

    def _why(
        self, fired: str, tide: float, threshold: float, progress_s: float, change: float, stage: int
    ) -> str:
        parts = []
        where = f" at {self.db.slot_names[stage]!r}" if self.db is not None else ""
        for name in fired.split("+"):
            if name == Detector.CHANGE.value:
                parts.append(f"change {change:.4g} > {self._change_limit[stage]:.4g}{where}")
            elif name == Detector.SCENE.value:
                parts.append(
                    f"an object moved {self._scene_score * 100:.3g} cm in a step > {self._scene_limit * 100:.3g} cm"
                )
            elif name == Detector.GRIP.value:
                parts.append(
                    f"gripper moved {self._grip_score * 1000:.3g} mm in a step > {self._grip_limit * 1000:.3g} mm"
                )
            elif name == Detector.HOLD.value:
                parts.append(
                    f"gripper closed to {-self._hold_score * 1000:.3g} mm, below every successful hold "
                    f"({-self._hold_limit * 1000:.3g} mm)"
                )
            elif name == Detector.PROGRESS.value:
                limit = self._progress_limit[stage] / self.config.control_hz
                parts.append(f"no progress for {progress_s:.2f} s > {limit:.2f} s{where}")
            else:
                parts.append(f"TIDE {tide:.6g} > threshold {threshold:.6g}")
        return "; ".join(parts)

    def _score_scene(self, t: int, scene: npt.NDArray[np.floating]) -> None:
        """The scene score of step t (the largest one-step move of a point, m; NaN unless the
        previous step passed a scene), then keep this step's scene. Scalar Python over the few
        points of a scene: no array temporaries on the hot path."""
        prev = self._prev_scene
        if self._prev_scene_step == t - 1:
            best = 0.0
            for i in range(0, scene.size, 3):
                dx = float(scene[i]) - float(prev[i])
                dy = float(scene[i + 1]) - float(prev[i + 1])
                dz = float(scene[i + 2]) - float(prev[i + 2])
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                if d > best:
                    best = d
            self._scene_score = best
        prev[...] = scene
        self._prev_scene_step = t

    def _note_motion(self, t: int, position: F32, action: F32) -> bool:
        """Record gripper motion at step t; whether no gripper moved within the gate window. Sets
        the grip score (the largest one-step move of a gripper's position; NaN unless its own
        gate window saw no command move and a previous position is known) and, under the same
        window, the hold score (minus the smallest gripper opening).

        Scalar Python for the one or two grippers of an arm: no array temporaries on the hot path.
        """
        prev_act, prev_pos = self._prev_grip_act, self._prev_grip_pos
        eps, check = self._gate_eps, self._has_prev_grip
        moved = False
        grip = math.nan
        low = math.inf  # the smallest opening
        for j, i in enumerate(self._grip):
            a, p = float(action[i]), float(position[i])
            if p < low:
                low = p
            if check:
                dp = abs(p - float(prev_pos[j]))
                if abs(a - float(prev_act[j])) > eps or (self._gate_position and dp > eps):
                    moved = True
                if not dp <= grip:  # the first gripper, or a larger move
                    grip = dp
            prev_act[j] = a
            prev_pos[j] = p
        if self._grip:
            self._has_prev_grip = True
        if moved and t >= self._gate_from:  # moves in the startup transient do not count
            self._last_motion = t
        if t - self._last_motion > self._grip_gate_steps:
            self._grip_score = grip
            self._hold_score = -low if self._grip else math.nan
        else:
            self._grip_score = self._hold_score = math.nan
        return t - self._last_motion > self._gate_steps

    def _start_target(self, t: int, fired: str) -> F32:
        target = self._start.copy()
        j = self.config.retry_jitter_rad
        if j > 0 and Detector.PROGRESS.value in fired.split("+"):
            rng = np.random.default_rng([self.respawn_count, t])
            offset = rng.uniform(-j, j, self.action_dim).astype(np.float32)
            offset[self._grip] = 0.0
            target += offset
        return target

    def _valid_target(self, k: int) -> bool:
        if not self.config.valid_targets_only or not self._grip:
            return True
        assert self._tracker is not None
        return bool(np.all(self._tracker.snapshots[k, self._grip] >= self.config.gripper_open_min_m))

    def _stays(self, t: int, fired: str, position: F32) -> bool:
        """Whether this alarm lets the policy re-plan in place (``stay_when_open``): the instant detectors
        alone fired, no alarm or respawn ended within the ladder's window, and every gripper is
        open (holding nothing)."""
        cfg = self.config
        if not cfg.stay_when_open or cfg.respawn_target is RespawnTarget.LATEST_PEAKED or not self._grip:
            return False
        if not set(fired.split("+")) <= _INSTANT:
            return False
        if self._last_respawn_end >= 0 and t - self._last_respawn_end <= cfg.ladder_window_steps:
            return False
        low = cfg.gripper_open_min_m
        return all(float(position[i]) >= low for i in self._grip)

    def _pick_target(self, t: int, scene: F32 | None) -> tuple[int, str]:
        """The target: -1 the start pose; >= 0 a slot; -2 none (no_peak_policy decides); and the
        note of the rungs the ladder's scene match skipped ("" when none). scene: this step's
        (None: unknown)."""
        cfg = self.config
        tracker = self._tracker
        if cfg.respawn_target is RespawnTarget.START:
            return -1, ""
        if cfg.respawn_target is RespawnTarget.LATEST_PEAKED:
            if tracker is None:
                return -2, ""
            k = tracker.latest_peaked(t)
            if k >= 0 and not self._valid_target(k):
                return -2, ""
            return (k if k >= 0 else -2), ""
        # The ladder: valid peaked slots, latest peak first, then the start pose.
        rungs: list[int] = []
        if tracker is not None:
            ok = tracker.peaked(t)
            order = np.argsort(-tracker.best_step, kind="stable")
            rungs = [int(k) for k in order if ok[k] and self._valid_target(int(k))]
        rungs.append(-1)
        recent = self._last_respawn_end >= 0 and t - self._last_respawn_end <= cfg.ladder_window_steps
        rung = min(self._rung + 1, len(rungs) - 1) if recent else 0
        tol = cfg.scene_match_m
        note = ""
        if tol is not None and scene is not None and tracker is not None:
            # On down past the checkpoints whose scene no longer matches this step's.
            here = scene.astype(np.float64).reshape(-1, 3)
            skipped: list[str] = []
            while rungs[rung] >= 0:
                k = rungs[rung]
                then = tracker.scenes[k].astype(np.float64).reshape(-1, 3)
                dist = float(np.max(np.sqrt(np.sum((here - then) ** 2, axis=1))))  # the farthest-moved point
                if not dist > tol:  # NaN, a scene not recorded, counts as a match
                    break
                assert self.db is not None
                skipped.append(f"{self.db.slot_names[k]!r} ({dist * 100:.3g} cm)")
                rung += 1
            if skipped:
                names = ", ".join(skipped)
                note = f"the scene moved more than {tol * 100:.3g} cm since {names}: skipped"
        self._rung = rung
        return rungs[rung], note

    def _finish(
        self,
        kind: DecisionKind,
        action: F32,
        tide: float,
        t: int,
        sims: F32,
        plan: RespawnPlan | None,
        reason: str,
        threshold: float | None = None,
        failing: bool = False,
        detector: str = "",
        progress_s: float = math.nan,
        change: float = math.nan,
        steady: bool = False,
    ) -> Decision:
        self.step_index = t + 1
        return Decision(
            kind=kind,
            action=action.copy(),
            tide=tide,
            threshold=self.calibration.threshold_at(t) if threshold is None else threshold,
            failing=failing,
            similarities=sims.copy(),
            step_index=t,
            respawn=plan,
            reason=reason,
            detector=detector,
            progress_s=progress_s,
            change=change,
            steady=steady,
            grip=self._grip_score,
            hold=self._hold_score,
            scene=self._scene_score,
        )

    def _respawn(
        self,
        k: int,
        name: str,
        target: F32,
        position: F32,
        tide: float,
        threshold: float,
        t: int,
        sims: F32,
        why: str,
        extra: tuple[str, float, float] = ("tide", math.nan, math.nan),
    ) -> Decision:
        origin = np.asarray(position, dtype=np.float32)  # as the state keeps it: rebuilt bit for bit
        via = self._lift(origin, target) if self.config.respawn_lift_m else None
        n = trajectory_steps(origin, target, self._max_step) if via is None else float(sum(via[2]))
        if n > self.config.max_respawn_steps:
            # Never plan (or store) an unbounded trajectory: hold for a person instead.
            self._enter_hold(_Hold.TOO_FAR, position, k, n, math.nan)  # (similarity: the steps)
            return self._finish(
                DecisionKind.HOLD, self._hold_pos, tide, t, sims, None, f"{why}; {self._hold_reason()}",
                threshold, True, *extra,
            )  # fmt: skip
        if via is None:
            traj = line_trajectory(origin, target, int(n), self.config.settle_steps)
        else:
            traj = via_trajectory((origin, via[0], via[1], target), via[2], self.config.settle_steps)
        reason = (
            f"{why}; respawn to {'slot ' + str(k) + ' ' if k >= 0 else ''}{name!r} in {traj.shape[0]} steps"
        )
        if via is not None:
            reason += f" (open {via[2][0]}, lift {via[2][1]}, travel {via[2][2]})"
        plan = RespawnPlan(k, name, target, traj, reason)
        # The plan that led here is stale: drop it. Slot data is kept (Algorithm 1), or, with
        # forget_later_slots, cut back to what the robot has returned to.
        self._agg.reset()
        if self.config.reset_statistic_on_respawn:
            self._stat.reset()
        tracker = self._tracker
        if self.config.forget_later_slots and tracker is not None:
            if k < 0:
                tracker.reset()
            else:
                tracker.forget_after(int(tracker.best_step[k]))
        self.respawn_count += 1
        self._traj = traj
        self._traj_from[...] = origin
        self._via = via
        self._traj_pos = 1
        self._pending_verify = k if self.config.verify_after_respawn else -2
        self._phase = _Phase.RESPAWNING
        if traj.shape[0] == 1:
            self._end_trajectory(t)
        return self._finish(
            DecisionKind.RESPAWN, traj[0], tide, t, sims, plan, reason, threshold, True, *extra
        )

    def _lift(self, origin: F32, target: F32) -> tuple[F32, F32, tuple[int, int, int]] | None:
        """The released and lifted waypoints (`lift_waypoints`) and each leg's rows at the speed
        limits; None where neither moves anything (the straight line, as without the lift) or a
        lifted trajectory would outlast ``max_respawn_s`` (the straight line, and the caller's
        distance check, then decide)."""
        released, lifted = lift_waypoints(origin, target, self.config.respawn_lift_m)
        if np.array_equal(released, origin) and np.array_equal(lifted, origin):
            return None
        ends = ((origin, released), (released, lifted), (lifted, target))
        steps = [0.0 if np.array_equal(a, b) else trajectory_steps(a, b, self._max_step) for a, b in ends]
        if not sum(steps) <= self.config.max_respawn_steps:  # (inf and nan fail too)
            return None
        return released, lifted, (int(steps[0]), int(steps[1]), int(steps[2]))

    def _end_trajectory(self, t: int) -> None:
        self._phase = _Phase.NORMAL
        self._cooldown_left = self.config.cooldown_steps
        self._traj = np.zeros((0, self.action_dim), dtype=np.float32)
        self._traj_from.fill(0.0)
        self._via = None
        self._traj_pos = 0
        self._last_respawn_end = t
        self._det.restart_progress(t + 1)
        if self.config.retry_n_execute:  # the next step takes a fresh chunk to execute
            self._replay = True
            self._plan_pos = self.config.retry_n_execute

    def _verify_gate(self, k: int) -> float:
        if self.config.use_similarity_gates and self.db is not None and self.db.gates is not None:
            return float(self.db.gates[k])
        return self.config.verify_min_similarity

    def _enter_hold(self, code: _Hold, position: F32, slot: int, sim: float, gate: float) -> None:
        self._phase = _Phase.HOLD
        self._hold = code
        self._hold_pos[...] = position
        self._hold_slot = slot
        self._hold_similarity = sim
        self._hold_gate = gate

    def _hold_reason(self) -> str:
        if self._hold is _Hold.NO_PEAK:
            return "holding: failure flagged with no peaked slot (no_peak_policy=hold)"
        if self._hold is _Hold.BUDGET:
            return f"holding: the respawn budget ({self.config.max_respawns} per episode) is spent"
        if self._hold is _Hold.TOO_FAR:
            steps, k = self._hold_similarity, self._hold_slot
            name = "start" if k < 0 or self.db is None else self.db.slot_names[k]
            need = f"{steps / self.config.control_hz:.3g} s" if math.isfinite(steps) else "forever"
            return (
                f"holding: the respawn to {name!r} would take {need}, over max_respawn_s="
                f"{self.config.max_respawn_s:g} at the speed limits (is the reported position plausible?)"
            )
        name = self.db.slot_names[self._hold_slot] if self.db is not None else str(self._hold_slot)
        return (
            f"holding: after the respawn to {name!r} the similarity {self._hold_similarity:.4f} "
            f"did not reach the gate {self._hold_gate:.4f} (scene not in the checkpoint state)"
        )

    # --- serialization ----------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """The mutable state: fixed header, raw little-endian arrays, CRC-32 of all of it."""
        agg = self._agg
        is_queue = isinstance(agg, ActionQueue)
        last_progress, prev_step, has_prev, stage = self._det.state()
        tr = self._tracker
        scene_dim = 0 if tr is None else tr.scene_dim
        prev_dim = self._scene_dim if self._scene_watch and self._prev_scene_step >= 0 else 0
        via = self._via
        version = (
            _VERSION_VIA if via is not None
            else _VERSION if prev_dim else _VERSION_SLOT_SCENES if scene_dim else _VERSION_WITHOUT_SCENES
        )  # fmt: skip
        header = _HEADER.pack(
            _MAGIC, version, self.chunk_size, self.action_dim,
            self.n_slots, self.feature_dim, int(is_queue), self.calibration.tide.n_execute, self.step_index,
            agg.position if isinstance(agg, ActionQueue) else agg.steps,
            int(agg.has_chunk) if isinstance(agg, ActionQueue) else 0,
            int(self._phase), int(self._has_start), int(self._hold), self._traj.shape[0], self._traj_pos,
            self._cooldown_left, self._pending_verify, self._hold_slot, self.respawn_count,
            self._stat.smoothed, self._hold_similarity, self._hold_gate,
            last_progress, prev_step, int(has_prev), self._rung, self._last_respawn_end,
            max(self._last_motion, -(2**62)), int(self._has_prev_grip), stage,
        )  # fmt: skip
        parts = [header, _RETRY.pack(int(self._replay), self._plan_pos), _le(agg.state_plan(), "<f8")]
        if tr is not None:
            parts += [_le(tr.max_similarity, "<f4"), _le(tr.best_step, "<i8"), _le(tr.snapshots, "<f4")]
        # The trajectory as its two ends: the rows are rebuilt from them (`line_trajectory`).
        target = self._traj[-1] if self._traj.shape[0] else self._traj_from
        parts += [_le(self._start, "<f4"), _le(self._hold_pos, "<f4"), _le(self._traj_from, "<f4")]
        parts.append(_le(target, "<f4"))
        parts += [
            _le(self._det.previous_feature, "<f4"),
            _le(self._prev_grip_pos, "<f4"),
            _le(self._prev_grip_act, "<f4"),
        ]
        if self._replay:
            parts.append(_le(self._plan, "<f4"))
        if prev_dim or via is not None:  # (v6, v7) slot scenes if recorded, previous scene if held
            parts.append(_SCENES.pack(scene_dim, prev_dim, self._prev_scene_step if prev_dim else -2))
            if scene_dim:
                assert tr is not None
                parts.append(_le(tr.scenes, "<f4"))
            if prev_dim:
                parts.append(_le(self._prev_scene, "<f4"))
            if via is not None:  # (v7) the lifted trajectory's legs and waypoints
                parts += [_VIA.pack(*via[2]), _le(via[0], "<f4"), _le(via[1], "<f4")]
        elif scene_dim:  # (v5) the scenes at the slot maxima
            assert tr is not None
            parts += [_SCENE.pack(scene_dim), _le(tr.scenes, "<f4")]
        body = b"".join(parts)
        return body + _CRC.pack(zlib.crc32(body))

    def load_bytes(self, data: bytes) -> None:
        """Replace this session's state with ``data`` (from ``to_bytes`` of a matching session)."""
        view = memoryview(data)
        if len(view) < _HEADER.size + _CRC.size:
            raise ValueError(f"session state too short ({len(view)} bytes)")
        (crc,) = _CRC.unpack_from(view, len(view) - _CRC.size)
        if zlib.crc32(view[: len(view) - _CRC.size]) != crc:
            raise ValueError("session state checksum mismatch (corrupt or truncated)")
        h = _HEADER.unpack_from(view, 0)
        magic, version, k, d, s, fd, is_queue, n_exec = h[:8]
        if magic != _MAGIC:
            raise ValueError("not a Rewind session state")
        if version not in _READS:
            raise ValueError(f"session state format version {version}, this build reads {list(_READS)}")
        mine = (
            self.chunk_size, self.action_dim, self.n_slots, self.feature_dim,
            int(isinstance(self._agg, ActionQueue)), self.calibration.tide.n_execute,
        )  # fmt: skip
        if (k, d, s, fd, is_queue, n_exec) != mine:
            raise ValueError(
                f"session state shapes (K, D, S, d, queue, n_execute) = {(k, d, s, fd, is_queue, n_exec)} "
                f"do not match this session's {mine}"
            )
        (step_index, agg_steps, has_chunk, phase, has_start, hold, traj_len, traj_pos, cooldown,
         pending, hold_slot, respawns, smoothed, hold_sim, hold_gate, last_progress, prev_step,
         has_prev, rung, last_end, last_motion, has_prev_grip, stage) = h[8:]  # fmt: skip
        g = len(self._grip)
        replay, plan_pos, off = 0, 0, _HEADER.size
        if version >= 4:
            if len(view) < off + _RETRY.size + _CRC.size:
                raise ValueError(f"session state too short ({len(view)} bytes)")
            replay, plan_pos = _RETRY.unpack_from(view, off)
            off += _RETRY.size
        settle = self.config.settle_steps  # the trajectory's last rows: its target, held
        expected = (
            off + 8 * k * d + (4 * s + 8 * s + 4 * s * d) + 16 * d
            + 4 * fd + 8 * g + (4 * k * d if replay else 0) + _CRC.size
        )  # fmt: skip
        scene_dim = prev_dim = 0
        prev_scene_step = -2
        section = _SCENES if version >= 6 else _SCENE
        if version >= 5:
            at = expected - _CRC.size
            if len(view) < at + section.size + _CRC.size:
                raise ValueError(f"session state too short ({len(view)} bytes)")
            if version >= 6:
                scene_dim, prev_dim, prev_scene_step = _SCENES.unpack_from(view, at)
                if version == _VERSION_VIA and prev_dim == 0:  # no previous scene held
                    bad = prev_scene_step != -2 or (scene_dim and (s == 0 or scene_dim % 3))
                else:
                    bad = (
                        (scene_dim and (s == 0 or scene_dim != prev_dim)) or prev_dim == 0 or prev_dim % 3
                        or not 0 <= prev_scene_step < step_index or not self._scene_watch
                    )  # fmt: skip
                if bad:
                    raise ValueError("session state scene section out of range")
            else:
                (scene_dim,) = _SCENE.unpack_from(view, at)
                if s == 0 or scene_dim == 0 or scene_dim % 3:
                    raise ValueError("session state scene section out of range")
            expected += section.size + 4 * s * scene_dim + 4 * prev_dim
        legs: tuple[int, ...] = ()
        if version == _VERSION_VIA:
            at = expected - _CRC.size
            if len(view) < at + _VIA.size + _CRC.size:
                raise ValueError(f"session state too short ({len(view)} bytes)")
            legs = _VIA.unpack_from(view, at)
            if (
                d % 7 or not self.config.respawn_lift_m or sum(legs) < 1
                or sum(legs) + settle != traj_len or phase != _Phase.RESPAWNING
            ):  # fmt: skip
                raise ValueError("session state lifted trajectory out of range")
            expected += _VIA.size + 8 * d
        if len(view) != expected:
            raise ValueError(f"session state is {len(view)} bytes, expected {expected}")
        if not (
            0 <= phase <= 2 and 0 <= hold <= 4 and traj_pos <= traj_len and step_index >= 0
            and 0 <= stage < max(1, s) and traj_len <= self.config.max_respawn_steps + settle
            and (traj_len == 0 or traj_len > settle) and replay in (0, 1) and 0 <= plan_pos <= k
        ):  # fmt: skip
            raise ValueError("session state fields out of range")
        plan, off = _take(view, off, "<f8", (k, d))
        if s:
            max_sim, off = _take(view, off, "<f4", (s,))
            best, off = _take(view, off, "<i8", (s,))
            snaps, off = _take(view, off, "<f4", (s, d))
        start, off = _take(view, off, "<f4", (d,))
        hold_pos, off = _take(view, off, "<f4", (d,))
        traj_from, off = _take(view, off, "<f4", (d,))
        traj_to, off = _take(view, off, "<f4", (d,))
        prev_feat, off = _take(view, off, "<f4", (fd,))
        grip_pos, off = _take(view, off, "<f4", (g,))
        grip_act, off = _take(view, off, "<f4", (g,))
        if replay:
            plan_rows, off = _take(view, off, "<f4", (k, d))
        if version >= 5:
            off += section.size
        if scene_dim:
            scenes, off = _take(view, off, "<f4", (s, scene_dim))
        if prev_dim:
            prev_scene, off = _take(view, off, "<f4", (prev_dim,))
        via: tuple[F32, F32, tuple[int, int, int]] | None = None
        if legs:
            off += _VIA.size
            released, off = _take(view, off, "<f4", (d,))
            lifted, off = _take(view, off, "<f4", (d,))
            via = (np.array(released, np.float32), np.array(lifted, np.float32), (legs[0], legs[1], legs[2]))
        # All parsed: now mutate.
        if isinstance(self._agg, ActionQueue):
            self._agg.load_state(plan.astype(np.float64), agg_steps, bool(has_chunk))
        else:
            self._agg.load_state(plan.astype(np.float64), agg_steps)
        self._stat.smoothed = smoothed
        if self._tracker is not None:
            self._tracker.max_similarity[...] = max_sim
            self._tracker.best_step[...] = best
            self._tracker.snapshots[...] = snaps
            self._tracker.set_scene_dim(scene_dim)
            if scene_dim:
                self._tracker.scenes[...] = scenes
        self.step_index = step_index
        self._phase = _Phase(phase)
        self._has_start = bool(has_start)
        self._hold = _Hold(hold)
        self._traj_from[...] = traj_from
        if via is not None:
            points = (self._traj_from, via[0], via[1], traj_to.astype(np.float32))
            self._traj = via_trajectory(points, via[2], settle)
        elif traj_len:
            self._traj = line_trajectory(
                self._traj_from, traj_to.astype(np.float32), traj_len - settle, settle
            )
        else:
            self._traj = np.zeros((0, d), dtype=np.float32)
        self._via = via
        self._traj_pos = traj_pos
        self._cooldown_left = cooldown
        self._pending_verify = pending
        self._hold_slot = hold_slot
        self.respawn_count = respawns
        self._hold_similarity = hold_sim
        self._hold_gate = hold_gate
        self._start[...] = start
        self._hold_pos[...] = hold_pos
        self._det.load(last_progress, prev_step, bool(has_prev), prev_feat.astype(np.float32), stage)
        self._rung = rung
        self._last_respawn_end = last_end
        self._last_motion = last_motion
        self._has_prev_grip = bool(has_prev_grip)
        self._prev_grip_pos[...] = grip_pos
        self._prev_grip_act[...] = grip_act
        self._replay = bool(replay)
        self._plan_pos = plan_pos
        if replay:
            self._plan[...] = plan_rows
        self._scene_dim = prev_dim or scene_dim
        self._prev_scene = (
            np.array(prev_scene, dtype=np.float32)
            if prev_dim
            else np.zeros(self._scene_dim, dtype=np.float32)
        )
        self._prev_scene_step = prev_scene_step

    @classmethod
    def from_bytes(
        cls, data: bytes, config: SafeguardConfig, calibration: Calibration, db: CheckpointDB | None
    ) -> SafeguardSession:
        session = cls(config, calibration, db)
        session.load_bytes(data)
        return session


def _check_vector(x: object, n: int, name: str, finite: bool = True) -> None:
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(x).__name__}")
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    if x.dtype != np.float32 and x.dtype != np.float64:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")
    # (features skip this: the norm in SlotTracker.similarities already rejects non-finite ones)
    if finite and not math.isfinite(float(np.add.reduce(x, axis=None))):
        raise ValueError(f"{name} contains non-finite values")


def _le(a: npt.NDArray[np.generic], dtype: str) -> bytes:
    return np.ascontiguousarray(a, dtype=dtype).tobytes()


def _take(
    view: memoryview, off: int, dtype: str, shape: tuple[int, ...]
) -> tuple[npt.NDArray[np.generic], int]:
    count = math.prod(shape)
    arr = np.frombuffer(view, dtype=dtype, count=count, offset=off).reshape(shape)
    return arr, off + arr.nbytes
