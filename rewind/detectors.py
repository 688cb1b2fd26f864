"""The detector suite: TIDE, a progress clock and a sudden-change score, fused under one budget.

Every detector is zero-shot: its threshold is a split-conformal bound learned from *successful*
rollouts only, one score per episode (its maximum from step ``trim`` on), so a detector's
false-alarm rate is bounded per episode, not per step. The episode-level budget ``alpha_total``
is split evenly across the detectors that may alarm (a union bound): a successful episode is
flagged by any of them with probability <= alpha_total.

- ``tide`` (the paper's, eq. 4, optionally smoothed): chunk-to-chunk disagreement. It sees a
  policy hesitating between modes, and misses a policy that stalls confidently.
- ``progress``: seconds since any checkpoint slot's similarity last reached a new high (by more
  than ``progress_margin``). A successful episode keeps approaching its next checkpoint; a stall,
  a missed grasp that never closes on the object, or a loop that goes nowhere stops the clock's
  resets. Restarted when a respawn trajectory ends.
- ``change``: the cosine distance between consecutive encoder features, 1 - cos(f_t, f_{t-1}).
  An object teleported, pushed or taken away moves the feature in one step by far more than the
  robot's own motion does, so a disturbance is caught within a step or two.
- ``scene``: how far any tracked object point moved in one step (m, the largest over the
  points), from the scene a step passes (object positions: the sim's environment state, or a
  tracker's estimates on a robot, `rewind.scene.scene_points`). An object taken away, put back or
  pushed jumps by centimetres in a step; carried by the gripper it moves at the arm's speed. It
  needs no gate, so it also sees a disturbance right after a grasp, where ``change`` is blind.
  Without a scene it scores nothing.
- ``grip``: how far a gripper's measured position moved in one step (m, the largest over the
  grippers) while no gripper command has moved within its own, shorter gate window. A held object that is
  pulled out or slips lets the fingers close under a constant command; an object pushed into
  open fingers moves them. A policy's feature may barely see it (a camera policy: the cube taken
  from the hand changes a few pixels), the fingers do. Blind, like ``change``, while a gripper is
  commanded to move: the robot's own grasps move the fingers by design.

``DetectorState`` is the online part (a few scalars and the previous unit feature), used alike
by `rewind.safeguard.SafeguardSession` online and by the evaluation offline
(``score_series``), so both compute the same numbers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class Detector(StrEnum):
    TIDE = "tide"
    PROGRESS = "progress"
    CHANGE = "change"
    GRIP = "grip"
    HOLD = "hold"
    SCENE = "scene"


# When several detectors fire on one step, the decision names them in this order.
DETECTOR_ORDER = (
    Detector.CHANGE, Detector.SCENE, Detector.GRIP, Detector.HOLD, Detector.PROGRESS, Detector.TIDE
)  # fmt: skip
# Detectors watched from ``change_from`` on (a short startup transient) rather than the trim.
EARLY_DETECTORS = frozenset({Detector.CHANGE, Detector.SCENE, Detector.GRIP, Detector.HOLD})


@dataclass(frozen=True, slots=True)
class DetectorThreshold:
    """One calibrated detector: alarm when its score exceeds ``threshold``.

    alpha: its share of the episode-level budget. n_scores: calibration episodes behind it.
    alpha_effective: 1/(n+1) when n episodes could not support alpha (the largest score is used).
    scores: the per-episode maxima the bound was taken over (() where not recorded).
    """

    detector: Detector
    threshold: float
    alpha: float
    n_scores: int
    alpha_effective: float
    scores: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "detector", Detector(self.detector))
        object.__setattr__(self, "scores", tuple(float(x) for x in self.scores))
        if not all(math.isfinite(x) for x in self.scores):
            raise ValueError(f"{self.detector.value}: scores must be finite")
        if math.isnan(self.threshold):
            raise ValueError(f"{self.detector.value}: threshold must not be NaN")
        if not 0.0 < self.alpha < 1.0 or not 0.0 < self.alpha_effective < 1.0:
            raise ValueError(f"{self.detector.value}: alpha must be in (0, 1)")
        if self.n_scores < 1:
            raise ValueError(f"{self.detector.value}: needs at least one calibration episode")


@dataclass(frozen=True, slots=True)
class DetectorSet:
    """The detectors a calibration alarms on, with their thresholds and shared settings.

    alpha_total: the episode-level false-alarm budget split across ``entries``.
    progress_margin: similarity gain that counts as progress. control_hz: converts steps to s.
    gate_eps / gate_steps: the change and grip scores are blind while any gripper has moved by
        more than gate_eps (m) within the last gate_steps steps: the robot's own grasps and
        releases move the feature (and the fingers) as much as a disturbance does.
        grip_gate_steps: the grip score's window, shorter: the fingers settle within a few steps
        of their command's last move, while the feature keeps moving longer; a short window lets
        it see an object pulled out right after the grasp. gate_position: the measured gripper
        position
        counts as well as the command (off: the command alone, so a gripper forced open by
        something else is a disturbance, not the robot's doing).
    change_from: the first step the change and grip scores were calibrated on and may alarm (-1:
        the calibration's trim, as the other detectors). Its startup transient is a few steps, so it
        can watch the approach that the progress clock's trim still hides.
    progress_scale / change_scale: (S,) per-stage scales, or () for none. The stage is the slot
        whose similarity made the latest progress (the checkpoint being approached); a score is
        divided by its stage's scale before it meets the threshold, so a stage that is slow or
        busy by nature (pushing a drawer, a grasp) does not set the bound for the quick ones.
        The thresholds of progress and change are then in units of their scale.
    gate_from: gripper motion before this step does not close the gates: the startup transient
        of an episode's first chunks (a flow-matching head's first samples disagree on the
        gripper command by a few mm, which would blind the change score through the approach,
        where a nudge comes). -1: every move counts (the calibrations made before it).
    scene_frame: the frame of the scenes the ``scene`` detector was calibrated on
        (`rewind.scene.scene_points`: ``world``, ``fixture`` or ``objects``); a caller passes its
        scenes in the same frame. "" where the set has no scene detector.
    """

    entries: tuple[DetectorThreshold, ...]
    alpha_total: float
    progress_margin: float = 1e-3
    control_hz: float = 30.0
    gate_eps: float = 1e-3
    gate_steps: int = 15
    gate_position: bool = False
    change_from: int = -1
    progress_scale: tuple[float, ...] = ()
    change_scale: tuple[float, ...] = ()
    grip_gate_steps: int = 4
    gate_from: int = -1
    scene_frame: str = ""

    def __post_init__(self) -> None:
        for name in ("progress_scale", "change_scale"):
            v = tuple(float(x) for x in getattr(self, name))
            if any(not (math.isfinite(x) and x > 0) for x in v):
                raise ValueError(f"{name} must hold finite values > 0")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "entries", tuple(self.entries))
        names = [e.detector for e in self.entries]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"detectors must be distinct and at least one, got {[n.value for n in names]}")
        if not 0.0 < self.alpha_total < 1.0:
            raise ValueError(f"alpha_total must be in (0, 1), got {self.alpha_total}")
        if not (math.isfinite(self.progress_margin) and self.progress_margin >= 0):
            raise ValueError("progress_margin must be finite and >= 0")
        if not (math.isfinite(self.control_hz) and self.control_hz > 0):
            raise ValueError("control_hz must be finite and > 0")
        if (
            not (math.isfinite(self.gate_eps) and self.gate_eps >= 0)
            or min(self.gate_steps, self.grip_gate_steps) < 0
        ):
            raise ValueError("gate_eps, gate_steps and grip_gate_steps must be >= 0")
        if self.change_from < -1 or self.gate_from < -1:
            raise ValueError("change_from and gate_from must be >= -1")
        if (Detector.SCENE in names) != bool(self.scene_frame):
            raise ValueError(
                "scene_frame names the scene detector's frame: set exactly when it is a detector"
            )
        if self.scene_frame:
            from rewind.model_settings import SCENE_FRAMES

            if self.scene_frame not in SCENE_FRAMES:
                raise ValueError(f"unknown scene_frame {self.scene_frame!r}: {', '.join(SCENE_FRAMES)}")

    def threshold(self, detector: Detector) -> float:
        """The threshold of ``detector``, +inf when it does not alarm."""
        for e in self.entries:
            if e.detector is detector:
                return e.threshold
        return math.inf

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.detector.value for e in self.entries)

    def to_dict(self) -> dict[str, object]:
        return {
            "alpha_total": self.alpha_total,
            "progress_margin": self.progress_margin,
            "control_hz": self.control_hz,
            "gate_eps": self.gate_eps,
            "gate_steps": self.gate_steps,
            "gate_position": self.gate_position,
            "change_from": self.change_from,
            "progress_scale": list(self.progress_scale),
            "change_scale": list(self.change_scale),
            "grip_gate_steps": self.grip_gate_steps,
            **({"gate_from": self.gate_from} if self.gate_from >= 0 else {}),
            **({"scene_frame": self.scene_frame} if self.scene_frame else {}),
            "entries": [
                {
                    "detector": e.detector.value,
                    "threshold": e.threshold if math.isfinite(e.threshold) else repr(e.threshold),
                    "alpha": e.alpha,
                    "n_scores": e.n_scores,
                    "alpha_effective": e.alpha_effective,
                    **({"scores": list(e.scores)} if e.scores else {}),
                }
                for e in self.entries
            ],
        }

    @classmethod
    def from_dict(cls, doc: object) -> DetectorSet:
        if not isinstance(doc, Mapping):
            raise ValueError("detectors must be an object")
        try:
            entries = []
            for e in doc["entries"]:
                thr = e["threshold"]
                if isinstance(thr, str) and thr not in ("inf", "-inf"):
                    raise ValueError(f"not a threshold: {thr!r}")
                entries.append(
                    DetectorThreshold(
                        detector=Detector(e["detector"]),
                        threshold=float(thr),
                        alpha=float(e["alpha"]),
                        n_scores=int(e["n_scores"]),
                        alpha_effective=float(e["alpha_effective"]),
                        scores=tuple(float(x) for x in e.get("scores", ())),
                    )
                )
            return cls(
                entries=tuple(entries),
                alpha_total=float(doc["alpha_total"]),
                progress_margin=float(doc["progress_margin"]),
                control_hz=float(doc["control_hz"]),
                gate_eps=float(doc["gate_eps"]),
                gate_steps=int(doc["gate_steps"]),
                gate_position=bool(doc.get("gate_position", False)),
                change_from=int(doc.get("change_from", -1)),
                progress_scale=tuple(float(x) for x in doc.get("progress_scale", ())),
                change_scale=tuple(float(x) for x in doc.get("change_scale", ())),
                grip_gate_steps=int(doc.get("grip_gate_steps", 4)),
                gate_from=int(doc.get("gate_from", -1)),
                scene_frame=str(doc.get("scene_frame", "")),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed detectors: {exc!r}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)


class DetectorState:
    """Online state of the progress clock and the change score (the TIDE state lives in
    `rewind.tide.TideStatistic`).

    Per step: ``progress(t, gained)`` with ``gained`` = the largest gain of any slot's similarity
    over its running maximum this step, and ``change(t, feature)``.
    """

    __slots__ = (
        "_prev",
        "_scratch",
        "feature_dim",
        "has_prev",
        "last_progress",
        "margin",
        "prev_step",
        "stage",
    )

    def __init__(self, feature_dim: int, margin: float) -> None:
        self.feature_dim = int(feature_dim)
        self.margin = float(margin)
        self._prev: F32 = np.zeros(self.feature_dim, dtype=np.float32)
        self._scratch: F32 = np.zeros(self.feature_dim, dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        self.last_progress = 0
        self.stage = 0
        self.prev_step = -2
        self.has_prev = False
        self._prev.fill(0.0)

    @property
    def previous_feature(self) -> F32:
        return self._prev

    def restart_progress(self, step: int) -> None:
        """The clock starts again at ``step`` (after a respawn trajectory)."""
        self.last_progress = int(step)

    def progress(self, step: int, gained: float, slot: int = 0) -> int:
        """Steps since the last progress, counting this step's gain (> margin resets the clock and
        makes ``slot``, the one that gained most, the current stage)."""
        if gained > self.margin:
            self.last_progress = step
            self.stage = slot
        return step - self.last_progress

    def change(self, step: int, feature: F32, unit: F32 | None = None, inv_norm: float = math.nan) -> float:
        """1 - cos(f_t, f_{t-1}); NaN when the previous step had no feature. Stores f_t / |f_t|.

        unit, inv_norm: f_t / |f_t| and 1 / |f_t| when the caller has them already (the slot
        tracker normalizes every feature), which saves a norm and a scaling per step; the result
        is the same to the bit.
        """
        if unit is None or math.isnan(inv_norm):
            norm = math.sqrt(float(np.dot(feature, feature)))
            if not (norm > 0.0 and math.isfinite(norm)):
                raise ValueError("feature must be finite and non-zero")
            inv_norm = 1.0 / norm
            np.multiply(feature, inv_norm, out=self._scratch)
            unit = self._scratch
        score = math.nan
        if self.has_prev and self.prev_step == step - 1:
            score = max(0.0, 1.0 - float(np.dot(self._prev, feature)) * inv_norm)
        self._prev[...] = unit
        self.has_prev = True
        self.prev_step = step
        return score

    def state(self) -> tuple[int, int, bool, int]:
        return self.last_progress, self.prev_step, self.has_prev, self.stage

    def load(self, last_progress: int, prev_step: int, has_prev: bool, prev: F32, stage: int = 0) -> None:
        self.last_progress = int(last_progress)
        self.stage = int(stage)
        self.prev_step = int(prev_step)
        self.has_prev = bool(has_prev)
        self._prev[...] = prev


# --- offline: score series of recorded rollouts, and calibration -------------------------------
@dataclass(frozen=True, slots=True)
class ScoreSeries:
    """Per-step scores of one rollout: progress (s) and change, (T,) float64 (NaN where
    undefined), and the stage (T,) int64 (the slot of the latest progress)."""

    progress_s: F64
    change: F64
    stage: npt.NDArray[np.int64]


def steps_since_gripper_motion(
    positions: npt.ArrayLike,
    actions: npt.ArrayLike,
    gripper_dims: Sequence[int],
    *,
    eps: float,
    use_position: bool = False,
    from_step: int = -1,
) -> npt.NDArray[np.int64]:
    """(T,) steps since any gripper last moved by more than ``eps`` (its command, and its position
    with ``use_position``); a very large number before any move or without a gripper. A gate of
    ``w`` steps is open where this exceeds ``w``. Moves before ``from_step`` do not count
    (``DetectorSet.gate_from``; -1: all do)."""
    pos = np.asarray(positions, dtype=np.float32)
    act = np.asarray(actions, dtype=np.float32)
    t_total = pos.shape[0]
    never = 10**9
    idx = np.asarray(gripper_dims, dtype=np.intp)
    if idx.size == 0 or t_total == 0:
        return np.full(t_total, never, dtype=np.int64)
    moved = np.zeros(t_total, dtype=bool)
    moved[1:] = (np.abs(np.diff(act[:, idx], axis=0)) > eps).any(axis=1)
    if use_position:
        moved[1:] |= (np.abs(np.diff(pos[:, idx], axis=0)) > eps).any(axis=1)
    if from_step > 0:
        moved[:from_step] = False
    out = np.empty(t_total, dtype=np.int64)
    last = -never
    for t in range(t_total):
        if moved[t]:
            last = t
        out[t] = t - last
    return out


def steady_mask(
    positions: npt.ArrayLike,
    actions: npt.ArrayLike,
    gripper_dims: Sequence[int],
    *,
    eps: float,
    steps: int,
    use_position: bool = False,
    from_step: int = -1,
) -> npt.NDArray[np.bool_]:
    """(T,) whether no gripper moved by more than ``eps`` (its command, and its position with
    ``use_position``) within the last ``steps`` steps: the change detector's gate, as
    `SafeguardSession` applies it online."""
    since = steps_since_gripper_motion(
        positions, actions, gripper_dims, eps=eps, use_position=use_position, from_step=from_step
    )
    return since > steps


def grip_series(positions: npt.ArrayLike, steady: npt.NDArray[np.bool_], gripper_dims: Sequence[int]) -> F64:
    """(T,) the grip score: the largest one-step move of any gripper's measured position (m), NaN
    at step 0, where the gate is closed (``steady`` False) and without a gripper; as
    `SafeguardSession` scores it online."""
    pos = np.asarray(positions, dtype=np.float32)
    t_total = pos.shape[0]
    out = np.full(t_total, np.nan)
    idx = np.asarray(gripper_dims, dtype=np.intp)
    if idx.size == 0 or t_total < 2:
        return out
    # The float32 positions' differences in float64, as the session takes them online.
    moved = np.abs(pos[1:, idx].astype(np.float64) - pos[:-1, idx].astype(np.float64)).max(axis=1)
    out[1:] = np.where(steady[1:], moved, np.nan)
    return out


def hold_series(positions: npt.ArrayLike, steady: npt.NDArray[np.bool_], gripper_dims: Sequence[int]) -> F64:
    """(T,) the hold score: minus the smallest gripper opening (m), NaN where the gate is closed
    (``steady`` False) and without a gripper; as `SafeguardSession` scores it online. It exceeds
    its bound when a still gripper has closed further than in any successful episode: on nothing
    (a missed grasp) or on an object that left it."""
    pos = np.asarray(positions, dtype=np.float32)
    out = np.full(pos.shape[0], np.nan)
    idx = np.asarray(gripper_dims, dtype=np.intp)
    if idx.size == 0 or pos.shape[0] == 0:
        return out
    low = pos[:, idx].astype(np.float64).min(axis=1)
    out[steady] = -low[steady]
    return out


def scene_series(scenes: npt.ArrayLike) -> F64:
    """(T,) the scene score: the largest one-step move of any point (m) of a (T, 3P) series of
    scenes, NaN at step 0 and where either step's scene is missing (a NaN row); as
    `SafeguardSession` scores it online (float32 points, differences in float64)."""
    sc = np.asarray(scenes, dtype=np.float32)
    if sc.ndim != 2 or sc.shape[1] == 0 or sc.shape[1] % 3:
        raise ValueError(f"scenes must be (T, 3P) with P >= 1, got {sc.shape}")
    out = np.full(sc.shape[0], np.nan)
    if sc.shape[0] < 2:
        return out
    p = sc.astype(np.float64).reshape(sc.shape[0], -1, 3)
    d = p[1:] - p[:-1]
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
    with np.errstate(invalid="ignore"):
        out[1:] = dist.max(axis=1)
    return out


def score_series(
    features: npt.ArrayLike, templates: F32, *, control_hz: float, margin: float = 1e-3
) -> ScoreSeries:
    """The progress clock and change score of one plain rollout (features (T, d), every step).

    Runs the same `DetectorState` and slot running-maximum the online session runs.
    """
    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 2 or f.shape[1] != templates.shape[1]:
        raise ValueError(f"features must be (T, {templates.shape[1]}), got {f.shape}")
    t_total = f.shape[0]
    st = DetectorState(f.shape[1], margin)
    best = np.full(templates.shape[0], -np.inf, dtype=np.float32)
    prog = np.empty(t_total)
    chg = np.empty(t_total)
    stage = np.empty(t_total, dtype=np.int64)
    unit = f / np.linalg.norm(f, axis=1, keepdims=True)
    sims = (unit @ templates.T).astype(np.float32)  # (T, S)
    for t in range(t_total):
        srow = sims[t]
        gain = srow - best
        k = int(np.argmax(gain))
        np.maximum(best, srow, out=best)
        prog[t] = st.progress(t, float(gain[k]), k) / control_hz
        chg[t] = st.change(t, f[t])
        stage[t] = st.stage
    return ScoreSeries(prog, chg, stage)


@dataclass(frozen=True, slots=True)
class SuiteRecord:
    """What calibrating the suite needs of one successful rollout (every step queried).

    tide: (T,) the TIDE series with the statistic's settings; features (T, d); positions and
    actions (T, D) in the action layout; scenes (T, 3P) the scene each step passed, in the
    frame the scene detector is calibrated in (None: no scene, so no scene score).
    """

    tide: F64
    features: F32
    positions: F32
    actions: F32
    scenes: F32 | None = None


def suite_scores(
    record: SuiteRecord,
    templates: F32,
    *,
    control_hz: float,
    gripper_dims: Sequence[int],
    margin: float = 1e-3,
    gate_eps: float = 1e-3,
    gate_steps: int = 15,
    gate_position: bool = False,
    progress_scale: Sequence[float] = (),
    change_scale: Sequence[float] = (),
    grip_gate_steps: int = 4,
    gate_from: int = -1,
) -> dict[Detector, F64]:
    """Per-step score of every detector on one plain rollout, as the online session alarms on
    them: progress and change divided by their stage's scale (when scales are given), the change
    and grip scores NaN where the gripper gate blinds them; the scene score only where the record
    has scenes."""
    s = score_series(record.features, templates, control_hz=control_hz, margin=margin)
    # One pass over the gripper motion serves both gates (the change score's and the grip score's).
    since = steps_since_gripper_motion(
        record.positions, record.actions, gripper_dims, eps=gate_eps, use_position=gate_position,
        from_step=gate_from,
    )  # fmt: skip
    change = np.where(since > gate_steps, s.change, np.nan)
    grip = grip_series(record.positions, since > grip_gate_steps, gripper_dims)
    hold = hold_series(record.positions, since > grip_gate_steps, gripper_dims)
    prog = s.progress_s
    if progress_scale:
        prog = prog / np.asarray(progress_scale)[s.stage]
    if change_scale:
        change = change / np.asarray(change_scale)[s.stage]
    out = {Detector.TIDE: np.asarray(record.tide, dtype=np.float64), Detector.PROGRESS: prog,
           Detector.CHANGE: change, Detector.GRIP: grip, Detector.HOLD: hold}  # fmt: skip
    if record.scenes is not None:
        out[Detector.SCENE] = scene_series(record.scenes)
    return out


def stage_scales(
    values: Sequence[F64], stages: Sequence[npt.NDArray[np.int64]], n_slots: int, *, trim: int, floor: float
) -> tuple[float, ...]:
    """(S,) the largest value seen in each stage (from step ``trim`` on), at least ``floor``; a
    stage never seen takes the largest value of any stage."""
    best = np.full(n_slots, -np.inf)
    for v, st in zip(values, stages, strict=True):
        v = np.asarray(v, dtype=np.float64)[trim:]
        st = np.asarray(st)[trim:]
        ok = ~np.isnan(v)
        np.maximum.at(best, st[ok], v[ok])
    seen = np.isfinite(best)
    top = float(best[seen].max()) if seen.any() else floor
    best[~seen] = top
    return tuple(float(max(x, floor)) for x in best)


def calibrate_suite(
    records: Sequence[SuiteRecord],
    templates: F32,
    detectors: Sequence[Detector | str],
    *,
    alpha_total: float,
    trim: int,
    control_hz: float,
    gripper_dims: Sequence[int],
    margin: float = 1e-3,
    gate_eps: float = 1e-3,
    gate_steps: int = 15,
    gate_position: bool = False,
    change_from: int = 5,
    grip_gate_steps: int = 4,
    gate_from: int = -1,
    per_stage: bool = False,
    fit_fraction: float = 0.5,
    progress_floor_s: float = 0.5,
    change_floor: float = 0.005,
    scene_frame: str = "",
) -> tuple[DetectorSet, DetectorThreshold]:
    """Thresholds for ``detectors`` from successful rollouts: alpha_total split evenly, one
    per-episode maximum per detector (from step ``trim`` on). Also returns TIDE's episode-level
    threshold (its share when it alarms, alpha_total otherwise) for the calibration's TIDE field.

    scene_frame: the frame of the records' scenes, recorded in the set when ``scene`` is one of
    the detectors (every record must then have scenes).

    per_stage: the leading ``fit_fraction`` of the episodes fix each stage's scale (its largest
    score there, at least the floor); the thresholds are then conformal bounds on the remaining
    episodes' scaled maxima (a split, so the bound stays valid). Without it: one scale (1).
    """
    names = tuple(Detector(d) for d in detectors)
    if not names:
        raise ValueError("name at least one detector")
    if not records:
        raise ValueError("no successful rollouts to calibrate on")
    p_scale: tuple[float, ...] = ()
    c_scale: tuple[float, ...] = ()
    if per_stage:
        if not 0.0 < fit_fraction < 1.0 or len(records) < 2:
            raise ValueError("per-stage scales need 0 < fit_fraction < 1 and at least 2 rollouts")
        n_fit = min(max(1, round(len(records) * fit_fraction)), len(records) - 1)
        raw = [
            score_series(r.features, templates, control_hz=control_hz, margin=margin) for r in records[:n_fit]
        ]
        steadies = [
            steady_mask(
                r.positions,
                r.actions,
                gripper_dims,
                eps=gate_eps,
                steps=gate_steps,
                use_position=gate_position,
                from_step=gate_from,
            )
            for r in records[:n_fit]
        ]
        s_count = templates.shape[0]
        stages = [x.stage for x in raw]
        p_scale = stage_scales(
            [x.progress_s for x in raw], stages, s_count, trim=trim, floor=progress_floor_s
        )
        c_scale = stage_scales(
            [np.where(st, x.change, np.nan) for x, st in zip(raw, steadies, strict=True)], stages, s_count,
            trim=change_from, floor=change_floor,
        )  # fmt: skip
        records = records[n_fit:]
    scores = [
        suite_scores(r, templates, control_hz=control_hz, gripper_dims=gripper_dims, margin=margin,
                     gate_eps=gate_eps, gate_steps=gate_steps, gate_position=gate_position,
                     progress_scale=p_scale, change_scale=c_scale, grip_gate_steps=grip_gate_steps,
                     gate_from=gate_from)
        for r in records
    ]  # fmt: skip
    return suite_thresholds(
        scores, names, alpha_total=alpha_total, trim=trim, control_hz=control_hz, margin=margin,
        gate_eps=gate_eps, gate_steps=gate_steps, gate_position=gate_position, change_from=change_from,
        progress_scale=p_scale, change_scale=c_scale, grip_gate_steps=grip_gate_steps, gate_from=gate_from,
        scene_frame=scene_frame,
    )  # fmt: skip


def suite_thresholds(
    scores: Sequence[Mapping[Detector, F64]],
    detectors: Sequence[Detector | str],
    *,
    alpha_total: float,
    trim: int,
    control_hz: float,
    margin: float = 1e-3,
    gate_eps: float = 1e-3,
    gate_steps: int = 15,
    gate_position: bool = False,
    change_from: int = 5,
    progress_scale: Sequence[float] = (),
    change_scale: Sequence[float] = (),
    grip_gate_steps: int = 4,
    gate_from: int = -1,
    scene_frame: str = "",
) -> tuple[DetectorSet, DetectorThreshold]:
    """The thresholds step of `calibrate_suite`, from per-step scores already computed: one
    mapping per successful episode, each detector's (T,) series as the session alarms on it
    (progress in s, the change score NaN where the gripper gate blinds it, both already divided
    by their stage's scale when scales are given). The settings are recorded in the set; they
    must be those the scores were computed with. A session's trace holds these series, so the
    admin calibrates a fleet from its history with this same function.

    Raises ValueError when a detector has no score in any episode: it is not calibrated rather
    than given a threshold that never alarms, or one that alarms on everything."""
    names = tuple(Detector(d) for d in detectors)
    if not names:
        raise ValueError("name at least one detector")
    if not scores:
        raise ValueError("no successful rollouts to calibrate on")
    alpha = alpha_total / len(names)
    if Detector.SCENE in names:
        if not scene_frame:
            raise ValueError("scene: name the frame of the calibration scenes (scene_frame)")
        if any(Detector.SCENE not in s for s in scores):
            raise ValueError("scene: every calibration episode needs its scenes (object positions per step)")
    entries = []
    for det in names:
        start = change_from if det in EARLY_DETECTORS else trim
        maxima = episode_maxima([s[det] for s in scores], start)
        if maxima.size == 0:
            # No score to bound (e.g. the change score blinded by the gripper gate throughout).
            # Refused, as an infinite TIDE threshold is: any threshold here would be made up, and
            # either one silently off (+inf) or one that alarms on every score (0).
            why = " (e.g. the gripper gate blinded it on every step)" if det in EARLY_DETECTORS else ""
            raise ValueError(
                f"{det.value}: no successful episode has a {det.value} score from step {start} on{why}; "
                f"nothing to calibrate it on: leave {det.value} out of the detectors"
            )
        entries.append(fit_threshold(det, maxima, alpha))
    tide_alpha = alpha if Detector.TIDE in names else alpha_total
    tide = fit_threshold(Detector.TIDE, episode_maxima([s[Detector.TIDE] for s in scores], trim), tide_alpha)
    dset = DetectorSet(
        tuple(entries), alpha_total, margin, control_hz, gate_eps, gate_steps, gate_position, change_from,
        tuple(progress_scale), tuple(change_scale), grip_gate_steps, gate_from,
        scene_frame if Detector.SCENE in names else "",
    )  # fmt: skip
    return dset, tide


def episode_maxima(series: Sequence[F64], trim: int) -> F64:
    """One score per episode: the maximum defined value from step ``trim`` on."""
    out = []
    for s in series:
        tail = np.asarray(s, dtype=np.float64)[trim:]
        tail = tail[~np.isnan(tail)]
        if tail.size:
            out.append(float(tail.max()))
    return np.asarray(out)


def fit_threshold(detector: Detector, maxima: npt.ArrayLike, alpha: float) -> DetectorThreshold:
    """Split-conformal (1 - alpha) bound on per-episode maxima; the largest one if n is too small."""
    from rewind.conformal import conformal_threshold_or_max

    m = np.asarray(maxima, dtype=np.float64).ravel()
    if m.size < 1 or not np.isfinite(m).all():
        raise ValueError(f"{detector.value}: need finite per-episode maxima from at least one episode")
    q, eff = conformal_threshold_or_max(m, alpha)
    return DetectorThreshold(detector, q, alpha, m.size, eff, tuple(m.tolist()))


def first_alarm_step(
    scores: Mapping[Detector, F64], thresholds: DetectorSet, start: int
) -> tuple[int | None, str]:
    """The first step where any detector of the set exceeds its threshold, and which: from
    ``start`` on (the change score from the set's ``change_from`` when that is set)."""
    t_total = min(s.size for s in scores.values())
    fired: list[npt.NDArray[np.bool_]] = []
    names: list[Detector] = []
    for det in DETECTOR_ORDER:
        if det in scores and det.value in thresholds.names:
            with np.errstate(invalid="ignore"):
                f = scores[det][:t_total] > thresholds.threshold(det)
            first = (
                thresholds.change_from if det in EARLY_DETECTORS and thresholds.change_from >= 0 else start
            )
            f[:first] = False
            fired.append(f)
            names.append(det)
    if not fired:
        return None, ""
    any_fired = np.logical_or.reduce(fired)
    idx = np.flatnonzero(any_fired)
    if idx.size == 0:
        return None, ""
    t = int(idx[0])
    return t, "+".join(n.value for n, f in zip(names, fired, strict=True) if f[t])
