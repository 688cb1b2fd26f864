"""Split-conformal calibration of the TIDE failure threshold (paper eq. 1 and Section IV-B).

Three modes, all computed from TIDE series of successful held-out rollouts (``tide_series``):

- ``pooled`` (the paper): every per-step score after trimming ``trim`` frames at both ends of
  each episode, pooled; bounds the per-STEP false-alarm rate by alpha.
- ``episode_max``: one score per episode, its maximum over the trimmed steps; bounds the
  per-EPISODE false-alarm rate by alpha (900 steps at a per-step alpha of 0.001 would alarm on
  about 60% of successful episodes if exceedances were independent: 1 - 0.999**900 = 0.59).
- ``time_varying``: FAIL-Detect's band ``mu_t + h * sigma_t`` (mean curve and max-deviation
  shape fitted on one split, width h conformal on the other).

Threshold: the k-th smallest score with ``k = ceil((n + 1)(1 - alpha))``. When k > n there is no
finite threshold: the result is +inf and an ``InfiniteThresholdWarning`` says so (never a
silent clip to the maximum score, which would void the guarantee).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from fractions import Fraction
from pathlib import Path

import numpy as np
import numpy.typing as npt

from rewind.detectors import DetectorSet, DetectorThreshold
from rewind.tide import Aggregation, TideSettings

F64 = npt.NDArray[np.float64]

CALIBRATION_FORMAT = "rewind.calibration/1"


class InfiniteThresholdWarning(UserWarning):
    """Too few calibration scores for the requested alpha: the threshold is +inf."""


class CalibrationMode(StrEnum):
    POOLED = "pooled"
    EPISODE_MAX = "episode_max"
    TIME_VARYING = "time_varying"


def conformal_rank(n: int, alpha: float) -> int:
    """k = ceil((n + 1)(1 - alpha)), computed in exact rational arithmetic.

    Floating point gets boundary cases wrong (1000 * (1 - 0.001) is 998.999...): alpha is read as
    the decimal the user wrote.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    return math.ceil((n + 1) * (1 - Fraction(repr(float(alpha)))))


def conformal_threshold(scores: npt.ArrayLike, alpha: float) -> float:
    """The split-conformal (1 - alpha) threshold of finite scores; +inf (with a warning) if k > n."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    if not np.isfinite(s).all():
        raise ValueError("conformal scores must be finite (drop undefined steps first)")
    n = s.size
    k = conformal_rank(n, alpha)
    if k > n:
        warnings.warn(
            f"{n} calibration scores cannot support alpha={alpha}: k = ceil((n+1)(1-alpha)) = {k} > n, "
            f"so the threshold is +inf (no alarm will ever fire). Use at least "
            f"{math.ceil(1 / alpha) - 1} scores or alpha >= {1 / (n + 1):.3g}.",
            InfiniteThresholdWarning,
            stacklevel=2,
        )
        return math.inf
    return float(np.partition(s, k - 1)[k - 1])


def conformal_threshold_or_max(scores: npt.ArrayLike, alpha: float) -> tuple[float, float]:
    """(threshold, alpha actually used): the split-conformal threshold, or, where the scores
    cannot support alpha (k > n), the largest score, whose miscoverage is 1/(n + 1)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InfiniteThresholdWarning)
        q = conformal_threshold(s, alpha)
    if math.isfinite(q):
        return q, alpha
    return float(s.max()), 1.0 / (s.size + 1)


def trim_series(series: npt.ArrayLike, trim: int) -> F64:
    """Drop ``trim`` frames at both ends (startup and completion transients)."""
    if trim < 0:
        raise ValueError(f"trim must be >= 0, got {trim}")
    s = np.asarray(series, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"a TIDE series must be 1-D, got shape {s.shape}")
    return s[trim : s.size - trim] if s.size > 2 * trim else s[:0]


def _defined(s: F64) -> F64:
    """Steps with a TIDE value; NaN marks steps without overlap, +-inf is a caller error."""
    if np.isinf(s).any():
        raise ValueError("TIDE series contain infinite values")
    return s[~np.isnan(s)]


def pooled_scores(series: Sequence[npt.ArrayLike], trim: int) -> F64:
    """Per-step scores of all episodes after trimming, NaN (undefined) steps dropped."""
    parts = [_defined(trim_series(s, trim)) for s in series]
    return np.concatenate(parts) if parts else np.zeros(0)


def episode_max_scores(series: Sequence[npt.ArrayLike], trim: int) -> F64:
    """One score per episode: its maximum defined score after trimming (episodes with none drop out)."""
    out = [float(d.max()) for d in (_defined(trim_series(s, trim)) for s in series) if d.size]
    return np.asarray(out, dtype=np.float64)


def _encode_float(x: float) -> float | str:
    return x if math.isfinite(x) else repr(x)  # 'inf', '-inf', 'nan': strict JSON has no literal


def _decode_float(x: object) -> float:
    if isinstance(x, str):
        if x not in ("inf", "-inf", "nan"):
            raise ValueError(f"not a number: {x!r}")
        return float(x)
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ValueError(f"expected a number, got {x!r}")
    return float(x)


@dataclass(frozen=True, slots=True, eq=False)
class Calibration:
    """A calibrated failure threshold and the statistic it is valid for.

    mode: pooled | episode_max | time_varying.
    alpha: target miscoverage.
    n_scores: number of scores the quantile was taken over.
    threshold: the scalar threshold q (pooled, episode_max) or the band width h (time_varying);
        +inf when the scores cannot support alpha.
    trim: boundary frames dropped per episode end.
    tide: the statistic's settings (action_scale, weighting, smoothing, aggregation).
    chunk_size: K of the chunks the statistic was computed on.
    policy_digest: content digest of the policy the scores came from.
    source_episodes: indices of the calibration episodes.
    detectors: the detector suite it alarms on (None: TIDE alone at ``threshold``, as before).
    scores: the scores ``threshold`` was taken over (pooled: per-step TIDE; episode_max: the
        per-episode maxima; time_varying: the per-episode band exceedances), so a reader can see
        the distribution behind the bound; () in files written before they were kept.
    band_mean, band_scale: (L,) float64 mu_t and sigma_t (time_varying only, else None);
        steps beyond L use the last entry.
    """

    mode: CalibrationMode
    alpha: float
    n_scores: int
    threshold: float
    trim: int
    tide: TideSettings
    chunk_size: int
    policy_digest: str
    source_episodes: tuple[int, ...] = ()
    band_mean: F64 | None = None
    band_scale: F64 | None = None
    detectors: DetectorSet | None = None
    scores: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", CalibrationMode(self.mode))
        object.__setattr__(self, "scores", tuple(float(x) for x in self.scores))
        if not all(math.isfinite(x) for x in self.scores):
            raise ValueError("calibration scores must be finite")
        object.__setattr__(self, "source_episodes", tuple(int(e) for e in self.source_episodes))
        if not (0.0 < self.alpha < 1.0):
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.n_scores < 0 or self.trim < 0:
            raise ValueError("n_scores and trim must be >= 0")
        if math.isnan(self.threshold):
            raise ValueError("threshold must not be NaN")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.tide.aggregation is Aggregation.QUEUE and self.tide.n_execute >= self.chunk_size:
            raise ValueError("queue mode needs n_execute < chunk_size for chunks to overlap")
        if not isinstance(self.policy_digest, str):
            raise TypeError("policy_digest must be a str")
        banded = self.mode is CalibrationMode.TIME_VARYING
        if banded != (self.band_mean is not None) or banded != (self.band_scale is not None):
            raise ValueError("band_mean and band_scale are required for time_varying mode and only then")
        if self.band_mean is not None and self.band_scale is not None:
            mean = np.array(self.band_mean, dtype=np.float64)
            scale = np.array(self.band_scale, dtype=np.float64)
            if mean.ndim != 1 or mean.size == 0 or mean.shape != scale.shape:
                raise ValueError("band_mean and band_scale must be non-empty (L,) vectors of equal length")
            # A NaN entry would never alarm (TIDE > NaN is False): such a band disables detection
            # at those steps, and `calibrate` always writes a finite one.
            if not np.isfinite(mean).all() or not (np.isfinite(scale).all() and (scale > 0).all()):
                raise ValueError("band_mean must be finite; band_scale must be finite and > 0")
            mean.setflags(write=False)
            scale.setflags(write=False)
            object.__setattr__(self, "band_mean", mean)
            object.__setattr__(self, "band_scale", scale)

    @property
    def action_dim(self) -> int:
        return self.tide.action_dim

    @property
    def finite(self) -> bool:
        return math.isfinite(self.threshold)

    def threshold_at(self, step: int) -> float:
        """The threshold applied at control step ``step`` of an episode."""
        if self.band_mean is None or self.band_scale is None:
            return self.threshold
        i = min(step, self.band_mean.size - 1)
        return float(self.band_mean[i] + self.threshold * self.band_scale[i])

    def is_failing(self, tide: float, step: int) -> bool:
        """Eq. 5: TIDE > q (NaN, an undefined step, never alarms)."""
        return tide > self.threshold_at(step)

    # --- JSON -------------------------------------------------------------------------------
    def to_json(self) -> str:
        t = self.tide
        doc: dict[str, object] = {
            "format": CALIBRATION_FORMAT,
            "mode": self.mode.value,
            "alpha": self.alpha,
            "n_scores": self.n_scores,
            "threshold": _encode_float(self.threshold),
            "trim": self.trim,
            "chunk_size": self.chunk_size,
            "policy_digest": self.policy_digest,
            "source_episodes": list(self.source_episodes),
            "statistic": {
                "action_scale": [float(x) for x in t.action_scale],
                "step_decay": t.step_decay,
                "ema": t.ema,
                "aggregation": t.aggregation.value,
                "n_execute": t.n_execute,
                "ensemble_m": t.ensemble_m,
            },
            "band_mean": None
            if self.band_mean is None
            else [_encode_float(float(x)) for x in self.band_mean],
            "band_scale": None if self.band_scale is None else [float(x) for x in self.band_scale],
        }
        if self.detectors is not None:
            doc["detectors"] = self.detectors.to_dict()
        if self.scores:
            doc["scores"] = list(self.scores)
        return json.dumps(doc, indent=1, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> Calibration:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"calibration is not valid JSON: {exc}") from exc
        except RecursionError:
            raise ValueError("calibration JSON is nested too deeply") from None
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"not a {CALIBRATION_FORMAT} document")
        expected = {
            "format", "mode", "alpha", "n_scores", "threshold", "trim", "chunk_size",
            "policy_digest", "source_episodes", "statistic", "band_mean", "band_scale",
        }  # fmt: skip
        # "detectors" (the detector suite) and "scores" are optional: older files still load.
        optional = {"detectors", "scores"}
        if set(doc) - optional != expected:
            raise ValueError(
                f"calibration keys differ from the format: {sorted((set(doc) - optional) ^ expected)}"
            )
        st = doc["statistic"]
        if not isinstance(st, dict):
            raise ValueError("statistic must be an object")
        try:
            tide = TideSettings(
                action_scale=np.asarray(st["action_scale"], dtype=np.float32),
                step_decay=None if st["step_decay"] is None else float(st["step_decay"]),
                ema=float(st["ema"]),
                aggregation=Aggregation(st["aggregation"]),
                n_execute=int(st["n_execute"]),
                ensemble_m=float(st["ensemble_m"]),
            )
            bm, bs = doc["band_mean"], doc["band_scale"]
            return cls(
                mode=CalibrationMode(doc["mode"]),
                alpha=_decode_float(doc["alpha"]),
                n_scores=int(doc["n_scores"]),
                threshold=_decode_float(doc["threshold"]),
                trim=int(doc["trim"]),
                tide=tide,
                chunk_size=int(doc["chunk_size"]),
                policy_digest=str(doc["policy_digest"]),
                source_episodes=tuple(int(e) for e in doc["source_episodes"]),
                band_mean=None if bm is None else np.asarray([_decode_float(x) for x in bm]),
                band_scale=None if bs is None else np.asarray([_decode_float(x) for x in bs]),
                detectors=DetectorSet.from_dict(doc["detectors"]) if "detectors" in doc else None,
                scores=tuple(float(x) for x in doc.get("scores", ())),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed calibration: {exc!r}") from exc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        return cls.from_json(Path(path).read_text(encoding="utf-8"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Calibration):
            return NotImplemented
        return self.to_json() == other.to_json()

    __hash__ = None  # type: ignore[assignment]


def _band(curves: Sequence[F64], length: int) -> tuple[F64, F64]:
    """Mean curve and max-deviation shape over episodes of unequal length (NaN-aware)."""
    stack = np.full((len(curves), length), np.nan)
    for i, c in enumerate(curves):
        stack[i, : c.size] = c
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns are handled below
        mean = np.nanmean(stack, axis=0)
        dev = np.nanmax(np.abs(stack - mean), axis=0)
    dev = np.where(np.isnan(dev), 0.0, dev)
    # A single fitting curve (or identical ones) has zero deviation; a floor keeps the
    # normalized exceedance finite without changing well-estimated steps.
    floor = max(float(dev.max()) * 1e-3, 1e-12)
    return mean, np.maximum(dev, floor)


def calibrate(
    series: Sequence[npt.ArrayLike],
    *,
    tide: TideSettings,
    chunk_size: int,
    policy_digest: str,
    alpha: float = 0.001,
    trim: int = 30,
    mode: CalibrationMode | str = CalibrationMode.POOLED,
    source_episodes: Sequence[int] = (),
    fit_fraction: float = 0.5,
) -> Calibration:
    """Calibrate a threshold from the TIDE series of successful rollouts.

    series: one (T_e,) float64 TIDE series per episode, from ``tide_series(chunks, tide)``.
    fit_fraction: time_varying only, the leading share of episodes used to fit mu_t and sigma_t;
        the rest calibrates the width h.
    """
    mode = CalibrationMode(mode)
    arrays = [np.asarray(s, dtype=np.float64) for s in series]
    if not arrays:
        raise ValueError("calibration needs at least one episode")
    if source_episodes and len(source_episodes) != len(arrays):
        raise ValueError(f"{len(source_episodes)} source episode ids for {len(arrays)} series")

    def make(
        scores: F64, threshold: float, band_mean: F64 | None = None, band_scale: F64 | None = None
    ) -> Calibration:
        return Calibration(
            mode=mode,
            alpha=alpha,
            n_scores=int(scores.size),
            threshold=threshold,
            trim=trim,
            tide=tide,
            chunk_size=chunk_size,
            policy_digest=policy_digest,
            source_episodes=tuple(source_episodes),
            band_mean=band_mean,
            band_scale=band_scale,
            scores=tuple(scores.tolist()),
        )

    if mode is CalibrationMode.POOLED:
        scores = pooled_scores(arrays, trim)
        return make(scores, conformal_threshold(scores, alpha))
    if mode is CalibrationMode.EPISODE_MAX:
        scores = episode_max_scores(arrays, trim)
        return make(scores, conformal_threshold(scores, alpha))
    if len(arrays) < 2:
        raise ValueError("time_varying calibration needs at least 2 episodes (fit and calibration splits)")
    if not 0.0 < fit_fraction < 1.0:
        raise ValueError(f"fit_fraction must be in (0, 1), got {fit_fraction}")
    n_fit = min(max(1, round(len(arrays) * fit_fraction)), len(arrays) - 1)
    for a in arrays:
        _defined(a)  # rejects infinities
    length = max(a.size for a in arrays)
    mean, scale = _band(arrays[:n_fit], length)
    exceed = []
    for a in arrays[n_fit:]:
        z = (trim_series(a, trim) - mean[trim : trim + max(a.size - 2 * trim, 0)]) / scale[
            trim : trim + max(a.size - 2 * trim, 0)
        ]
        z = z[~np.isnan(z)]
        if z.size:
            exceed.append(float(z.max()))
    h = conformal_threshold(np.asarray(exceed), alpha)
    # Steps no fitting episode defines (step 0, or past the fitting episodes' length) inherit
    # the nearest defined band value, so the band is finite wherever a score may appear.
    defined = ~np.isnan(mean)
    if not defined.any():
        raise ValueError("no defined TIDE steps in the fitting episodes")
    idx = np.where(defined, np.arange(length), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(defined))
    idx = np.where(idx < 0, first, idx)
    return make(np.asarray(exceed, dtype=np.float64), h, mean[idx], scale[idx])


def suite_calibration(
    detectors: DetectorSet,
    tide_threshold: DetectorThreshold,
    *,
    trim: int,
    tide: TideSettings,
    chunk_size: int,
    policy_digest: str,
    source_episodes: Sequence[int] = (),
) -> Calibration:
    """The `Calibration` that holds a detector suite (`rewind.detectors.calibrate_suite` or
    `suite_thresholds`): per-episode maxima, so its own TIDE field is the episode-level bound."""
    return Calibration(
        mode=CalibrationMode.EPISODE_MAX, alpha=tide_threshold.alpha, n_scores=tide_threshold.n_scores,
        threshold=tide_threshold.threshold, trim=trim, tide=tide, chunk_size=chunk_size,
        policy_digest=policy_digest, source_episodes=tuple(source_episodes), detectors=detectors,
    )  # fmt: skip
