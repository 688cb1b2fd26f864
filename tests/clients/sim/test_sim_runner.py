import numpy as np

from clients.sim.runner import KIND_ACT, KIND_HOLD, KIND_RESPAWN, _execute
from rewind.api.v1 import types_pb2
from services.common.tensors import encode_tensor

POS = np.arange(7, dtype=np.float32)


def _decision(kind, action=None):
    d = types_pb2.Decision(kind=kind)
    if action is not None:
        encode_tensor(np.asarray(action, np.float32), out=d.action)
    return d


def test_no_decision_holds_the_measured_position():
    action, kind = _execute(None, POS, 7)
    assert kind == KIND_HOLD
    np.testing.assert_array_equal(action, POS)


def test_act_and_respawn_rows_are_actuated():
    a, k = _execute(_decision(types_pb2.DECISION_KIND_ACT, np.ones(7)), POS, 7)
    assert k == KIND_ACT
    np.testing.assert_array_equal(a, np.ones(7))
    a, k = _execute(_decision(types_pb2.DECISION_KIND_RESPAWN, np.full(7, 2.0)), POS, 7)
    assert k == KIND_RESPAWN
    np.testing.assert_array_equal(a, np.full(7, 2.0))


def test_hold_and_malformed_decisions_hold():
    for d in (
        _decision(types_pb2.DECISION_KIND_HOLD, np.ones(7)),
        _decision(types_pb2.DECISION_KIND_ACT, np.ones(6)),  # wrong size
        _decision(types_pb2.DECISION_KIND_ACT, np.full(7, np.nan)),  # non-finite
        _decision(types_pb2.DECISION_KIND_UNSPECIFIED, np.ones(7)),
    ):
        action, kind = _execute(d, POS, 7)
        assert kind == KIND_HOLD
        np.testing.assert_array_equal(action, POS)
