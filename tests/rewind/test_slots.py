"""SlotTracker (eqs. 8-10) against a direct re-computation over the whole history."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rewind.slots import SlotTracker, calibrate_gates
from rewind.templates import normalize_rows


@settings(max_examples=25, deadline=None)
@given(
    s=st.integers(1, 5),
    d=st.integers(2, 8),
    n=st.integers(1, 40),
    gap=st.integers(0, 6),
    seed=st.integers(0, 2**31 - 1),
)
def test_tracker_matches_history_argmax(s: int, d: int, n: int, gap: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    templates = normalize_rows(rng.normal(size=(s, d)))
    feats = rng.normal(size=(n, d)).astype(np.float32)
    # repeat some features so ties occur: argmax must keep the FIRST occurrence
    feats[n // 2 :] = feats[: n - n // 2]
    actions = rng.normal(size=(n, 3)).astype(np.float32)
    tr = SlotTracker(templates, gap, 3)
    for t in range(n):
        sims = tr.update(feats[t], actions[t], t)
        f = feats[t].astype(np.float64) / np.linalg.norm(feats[t])
        np.testing.assert_allclose(sims, templates @ f, rtol=1e-5, atol=1e-6)
    hist = np.array([templates @ (f / np.linalg.norm(f)) for f in feats])  # (n, s)
    t_star = hist.argmax(axis=0)
    np.testing.assert_array_equal(tr.best_step, t_star)
    np.testing.assert_array_equal(tr.snapshots, actions[t_star])
    np.testing.assert_allclose(tr.max_similarity, hist.max(axis=0), rtol=1e-5, atol=1e-6)
    peaked = (n - 1) - t_star > gap
    np.testing.assert_array_equal(tr.peaked(n - 1), peaked)
    if peaked.any():
        expect = max(np.flatnonzero(peaked), key=lambda k: (t_star[k], k))
        assert tr.latest_peaked(n - 1) == expect
    else:
        assert tr.latest_peaked(n - 1) == -1


def test_unobserved_slots_never_peak_and_gates_filter() -> None:
    t = np.eye(3, dtype=np.float32)
    tr = SlotTracker(t[:2, :2].copy(), peak_gap=2, action_dim=1)
    assert not tr.peaked(100).any()
    tr.update(np.array([1, 0.1], np.float32), np.array([7.0], np.float32), 0)
    tr.update(np.array([0, 1], np.float32), np.array([8.0], np.float32), 1)
    assert tr.latest_peaked(3) == 0  # slot 0 peaked at 0: 3 - 0 > 2; slot 1 at 1: 3 - 1 = 2 not > 2
    assert tr.latest_peaked(4) == 1
    assert tr.snapshots[1, 0] == 8.0
    gated = SlotTracker(t, 2, 1, gates=np.array([0.999, 0.5, 0.5], np.float32))
    gated.update(np.array([1, 0.1, 0], np.float32), np.array([7.0], np.float32), 0)
    assert not gated.peaked(10)[0]  # max similarity 0.995 < 0.999


def test_tracker_rejects_bad_feature() -> None:
    tr = SlotTracker(np.eye(2, dtype=np.float32), 1, 1)
    with pytest.raises(ValueError, match="non-zero"):
        tr.update(np.zeros(2, np.float32), np.zeros(1, np.float32), 0)
    with pytest.raises(ValueError, match="finite"):
        tr.update(np.array([np.inf, 0], np.float32), np.zeros(1, np.float32), 0)
    assert (tr.best_step == -1).all()


def test_calibrate_gates() -> None:
    maxima = np.array([[0.9, 0.5], [0.8, 0.7], [0.95, 0.6], [0.85, 0.4]] * 5)  # 20 rollouts
    gates = calibrate_gates(maxima, alpha=0.1)  # floor(0.1 * 21) = 2nd smallest
    np.testing.assert_allclose(gates, [0.8, 0.4])
    with pytest.warns(UserWarning, match="open"):
        assert np.isneginf(calibrate_gates(maxima[:3], alpha=0.1)).all()
