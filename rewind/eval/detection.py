"""The detection table (paper Table I protocol) on recorded rollouts.

Protocol, per task/policy:

- Calibration: the TIDE series (or a baseline's score series) of 10 held-out *successful*
  rollouts, trimmed by ``trim`` frames at both ends; per-step split-conformal threshold at
  ``alpha`` (``pooled``), or one score per episode (``episode_max``: ``tide_episode``), or
  FAIL-Detect's time-varying band (``fail_detect``).
- Test: unperturbed rollouts labelled post-hoc by the task's success predicate. An episode is
  flagged at its first step t >= trim whose score exceeds the threshold (the first ``trim``
  steps are the startup transient the calibration also ignored; the end is not trimmed: an
  online detector cannot know where the episode ends).
- Delay: from the failure onset proxy `rewind.eval.metrics.failure_onset` (the last step the
  task phase advanced) or the perturbation step when one is recorded.
- Baselines are fitted on nominal policy features (the demonstrations through the encoder, or
  a separate set of successful rollouts) and then thresholded exactly like TIDE.

When the calibration set is too small for ``alpha`` (k = ceil((n+1)(1-alpha)) > n: 10 episode
maxima, or 5 band-calibration curves, cannot support alpha = 0.001), the largest calibration
score is used instead (k = n, i.e. an effective alpha of 1/(n+1)); ``MethodOutcome.alpha_effective``
records it and the markdown says so. Never silent: an infinite threshold would flag nothing.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from rewind.conformal import (
    CalibrationMode,
    InfiniteThresholdWarning,
    calibrate,
    conformal_threshold_or_max,
    episode_max_scores,
    pooled_scores,
)
from rewind.detectors import Detector, DetectorSet, first_alarm_step, suite_scores
from rewind.eval.baselines import DETECTORS, TrainSettings
from rewind.eval.metrics import DetectionResult, detection_metrics, failure_onset, first_alarm
from rewind.policies.rollout import RolloutRecord
from rewind.tide import TideSettings, tide_series

F64 = npt.NDArray[np.float64]

METHODS = ("tide", "tide_smoothed", "tide_episode", "fail_detect", "rnd", "clustering", "mahalanobis")


class Thresholding(StrEnum):
    POOLED = "pooled"
    EPISODE_MAX = "episode_max"
    TIME_VARYING = "time_varying"


@dataclass(frozen=True, slots=True)
class DetectionSettings:
    """alpha: conformal miscoverage. trim: Delta frames (calibration trim and test skip).
    ema: smoothing of the ``tide_smoothed`` method. baseline: training of the learned baselines."""

    alpha: float = 0.001
    trim: int = 30
    ema: float = 0.98
    baseline: TrainSettings = field(default_factory=TrainSettings)
    n_clusters: int = 64

    def __post_init__(self) -> None:
        if not 0 < self.alpha < 1 or self.trim < 0 or not 0 <= self.ema < 1 or self.n_clusters < 1:
            raise ValueError("need 0 < alpha < 1, trim >= 0, 0 <= ema < 1, n_clusters >= 1")


@dataclass(frozen=True, slots=True)
class Threshold:
    """A fitted threshold: scalar ``value`` or a per-step ``band`` (L,) (steps past L use the last)."""

    thresholding: Thresholding
    value: float
    band: F64 | None
    n_scores: int
    alpha_effective: float

    def for_alarm(self) -> float | F64:
        return self.value if self.band is None else self.band


@dataclass(frozen=True, slots=True)
class MethodOutcome:
    """One method on one test set.

    result: the table row. threshold: what was applied. alarms: first alarm step per test
    episode (None: never flagged). scores: (T_e,) per test episode (for plots).
    """

    method: str
    result: DetectionResult
    threshold: Threshold
    alarms: tuple[int | None, ...]
    scores: tuple[F64, ...]


def fit_threshold(
    series: Sequence[F64],
    thresholding: Thresholding,
    *,
    alpha: float,
    trim: int,
    tide: TideSettings,
    chunk_size: int,
) -> Threshold:
    """Thresholds for any per-step score series, reusing `rewind.conformal` (no second copy of CP).

    tide/chunk_size only fill the `Calibration` record ``calibrate`` builds for the band; the
    band itself depends on the scores alone.
    """
    if thresholding is Thresholding.TIME_VARYING:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InfiniteThresholdWarning)
            cal = calibrate(
                series, tide=tide, chunk_size=chunk_size, policy_digest="", alpha=alpha, trim=trim,
                mode=CalibrationMode.TIME_VARYING,
            )  # fmt: skip
        assert cal.band_mean is not None
        assert cal.band_scale is not None
        h, a_eff = cal.threshold, alpha
        if not math.isfinite(h):
            # Recompute the exceedances calibrate() took the quantile over, and use their maximum.
            n_fit = min(max(1, round(len(series) * 0.5)), len(series) - 1)
            z = []
            for s in series[n_fit:]:
                s = np.asarray(s, dtype=np.float64)
                idx = np.arange(trim, max(s.size - trim, trim))
                if idx.size == 0:
                    continue
                zz = (s[idx] - cal.band_mean[np.minimum(idx, cal.band_mean.size - 1)]) / cal.band_scale[
                    np.minimum(idx, cal.band_scale.size - 1)
                ]
                zz = zz[~np.isnan(zz)]
                if zz.size:
                    z.append(float(zz.max()))
            h, a_eff = max(z), 1.0 / (len(z) + 1)
        band = cal.band_mean + h * cal.band_scale
        return Threshold(thresholding, h, band, cal.n_scores, a_eff)
    scores = (
        pooled_scores(series, trim)
        if thresholding is Thresholding.POOLED
        else episode_max_scores(series, trim)
    )
    q, a_eff = conformal_threshold_or_max(scores, alpha)
    return Threshold(thresholding, q, None, int(scores.size), a_eff)


def onset_of(record: RolloutRecord) -> int:
    """Failure onset: the perturbation step when recorded, else the phase-progress proxy."""
    ps = record.meta.perturbation_step
    return ps if ps is not None else failure_onset(record.phases)


def evaluate_scores(
    method: str,
    calibration: Sequence[F64],
    test: Sequence[F64],
    records: Sequence[RolloutRecord],
    thresholding: Thresholding,
    settings: DetectionSettings,
    tide: TideSettings,
    chunk_size: int,
    fps: float,
) -> MethodOutcome:
    thr = fit_threshold(
        calibration, thresholding, alpha=settings.alpha, trim=settings.trim, tide=tide, chunk_size=chunk_size
    )
    alarms = tuple(first_alarm(s, thr.for_alarm(), skip=settings.trim) for s in test)
    result = detection_metrics(
        alarms, [r.meta.success for r in records], [onset_of(r) for r in records], fps=fps
    )
    return MethodOutcome(method, result, thr, alarms, tuple(test))


def evaluate_detection(
    calibration: Sequence[RolloutRecord],
    test: Sequence[RolloutRecord],
    fit_features: Sequence[npt.ArrayLike],
    *,
    tide: TideSettings,
    chunk_size: int,
    settings: DetectionSettings = DetectionSettings(),
    methods: Sequence[str] = METHODS,
) -> dict[str, MethodOutcome]:
    """Every method of ``methods`` on one test set.

    calibration: successful held-out rollouts. test: the labelled test rollouts.
    fit_features: nominal (T_e, d) features the learned baselines are fitted on.
    tide: the raw statistic's settings (``tide_smoothed`` adds ``settings.ema``).
    """
    if not calibration or not all(r.meta.success for r in calibration):
        raise ValueError("calibration needs successful rollouts only")
    if not test:
        raise ValueError("empty test set")
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; have {METHODS}")
    fps = calibration[0].meta.control_hz
    out: dict[str, MethodOutcome] = {}
    raw_cal = raw_test = None
    for m in methods:
        if m in ("tide", "tide_episode"):
            if raw_cal is None or raw_test is None:
                raw_cal = [tide_series(r.chunks, tide) for r in calibration]
                raw_test = [tide_series(r.chunks, tide) for r in test]
            mode = Thresholding.POOLED if m == "tide" else Thresholding.EPISODE_MAX
            out[m] = evaluate_scores(m, raw_cal, raw_test, test, mode, settings, tide, chunk_size, fps)
        elif m == "tide_smoothed":
            sm = TideSettings(
                action_scale=tide.action_scale, step_decay=tide.step_decay, ema=settings.ema,
                aggregation=tide.aggregation, n_execute=tide.n_execute, ensemble_m=tide.ensemble_m,
            )  # fmt: skip
            cal_s = [tide_series(r.chunks, sm) for r in calibration]
            test_s = [tide_series(r.chunks, sm) for r in test]
            out[m] = evaluate_scores(
                m, cal_s, test_s, test, Thresholding.POOLED, settings, tide, chunk_size, fps
            )
        else:
            cls = DETECTORS[m]
            if m in ("rnd", "fail_detect"):
                det = cls(settings.baseline)  # type: ignore[call-arg]
            elif m == "clustering":
                det = cls(settings.n_clusters)  # type: ignore[call-arg]
            else:
                det = cls()
            det.fit(list(fit_features))
            cal_s = [det.score(r.features) for r in calibration]
            test_s = [det.score(r.features) for r in test]
            mode = Thresholding.TIME_VARYING if m == "fail_detect" else Thresholding.POOLED
            out[m] = evaluate_scores(m, cal_s, test_s, test, mode, settings, tide, chunk_size, fps)
    return out


def evaluate_suite(
    test: Sequence[RolloutRecord],
    detectors: DetectorSet,
    templates: npt.NDArray[np.float32],
    *,
    tide: TideSettings,
    gripper_dims: Sequence[int],
    trim: int,
    method: str = "rewind",
    scene: tuple[Sequence[str], str] | None = None,
) -> MethodOutcome:
    """The product default's detector suite (thresholds as shipped) on labelled test rollouts:
    the same scores and gate `SafeguardSession` alarms on (`rewind.detectors.suite_scores`).
    scene: (the environment state's names, the frame) for a suite with the scene detector; the
    records must then hold their environment states."""
    from rewind.eval.records import suite_record

    if not test:
        raise ValueError("empty test set")
    if Detector.SCENE.value in detectors.names and (
        scene is None or any(r.environment_states is None for r in test)
    ):
        raise ValueError("the scene detector needs the environment state's names and records that kept it")
    fps = test[0].meta.control_hz
    alarms: list[int | None] = []
    shown: list[F64] = []
    for r in test:
        rec = suite_record(r, tide, scene)
        sc = suite_scores(
            rec, templates, control_hz=fps, gripper_dims=gripper_dims, margin=detectors.progress_margin,
            gate_eps=detectors.gate_eps, gate_steps=detectors.gate_steps, gate_position=detectors.gate_position,
            progress_scale=detectors.progress_scale, change_scale=detectors.change_scale,
            grip_gate_steps=detectors.grip_gate_steps, gate_from=detectors.gate_from,
        )  # fmt: skip
        t, _ = first_alarm_step(sc, detectors, trim)
        alarms.append(t)
        shown.append(sc[Detector.PROGRESS] / max(detectors.threshold(Detector.PROGRESS), 1e-9))
    result = detection_metrics(alarms, [r.meta.success for r in test], [onset_of(r) for r in test], fps=fps)
    thr = Threshold(Thresholding.EPISODE_MAX, 1.0, None, detectors.entries[0].n_scores, detectors.alpha_total)
    return MethodOutcome(method, result, thr, tuple(alarms), tuple(shown))


def evaluate_timeout(
    calibration_lengths: Sequence[int], test: Sequence[RolloutRecord], *, alpha: float
) -> MethodOutcome:
    """The episode-length baseline: alarm once an episode runs longer than a split-conformal
    bound on the calibration successes' lengths (successes end at success, failures run on)."""
    if not test or not calibration_lengths:
        raise ValueError("need calibration lengths and a test set")
    lengths = np.asarray(calibration_lengths, dtype=np.float64)
    q, a_eff = conformal_threshold_or_max(lengths, alpha)
    fps = test[0].meta.control_hz
    alarms: list[int | None] = []
    for r in test:
        t = math.floor(q) + 1  # the first step past the bound
        alarms.append(t if t < r.meta.steps else None)
    result = detection_metrics(alarms, [r.meta.success for r in test], [onset_of(r) for r in test], fps=fps)
    ramps = tuple(np.arange(r.meta.steps, dtype=np.float64) for r in test)
    return MethodOutcome("timeout", result, Threshold(Thresholding.EPISODE_MAX, q, None, lengths.size, a_eff),
                         tuple(alarms), ramps)  # fmt: skip
