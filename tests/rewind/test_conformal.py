"""Split-conformal thresholds, modes and the Calibration JSON round trip."""

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rewind.conformal import (
    Calibration,
    CalibrationMode,
    InfiniteThresholdWarning,
    calibrate,
    conformal_rank,
    conformal_threshold,
    trim_series,
)
from rewind.tide import Aggregation, TideSettings

TIDE = TideSettings(np.array([1.0, 0.5], np.float32), step_decay=0.9, ema=0.2)


def test_rank_is_exact_at_decimal_boundaries() -> None:
    assert conformal_rank(999, 0.001) == 999  # (1000)(0.999) = 999 exactly
    assert conformal_rank(1000, 0.001) == 1000  # 1001 * 0.999 = 999.999
    assert conformal_rank(9, 0.1) == 9
    assert conformal_rank(19, 0.05) == 19


@settings(max_examples=40, deadline=None)
@given(
    scores=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=60),
    alpha=st.sampled_from([0.5, 0.2, 0.1, 0.05]),
)
def test_threshold_is_kth_smallest(scores: list[float], alpha: float) -> None:
    n = len(scores)
    k = math.ceil((n + 1) * (1 - alpha) - 1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InfiniteThresholdWarning)
        q = conformal_threshold(scores, alpha)
    if k > n:
        assert q == math.inf
    else:
        assert q == sorted(scores)[k - 1]
        # coverage of the calibration set itself: at least k of n scores are <= q
        assert sum(s <= q for s in scores) >= k


def test_too_few_scores_give_inf_with_warning_never_a_clip() -> None:
    with pytest.warns(InfiniteThresholdWarning, match=r"k = ceil"):
        assert conformal_threshold(np.arange(10.0), 0.001) == math.inf


def test_threshold_rejects_nonfinite() -> None:
    with pytest.raises(ValueError, match="finite"):
        conformal_threshold([1.0, np.nan], 0.1)


def test_trim() -> None:
    np.testing.assert_array_equal(trim_series(np.arange(10.0), 3), [3, 4, 5, 6])
    assert trim_series(np.arange(6.0), 3).size == 0
    with pytest.raises(ValueError, match="trim"):
        trim_series(np.arange(3.0), -1)


def _series(seed: int, n_eps: int = 8, length: int = 120) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_eps):
        s = rng.gamma(2.0, 1.0, size=length)
        s[0] = np.nan
        out.append(s)
    return out


def test_pooled_uses_trimmed_defined_steps() -> None:
    series = _series(0)
    cal = calibrate(series, tide=TIDE, chunk_size=10, policy_digest="p", alpha=0.01, trim=5)
    pooled = np.concatenate([s[5:-5] for s in series])
    pooled = pooled[~np.isnan(pooled)]
    assert cal.n_scores == pooled.size
    assert cal.threshold == conformal_threshold(pooled, 0.01)
    assert cal.is_failing(cal.threshold + 1e-9, 0)
    assert not cal.is_failing(cal.threshold, 0)
    assert not cal.is_failing(math.nan, 0)


def test_episode_max_mode() -> None:
    series = _series(1, n_eps=30)
    cal = calibrate(
        series, tide=TIDE, chunk_size=10, policy_digest="p", alpha=0.1, trim=2, mode="episode_max"
    )
    maxima = [np.nanmax(s[2:-2]) for s in series]
    assert cal.mode is CalibrationMode.EPISODE_MAX
    assert cal.n_scores == 30
    assert cal.threshold == conformal_threshold(maxima, 0.1)
    # every calibration episode below the threshold except at most floor(alpha (n+1)) of them
    assert sum(m > cal.threshold for m in maxima) <= 3


def test_time_varying_band() -> None:
    series = _series(2, n_eps=12)
    cal = calibrate(
        series,
        tide=TIDE,
        chunk_size=10,
        policy_digest="p",
        alpha=0.3,
        trim=3,
        mode="time_varying",
        fit_fraction=0.5,
    )
    fit = np.stack(series[:6])
    mu = np.full(fit.shape[1], np.nan)
    sigma = np.full(fit.shape[1], np.nan)
    mu[1:] = fit[:, 1:].mean(axis=0)
    sigma[1:] = np.abs(fit[:, 1:] - mu[1:]).max(axis=0)
    t = 50
    assert cal.band_mean is not None
    assert cal.band_scale is not None
    assert cal.band_mean[t] == pytest.approx(mu[t])
    assert cal.band_scale[t] == pytest.approx(sigma[t])
    z = [np.max(((s - mu) / sigma)[3:-3]) for s in series[6:]]
    assert cal.threshold == pytest.approx(conformal_threshold(z, 0.3))
    assert cal.threshold_at(t) == pytest.approx(mu[t] + cal.threshold * sigma[t])
    assert cal.threshold_at(10_000) == cal.threshold_at(len(series[0]) - 1)
    assert math.isfinite(cal.threshold_at(0))  # step 0 has no score but inherits a finite band


def test_json_round_trip_including_inf(tmp_path) -> None:
    with pytest.warns(InfiniteThresholdWarning):
        cal = calibrate(_series(3, 3), tide=TIDE, chunk_size=10, policy_digest="abc", source_episodes=[4, 5, 6],
                        alpha=0.001, mode="episode_max")  # fmt: skip
    assert cal.threshold == math.inf
    assert not cal.finite
    cal.save(tmp_path / "cal.json")
    back = Calibration.load(tmp_path / "cal.json")
    assert back == cal
    assert back.source_episodes == (4, 5, 6)
    assert back.tide == TIDE
    band = calibrate(
        _series(4, 6), tide=TIDE, chunk_size=10, policy_digest="abc", alpha=0.3, mode="time_varying"
    )
    back = Calibration.from_json(band.to_json())
    assert back == band
    np.testing.assert_array_equal(back.band_mean, band.band_mean)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d.replace('"pooled"', '"bogus"'),
        lambda d: d.replace('"format": "rewind.calibration/1"', '"format": "x"'),
        lambda d: d.replace('"trim"', '"trimm"'),
        lambda d: d[:-5],
        lambda d: d.replace('"threshold": 1.5', '"threshold": "big"'),
    ],
)
def test_json_rejects_malformed(mutate) -> None:
    cal = Calibration("pooled", 0.01, 100, 1.5, 0, TIDE, 10, "p")
    with pytest.raises(ValueError, match=r"format|document|keys|JSON|number|bogus"):
        Calibration.from_json(mutate(cal.to_json()))


def test_calibration_validation() -> None:
    with pytest.raises(ValueError, match="alpha"):
        Calibration("pooled", 0.0, 1, 1.0, 0, TIDE, 10, "p")
    with pytest.raises(ValueError, match="band"):
        Calibration("time_varying", 0.1, 1, 1.0, 0, TIDE, 10, "p")
    q = TideSettings(np.ones(2, np.float32), aggregation=Aggregation.QUEUE, n_execute=10)
    with pytest.raises(ValueError, match="n_execute"):
        Calibration("pooled", 0.1, 1, 1.0, 0, q, 10, "p")


def test_band_with_nan_entries_is_refused() -> None:
    # TIDE > NaN is never true: a NaN band entry silently disables detection at that step.
    tide = TideSettings(np.ones(2, np.float32))
    for mean in (np.full(5, np.nan), np.array([0.1, np.nan, 0.2])):
        with pytest.raises(ValueError, match="band_mean must be finite"):
            Calibration("time_varying", 0.1, 10, 1.0, 0, tide, 4, "p", (), mean, np.ones(mean.size))


def test_deeply_nested_json_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="nested too deeply"):
        Calibration.from_json("[" * 100_000 + "]" * 100_000)


def test_calibration_keeps_its_scores_and_older_files_load():
    import json as _json

    from rewind.conformal import Calibration as _Cal
    from rewind.conformal import calibrate as _calibrate
    from rewind.tide import TideSettings as _Tide

    series = [np.linspace(0, 1, 50) * (1 + 0.1 * e) for e in range(9)]
    cal = _calibrate(series, tide=_Tide(action_scale=np.ones(2, np.float32)), chunk_size=4, policy_digest="d",
                     alpha=0.2, trim=5, mode="episode_max")  # fmt: skip
    assert len(cal.scores) == cal.n_scores == 9
    assert cal.threshold in cal.scores
    assert _Cal.from_json(cal.to_json()) == cal
    doc = _json.loads(cal.to_json())
    del doc["scores"]
    older = _Cal.from_json(_json.dumps(doc))
    assert older.scores == ()
    assert older.threshold == cal.threshold
