"""Unit tests of the evaluation pieces that need no policy: thresholds, rates, timing, README."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rewind.eval.detection import Thresholding, fit_threshold
from rewind.eval.success import Rate
from rewind.eval.tables import write_readme
from rewind.eval.timing import TimingCase, time_stages
from rewind.tide import TideSettings

TIDE = TideSettings(np.ones(3, np.float32))


def test_pooled_threshold_is_the_conformal_quantile_when_supported() -> None:
    rng = np.random.default_rng(0)
    series = [rng.random(1200) for _ in range(2)]
    thr = fit_threshold(series, Thresholding.POOLED, alpha=0.01, trim=10, tide=TIDE, chunk_size=4)
    scores = np.concatenate([s[10:-10] for s in series])
    k = math.ceil((scores.size + 1) * 0.99)
    assert thr.value == pytest.approx(np.sort(scores)[k - 1])
    assert thr.alpha_effective == 0.01
    assert thr.n_scores == scores.size


def test_unsupported_alpha_falls_back_to_the_largest_score_and_says_so() -> None:
    series = [np.array([0.1, 0.2, 0.9, 0.3]), np.array([0.4, 0.5, 0.2, 0.1])]
    thr = fit_threshold(series, Thresholding.EPISODE_MAX, alpha=0.001, trim=0, tide=TIDE, chunk_size=4)
    assert thr.value == 0.9
    assert thr.alpha_effective == pytest.approx(1 / 3)


def test_time_varying_band_is_finite_and_per_step() -> None:
    rng = np.random.default_rng(1)
    series = [np.linspace(0, 1, 50) + 0.1 * rng.random(50) for _ in range(6)]
    thr = fit_threshold(series, Thresholding.TIME_VARYING, alpha=0.001, trim=2, tide=TIDE, chunk_size=4)
    assert thr.band is not None
    assert thr.band.shape == (50,)
    assert np.isfinite(thr.band).all()
    # The band covers every calibration curve past the trim (h is their max exceedance here).
    for s in series[3:]:
        assert (s[2:-2] <= thr.band[2:-2] + 1e-12).all()


def test_rate_interval_contains_the_rate() -> None:
    r = Rate(7, 10)
    lo, hi = r.interval
    assert lo < r.rate < hi
    assert r.to_dict() == {"success_rate": 0.7, "n": 10}
    with pytest.raises(ValueError, match="n >= 1"):
        Rate(3, 2)


def test_timing_reports_every_stage() -> None:
    st = time_stages(TimingCase(10, 7, 16, 2), steps=50, repeats=2)
    assert set(st) == {"tide", "cosine_similarity", "slot_bookkeeping", "session_step", "total"}
    assert all(v.mean_us > 0 for v in st.values())
    parts = st["tide"].mean_us + st["cosine_similarity"].mean_us + st["slot_bookkeeping"].mean_us
    assert st["total"].mean_us == pytest.approx(parts)


def test_readme_checks_targets_from_the_json(tmp_path: Path) -> None:
    row = {
        "tpr": 1.0,
        "tnr": 0.9,
        "balanced_accuracy": 0.95,
        "n_success": 10,
        "n_failure": 5,
        "mean_detection_delay_s": 0.5,
    }
    low = {**row, "balanced_accuracy": 0.6}
    det = {
        "pick_place/act": {"rewind": row, "fail_detect": low, "timeout": low, "paper": low},
        "drawer/act": {
            "rewind": {**row, "balanced_accuracy": 0.97},
            "fail_detect": {**row, "balanced_accuracy": 0.99},
        },
    }
    (tmp_path / "detection.json").write_text(json.dumps(det))
    arm = {"success_rate": 0.6, "n": 10, "rescued": 2, "lost": 1, "median_alarm_delay_s": 0.2}
    succ = {
        # a row of an earlier protocol (no paper_mode arm): shown, not averaged
        "drawer/act/none": {
            "baseline": {"success_rate": 0.5, "n": 10},
            "rewind": {"success_rate": 0.0, "n": 10},
        },
        "pick_place/act/none": {
            "baseline": {"success_rate": 0.5, "n": 10},
            "rewind": arm,
            "paper_mode": arm,
            "rescued": 2,
            "lost": 1,
        },
        "pick_place/act/paper": {
            "baseline": {"success_rate": 0.0, "n": 10},
            "rewind": {**arm, "success_rate": 0.5, "lost": 0, "model_settings": {"respawn_target": "ladder"}},
            "paper_mode": {**arm, "success_rate": 0.1, "lost": 0},
        },
    }
    (tmp_path / "success.json").write_text(json.dumps(succ))
    text = write_readme(tmp_path).read_text()
    assert "`rewind` average balanced accuracy 0.960 over 2 rows (target >= 0.95: met)" in text
    assert "`rewind` above `fail_detect` on every row: missed (drawer/act)" in text
    assert "`rewind` above the `timeout` baseline on average: 0.960 vs 0.600 (met)" in text
    assert (
        "success lift, `rewind`, unperturbed: +10.0 pp averaged over 1 policies (target >= +15 pp: missed)"
        in text
    )
    assert (
        "success lift, `rewind`, paper protocol: +50.0 pp averaged over 1 policies (target >= +40 pp: met)"
        in text
    )
    assert "success lift, `paper_mode`, paper protocol: +10.0 pp" in text
    assert "lost <= 2% of episodes on every row: missed (pick_place/act/none 10%)" in text
    assert "median alarm delay, paper protocol: 0.20 s" in text
    assert "| pick_place/act | paper protocol | 0.0% (0/10)" in text
    # the suite table marks the row run with the model's own settings (safeguard.json)
    suite_row = next(
        line for line in text.splitlines() if line.startswith("| pick_place/act | ") and "settings" in line
    )
    assert suite_row.endswith("+ settings |")
    assert (tmp_path / "figures" / "success_bars.png").exists()
