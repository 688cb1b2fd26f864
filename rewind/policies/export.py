"""Re-export a verified checkpoint with other weight storage (e.g. float16 for shipping).

    python -m rewind.policies.export models/pick_place/act rewind/artifacts/pick_place/act --dtype float16

The policy id and provenance are kept; the digest changes with the bytes (it is a new policy,
so calibrations and checkpoint DBs must be built against the exported one).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from rewind.policies.checkpoint import load_checkpoint, save_checkpoint


def export_checkpoint(
    src: str | Path, dst: str | Path, *, dtype: torch.dtype, policy_id: str | None = None
) -> str:
    """Load ``src`` (verified), write it to ``dst`` with floats stored as ``dtype``; returns the digest."""
    ckpt = load_checkpoint(src)
    prov = {k: v for k, v in ckpt.provenance.items() if isinstance(v, str | int | float | bool) or v is None}
    prov["exported_from"] = ckpt.digest
    return save_checkpoint(
        dst,
        ckpt.model,
        ckpt.normalization,
        ckpt.metadata,
        policy_id=policy_id or ckpt.policy_id,
        provenance=prov,
        dtype=dtype,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--dtype", choices=("float32", "float16"), default="float16")
    parser.add_argument("--policy-id", default=None)
    args = parser.parse_args()
    digest = export_checkpoint(args.src, args.dst, dtype=getattr(torch, args.dtype), policy_id=args.policy_id)
    print(f"{args.dst}: digest {digest}")  # noqa: T201 - a command-line tool
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
