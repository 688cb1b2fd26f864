"""Server-side checkpoint-DB builds: dataset -> keyframes -> the policy's encoder feature at each
slot frame -> `rewind.templates.build_checkpoint_db`.

The pipeline is the one ``rewind build-db`` runs (`rewind.commands.build_db`; same library calls,
same episode order, so the same inputs give the same bytes), plus progress reporting, cooperative
cancellation and one episode in memory at a time. ``BuildRunner`` runs builds one at a time on a
worker thread (torch never runs on the event loop) and stores the result through
`services.admin.catalog.publish`, exactly as an upload is stored.
"""

from __future__ import annotations

import logging
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rewind.templates import TemplateMode
from services.admin.catalog import Catalog, CatalogError, publish
from services.admin.jobs import Job, JobStore
from services.common.artifacts import ArtifactInvalid, ArtifactKind
from services.safeguard.store import SessionNotFound, StoreUnavailable

if TYPE_CHECKING:
    from services.admin.calibrations import CalibrationPlan
    from services.safeguard.model import TraceEntry

log = logging.getLogger(__name__)
BUILD_JOB_KIND = "checkpoint-db-build"
CALIBRATION_JOB_KIND = "calibration-build"


class Progress(Protocol):
    def __call__(self, stage: str, done: int | None = None, total: int | None = None, /) -> None:
        """Enter ``stage``; ``done`` / ``total`` count episodes (kept as they were when omitted)."""


class BuildRejected(Exception):
    """A build request refused before any job exists; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class BuildFailed(Exception):
    """A build that ran but cannot produce a checkpoint DB (the message says why)."""


class BuildCancelled(BuildFailed):
    pass


@dataclass(frozen=True, slots=True)
class BuildSpec:
    """A validated build request. Paths are resolved (no symlink or '..' left) and inside the build
    roots. slot_names / gripper_dim: heuristic keyframes only (manual: from the annotation file)."""

    dataset: Path
    policy: Path
    keyframes: str
    annotations: Path | None
    slot_names: tuple[str, ...]
    gripper_dim: int
    mode: TemplateMode

    def __post_init__(self) -> None:
        if self.keyframes not in ("heuristic", "manual"):
            raise ValueError(f"keyframes must be heuristic or manual, got {self.keyframes!r}")
        if (self.keyframes == "manual") != (self.annotations is not None):
            raise ValueError("an annotations file is required with manual keyframes and only then")

    def to_json(self) -> dict[str, object]:
        return {
            "dataset": str(self.dataset),
            "policy": str(self.policy),
            "keyframes": self.keyframes,
            "annotations": None if self.annotations is None else str(self.annotations),
            "slots": list(self.slot_names),
            "gripper_dim": self.gripper_dim,
            "mode": self.mode.value,
        }


def resolve_under_roots(raw: str, roots: Sequence[Path], *, what: str, is_dir: bool) -> Path:
    """``raw`` resolved, if it is absolute, inside one of ``roots`` and an existing directory (or
    file); raises BuildRejected (403 outside the roots, 422 otherwise). The root check comes first,
    so nothing about paths outside the roots is revealed."""
    p = Path(raw)
    if not p.is_absolute():
        raise BuildRejected(422, f"{what} must be an absolute path on the admin server, got {raw!r}")
    try:
        resolved = p.resolve()  # follows symlinks and '..', so neither can leave the roots
    except (OSError, ValueError) as exc:
        raise BuildRejected(422, f"{what} {raw!r} is not a usable path: {exc}") from None
    if not any(resolved.is_relative_to(root.resolve()) for root in roots):
        raise BuildRejected(403, f"{what} {raw!r} is outside the build roots (REWIND_ADMIN_BUILD_ROOTS)")
    if is_dir and not resolved.is_dir():
        raise BuildRejected(422, f"{what} {raw!r} is not a directory on the admin server")
    if not is_dir and not resolved.is_file():
        raise BuildRejected(422, f"{what} {raw!r} is not a file on the admin server")
    return resolved


@dataclass(frozen=True, slots=True)
class BuiltDB:
    """files: the checkpoint DB's two files by name; episodes: those that gave templates' features;
    left_out: episodes the heuristic could not label."""

    files: Mapping[str, bytes]
    policy_digest: str
    feature_dim: int
    n_slots: int
    episodes: tuple[int, ...]
    left_out: tuple[int, ...]


def build_checkpoint_db_files(
    spec: BuildSpec, *, progress: Progress, should_stop: Callable[[], bool]
) -> BuiltDB:
    """Run the build (blocking, torch); raises BuildFailed, or the library's ValueError/OSError."""
    # Imported here: pyarrow and torch load with the first build, not with the admin.
    from rewind.data.lerobot import read_dataset
    from rewind.keyframes import heuristic_slots, load_annotations
    from rewind.policies import load_policy
    from rewind.policies.features import frame_features
    from rewind.templates import build_checkpoint_db

    progress("loading policy")
    policy = load_policy(spec.policy)
    pspec = policy.spec
    progress("reading dataset")
    ds = read_dataset(spec.dataset)
    missing = sorted({c.name for c in pspec.cameras} - set(ds.camera_names))
    if missing:
        raise BuildFailed(
            f"the policy reads cameras {missing} that the dataset lacks (it has {list(ds.camera_names)})"
        )
    position = {ds.record(i).episode_index: i for i in range(ds.num_episodes)}
    manual = None
    if spec.annotations is not None:
        manual = load_annotations(spec.annotations)
        unknown = sorted(set(manual.frames) - set(position))
        if unknown:
            raise BuildFailed(f"the annotations name episodes {unknown}, which the dataset does not have")
        slot_names, todo = manual.slot_names, sorted(manual.frames)
    else:
        slot_names, todo = spec.slot_names, sorted(position)
    features: list[np.ndarray] = []
    ids: list[int] = []
    left_out: list[int] = []
    for done, ep_index in enumerate(todo):
        if should_stop():
            raise BuildCancelled("cancelled: the admin is shutting down")
        progress("slot features", done, len(todo))
        e = ds.episode(position[ep_index])
        if manual is not None:
            frames: tuple[int, ...] | None = manual.frames[ep_index]
        else:
            frames = heuristic_slots(e, len(slot_names), spec.gripper_dim)
        if frames is None:
            left_out.append(ep_index)
            continue
        try:
            features.append(frame_features(policy, e, frames))
        except ValueError as exc:
            raise BuildFailed(str(exc)) from None
        ids.append(ep_index)
    progress("slot features", len(todo), len(todo))
    if not features:
        if manual is not None:
            raise BuildFailed("the annotations label no episodes")
        raise BuildFailed(
            f"no episode to build from: the heuristic found fewer than {len(slot_names)} phase "
            f"transitions or gripper events (action dim {spec.gripper_dim}) in each of the "
            f"{len(todo)} episodes"
        )
    progress("building templates")
    db = build_checkpoint_db(
        features, policy_digest=pspec.digest, slot_names=slot_names, episode_ids=ids, mode=spec.mode
    )
    with tempfile.TemporaryDirectory(prefix="rewind-build-") as tmp:
        db.save(tmp)
        files = {f: (Path(tmp) / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files}
    return BuiltDB(files, pspec.digest, pspec.feature_dim, db.n_slots, tuple(ids), tuple(left_out))


class BuildRunner:
    """Builds one at a time on one worker thread; state and outcome live in the `JobStore`.

    ``close()`` asks a running build to stop at its next episode, drops queued ones and waits.
    """

    def __init__(self, catalog: Catalog, jobs: JobStore, *, threads: int, max_pending: int) -> None:
        self._catalog = catalog
        self._jobs = jobs
        self._threads = threads
        self._max_pending = max_pending
        self._stop = threading.Event()
        self._submit_lock = threading.Lock()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rewind-build")

    def submit(self, name: str, spec: BuildSpec, alias: str | None) -> Job:
        """Queue a build of checkpoint DB ``name``; raises BuildRejected (429) when too many wait."""
        return self._submit(
            BUILD_JOB_KIND, ArtifactKind.CHECKPOINT_DB, name, spec.to_json() | {"alias": alias},
            lambda job_id: self._run(job_id, name, spec, alias),
        )  # fmt: skip

    def submit_calibration(
        self,
        name: str,
        plan: CalibrationPlan,
        alias: str | None,
        read_trace: Callable[[str], list[TraceEntry]],
    ) -> Job:
        """Queue a calibration of ``name`` from completed sessions (`services.admin.calibrations`);
        ``read_trace`` reads a session's trace from the history (blocking, from the worker)."""
        return self._submit(
            CALIBRATION_JOB_KIND, ArtifactKind.CALIBRATION, name, plan.to_json() | {"alias": alias},
            lambda job_id: self._run_calibration(job_id, name, plan, alias, read_trace),
        )  # fmt: skip

    def _submit(
        self,
        kind: str,
        akind: ArtifactKind,
        name: str,
        request: Mapping[str, object],
        run: Callable[[str], None],
    ) -> Job:
        with self._submit_lock:  # so that concurrent submits cannot both pass the limit
            if self._jobs.count_unfinished() >= self._max_pending:
                raise BuildRejected(
                    429, f"{self._max_pending} builds are already queued or running; retry later"
                )
            job = self._jobs.create(kind, akind.value, name, request)
            self._executor.submit(run, job.id)
        return job

    def _run_calibration(
        self,
        job_id: str,
        name: str,
        plan: CalibrationPlan,
        alias: str | None,
        read_trace: Callable[[str], list[TraceEntry]],
    ) -> None:
        from services.admin.calibrations import calibrate_from_traces

        stage = "starting"

        def progress(new_stage: str, done: int, total: int) -> None:
            nonlocal stage
            stage = new_stage
            self._jobs.progress(job_id, new_stage, done, total)

        try:
            done = calibrate_from_traces(plan, read_trace, progress=progress, should_stop=self._stop.is_set)
            progress("storing", len(plan.sessions), len(plan.sessions))
            files = {"calibration.json": (done.calibration.to_json() + "\n").encode()}
            info = publish(
                self._catalog, ArtifactKind.CALIBRATION, name, files,
                expect_policy_digest=plan.scoring.policy_digest, alias=alias,
            )  # fmt: skip
        except (
            BuildFailed,
            ArtifactInvalid,
            CatalogError,
            SessionNotFound,
            StoreUnavailable,
            TimeoutError,  # the store did not answer a trace read in time
            ValueError,
        ) as exc:
            why = (
                f"session {exc} left the history before the job read it"
                if isinstance(exc, SessionNotFound)
                else exc
            )
            log.warning("calibration job %s failed in stage %r: %s", job_id, stage, why)
            self._jobs.fail(job_id, f"{stage}: {why}")
            return
        except Exception:
            log.exception("calibration job %s crashed in stage %r", job_id, stage)
            self._jobs.fail(job_id, f"{stage}: internal error (details are in the admin log)")
            return
        cal = done.calibration
        if cal.detectors is not None:
            what = ", ".join(f"{e.detector.value} {e.threshold:.6g}" for e in cal.detectors.entries)
        else:
            what = f"{cal.mode.value} threshold {cal.threshold:.6g} over {cal.n_scores} scores"
        late = done.left_out[len(plan.left_out) :]  # left out once their traces were read
        left = f"; {len(plan.left_out)} left out (the request's left_out says why)" if plan.left_out else ""
        left += "".join(f"; left out {sid}: {why}" for sid, why in late)
        failures = f"; {len(plan.failures)} labelled failure(s) reported, not used" if plan.failures else ""
        self._jobs.succeed(
            job_id,
            info.version,
            f"{what} from {len(done.sessions)} successful session(s){failures}{left}"
            + (f"; alias {alias!r} moved" if alias else ""),
        )
        log.info("calibration job %s stored %s@%s", job_id, name, info.version)

    def _run(self, job_id: str, name: str, spec: BuildSpec, alias: str | None) -> None:
        stage = "starting"

        def progress(new_stage: str, done: int | None = None, total: int | None = None) -> None:
            nonlocal stage
            stage = new_stage
            self._jobs.progress(job_id, new_stage, done, total)

        try:
            import torch

            torch.set_num_threads(self._threads)  # process-wide; the admin runs no other torch
            built = build_checkpoint_db_files(spec, progress=progress, should_stop=self._stop.is_set)
            progress("storing")
            info = publish(
                self._catalog,
                ArtifactKind.CHECKPOINT_DB,
                name,
                built.files,
                expect_policy_digest=built.policy_digest,
                expect_feature_dim=built.feature_dim,
                alias=alias,
            )
        except (BuildFailed, ArtifactInvalid, CatalogError, ValueError, OSError, NotImplementedError) as exc:
            log.warning("build job %s failed in stage %r: %s", job_id, stage, exc)
            self._jobs.fail(job_id, f"{stage}: {exc}")
            return
        except Exception:
            log.exception("build job %s crashed in stage %r", job_id, stage)
            self._jobs.fail(job_id, f"{stage}: internal error (details are in the admin log)")
            return
        left = f"; left out {list(built.left_out)} (too few keyframe events)" if built.left_out else ""
        self._jobs.succeed(
            job_id,
            info.version,
            f"{built.n_slots} slots from {len(built.episodes)} episodes{left}; "
            f"policy {built.policy_digest[:12]}" + (f"; alias {alias!r} moved" if alias else ""),
        )
        log.info("build job %s stored %s@%s", job_id, name, info.version)

    def close(self) -> None:
        self._stop.set()
        self._executor.shutdown(wait=True, cancel_futures=True)
