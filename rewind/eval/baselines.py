"""Embedding-based failure detectors the paper compares TIDE against (Section V-A, "Baselines for failure detection").

Each detector is fitted on policy encoder features of nominal data (the training
demonstrations) and scores every step of a rollout; thresholds come from the same conformal
machinery as TIDE (``rewind.conformal``), calibrated on held-out successful rollouts.

- ``mahalanobis``: one Gaussian on PCA-projected embeddings (95% variance).
- ``clustering``: minimum Euclidean distance to 64 K-means centroids of PCA-projected embeddings.
- ``rnd``: random network distillation on embeddings (a fixed random target net, a trained
  predictor; score = squared prediction error): the FIPER-style proxy.
- ``fail_detect``: FAIL-Detect's logpZO: a flow-matching velocity field that carries embeddings
  O to N(0, I); score = ||O + v(O, 0)||^2, the one-step estimate of the latent's squared norm.
  Calibrated with FAIL-Detect's time-varying band.

Torch is imported only by the two learned detectors.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


def _stack(episodes: Sequence[npt.ArrayLike]) -> F64:
    arrays = [np.asarray(e, dtype=np.float64) for e in episodes]
    if not arrays or any(a.ndim != 2 for a in arrays):
        raise ValueError("fit needs at least one (T, d) feature array")
    d = arrays[0].shape[1]
    if any(a.shape[1] != d for a in arrays):
        raise ValueError("all feature arrays must share the feature dimension")
    x = np.concatenate(arrays, axis=0)
    if not np.isfinite(x).all():
        raise ValueError("features must be finite")
    return x


class Detector(abc.ABC):
    """A per-step OOD score over (T, d) policy features; higher means more anomalous."""

    name: str

    @abc.abstractmethod
    def fit(self, episodes: Sequence[npt.ArrayLike]) -> Detector: ...

    @abc.abstractmethod
    def score(self, features: npt.ArrayLike) -> F64:
        """(T, d) features -> (T,) float64 scores."""


class _Standardized(Detector):
    """Features are standardized with the fitting set's statistics before anything else."""

    def _fit_scale(self, x: F64) -> F64:
        self._mean = x.mean(axis=0)
        self._std = np.where(x.std(axis=0) > 1e-8, x.std(axis=0), 1.0)
        return (x - self._mean) / self._std

    def _apply_scale(self, features: npt.ArrayLike) -> F64:
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self._mean.size:
            raise ValueError(f"expected (T, {self._mean.size}) features, got {x.shape}")
        return (x - self._mean) / self._std


class MahalanobisDetector(_Standardized):
    name = "mahalanobis"

    def __init__(self, variance: float = 0.95) -> None:
        self.variance = variance

    def fit(self, episodes: Sequence[npt.ArrayLike]) -> MahalanobisDetector:
        z = self._fit_scale(_stack(episodes))
        self._pca = PCA(n_components=self.variance, svd_solver="full").fit(z)
        p = self._pca.transform(z)
        self._mu = p.mean(axis=0)
        cov = np.cov(p, rowvar=False).reshape(p.shape[1], p.shape[1])
        # A small ridge keeps the inverse defined when the fitting set is tiny.
        self._prec = np.linalg.inv(cov + 1e-6 * np.eye(cov.shape[0]))
        return self

    def score(self, features: npt.ArrayLike) -> F64:
        p = self._pca.transform(self._apply_scale(features)) - self._mu
        return np.sqrt(np.einsum("ti,ij,tj->t", p, self._prec, p))


class ClusteringDetector(_Standardized):
    name = "clustering"

    def __init__(self, n_clusters: int = 64, variance: float = 0.95, seed: int = 0) -> None:
        self.n_clusters = n_clusters
        self.variance = variance
        self.seed = seed

    def fit(self, episodes: Sequence[npt.ArrayLike]) -> ClusteringDetector:
        z = self._fit_scale(_stack(episodes))
        self._pca = PCA(n_components=self.variance, svd_solver="full").fit(z)
        p = self._pca.transform(z)
        k = min(self.n_clusters, p.shape[0])
        self._km = KMeans(n_clusters=k, n_init=3, random_state=self.seed).fit(p)
        return self

    def score(self, features: npt.ArrayLike) -> F64:
        p = self._pca.transform(self._apply_scale(features))
        c = self._km.cluster_centers_
        d2 = (p * p).sum(1)[:, None] - 2 * p @ c.T + (c * c).sum(1)[None, :]
        return np.sqrt(np.maximum(d2.min(axis=1), 0.0))


@dataclass(frozen=True, slots=True)
class TrainSettings:
    hidden: int = 256
    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.hidden <= 0 or self.epochs <= 0 or self.batch_size <= 0 or self.lr <= 0:
            raise ValueError("hidden, epochs, batch_size and lr must be positive")


def _mlp(d_in: int, hidden: int, d_out: int):  # type: ignore[no-untyped-def]
    import torch.nn as nn

    return nn.Sequential(
        nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, d_out)
    )


class RNDDetector(_Standardized):
    name = "rnd"

    def __init__(self, settings: TrainSettings = TrainSettings(), out_dim: int = 64) -> None:
        self.settings = settings
        self.out_dim = out_dim

    def fit(self, episodes: Sequence[npt.ArrayLike]) -> RNDDetector:
        import torch

        z = self._fit_scale(_stack(episodes))
        s = self.settings
        gen = torch.Generator().manual_seed(s.seed)
        torch.manual_seed(s.seed)
        self._target = _mlp(z.shape[1], s.hidden, self.out_dim).requires_grad_(False)
        self._pred = _mlp(z.shape[1], s.hidden, self.out_dim)
        x = torch.as_tensor(z, dtype=torch.float32)
        with torch.no_grad():
            y = self._target(x)
        opt = torch.optim.Adam(self._pred.parameters(), lr=s.lr)
        for _ in range(s.epochs):
            perm = torch.randperm(x.shape[0], generator=gen)
            for i in range(0, x.shape[0], s.batch_size):
                idx = perm[i : i + s.batch_size]
                loss = ((self._pred(x[idx]) - y[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        return self

    def score(self, features: npt.ArrayLike) -> F64:
        import torch

        x = torch.as_tensor(self._apply_scale(features), dtype=torch.float32)
        with torch.no_grad():
            err = ((self._pred(x) - self._target(x)) ** 2).mean(dim=1)
        return err.double().numpy()


class LogpZODetector(_Standardized):
    """FAIL-Detect's logpZO score on policy embeddings."""

    name = "fail_detect"

    def __init__(self, settings: TrainSettings = TrainSettings()) -> None:
        self.settings = settings

    def fit(self, episodes: Sequence[npt.ArrayLike]) -> LogpZODetector:
        import torch

        z = self._fit_scale(_stack(episodes))
        s = self.settings
        gen = torch.Generator().manual_seed(s.seed)
        torch.manual_seed(s.seed)
        d = z.shape[1]
        self._v = _mlp(d + 1, s.hidden, d)
        x = torch.as_tensor(z, dtype=torch.float32)
        opt = torch.optim.Adam(self._v.parameters(), lr=s.lr)
        for _ in range(s.epochs):
            perm = torch.randperm(x.shape[0], generator=gen)
            for i in range(0, x.shape[0], s.batch_size):
                o = x[perm[i : i + s.batch_size]]
                noise = torch.randn(o.shape, generator=gen)
                t = torch.rand((o.shape[0], 1), generator=gen)
                # Interpolant from data (t = 0) to noise (t = 1); the velocity is constant along it.
                xt = (1 - t) * o + t * noise
                loss = ((self._v(torch.cat([xt, t], dim=1)) - (noise - o)) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        return self

    def score(self, features: npt.ArrayLike) -> F64:
        import torch

        o = torch.as_tensor(self._apply_scale(features), dtype=torch.float32)
        with torch.no_grad():
            v = self._v(torch.cat([o, torch.zeros((o.shape[0], 1))], dim=1))
            zhat = o + v
        return (zhat * zhat).sum(dim=1).double().numpy()


DETECTORS: dict[str, type[Detector]] = {
    "mahalanobis": MahalanobisDetector,
    "clustering": ClusteringDetector,
    "rnd": RNDDetector,
    "fail_detect": LogpZODetector,
}
