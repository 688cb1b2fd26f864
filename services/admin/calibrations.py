"""Calibrations from the fleet's history: completed sessions labelled ``success`` -> a new
calibration version, computed on the server as a background job (`BuildRunner`).

A session's trace holds, per step, the scores its safeguard alarmed on, computed online with the
statistic of the calibration the session pinned: TIDE (eq. 4, smoothed as that calibration
says), the progress clock in seconds, the raw change score and whether the change score's
gripper gate was open. Unscaled and untrimmed: they are what `rewind calibrate` recomputes from
a rollout record of the same episode (`rewind.tide.tide_series`, `rewind.detectors.score_series`),
so the thresholds come from the same library calls (`rewind.conformal.calibrate`,
`rewind.detectors.suite_thresholds`) on the same numbers. Hence the rules:

- only successes set a threshold (split conformal on successes); labelled failures are counted
  and reported, never used;
- only plain rollouts count: a session with a respawn or a hold is left out (its scores after the
  intervention are not the policy's own, and a missed deadline leaves a step unscored), as is one
  whose trace lost its first steps to the trace length. Monitor-mode sessions are plain rollouts
  scored by every detector (the core observes only, with the checkpoint DB), as are guarded ones
  that never intervened; for the progress clock and the change score every step must have been
  scored from a feature, as `rewind calibrate --detectors` scores a record;
- every session must have computed the same statistic: one policy, one TIDE setting (the pinned
  calibrations' statistic), one control rate and one detector scoring setting; the new version
  keeps that statistic, so the safeguard alarms on exactly what was calibrated.

The request is checked against the history records before a job exists (`plan_calibration`,
`CalibrationRejected` = HTTP 4xx); the job reads the traces and computes (`calibrate_from_traces`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from rewind.conformal import Calibration, CalibrationMode, calibrate, conformal_rank, suite_calibration
from rewind.detectors import EARLY_DETECTORS, Detector, suite_thresholds
from rewind.model_settings import SCENE_FRAMES
from services.admin.builds import BuildFailed, BuildRejected
from services.safeguard.model import HistoryRecord, Label, TraceEntry, TraceKind

# calibrate_suite's split of the time_varying band (`rewind.conformal.calibrate`'s default).
_FIT_FRACTION = 0.5


class CalibrationRejected(BuildRejected):
    """A calibration request refused before any job exists (``status``: the HTTP status)."""


@dataclass(frozen=True, slots=True)
class Scoring:
    """What the scores in a session's trace were computed with (equal across a job's sessions).

    statistic: the pinned calibration's TIDE settings and chunk size; margin / gate_*: the
    progress margin and the change score's gripper gate (the pinned suite's, else the session's
    defaults); control_hz: converts the progress clock's steps to seconds; gripper_dims: the
    session's ``gripper_dims`` override as given ("" for the default layout), which says what
    the grip and hold scores measured.
    """

    policy_digest: str
    statistic: Calibration  # its tide, chunk_size (the other fields do not matter here)
    control_hz: float
    margin: float
    gate_eps: float
    gate_steps: int
    gate_position: bool
    grip_gate_steps: int = 4
    gripper_dims: str = ""

    def key(self, *, suite: bool) -> tuple[object, ...]:
        """What must be equal across a job's sessions (the detector settings only for a suite)."""
        t = self.statistic.tide
        tide = (
            self.policy_digest, tuple(float(x) for x in t.action_scale), t.step_decay, t.ema,
            t.aggregation.value, t.n_execute, t.ensemble_m, self.statistic.chunk_size, self.control_hz,
        )  # fmt: skip
        suite_key = (
            self.margin, self.gate_eps, self.gate_steps, self.gate_position, self.grip_gate_steps,
            self.gripper_dims,
        )  # fmt: skip
        return (*tide, *suite_key) if suite else tide

    def describe(self) -> str:
        t = self.statistic.tide
        return (
            f"policy {self.policy_digest[:12]}, TIDE ema {t.ema:g} step_decay {t.step_decay} "
            f"{t.aggregation.value} (n_execute {t.n_execute}), K {self.statistic.chunk_size}, "
            f"{self.control_hz:g} Hz, progress margin {self.margin:g}, gate {self.gate_eps:g}/{self.gate_steps}, "
            f"gripper_dims {self.gripper_dims or 'default'}"
        )


def scoring_of(rec: HistoryRecord, pinned: Calibration) -> Scoring:
    """The scoring a completed session's trace holds, given the calibration it pinned."""
    dets = pinned.detectors
    return Scoring(
        policy_digest=rec.meta.policy_digest,
        statistic=pinned,
        control_hz=rec.meta.control_hz,
        margin=1e-3 if dets is None else dets.progress_margin,
        gate_eps=1e-3 if dets is None else dets.gate_eps,
        gate_steps=15 if dets is None else dets.gate_steps,
        gate_position=False if dets is None else dets.gate_position,
        grip_gate_steps=4 if dets is None else dets.grip_gate_steps,
        gripper_dims=next((str(v) for k, v in rec.meta.overrides if k == "gripper_dims"), ""),
    )


@dataclass(frozen=True, slots=True)
class CalibrationRequest:
    """How to calibrate. Exactly one of ``mode`` (TIDE alone at ``alpha``, as `rewind calibrate
    --modes`) and ``detectors`` (the detector suite under ``alpha_total``, as `rewind calibrate
    --detectors`) is set; change_from: the suite's first step of the change score; scene_frame:
    with the scene detector (and only then), the frame the sessions' clients sent their scenes in
    (`rewind.scene.scene_points`), which the new calibration records."""

    trim: int
    mode: CalibrationMode | None = None
    alpha: float | None = None
    detectors: tuple[Detector, ...] = ()
    alpha_total: float | None = None
    change_from: int = 5
    scene_frame: str = ""

    def __post_init__(self) -> None:
        if (self.mode is None) == (not self.detectors):
            raise ValueError("give either a TIDE mode (with alpha) or detectors (with alpha_total)")
        if self.mode is not None and not (self.alpha is not None and 0.0 < self.alpha < 1.0):
            raise ValueError("alpha must be in (0, 1)")
        if self.detectors and not (self.alpha_total is not None and 0.0 < self.alpha_total < 1.0):
            raise ValueError("alpha_total must be in (0, 1)")
        if self.trim < 0 or self.change_from < 0:
            raise ValueError("trim and change_from must be >= 0")
        if Detector.SCENE in self.detectors and self.scene_frame not in SCENE_FRAMES:
            raise ValueError(f"the scene detector needs scene_frame, one of {', '.join(SCENE_FRAMES)}")
        if Detector.SCENE not in self.detectors and self.scene_frame:
            raise ValueError("scene_frame goes with the scene detector")

    @property
    def per_score_alpha(self) -> float:
        """The alpha one threshold is taken at (a suite splits alpha_total evenly)."""
        if self.mode is not None:
            assert self.alpha is not None
            return self.alpha
        assert self.alpha_total is not None
        return self.alpha_total / len(self.detectors)

    def to_json(self) -> dict[str, object]:
        return {
            "trim": self.trim,
            "mode": None if self.mode is None else self.mode.value,
            "alpha": self.alpha,
            "detectors": [d.value for d in self.detectors] or None,
            "alpha_total": self.alpha_total,
            "change_from": self.change_from if self.detectors else None,
            "scene_frame": self.scene_frame or None,
        }


@dataclass(frozen=True, slots=True)
class CalibrationPlan:
    """A checked request: the successes to calibrate on with their step counts (in this order:
    the new calibration's ``source_episodes`` are positions in ``sessions``, which the job's
    request record keeps), the labelled failures (reported only) and what was left out before
    any trace was read (session id, why)."""

    request: CalibrationRequest
    scoring: Scoring
    sessions: tuple[str, ...]
    steps: tuple[int, ...]
    failures: tuple[str, ...]
    left_out: tuple[tuple[str, str], ...]

    def to_json(self) -> dict[str, object]:
        return {
            **self.request.to_json(),
            "policy_digest": self.scoring.policy_digest,
            "sessions": list(self.sessions),
            "failures_reported": list(self.failures),
            "left_out": [{"session_id": s, "why": w} for s, w in self.left_out],
        }


def min_scores(alpha: float) -> int:
    """The fewest scores with a finite split-conformal (1 - alpha) threshold (k <= n)."""
    n = max(1, math.ceil(1 / alpha) - 2)
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


def _intervened(rec: HistoryRecord) -> str | None:
    s = rec.summary
    if s.respawns or s.holds:
        return f"not a plain rollout ({s.respawns} respawn(s), {s.holds} held step(s))"
    return None


def plan_calibration(
    request: CalibrationRequest,
    records: Sequence[HistoryRecord],
    pinned: Mapping[str, Calibration],
    *,
    explicit: bool,
) -> CalibrationPlan:
    """Check a request against the history records it names (``explicit``: by id, in request
    order) or that a filter matched; ``pinned``: version -> the calibration each session pinned.
    Raises CalibrationRejected (422) with the reason; nothing is changed."""
    if explicit:
        unlabelled = [r.meta.session_id for r in records if r.label is None]
        if unlabelled:
            raise CalibrationRejected(
                422,
                f"session(s) {unlabelled} are not labelled; label each with "
                "PUT /v1/sessions/history/{id}/label (success or failure) first",
            )
    failures = tuple(r.meta.session_id for r in records if r.label is Label.FAILURE)
    left_out: list[tuple[str, str]] = [
        (r.meta.session_id, "not labelled") for r in records if r.label is None
    ]
    used: list[HistoryRecord] = []
    for r in records:
        if r.label is not Label.SUCCESS:
            continue
        why = _intervened(r)
        if why is not None:
            left_out.append((r.meta.session_id, why))
        else:
            used.append(r)
    counted = f"{len(records)} session(s): {len(used)} usable success(es), {len(failures)} failure(s)"
    if left_out:
        counted += f", {len(left_out)} left out ({'; '.join(f'{s}: {w}' for s, w in left_out[:5])})"
    if not used:
        raise CalibrationRejected(422, f"no labelled success to calibrate on among {counted}")
    scorings: dict[tuple[object, ...], tuple[Scoring, list[str]]] = {}
    for r in used:
        cal = pinned[r.meta.calibration.version]
        sc = scoring_of(r, cal)
        scorings.setdefault(sc.key(suite=bool(request.detectors)), (sc, []))[1].append(r.meta.session_id)
    if len(scorings) > 1:
        groups = "; ".join(f"{sc.describe()}: {ids[:3]}" for sc, ids in scorings.values())
        raise CalibrationRejected(
            422,
            "the sessions computed different statistics, which one threshold cannot cover "
            f"(different policies or calibration settings): {groups}",
        )
    scoring = next(iter(scorings.values()))[0]
    if Detector.SCENE in request.detectors:
        _check_scene_frame(request.scene_frame, used, pinned)
    _check_enough(request, [r.summary.steps for r in used], counted)
    return CalibrationPlan(
        request=request,
        scoring=scoring,
        sessions=tuple(r.meta.session_id for r in used),
        steps=tuple(r.summary.steps for r in used),
        failures=failures,
        left_out=tuple(left_out),
    )


def _check_scene_frame(frame: str, used: Sequence[HistoryRecord], pinned: Mapping[str, Calibration]) -> None:
    """Refuse a scene calibration in a frame other than the one a session's pinned suite scored
    its scenes in (its clients were told to send that frame): one bound cannot cover both."""
    other: dict[str, list[str]] = {}
    for r in used:
        dets = pinned[r.meta.calibration.version].detectors
        if dets is not None and dets.scene_frame and dets.scene_frame != frame:
            other.setdefault(dets.scene_frame, []).append(r.meta.session_id)
    if other:
        groups = "; ".join(f"{f}: {ids[:3]}" for f, ids in other.items())
        raise CalibrationRejected(
            422,
            f"scene_frame {frame!r}, but some sessions pinned a scene detector calibrated in another frame, "
            f"so their clients sent scenes in that one: {groups}",
        )


def _check_enough(request: CalibrationRequest, steps: Sequence[int], counted: str) -> None:
    """Refuse a request whose threshold could not be finite: an upper bound on the scores the
    successes can give (every trimmed step scored) against what alpha needs."""
    alpha = request.per_score_alpha
    need = min_scores(alpha)
    trim = request.trim
    if request.mode is CalibrationMode.POOLED:
        have = sum(max(0, t - 2 * trim) for t in steps)
        unit = "per-step scores (steps after trimming both ends)"
    elif request.mode is CalibrationMode.TIME_VARYING:
        n_fit = min(max(1, round(len(steps) * _FIT_FRACTION)), len(steps) - 1) if len(steps) > 1 else 1
        have = len(steps) - n_fit
        unit = f"episodes in the band's calibration split (of {len(steps)})"
    else:
        have = len(steps)
        unit = "episodes"
    if have < need:
        what = (
            f"alpha {alpha:g}"
            if request.mode is not None
            else f"alpha_total/{len(request.detectors)} = {alpha:g}"
        )
        raise CalibrationRejected(
            422,
            f"too few labelled successes for {what}: at most {have} {unit}, a finite threshold needs "
            f"{need}; label more successful sessions or raise alpha ({counted})",
        )


@dataclass(frozen=True, slots=True)
class FleetCalibration:
    calibration: Calibration
    sessions: tuple[str, ...]
    left_out: tuple[tuple[str, str], ...]


def _complete(trace: Sequence[TraceEntry], steps: int) -> str | None:
    if len(trace) < steps:
        return (
            f"its trace holds the last {len(trace)} of {steps} steps "
            "(raise REWIND_SAFEGUARD_TRACE_LENGTH to keep whole episodes)"
        )
    if any(e.kind is not TraceKind.ACT for e in trace):
        return "not a plain rollout (a step other than ACT)"
    return None


def calibrate_from_traces(
    plan: CalibrationPlan,
    read_trace: Callable[[str], list[TraceEntry]],
    *,
    progress: Callable[[str, int, int], None],
    should_stop: Callable[[], bool],
) -> FleetCalibration:
    """Read the successes' traces and calibrate (blocking); raises BuildFailed with the reason."""
    req, sc = plan.request, plan.scoring
    n = len(plan.sessions)
    series: list[dict[Detector, np.ndarray]] = []
    used: list[str] = []
    source: list[int] = []  # positions in plan.sessions: the request's record names them
    left_out = list(plan.left_out)
    needs_gate = any(d in (Detector.CHANGE, Detector.GRIP, Detector.HOLD) for d in req.detectors)
    # `rewind calibrate --detectors` scores every step of a record from its feature: so must a trace.
    needs_tracker = any(d is not Detector.TIDE for d in req.detectors)
    for i, (sid, steps) in enumerate(zip(plan.sessions, plan.steps, strict=True)):
        if should_stop():
            raise BuildFailed("cancelled: the admin is shutting down")
        progress("reading traces", i, n)
        trace = read_trace(sid)
        why = _complete(trace, steps)
        if why is None and needs_gate and any(e.steady is None for e in trace):
            why = "its trace predates the record of the change score's gripper gate"
        if why is None and needs_tracker and any(math.isnan(e.progress_s) for e in trace):
            why = (
                "its trace lacks the progress clock on some step (no slot tracking there: a feature "
                "missing, or a monitor-mode session from a safeguard that scored TIDE only)"
            )
        if why is not None:
            left_out.append((sid, why))
            continue
        tide = np.array([e.tide for e in trace], dtype=np.float64)
        s = {Detector.TIDE: tide}
        if req.detectors:
            s[Detector.PROGRESS] = np.array([e.progress_s for e in trace], dtype=np.float64)
            s[Detector.CHANGE] = np.array(
                [e.change if e.steady else math.nan for e in trace], dtype=np.float64
            )
            # NaN wherever the gate was closed already (and in traces from before they were kept).
            s[Detector.GRIP] = np.array([e.grip for e in trace], dtype=np.float64)
            s[Detector.HOLD] = np.array([e.hold for e in trace], dtype=np.float64)
            # NaN wherever a step or the one before it came without a scene (and before it was kept).
            s[Detector.SCENE] = np.array([e.scene for e in trace], dtype=np.float64)
        series.append(s)
        used.append(sid)
        source.append(i)
    progress("calibrating", n, n)
    if not series:
        raise BuildFailed(f"no usable success left: {'; '.join(f'{s}: {w}' for s, w in left_out[-5:])}")
    base = sc.statistic
    try:
        if req.mode is not None:
            assert req.alpha is not None
            cal = calibrate(
                [s[Detector.TIDE] for s in series], tide=base.tide, chunk_size=base.chunk_size,
                policy_digest=sc.policy_digest, alpha=req.alpha, trim=req.trim, mode=req.mode,
                source_episodes=source,
            )  # fmt: skip
            if not math.isfinite(cal.threshold):
                raise BuildFailed(
                    f"too few calibration scores for alpha {req.alpha:g}: {cal.n_scores} scores from "
                    f"{len(series)} episode(s) give no finite threshold (need {min_scores(req.alpha)}); nothing stored"
                )
        else:
            assert req.alpha_total is not None
            alpha = req.per_score_alpha
            for det in req.detectors:
                start = req.change_from if det in EARLY_DETECTORS else req.trim
                n_det = sum(bool(np.isfinite(s[det][start:]).any()) for s in series)
                if n_det == 0:
                    raise BuildFailed(
                        f"the traces hold no {det.value} score from step {start} on: nothing to calibrate it on"
                    )
                if n_det < min_scores(alpha):
                    raise BuildFailed(
                        f"too few episodes with a {det.value} score for alpha {alpha:g}: {n_det}, "
                        f"a finite threshold needs {min_scores(alpha)}; nothing stored"
                    )
            dset, tide_thr = suite_thresholds(
                series, req.detectors, alpha_total=req.alpha_total, trim=req.trim,
                control_hz=sc.control_hz, margin=sc.margin, gate_eps=sc.gate_eps,
                gate_steps=sc.gate_steps, gate_position=sc.gate_position, change_from=req.change_from,
                grip_gate_steps=sc.grip_gate_steps, scene_frame=req.scene_frame,
            )  # fmt: skip
            cal = suite_calibration(
                dset,
                tide_thr,
                trim=req.trim,
                tide=base.tide,
                chunk_size=base.chunk_size,
                policy_digest=sc.policy_digest,
                source_episodes=source,
            )
    except ValueError as exc:
        raise BuildFailed(str(exc)) from None
    return FleetCalibration(cal, tuple(used), tuple(left_out))
