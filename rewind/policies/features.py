"""Encoder features of recorded frames: what checkpoint DBs and the embedding baselines are made of.

Torch-free at import; the policy does the work (``ChunkPolicy.predict_chunks``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from rewind.data.episode import Episode
from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy


def frame_observation(episode: Episode, t: int, policy: ChunkPolicy) -> Observation:
    """The observation the policy saw at frame ``t`` of a recorded episode (its cameras only)."""
    if not 0 <= t < episode.length:
        raise ValueError(f"episode {episode.index}: frame {t} is outside its {episode.length} frames")
    env = None if episode.environment_states is None else episode.environment_states[t]
    images = {c.name: episode.images[c.name][t] for c in policy.spec.cameras}
    return Observation(state=episode.states[t], environment_state=env, images=images, step_index=t)


def frame_features(
    policy: ChunkPolicy, episode: Episode, frames: Sequence[int], *, batch: int = 64
) -> npt.NDArray[np.float64]:
    """(len(frames), d) float64 encoder features of the given frames, ``batch`` frames per pass."""
    obs = [frame_observation(episode, int(t), policy) for t in frames]
    if not obs:
        return np.zeros((0, policy.spec.feature_dim), dtype=np.float64)
    parts = [policy.predict_chunks(obs[i : i + batch])[1] for i in range(0, len(obs), batch)]
    return np.concatenate(parts, axis=0).astype(np.float64)
