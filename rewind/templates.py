"""The checkpoint database: one feature template per recovery slot (paper eqs. 6-7).

For each slot, the encoder features of every demonstration at that slot's timestamp form a
point cloud; PCA keeps 95% of its variance, a Gaussian KDE with the paper's bandwidth
``h = mean_j(sigma_j) * E^(-1/(d_pca + 4))`` scores each episode, and the template is the
ORIGINAL-space feature of the highest-density episode (a real state, not a blurred centroid).
``mode="mean"`` (the centroid) is kept for the ablation.

Offline only; numpy only (PCA by SVD). Saved as safetensors + a JSON manifest; no pickle.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np
import numpy.typing as npt
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

DB_FORMAT = "rewind.checkpoint_db/1"
TENSORS_FILE = "checkpoint_db.safetensors"
MANIFEST_FILE = "checkpoint_db.json"
_UNIT_TOL = 1e-4


class TemplateMode(StrEnum):
    KDE = "kde"  # the paper
    MEAN = "mean"  # ablation: the per-slot centroid


@dataclass(frozen=True, slots=True)
class SlotBuild:
    """How one slot's template was chosen.

    pca_dims: d_pca kept (0 when the cloud has no variance).
    bandwidth: the KDE bandwidth h (0 when not applicable).
    chosen_episode: episode id whose feature is the template, -1 for the mean template.
    """

    pca_dims: int
    bandwidth: float
    chosen_episode: int


@dataclass(frozen=True, slots=True)
class BuildParams:
    """Build parameters and the outcome per slot (recorded in the manifest)."""

    mode: TemplateMode = TemplateMode.KDE
    variance_kept: float = 0.95
    std_ddof: int = 1
    slots: tuple[SlotBuild, ...] = ()
    dropped_episodes: tuple[int, ...] = ()  # episodes whose slot count differed from the modal one

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", TemplateMode(self.mode))
        if not 0.0 < self.variance_kept <= 1.0:
            raise ValueError(f"variance_kept must be in (0, 1], got {self.variance_kept}")
        if self.std_ddof not in (0, 1):
            raise ValueError(f"std_ddof must be 0 or 1, got {self.std_ddof}")


@dataclass(frozen=True, slots=True, eq=False)
class CheckpointDB:
    """Slot templates for online matching.

    slot_names: S names in task order.
    templates: (S, d) float32, each row unit-normalized.
    policy_digest: the policy whose encoder produced the features.
    source_episodes: episode ids the templates were built from.
    params: build parameters and per-slot outcome.
    gates: optional (S,) float32 similarity gates tau_k (``rewind.slots.calibrate_gates``).
    """

    slot_names: tuple[str, ...]
    templates: F32
    policy_digest: str
    source_episodes: tuple[int, ...] = ()
    params: BuildParams = field(default_factory=BuildParams)
    gates: F32 | None = None

    def __post_init__(self) -> None:
        names = tuple(self.slot_names)
        if not names or any(not isinstance(n, str) or not n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"slot_names must be distinct non-empty strings, got {names!r}")
        t = np.array(self.templates, dtype=np.float32)
        if t.ndim != 2 or t.shape[0] != len(names) or t.shape[1] < 1:
            raise ValueError(f"templates must be ({len(names)}, d), got {t.shape}")
        if not np.isfinite(t).all():
            raise ValueError("templates contain non-finite values")
        norms = np.linalg.norm(t.astype(np.float64), axis=1)
        if np.abs(norms - 1.0).max() > _UNIT_TOL:
            raise ValueError("template rows must be unit-normalized (use normalize_rows)")
        t.setflags(write=False)
        object.__setattr__(self, "slot_names", names)
        object.__setattr__(self, "templates", t)
        object.__setattr__(self, "source_episodes", tuple(int(e) for e in self.source_episodes))
        if self.params.slots and len(self.params.slots) != len(names):
            raise ValueError("params.slots must have one entry per slot")
        if self.gates is not None:
            g = np.array(self.gates, dtype=np.float32)
            if g.shape != (len(names),) or np.isnan(g).any():
                raise ValueError(f"gates must be ({len(names)},) without NaN, got {g.shape}")
            g.setflags(write=False)
            object.__setattr__(self, "gates", g)

    @property
    def n_slots(self) -> int:
        return len(self.slot_names)

    @property
    def feature_dim(self) -> int:
        return int(self.templates.shape[1])

    def with_gates(self, gates: npt.ArrayLike | None) -> CheckpointDB:
        return CheckpointDB(
            self.slot_names,
            self.templates,
            self.policy_digest,
            self.source_episodes,
            self.params,
            None if gates is None else np.asarray(gates, dtype=np.float32),
        )

    # --- persistence --------------------------------------------------------------------------
    def _manifest(self, tensors_sha256: str) -> dict[str, object]:
        p = self.params
        return {
            "format": DB_FORMAT,
            "slot_names": list(self.slot_names),
            "n_slots": self.n_slots,
            "feature_dim": self.feature_dim,
            "policy_digest": self.policy_digest,
            "source_episodes": list(self.source_episodes),
            "has_gates": self.gates is not None,
            "tensors_sha256": tensors_sha256,
            "params": {
                "mode": p.mode.value,
                "variance_kept": p.variance_kept,
                "std_ddof": p.std_ddof,
                "dropped_episodes": list(p.dropped_episodes),
                "slots": [
                    {"pca_dims": s.pca_dims, "bandwidth": s.bandwidth, "chosen_episode": s.chosen_episode}
                    for s in p.slots
                ],
            },
        }

    def save(self, directory: str | Path) -> None:
        """Write ``checkpoint_db.safetensors`` and ``checkpoint_db.json`` into ``directory``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        tensors = {"templates": np.ascontiguousarray(self.templates)}
        if self.gates is not None:
            tensors["gates"] = np.ascontiguousarray(self.gates)
        blob = st_save(tensors)
        (d / TENSORS_FILE).write_bytes(blob)
        manifest = self._manifest(hashlib.sha256(blob).hexdigest())
        (d / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, directory: str | Path) -> CheckpointDB:
        """Load and validate (digest, shapes, dtype, finiteness, unit norms, manifest keys)."""
        d = Path(directory)
        try:
            manifest = json.loads((d / MANIFEST_FILE).read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"checkpoint DB manifest is not valid JSON: {exc}") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != DB_FORMAT:
            raise ValueError(f"{d / MANIFEST_FILE} is not a {DB_FORMAT} manifest")
        blob = (d / TENSORS_FILE).read_bytes()
        if hashlib.sha256(blob).hexdigest() != manifest.get("tensors_sha256"):
            raise ValueError("checkpoint DB tensors do not match the manifest's sha256")
        try:
            tensors = st_load(blob)
            templates = tensors["templates"]
            n, dim = int(manifest["n_slots"]), int(manifest["feature_dim"])
            if templates.dtype != np.float32 or templates.shape != (n, dim):
                raise ValueError(
                    f"templates are {templates.shape} {templates.dtype}, manifest says ({n}, {dim}) float32"
                )
            has_gates = bool(manifest["has_gates"])
            if has_gates != ("gates" in tensors) or set(tensors) - {"templates", "gates"}:
                raise ValueError(f"unexpected tensors {sorted(tensors)} for has_gates={has_gates}")
            p = manifest["params"]
            params = BuildParams(
                mode=TemplateMode(p["mode"]),
                variance_kept=float(p["variance_kept"]),
                std_ddof=int(p["std_ddof"]),
                dropped_episodes=tuple(int(e) for e in p["dropped_episodes"]),
                slots=tuple(
                    SlotBuild(int(s["pca_dims"]), float(s["bandwidth"]), int(s["chosen_episode"]))
                    for s in p["slots"]
                ),
            )
            return cls(
                slot_names=tuple(str(x) for x in manifest["slot_names"]),
                templates=templates,
                policy_digest=str(manifest["policy_digest"]),
                source_episodes=tuple(int(e) for e in manifest["source_episodes"]),
                params=params,
                gates=tensors.get("gates"),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed checkpoint DB: {exc!r}") from exc

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CheckpointDB):
            return NotImplemented
        gates_equal = (self.gates is None and other.gates is None) or (
            self.gates is not None and other.gates is not None and np.array_equal(self.gates, other.gates)
        )
        return (
            self.slot_names == other.slot_names
            and np.array_equal(self.templates, other.templates)
            and self.policy_digest == other.policy_digest
            and self.source_episodes == other.source_episodes
            and self.params == other.params
            and gates_equal
        )

    __hash__ = None  # type: ignore[assignment]


def normalize_rows(x: npt.ArrayLike) -> F32:
    """Unit-normalize each row of (S, d); a zero row is an error (it has no direction)."""
    a = np.asarray(x, dtype=np.float64)
    norms = np.linalg.norm(a, axis=-1, keepdims=True)
    if (norms == 0).any() or not np.isfinite(norms).all():
        raise ValueError("cannot normalize a zero or non-finite feature")
    return (a / norms).astype(np.float32)


def pca_project(points: F64, variance_kept: float) -> F64:
    """(E, d) -> (E, d_pca): centered projection on the fewest components holding ``variance_kept``.

    At most rank(centered) <= E - 1 components exist, so fewer episodes than dimensions and
    zero-variance input dimensions are handled by construction; no variance gives (E, 0).
    """
    centered = points - points.mean(axis=0)
    u, s, _ = np.linalg.svd(centered, full_matrices=False)
    var = s * s
    total = float(var.sum())
    # Components below numerical noise are not variance (an SVD of identical rows is ~1e-30).
    scale = float(np.abs(points).max()) if points.size else 0.0
    if total <= (1e-12 * max(scale, 1e-300)) ** 2 * points.size:
        return np.zeros((points.shape[0], 0))
    ratio = np.cumsum(var) / total
    k = int(np.searchsorted(ratio, variance_kept - 1e-12) + 1)
    k = min(k, int((var > total * 1e-24).sum()))
    return u[:, :k] * s[:k]


def kde_select(
    points: npt.ArrayLike, variance_kept: float = 0.95, std_ddof: int = 1
) -> tuple[int, int, float]:
    """Eqs. 6-7: index of the highest-KDE-density point of an (E, d) cloud, d_pca and bandwidth h.

    Ties go to the lowest index. One point, or a cloud without variance, returns index 0.
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"points must be (E, d) with E >= 1, got {x.shape}")
    e = x.shape[0]
    if e == 1:
        return 0, 0, 0.0
    z = pca_project(x, variance_kept)
    d_pca = z.shape[1]
    if d_pca == 0:
        return 0, 0, 0.0
    sigma = z.std(axis=0, ddof=std_ddof)
    h = float(sigma.mean()) * e ** (-1.0 / (d_pca + 4))
    sq = np.square(z[:, None, :] - z[None, :, :]).sum(axis=-1)  # (E, E)
    logk = -sq / (2.0 * h * h)
    m = logk.max(axis=1, keepdims=True)
    log_density = (m + np.log(np.exp(logk - m).sum(axis=1, keepdims=True))).ravel()
    return int(np.argmax(log_density)), d_pca, h


def build_checkpoint_db(
    features: Sequence[npt.ArrayLike],
    *,
    policy_digest: str,
    slot_names: Sequence[str] | None = None,
    episode_ids: Sequence[int] | None = None,
    mode: TemplateMode | str = TemplateMode.KDE,
    variance_kept: float = 0.95,
    std_ddof: int = 1,
) -> CheckpointDB:
    """Build the DB from per-episode slot features.

    features: one (S_e, d) array per episode: the encoder feature (eq. 6) at each of its slot
        timestamps, in slot order. Episodes whose S_e differs from the most common count are
        dropped and listed in ``params.dropped_episodes`` (ties: the larger count).
    slot_names: S names (default slot_0 ...). episode_ids: default 0 .. E-1.
    """
    mode = TemplateMode(mode)
    if not features:
        raise ValueError("no episodes")
    arrays = [np.asarray(f, dtype=np.float64) for f in features]
    ids = list(range(len(arrays))) if episode_ids is None else [int(i) for i in episode_ids]
    if len(ids) != len(arrays):
        raise ValueError(f"{len(ids)} episode ids for {len(arrays)} episodes")
    for i, a in zip(ids, arrays, strict=True):
        if a.ndim != 2 or a.shape[0] < 1:
            raise ValueError(f"episode {i}: features must be (S_e, d) with S_e >= 1, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"episode {i}: features contain non-finite values")
    dims = {a.shape[1] for a in arrays}
    if len(dims) != 1:
        raise ValueError(f"episodes disagree on the feature dimension: {sorted(dims)}")
    counts = Counter(a.shape[0] for a in arrays)
    top = max(counts.values())
    n_slots = max(c for c, v in counts.items() if v == top)
    kept = [(i, a) for i, a in zip(ids, arrays, strict=True) if a.shape[0] == n_slots]
    dropped = tuple(i for i, a in zip(ids, arrays, strict=True) if a.shape[0] != n_slots)
    names = tuple(f"slot_{k}" for k in range(n_slots)) if slot_names is None else tuple(slot_names)
    if len(names) != n_slots:
        raise ValueError(f"{len(names)} slot names for {n_slots} slots")
    cloud = np.stack([a for _, a in kept])  # (E, S, d)
    kept_ids = [i for i, _ in kept]
    rows = []
    builds = []
    for k in range(n_slots):
        pts = cloud[:, k, :]
        if mode is TemplateMode.MEAN:
            rows.append(pts.mean(axis=0))
            builds.append(SlotBuild(0, 0.0, -1))
        else:
            idx, d_pca, h = kde_select(pts, variance_kept, std_ddof)
            rows.append(pts[idx])
            builds.append(SlotBuild(d_pca, h if math.isfinite(h) else 0.0, kept_ids[idx]))
    return CheckpointDB(
        slot_names=names,
        templates=normalize_rows(np.stack(rows)),
        policy_digest=policy_digest,
        source_episodes=tuple(kept_ids),
        params=BuildParams(mode, variance_kept, std_ddof, tuple(builds), dropped),
    )
