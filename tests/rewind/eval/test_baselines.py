import numpy as np
import pytest

from rewind.eval.baselines import (
    ClusteringDetector,
    LogpZODetector,
    MahalanobisDetector,
    RNDDetector,
    TrainSettings,
)


def _data(seed=0, d=16):
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(4, d))
    nominal = [rng.normal(size=(60, 4)) @ basis + 0.05 * rng.normal(size=(60, d)) for _ in range(5)]
    test_in = rng.normal(size=(100, 4)) @ basis + 0.05 * rng.normal(size=(100, d))
    # Off the nominal manifold both inside the principal subspace (what PCA-based detectors see)
    # and across it.
    test_out = (rng.normal(size=(100, 4)) + 4.0) @ basis + rng.normal(scale=1.0, size=(100, d))
    return nominal, test_in, test_out


def _auc(pos, neg):
    # Probability that an OOD step scores above an in-distribution step.
    return float((pos[:, None] > neg[None, :]).mean())


FAST = TrainSettings(hidden=64, epochs=30, batch_size=64)


@pytest.mark.parametrize(
    "make",
    [
        MahalanobisDetector,
        lambda: ClusteringDetector(n_clusters=16),
        lambda: RNDDetector(FAST),
        lambda: LogpZODetector(FAST),
    ],
)
def test_detector_separates_ood_from_nominal(make):
    nominal, test_in, test_out = _data()
    det = make().fit(nominal)
    s_in, s_out = det.score(test_in), det.score(test_out)
    assert s_in.shape == (100,)
    assert np.isfinite(s_in).all()
    assert _auc(s_out, s_in) > 0.9


def test_detector_rejects_wrong_feature_dim():
    nominal, _, _ = _data()
    det = MahalanobisDetector().fit(nominal)
    with pytest.raises(ValueError, match=r"expected \(T, 16\)"):
        det.score(np.zeros((3, 8)))


def test_fit_rejects_non_finite():
    with pytest.raises(ValueError, match="finite"):
        MahalanobisDetector().fit([np.full((5, 3), np.nan)])


def test_learned_detectors_are_seeded():
    nominal, test_in, _ = _data()
    a = RNDDetector(FAST).fit(nominal).score(test_in)
    b = RNDDetector(FAST).fit(nominal).score(test_in)
    np.testing.assert_array_equal(a, b)
