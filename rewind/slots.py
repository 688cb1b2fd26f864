"""Online slot tracking (paper eqs. 8-10).

Per step one mat-vec gives the cosine similarity of the current encoder feature to every
(pre-normalized) template; each slot keeps its running maximum, the step where it was reached
and the action executed then (the respawn target). A slot is *peaked* once its maximum is older
than ``peak_gap`` steps: the robot passed that checkpoint and moved on. Optionally
(``set_scene_dim``) each slot also keeps the scene vector (object positions) observed at its
maximum, so a caller can tell whether the scene still matches the checkpoint.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


class SlotTracker:
    """Running-maximum bookkeeping for S slot templates.

    templates: (S, d) float32, rows unit-normalized.
    peak_gap: Delta_peak in control steps; slot k is peaked when ``t - t*_k > peak_gap``.
    gates: optional (S,) float32 tau_k; a slot counts only once its maximum reaches tau_k.
    action_dim: D of the action snapshots.
    """

    __slots__ = (
        "_feat",
        "_improved",
        "_inv_norm",
        "_sims",
        "action_dim",
        "best_step",
        "gates",
        "max_similarity",
        "peak_gap",
        "scenes",
        "snapshots",
        "templates",
    )

    def __init__(self, templates: F32, peak_gap: int, action_dim: int, gates: F32 | None = None) -> None:
        if templates.ndim != 2 or templates.shape[0] < 1 or templates.dtype != np.float32:
            raise ValueError(
                f"templates must be (S, d) float32 with S >= 1, got {templates.shape} {templates.dtype}"
            )
        if peak_gap < 0 or action_dim < 1:
            raise ValueError(f"peak_gap must be >= 0 and action_dim >= 1, got {peak_gap}, {action_dim}")
        s = templates.shape[0]
        if gates is not None and (gates.shape != (s,) or np.isnan(gates).any()):
            raise ValueError(f"gates must be ({s},) without NaN, got {gates.shape}")
        self.templates = np.ascontiguousarray(templates)
        self.peak_gap = int(peak_gap)
        self.action_dim = int(action_dim)
        self.gates = None if gates is None else gates.astype(np.float32)
        self.max_similarity: F32 = np.full(s, -np.inf, dtype=np.float32)
        self.best_step: I64 = np.full(s, -1, dtype=np.int64)  # t*_k; -1 = never observed
        self.snapshots: F32 = np.zeros((s, action_dim), dtype=np.float32)
        # (S, E) the scene at each slot's maximum (NaN: unknown); E = 0 until set_scene_dim.
        self.scenes: F32 = np.zeros((s, 0), dtype=np.float32)
        self._sims: F32 = np.empty(s, dtype=np.float32)
        self._feat: F32 = np.empty(templates.shape[1], dtype=np.float32)
        self._improved = np.empty(s, dtype=bool)
        self._inv_norm = math.nan

    @property
    def unit_feature(self) -> F32:
        """The last feature ``similarities`` normalized (a view of an internal buffer)."""
        return self._feat

    @property
    def inv_norm(self) -> float:
        """1 / |f| of the last feature ``similarities`` saw."""
        return self._inv_norm

    @property
    def scene_dim(self) -> int:
        """E of the recorded scene vectors (0: scenes are not recorded)."""
        return int(self.scenes.shape[1])

    def set_scene_dim(self, dim: int) -> None:
        """Start recording an (E,) scene vector at each slot's maximum (all unknown, NaN, so far).
        0 stops recording."""
        if dim < 0:
            raise ValueError(f"scene dim must be >= 0, got {dim}")
        self.scenes = np.full((self.n_slots, int(dim)), np.nan, dtype=np.float32)

    def _record_scene(self, improved: npt.NDArray[np.bool_], scene: F32 | None) -> None:
        if self.scenes.shape[1]:
            src = np.float32(np.nan) if scene is None else scene[None, :]
            np.copyto(self.scenes, src, where=improved[:, None])

    @property
    def n_slots(self) -> int:
        return int(self.templates.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.templates.shape[1])

    def similarities(self, feature: F32) -> F32:
        """(S,) cosine similarities s(t) = T_hat @ f_hat (eq. 8) into an internal buffer (no copy)."""
        norm = math.sqrt(float(np.dot(feature, feature)))
        if not (norm > 0.0 and math.isfinite(norm)):
            raise ValueError("feature must be finite and non-zero")
        self._inv_norm = 1.0 / norm
        np.multiply(feature, self._inv_norm, out=self._feat)
        np.dot(self.templates, self._feat, out=self._sims)
        return self._sims

    def update(self, feature: F32, action: F32, step: int, scene: F32 | None = None) -> F32:
        """Eq. 9: fold step ``step``'s feature (d,) and executed action (D,) in; return s(t) (view)."""
        sims = self.similarities(feature)
        self.record(sims, action, step, scene)
        return sims

    def record_gain(self, sims: F32, action: F32, step: int, scene: F32 | None = None) -> tuple[float, int]:
        """``record``, returning the largest gain of a slot over its previous maximum and that slot
        ((-inf, -1) when no slot improved: the common case once past the peaks, at no extra cost)."""
        improved = np.greater(sims, self.max_similarity, out=self._improved)
        if not improved.any():
            return -math.inf, -1
        gain = sims - self.max_similarity
        best = int(np.argmax(gain))
        out = float(gain[best])
        np.copyto(self.max_similarity, sims, where=improved)
        np.copyto(self.best_step, step, where=improved)
        np.copyto(self.snapshots, action[None, :], where=improved[:, None])
        self._record_scene(improved, scene)
        return out, best

    def record(self, sims: F32, action: F32, step: int, scene: F32 | None = None) -> None:
        """Fold a step in. scene: (E,) the scene this step, kept per improved slot while scenes are
        recorded (``set_scene_dim``; None records it as unknown)."""
        # Strictly greater keeps the first step of a tie, as argmax over t' <= t does.
        improved = np.greater(sims, self.max_similarity, out=self._improved)
        if improved.any():  # rare once past the peaks: skip the masked writes
            np.copyto(self.max_similarity, sims, where=improved)
            np.copyto(self.best_step, step, where=improved)
            np.copyto(self.snapshots, action[None, :], where=improved[:, None])
            self._record_scene(improved, scene)

    def peaked(self, step: int) -> npt.NDArray[np.bool_]:
        """(S,) eq. 10 at ``step``, restricted to observed slots that pass their gate."""
        ok = (self.best_step >= 0) & (step - self.best_step > self.peak_gap)
        if self.gates is not None:
            ok &= self.max_similarity >= self.gates
        return ok

    def latest_peaked(self, step: int) -> int:
        """k* = the peaked slot with the largest t*_k (ties: the later slot), or -1 if none."""
        ok = self.peaked(step)
        if not ok.any():
            return -1
        score = np.where(ok, self.best_step, -1)
        return int(self.n_slots - 1 - np.argmax(score[::-1]))

    def forget_after(self, step: int) -> None:
        """Forget the slots whose maximum came after ``step``: after a respawn to a checkpoint
        reached at ``step``, the checkpoints the robot passed later count as not passed."""
        later = self.best_step > step
        if later.any():
            self.max_similarity[later] = -np.inf
            self.best_step[later] = -1
            self.snapshots[later] = 0.0
            self.scenes[later] = np.nan

    def reset(self) -> None:
        """Forget all slot data (a new episode; respawns keep it)."""
        self.max_similarity.fill(-np.inf)
        self.best_step.fill(-1)
        self.snapshots.fill(0.0)
        self.scenes.fill(np.nan)


def calibrate_gates(max_similarities: npt.ArrayLike, alpha: float = 0.05) -> F32:
    """Per-slot gates tau_k from successful rollouts: a lower conformal bound on the slot maxima.

    max_similarities: (E, S), each successful rollout's running maximum per slot at its end
        (``SlotTracker.max_similarity``). tau_k is the floor(alpha (E + 1))-th smallest value, so
        a new successful rollout reaches tau_k with probability >= 1 - alpha. With too few rollouts
        for alpha the gate is -inf (open) and a warning says so.
    """
    m = np.asarray(max_similarities, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] < 1 or not np.isfinite(m).all():
        raise ValueError(f"max_similarities must be a finite (E, S) array with E >= 1, got {m.shape}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    e = m.shape[0]
    k = math.floor(alpha * (e + 1) + 1e-12)
    if k < 1:
        warnings.warn(
            f"{e} rollouts cannot support a gate at alpha={alpha}; gates are open (-inf)",
            UserWarning,
            stacklevel=2,
        )
        return np.full(m.shape[1], -np.inf, dtype=np.float32)
    return np.sort(m, axis=0)[k - 1].astype(np.float32)
