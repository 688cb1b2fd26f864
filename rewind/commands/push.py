"""``rewind push``: upload a calibration or a checkpoint DB to the admin service as a new version.

    rewind push calibration pick_place artifacts/calibrations/pick_place --admin http://127.0.0.1:8000
    rewind push checkpoint-db pick_place artifacts/checkpoint-dbs/pick_place \
        --admin http://127.0.0.1:8000 --alias production

PATH is what ``rewind calibrate --out`` / ``rewind build-db --out`` wrote: a directory holding
``calibration.json``, or ``checkpoint_db.json`` + ``checkpoint_db.safetensors`` (the layout of
the safeguard's ``REWIND_SAFEGUARD_ARTIFACTS_DIR``: ``calibrations/<name>/`` and
``checkpoint-dbs/<name>/``); a calibration may also be given as its JSON file. The files are
checked here before anything is sent, the admin validates them again, and ``--alias`` moves that
alias to the new version in the same request. The admin's bearer token comes from
``--token-file`` or the ``REWIND_TOKEN`` environment variable.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from rich.console import Console

KINDS = {
    # what the user types -> (the admin's URL segment, the files of one version)
    "calibration": ("calibrations", ("calibration.json",)),
    "checkpoint-db": ("checkpoint-dbs", ("checkpoint_db.json", "checkpoint_db.safetensors")),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("kind", choices=sorted(KINDS))
    parser.add_argument("name", help="artifact name the safeguard is asked for (e.g. --calibration NAME)")
    parser.add_argument(
        "path", type=Path, help="directory with the kind's files (a calibration: or its JSON)"
    )
    parser.add_argument("--admin", required=True, help="admin service URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--alias", default=None, help="move this alias (e.g. production) to the new version")
    parser.add_argument(
        "--token-file", type=Path, default=None, help="bearer token file (else $REWIND_TOKEN)"
    )
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds")


def read_files(kind: str, path: Path) -> dict[str, bytes]:
    """The files of one version of ``kind`` at ``path``, checked as the safeguard will load them."""
    names = KINDS[kind][1]
    if kind == "calibration" and path.is_file():
        files = {names[0]: path.read_bytes()}
    elif path.is_dir():
        missing = [f for f in names if not (path / f).is_file()]
        if missing:
            raise SystemExit(f"{path}: missing {', '.join(missing)} (a {kind} directory holds {list(names)})")
        files = {f: (path / f).read_bytes() for f in names}
    else:
        raise SystemExit(f"{path}: no such {'file or ' if kind == 'calibration' else ''}directory")
    try:
        if kind == "calibration":
            from rewind.conformal import Calibration

            Calibration.from_json(files[names[0]].decode("utf-8"))
        else:
            from rewind.templates import CheckpointDB

            CheckpointDB.load(path)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, OSError) as exc:
        raise SystemExit(f"{path}: not a valid {kind} ({exc})") from None
    return files


def _token(args: argparse.Namespace) -> str:
    if args.token_file is not None:
        try:
            return args.token_file.read_text().strip()
        except OSError as exc:
            raise SystemExit(f"--token-file: {exc}") from None
    return os.environ.get("REWIND_TOKEN", "").strip()


def run(args: argparse.Namespace) -> int:
    try:
        import httpx
    except ImportError:
        raise SystemExit("rewind push needs httpx: pip install 'rewind-il[services]'") from None
    segment, _ = KINDS[args.kind]
    files = read_files(args.kind, args.path)
    token = _token(args)
    headers = {"authorization": f"Bearer {token}"} if token else {}
    data = {"alias": args.alias} if args.alias else {}
    url = f"{args.admin.rstrip('/')}/v1/{segment}/{args.name}/versions"
    try:
        r = httpx.post(
            url,
            files=[("files", (name, blob, "application/octet-stream")) for name, blob in files.items()],
            data=data,
            headers=headers,
            timeout=args.timeout,
        )
    except httpx.HTTPError as exc:
        raise SystemExit(f"rewind push: admin service at {args.admin} unreachable ({exc})") from None
    if r.status_code != 201:
        raise SystemExit(f"rewind push: the admin refused the {args.kind} ({r.status_code}: {_detail(r)})")
    info = r.json()
    aliases = ", ".join(info.get("aliases", [])) or "none"
    Console().print(
        f"pushed {args.kind} {args.name}@{info['version']} (policy {str(info['summary']['policy_digest'])[:12]}, "
        f"aliases: {aliases})"
    )
    return 0


def _detail(r: object) -> str:
    import httpx

    assert isinstance(r, httpx.Response)
    try:
        body = r.json()
    except json.JSONDecodeError:
        return r.text.strip()[:200] or r.reason_phrase
    detail = body.get("detail") if isinstance(body, dict) else None
    return str(detail if detail is not None else body)[:300]
