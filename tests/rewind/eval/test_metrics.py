import math

import numpy as np
import pytest

from rewind.eval.metrics import detection_metrics, failure_onset, first_alarm, wilson_interval


def test_first_alarm_scalar_and_skip():
    s = np.array([5.0, 0.1, 0.2, 3.0, 4.0])
    assert first_alarm(s, 1.0) == 0
    assert first_alarm(s, 1.0, skip=1) == 3
    assert first_alarm(s, 10.0) is None


def test_first_alarm_band_extends_last_value_and_ignores_nan():
    s = np.array([np.nan, 0.5, 0.5, 0.5, 2.0])
    band = np.array([0.0, 1.0, 0.4])
    # step 0 is NaN (never alarms); step 2 exceeds 0.4.
    assert first_alarm(s, band) == 2
    assert first_alarm(s, np.array([1.0])) == 4


def test_failure_onset_is_last_phase_advance():
    assert failure_onset([0, 0, 1, 1, 2, 2, 1, 1]) == 4
    assert failure_onset([0, 0, 0]) == 0


def test_detection_metrics_counts():
    alarms = [None, 10, None, 30, None]
    success = [True, True, False, False, True]
    onsets = [0, 0, 5, 15, 0]
    r = detection_metrics(alarms, success, onsets, fps=30.0)
    assert r.n_success == 3
    assert r.n_failure == 2
    assert r.tpr == pytest.approx(0.5)
    assert r.tnr == pytest.approx(2 / 3)
    assert r.balanced_accuracy == pytest.approx((0.5 + 2 / 3) / 2)
    assert r.mean_detection_delay_s == pytest.approx(0.5)


def test_detection_metrics_without_failures():
    r = detection_metrics([None, None], [True, True], [0, 0], fps=30)
    assert math.isnan(r.tpr)
    assert r.tnr == 1.0
    # TPR undefined: balanced accuracy is undefined too, not the one defined rate.
    assert math.isnan(r.balanced_accuracy)
    assert r.mean_detection_delay_s is None


def test_balanced_accuracy_is_undefined_without_successes():
    # A detector flagging everything on a test set with no successes is not "1.00 balanced".
    r = detection_metrics([3, 4], [False, False], [0, 0], fps=30)
    assert r.tpr == 1.0
    assert math.isnan(r.tnr)
    assert math.isnan(r.balanced_accuracy)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4)
    assert hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == pytest.approx(0.0, abs=1e-12)
    assert hi == pytest.approx(0.1611, abs=1e-4)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)
