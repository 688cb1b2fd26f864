"""Episode-level detection metrics and binomial intervals (the paper's Section V protocol).

An episode is *flagged* when its score exceeds the threshold at any evaluated step. TPR is the
share of failed episodes flagged, TNR the share of successful episodes never flagged, balanced
accuracy their mean (the paper's Table I metric).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def first_alarm(scores: npt.ArrayLike, threshold: float | npt.ArrayLike, *, skip: int = 0) -> int | None:
    """The first step t >= skip with scores[t] > threshold[t] (NaN scores never alarm), or None.

    threshold: a scalar, or a (T',) per-step band (steps past its end use its last value).
    """
    s = np.asarray(scores, dtype=np.float64)
    thr = np.asarray(threshold, dtype=np.float64)
    if thr.ndim == 0:
        band = np.full(s.shape, float(thr))
    else:
        if thr.size == 0:
            raise ValueError("empty threshold band")
        band = thr[np.minimum(np.arange(s.size), thr.size - 1)]
    over = np.zeros(s.shape, dtype=bool)
    np.greater(s, band, out=over, where=~np.isnan(s))
    over[: max(skip, 0)] = False
    idx = np.flatnonzero(over)
    return int(idx[0]) if idx.size else None


def failure_onset(phases: npt.ArrayLike) -> int:
    """Where a failed episode went wrong, approximated as the last step its phase advanced.

    For an unperturbed rollout no ground-truth failure time exists; the step after which the task
    stopped making progress is the closest observable proxy (documented in results/README.md).
    """
    p = np.asarray(phases)
    if p.size == 0:
        return 0
    best = np.maximum.accumulate(p)
    advanced = np.flatnonzero(np.diff(best) > 0)
    return int(advanced[-1] + 1) if advanced.size else 0


@dataclass(frozen=True, slots=True)
class DetectionResult:
    tpr: float
    tnr: float
    balanced_accuracy: float
    n_success: int
    n_failure: int
    mean_detection_delay_s: float | None

    def to_dict(self) -> dict[str, float | int | None]:
        return {
            "tpr": self.tpr,
            "tnr": self.tnr,
            "balanced_accuracy": self.balanced_accuracy,
            "n_success": self.n_success,
            "n_failure": self.n_failure,
            "mean_detection_delay_s": self.mean_detection_delay_s,
        }


def detection_metrics(
    alarms: Sequence[int | None],
    success: Sequence[bool],
    onsets: Sequence[int],
    *,
    fps: float,
) -> DetectionResult:
    """Episode-level TPR / TNR / balanced accuracy and the mean delay of caught failures.

    alarms: first alarm step per episode (None: never flagged).
    onsets: failure onset step per episode (ignored for successes).
    Delays are clipped at zero: an alarm before the onset proxy counts as immediate.
    With no failures (or no successes) the corresponding rate is NaN, and so is balanced
    accuracy: the mean of one defined rate would read as a score it is not (a test set without
    successes and a detector that flags everything would get 1.0).
    """
    if not (len(alarms) == len(success) == len(onsets)):
        raise ValueError("alarms, success and onsets must have one entry per episode")
    fail_idx = [i for i, ok in enumerate(success) if not ok]
    ok_idx = [i for i, ok in enumerate(success) if ok]
    tpr = float(np.mean([alarms[i] is not None for i in fail_idx])) if fail_idx else math.nan
    tnr = float(np.mean([alarms[i] is None for i in ok_idx])) if ok_idx else math.nan
    bal = (tpr + tnr) / 2 if fail_idx and ok_idx else math.nan
    delays = [max(0, a - onsets[i]) / fps for i in fail_idx if (a := alarms[i]) is not None]
    return DetectionResult(
        tpr=tpr,
        tnr=tnr,
        balanced_accuracy=bal,
        n_success=len(ok_idx),
        n_failure=len(fail_idx),
        mean_detection_delay_s=float(np.mean(delays)) if delays else None,
    )


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (well-behaved at 0 and n)."""
    if n <= 0:
        raise ValueError("n must be positive")
    if not 0 <= successes <= n:
        raise ValueError("successes must be in [0, n]")
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
