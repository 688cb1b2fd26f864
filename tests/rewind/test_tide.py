"""TIDE (eq. 4) against a direct formula, including the before-update window."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rewind.ensembler import TemporalEnsembler
from rewind.tide import Aggregation, TideSettings, TideStatistic, tide_series


def direct_tide(chunks: np.ndarray, scale: np.ndarray, gamma: float | None, m: float = 0.01) -> np.ndarray:
    """Reference: keep every chunk; at step t compare the ensemble of chunks < t for steps
    t..t+K-2 with fresh chunk t (the plan BEFORE the update)."""
    n, k, d = chunks.shape
    out = np.full(n, np.nan)
    for t in range(1, n):
        num = den = 0.0
        for tau in range(k - 1):
            preds = [chunks[s, t + tau - s] for s in range(max(0, t + tau - k + 1), t)]
            w = np.exp(-m * np.arange(len(preds)))
            plan = (w[:, None] * np.array(preds)).sum(0) / w.sum()
            g = 1.0 if gamma is None else gamma**tau
            num += g * (((plan - chunks[t, tau]) / scale) ** 2).sum()
            den += g * d
        out[t] = num / den
    return out


@settings(max_examples=20, deadline=None)
@given(
    k=st.integers(2, 7),
    d=st.integers(1, 4),
    n=st.integers(2, 20),
    gamma=st.sampled_from([None, 0.9, 0.5]),
    seed=st.integers(0, 2**31 - 1),
)
def test_series_matches_direct_formula(k: int, d: int, n: int, gamma: float | None, seed: int) -> None:
    rng = np.random.default_rng(seed)
    chunks = rng.normal(size=(n, k, d)).astype(np.float32)
    scale = rng.uniform(0.2, 3.0, size=d).astype(np.float32)
    got = tide_series(chunks, TideSettings(scale, step_decay=gamma))
    want = direct_tide(chunks.astype(np.float64), scale.astype(np.float64), gamma)
    assert math.isnan(got[0])
    np.testing.assert_allclose(got[1:], want[1:], rtol=1e-6)


def test_window_is_before_the_update_not_after() -> None:
    # Constant-velocity chunks: chunk t predicts x(s) = s for s = t .. t+K-1. The before-update
    # window aligns equal timesteps, so TIDE is exactly 0; the off-by-one (fold first, then
    # compare) would compare x(s) with x(s+1) and give 1.
    k, n = 5, 12
    chunks = np.array([[[t + j] for j in range(k)] for t in range(n)], np.float32)
    s = tide_series(chunks, TideSettings(np.ones(1, np.float32)))
    np.testing.assert_array_equal(s[1:], 0.0)


def test_scale_normalizes() -> None:
    rng = np.random.default_rng(0)
    chunks = rng.normal(size=(10, 4, 2)).astype(np.float32)
    base = tide_series(chunks, TideSettings(np.ones(2, np.float32)))
    scaled = tide_series(chunks * 3, TideSettings(np.full(2, 3.0, np.float32)))
    np.testing.assert_allclose(base, scaled, rtol=1e-5)


def test_ema_smoothing_is_causal_and_resets() -> None:
    settings_ = TideSettings(np.ones(1, np.float32), ema=0.5)
    stat = TideStatistic(settings_, 3)
    assert stat.smooth(4.0) == 4.0
    assert stat.smooth(0.0) == 2.0
    assert math.isnan(stat.smooth(math.nan))
    assert stat.smoothed == 2.0
    stat.reset()
    assert stat.smooth(8.0) == 8.0
    rng = np.random.default_rng(1)
    chunks = rng.normal(size=(15, 4, 1)).astype(np.float32)
    raw = tide_series(chunks, TideSettings(np.ones(1, np.float32)))
    sm = tide_series(chunks, settings_)
    expect = [raw[1]]
    for x in raw[2:]:
        expect.append(0.5 * expect[-1] + 0.5 * x)
    np.testing.assert_allclose(sm[1:], expect, rtol=1e-12)


def test_queue_mode_compares_with_remaining_queue() -> None:
    rng = np.random.default_rng(2)
    k, n_exec = 6, 2
    chunks = rng.normal(size=(9, k, 3)).astype(np.float32)
    s = tide_series(
        chunks, TideSettings(np.ones(3, np.float32), aggregation=Aggregation.QUEUE, n_execute=n_exec)
    )
    assert np.isnan(s[[0, 1, 3, 5, 7]]).all()
    for t in (2, 4, 6, 8):
        prev = chunks[t - n_exec]
        want = np.mean((prev[n_exec:] - chunks[t][: k - n_exec]) ** 2)
        assert s[t] == pytest.approx(want, rel=1e-6)


def test_online_statistic_equals_series() -> None:
    rng = np.random.default_rng(3)
    chunks = rng.normal(size=(20, 5, 2)).astype(np.float32)
    st_ = TideSettings(np.array([1.0, 2.0], np.float32), step_decay=0.8, ema=0.3)
    series = tide_series(chunks, st_)
    ens, stat = TemporalEnsembler(5, 2), TideStatistic(st_, 5)
    for t in range(20):
        got = stat.push(ens.plan(), chunks[t])
        ens.update(chunks[t])
        assert (math.isnan(got) and math.isnan(series[t])) or got == series[t]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"action_scale": np.zeros(2, np.float32)},
        {"action_scale": np.ones((2, 2), np.float32)},
        {"action_scale": np.ones(2, np.float32), "ema": 1.0},
        {"action_scale": np.ones(2, np.float32), "step_decay": 0.0},
        {"action_scale": np.ones(2, np.float32), "n_execute": 3},
    ],
)
def test_settings_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=r"action_scale|ema|step_decay|n_execute"):
        TideSettings(**kwargs)


def test_series_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match="chunks must be"):
        tide_series(np.zeros((3, 4, 2), np.float32), TideSettings(np.ones(3, np.float32)))
