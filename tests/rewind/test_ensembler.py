"""TemporalEnsembler and ActionQueue against straightforward reference formulas."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rewind.ensembler import ActionQueue, TemporalEnsembler


def naive_ensemble(chunks: np.ndarray, m: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """ACT's formula from every stored chunk: actions (T, D) and the plan before each update."""
    n, k, d = chunks.shape
    actions = np.zeros((n, d))
    plans = []
    for t in range(n):
        # Plan before folding chunk t: future steps t..t+K-2 predicted by chunks t-K+1..t-1.
        rows = []
        for j in range(k - 1 if t > 0 else 0):
            preds = [chunks[s, t + j - s] for s in range(max(0, t + j - k + 1), t)]
            w = np.exp(-m * np.arange(len(preds)))  # i = 0 the oldest
            rows.append((w[:, None] * np.array(preds)).sum(0) / w.sum())
        plans.append(np.array(rows).reshape(-1, d))
        preds = [chunks[s, t - s] for s in range(max(0, t - k + 1), t + 1)]
        w = np.exp(-m * np.arange(len(preds)))
        actions[t] = (w[:, None] * np.array(preds)).sum(0) / w.sum()
    return actions, plans


@settings(max_examples=25, deadline=None)
@given(
    k=st.integers(1, 8),
    d=st.integers(1, 4),
    n=st.integers(1, 25),
    m=st.sampled_from([0.0, 0.01, 0.5]),
    seed=st.integers(0, 2**31 - 1),
)
def test_ensembler_matches_average_over_stored_chunks(k: int, d: int, n: int, m: float, seed: int) -> None:
    chunks = np.random.default_rng(seed).normal(size=(n, k, d)).astype(np.float32)
    expected_actions, expected_plans = naive_ensemble(chunks.astype(np.float64), m)
    ens = TemporalEnsembler(k, d, m)
    for t in range(n):
        np.testing.assert_allclose(ens.plan(), expected_plans[t], rtol=1e-9, atol=1e-9)
        action = ens.update(chunks[t])
        assert action.dtype == np.float32
        np.testing.assert_allclose(action, expected_actions[t], rtol=1e-5, atol=1e-6)


def test_oldest_prediction_weighs_most() -> None:
    ens = TemporalEnsembler(2, 1, m=1.0)
    ens.update(np.array([[0.0], [0.0]], np.float32))
    a = ens.update(np.array([[1.0], [1.0]], np.float32))
    # weights 1 (old, value 0) and e^-1 (new, value 1)
    assert a[0] == pytest.approx(np.exp(-1) / (1 + np.exp(-1)), rel=1e-6)


def test_counts_and_fixed_memory() -> None:
    ens = TemporalEnsembler(4, 2)
    assert ens.counts().tolist() == [0, 0, 0, 0]
    buf_id = id(ens._buf)
    for _ in range(3):
        ens.update(np.zeros((4, 2), np.float32))
    assert ens.counts().tolist() == [3, 2, 1, 0]
    for _ in range(100):
        ens.update(np.zeros((4, 2), np.float32))
    assert ens.counts().tolist() == [3, 2, 1, 0]
    assert id(ens._buf) == buf_id
    assert ens._buf.shape == (8, 2)


def test_reset_forgets_plan() -> None:
    ens = TemporalEnsembler(3, 1)
    ens.update(np.full((3, 1), 5.0, np.float32))
    ens.reset()
    assert ens.overlap == 0
    assert ens.update(np.full((3, 1), 1.0, np.float32))[0] == 1.0


@pytest.mark.parametrize(
    ("chunk", "error"),
    [
        (np.zeros((3, 2), np.float32), ValueError),
        (np.zeros((4, 2), np.int64), TypeError),
        (np.full((4, 2), np.nan, np.float32), ValueError),
        ([[0.0, 0.0]] * 4, TypeError),
    ],
)
def test_bad_chunk_rejected_without_state_change(chunk: object, error: type) -> None:
    ens = TemporalEnsembler(4, 2)
    ens.update(np.ones((4, 2), np.float32))
    before = ens.plan().copy()
    with pytest.raises(error):
        ens.update(chunk)  # type: ignore[arg-type]
    np.testing.assert_array_equal(ens.plan(), before)
    assert ens.steps == 1


def test_action_queue_executes_n_then_exposes_remainder() -> None:
    q = ActionQueue(5, 1, n_execute=2)
    c0 = np.arange(5, dtype=np.float32)[:, None]
    assert q.needs_chunk
    assert q.overlap == 0
    assert q.update(c0)[0] == 0.0
    assert not q.needs_chunk
    with pytest.raises(ValueError, match="pop"):
        q.update(c0)
    assert q.pop()[0] == 1.0
    assert q.needs_chunk
    np.testing.assert_array_equal(q.plan()[:, 0], [2.0, 3.0, 4.0])  # aligned with the fresh chunk
    assert q.update(c0 + 10)[0] == 10.0
    q.reset()
    assert q.needs_chunk
    assert q.overlap == 0
    with pytest.raises(ValueError, match="n_execute"):
        ActionQueue(5, 1, n_execute=6)
