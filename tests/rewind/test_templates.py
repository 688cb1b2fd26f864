"""Checkpoint DB: KDE template selection (eqs. 6-7), edge cases, safetensors + JSON persistence."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rewind.templates import (
    MANIFEST_FILE,
    TENSORS_FILE,
    CheckpointDB,
    TemplateMode,
    build_checkpoint_db,
    kde_select,
    normalize_rows,
)


def reference_select(points: np.ndarray) -> int:
    """Independent: sklearn PCA (95%) + an explicit Gaussian kernel sum with the paper's h."""
    decomposition = pytest.importorskip("sklearn.decomposition")
    z = decomposition.PCA(n_components=0.95, svd_solver="full").fit_transform(points)
    e, d = z.shape
    h = z.std(axis=0, ddof=1).mean() * e ** (-1.0 / (d + 4))
    density = [sum(np.exp(-np.sum((z[i] - z[j]) ** 2) / (2 * h * h)) for j in range(e)) for i in range(e)]
    return int(np.argmax(density))


@settings(max_examples=20, deadline=None)
@given(e=st.integers(3, 25), d=st.integers(2, 40), seed=st.integers(0, 2**31 - 1))
def test_kde_matches_reference(e: int, d: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # a dense cluster plus outliers, so the mode is well defined
    pts = rng.normal(size=(e, d)) * rng.uniform(0.1, 3.0, size=d)
    pts[: e // 3] += 5.0 * rng.normal(size=d)
    idx, d_pca, h = kde_select(pts)
    assert idx == reference_select(pts)
    assert 1 <= d_pca <= min(e - 1, d)
    assert h > 0


def test_template_is_original_space_feature_of_the_mode() -> None:
    rng = np.random.default_rng(0)
    cluster = rng.normal(size=(9, 16)) * 0.01 + 1.0
    outliers = rng.normal(size=(3, 16)) * 5.0
    feats = np.concatenate([cluster, outliers])  # (12, 16)
    per_episode = [np.stack([f, -f]) for f in feats]  # 2 slots per episode
    db = build_checkpoint_db(per_episode, policy_digest="p", episode_ids=range(100, 112))
    chosen = db.params.slots[0].chosen_episode
    assert 100 <= chosen < 109  # inside the cluster
    np.testing.assert_allclose(db.templates[0], normalize_rows(feats[chosen - 100][None])[0], rtol=1e-6)
    mean_db = build_checkpoint_db(per_episode, policy_digest="p", mode="mean")
    np.testing.assert_allclose(mean_db.templates[0], normalize_rows(feats.mean(0)[None])[0], rtol=1e-5)
    assert mean_db.params.mode is TemplateMode.MEAN
    assert mean_db.params.slots[0].chosen_episode == -1


def test_edge_cases() -> None:
    rng = np.random.default_rng(1)
    one = build_checkpoint_db([rng.normal(size=(3, 8))], policy_digest="p")  # one episode
    assert one.n_slots == 3
    assert one.params.slots[0].chosen_episode == 0
    few = build_checkpoint_db([rng.normal(size=(2, 256)) for _ in range(4)], policy_digest="p")  # E << d
    assert all(1 <= s.pca_dims <= 3 for s in few.params.slots)
    zero_var = rng.normal(size=(6, 1, 10))
    zero_var[:, :, :5] = 3.0  # constant dimensions
    db = build_checkpoint_db(list(zero_var), policy_digest="p")
    assert np.isfinite(db.templates).all()
    identical = build_checkpoint_db([np.ones((2, 4))] * 5, policy_digest="p")  # no variance at all
    assert identical.params.slots[0].pca_dims == 0
    assert identical.params.slots[0].chosen_episode == 0
    mixed = [rng.normal(size=(3, 4)) for _ in range(4)] + [rng.normal(size=(2, 4))]
    m = build_checkpoint_db(mixed, policy_digest="p", episode_ids=[10, 11, 12, 13, 14])
    assert m.n_slots == 3
    assert m.params.dropped_episodes == (14,)
    assert m.source_episodes == (10, 11, 12, 13)


def test_build_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="feature dimension"):
        build_checkpoint_db([np.ones((2, 3)), np.ones((2, 4))], policy_digest="p")
    with pytest.raises(ValueError, match="non-finite"):
        build_checkpoint_db([np.full((2, 3), np.nan)], policy_digest="p")
    with pytest.raises(ValueError, match="zero"):
        build_checkpoint_db([np.zeros((2, 3))], policy_digest="p")
    with pytest.raises(ValueError, match="slot names"):
        build_checkpoint_db([np.ones((2, 3))], policy_digest="p", slot_names=["a"])


def _db() -> CheckpointDB:
    rng = np.random.default_rng(2)
    db = build_checkpoint_db([rng.normal(size=(3, 32)) for _ in range(6)], policy_digest="sha256:abc",
                             slot_names=["grasp", "lift", "place"])  # fmt: skip
    return db.with_gates(np.array([0.5, 0.6, 0.7], np.float32))


def test_save_load_round_trip(tmp_path) -> None:
    db = _db()
    db.save(tmp_path)
    back = CheckpointDB.load(tmp_path)
    assert back == db
    assert back.feature_dim == 32
    assert back.slot_names == ("grasp", "lift", "place")
    assert back.templates.dtype == np.float32
    assert not back.templates.flags.writeable
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    assert manifest["policy_digest"] == "sha256:abc"
    assert manifest["n_slots"] == 3
    no_gates = db.with_gates(None)
    no_gates.save(tmp_path / "b")
    assert CheckpointDB.load(tmp_path / "b").gates is None


def test_load_validates(tmp_path) -> None:
    db = _db()
    db.save(tmp_path)
    blob = bytearray((tmp_path / TENSORS_FILE).read_bytes())
    blob[-1] ^= 0xFF
    (tmp_path / TENSORS_FILE).write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="sha256"):
        CheckpointDB.load(tmp_path)
    db.save(tmp_path)
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    manifest["feature_dim"] = 16
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="manifest says"):
        CheckpointDB.load(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text("{")
    with pytest.raises(ValueError, match="JSON"):
        CheckpointDB.load(tmp_path)


def test_value_validation() -> None:
    with pytest.raises(ValueError, match="unit"):
        CheckpointDB(("a",), np.ones((1, 3), np.float32), "p")
    with pytest.raises(ValueError, match="distinct"):
        CheckpointDB(("a", "a"), normalize_rows(np.eye(2)), "p")
    with pytest.raises(ValueError, match="non-finite"):
        CheckpointDB(("a",), np.full((1, 2), np.nan, np.float32), "p")
