"""Intra-op threads for single-observation calls, chosen by measuring.

A small ACT (d_model 128, a few tokens) runs hundreds of tiny matrix products per forward; with
two OpenMP threads each one pays a wake-up and a join that cost more than the product itself
(on this project's 2-core CPU a 3x128 by 128x128 product took about 40 us on two threads and
9 us on one). A large one (ResNet, d_model 512, chunk 100) gains from the second thread. Which
side of that line a model sits on depends on the CPU, so `tune_single_call_threads` times the
policy's own batch-1 call with one thread and with the process's thread count, alternating, and
keeps the faster; `intra_op_threads` then applies it to every call whose batch is 1 (larger
batches keep the process's setting, which is what they are sized for).

The inference service tunes each policy once at load (``REWIND_INFERENCE_TUNE_THREADS``, on by
default); ``benchmarks/policy_bench.py`` times the policy the same way the service runs it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch

from rewind.observation import Observation
from rewind.policies.base import PolicySpec


@contextlib.contextmanager
def intra_op_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (None or the current count: unchanged)."""
    if n is None:
        yield
        return
    prev = torch.get_num_threads()
    if n == prev:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def tune_single_call_threads(call: Callable[[], object], *, rounds: int = 16, calls: int = 4) -> int | None:
    """The thread count (1, or None for the process's own) under which ``call`` is faster.

    ``call`` runs one batch-1 inference. Both settings are timed in alternating rounds (so both
    see the same load), ``calls`` calls per round after a warm-up; the fastest round of each
    decides (interference only ever adds time, so the minimum is the steadiest estimate of what a
    setting costs). With one thread configured there is nothing to choose: None.
    """
    base = torch.get_num_threads()
    if base <= 1:
        return None
    for n in (1, None):  # warm both paths (oneDNN primitives are created per thread count)
        with intra_op_threads(n):
            for _ in range(2):
                call()
    means: dict[int | None, list[float]] = {1: [], None: []}
    for r in range(rounds):
        for n in (1, None) if r % 2 == 0 else (None, 1):
            with intra_op_threads(n):
                t0 = time.perf_counter()
                for _ in range(calls):
                    call()
                means[n].append((time.perf_counter() - t0) / calls)
    return 1 if min(means[1]) < min(means[None]) else None


def probe_observation(spec: PolicySpec) -> Observation:
    """An observation of ``spec``'s shapes to time calls on (zero state, mid-grey images)."""
    return Observation(
        state=np.zeros(spec.state_size, dtype=np.float32),
        environment_state=(
            np.zeros(spec.environment_state_size, dtype=np.float32) if spec.environment_state_size else None
        ),
        images={c.name: np.full((c.height, c.width, 3), 128, dtype=np.uint8) for c in spec.cameras},
    )
