"""Batch-1 thread choice: measured, applied to batch-1 calls only, the process setting restored."""

import time
from pathlib import Path

import numpy as np
import torch

from rewind.policies import load_policy
from rewind.policies.threads import intra_op_threads, probe_observation, tune_single_call_threads

SHIPPED = Path(__file__).resolve().parents[3] / "rewind" / "artifacts" / "pick_place" / "act"


def _sleepy(one_s: float, many_s: float):  # a call whose cost depends on the thread count
    def call() -> None:
        time.sleep(one_s if torch.get_num_threads() == 1 else many_s)

    return call


def test_the_faster_thread_setting_is_chosen_and_the_count_restored() -> None:
    prev = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert tune_single_call_threads(_sleepy(0.0002, 0.002), rounds=4, calls=1) == 1
        assert tune_single_call_threads(_sleepy(0.002, 0.0002), rounds=4, calls=1) is None
        assert torch.get_num_threads() == 2
        with intra_op_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        torch.set_num_threads(1)  # one thread configured: nothing to choose
        assert tune_single_call_threads(_sleepy(0.0, 0.0)) is None
    finally:
        torch.set_num_threads(prev)


def test_a_tuned_policy_applies_its_choice_to_batch_1_only_with_identical_outputs() -> None:
    policy = load_policy(SHIPPED)
    obs = probe_observation(policy.spec)
    prev = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ref_chunk, ref_feat = policy.predict_chunks([obs])
        seen: list[int] = []
        original = policy._plan

        def spy(*a, **k):  # type: ignore[no-untyped-def]
            seen.append(torch.get_num_threads())
            return original(*a, **k)

        policy._plan = spy
        policy.single_call_threads = 1
        chunk, feat = policy.predict_chunks([obs])
        policy.predict_chunks([obs, obs])
        assert seen == [1, 2]
        assert torch.get_num_threads() == 2
        np.testing.assert_allclose(chunk, ref_chunk, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(feat, ref_feat, rtol=1e-5, atol=1e-5)
        policy._plan = original
        assert policy.tune_threads(obs) in (1, None)
    finally:
        torch.set_num_threads(prev)
