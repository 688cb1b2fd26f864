"""Count the OpenMP parallel regions one batch-1 forward opens, Rewind's and LeRobot's ACT alike.

    .venv/bin/python tools/omp_regions.py [--threads 2] [--out results/omp_regions.json]

On a machine whose cores are shared, every parallel region can stall until the scheduler runs
the region's other thread, so the count is what batch-1 latency under load follows. A tiny C
shim (compiled here with ``cc``) wraps libgomp's ``GOMP_parallel`` through ``LD_PRELOAD`` and
counts its calls; each side runs in its own interpreter under the shim (LeRobot's in the
``.lerobot-venv`` that tools/lerobot_env.sh builds, skipped when it is absent), at the
configurations of benchmarks/policy_bench.py.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEER_PYTHON = ROOT / ".lerobot-venv" / "bin" / "python"

SHIM = r"""
#define _GNU_SOURCE
#include <dlfcn.h>
static long n_regions = 0;
void rewind_regions_reset(void) { n_regions = 0; }
long rewind_regions_count(void) { return n_regions; }
typedef void (*parallel_fn)(void (*)(void *), void *, unsigned, unsigned);
void GOMP_parallel(void (*fn)(void *), void *data, unsigned num_threads, unsigned flags) {
    static parallel_fn real = 0;
    if (!real) real = (parallel_fn)dlsym(RTLD_NEXT, "GOMP_parallel");
    n_regions++;
    real(fn, data, num_threads, flags);
}
"""


def _counter() -> ctypes.CDLL:
    lib = ctypes.CDLL(os.environ["LD_PRELOAD"])
    lib.rewind_regions_count.restype = ctypes.c_long
    return lib


def _count(lib: ctypes.CDLL, call: object) -> int:
    assert callable(call)
    for _ in range(3):
        call()
    lib.rewind_regions_reset()
    call()
    return int(lib.rewind_regions_count())


SHIPPED = "pick_place/act"  # the shipped models' size (d_model 128, FFN 512, chunk 50)


def child_rewind(threads: int) -> dict[str, int]:
    import torch

    sys.path.insert(0, str(ROOT))
    from benchmarks.policy_bench import ARTIFACTS, REFERENCE_CASES, _observations, _random_policy
    from rewind.policies import load_policy

    torch.set_num_threads(threads)
    lib = _counter()
    out = {}
    cases = {SHIPPED: load_policy(ARTIFACTS / SHIPPED)} | {
        n: _random_policy(c) for n, c in REFERENCE_CASES.items()
    }
    for name, policy in cases.items():
        obs = _observations(policy, 1)
        out[name] = _count(lib, lambda p=policy, o=obs: p.predict_chunks(o))
    return out


def child_lerobot(threads: int, configs: dict[str, dict[str, object]]) -> dict[str, int]:
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from lerobot_peer import _call, build

    torch.set_num_threads(threads)
    lib = _counter()
    out = {}
    for name, cfg in configs.items():
        policy, batch = build(cfg)
        out[name] = _count(lib, lambda p=policy, b=batch: _call(p, b))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--child", choices=["rewind", "lerobot"], help=argparse.SUPPRESS)
    parser.add_argument("--configs", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child == "rewind":
        print(json.dumps(child_rewind(args.threads)))  # noqa: T201 - read by the parent
        return 0
    if args.child == "lerobot":
        print(json.dumps(child_lerobot(args.threads, json.loads(args.configs))))  # noqa: T201
        return 0
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        print("omp_regions: needs a C compiler (cc) for the counting shim", file=sys.stderr)  # noqa: T201
        return 1
    sys.path.insert(0, str(ROOT))
    from benchmarks.policy_bench import ARTIFACTS, REFERENCE_CASES, peer_config
    from rewind.policies.configuration_act import ACTConfig

    with tempfile.TemporaryDirectory() as tmp:
        src, lib = Path(tmp) / "shim.c", Path(tmp) / "shim.so"
        src.write_text(SHIM)
        subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(lib), str(src), "-ldl"], check=True)
        env = {**os.environ, "LD_PRELOAD": str(lib)}
        me = [str(Path(__file__).resolve()), "--threads", str(args.threads)]
        rewind = json.loads(
            subprocess.run(
                [sys.executable, *me, "--child", "rewind"],
                env=env,
                check=True,
                capture_output=True,
                text=True,
            ).stdout
        )
        lerobot: dict[str, int] | None = None
        if PEER_PYTHON.exists():
            shipped = ACTConfig.from_json(
                json.loads((ARTIFACTS / SHIPPED / "config.json").read_text())["policy"]
            )
            cases = {SHIPPED: shipped, **REFERENCE_CASES}
            configs = json.dumps({n: peer_config(c) for n, c in cases.items()})
            lerobot = json.loads(
                subprocess.run(
                    [str(PEER_PYTHON), *me, "--child", "lerobot", "--configs", configs],
                    env=env,
                    check=True,
                    capture_output=True,
                    text=True,
                ).stdout.splitlines()[-1]
            )
    result = {
        "command": "python tools/omp_regions.py --threads " + str(args.threads),
        "threads": args.threads,
        "regions_per_forward": {
            n: {"rewind": rewind[n], "lerobot": None if lerobot is None else lerobot[n]} for n in rewind
        },
    }
    text = json.dumps(result, indent=2) + "\n"
    if args.out is not None:
        args.out.write_text(text)
    print(text, end="")  # noqa: T201 - the tool's output
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
