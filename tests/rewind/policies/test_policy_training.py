"""A few training steps on synthetic episodes: loss falls, checkpoints load, resume continues."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import ACTION_DIM, CHUNK, synthetic_episodes, tiny_config, tiny_metadata

from rewind.data.episode import Episode
from rewind.observation import Observation
from rewind.policies import load_policy, read_spec
from rewind.policies.base import PolicyKind
from rewind.policies.normalization import Normalization
from rewind.policies.training import (
    ChunkDataset,
    TrainConfig,
    _fingerprint,
    _same_run,
    random_shift,
    split_episodes,
    train_policy,
)


def test_chunk_dataset_windows_and_padding(episodes: list[Episode]) -> None:
    cfg = tiny_config(PolicyKind.ACT_CVAE)
    norm = Normalization.from_episodes(episodes, use_environment_state=False)
    data = ChunkDataset(episodes, cfg, norm)
    assert len(data) == sum(e.length for e in episodes)
    last = episodes[1].length - 2  # two real actions left in episode 1
    row = int(np.flatnonzero((data.index[:, 0] == 1) & (data.index[:, 1] == last))[0])
    inputs, targets = data.batch(np.array([row]), torch.device("cpu"))
    expected = (episodes[1].actions[last:] - norm.action.mean) / norm.action.std
    np.testing.assert_allclose(targets.actions[0, :2].numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(
        targets.actions[0, 2:].numpy(), np.repeat(expected[-1:], CHUNK - 2, 0), rtol=1e-6
    )
    assert targets.action_is_pad[0].tolist() == [False, False] + [True] * (CHUNK - 2)
    np.testing.assert_allclose(
        inputs.state[0].numpy(), (episodes[1].states[last] - norm.state.mean) / norm.state.std, rtol=1e-6
    )


def test_split_is_seeded_and_disjoint() -> None:
    train, val = split_episodes(10, 0.2, seed=3)
    assert sorted(train + val) == list(range(10))
    assert len(val) == 2
    assert split_episodes(10, 0.2, seed=3) == (train, val)
    assert split_episodes(1, 0.5, seed=0) == ([0], [])


@pytest.mark.parametrize("kind", list(PolicyKind))
def test_training_reduces_loss_and_writes_loadable_policy(tmp_path: Path, kind: PolicyKind) -> None:
    eps = synthetic_episodes(6, vision=kind is PolicyKind.ACT_CVAE)
    cfg = tiny_config(kind, vision=kind is PolicyKind.ACT_CVAE)
    tc = TrainConfig(steps=60, batch_size=8, lr=1e-3, log_every=10, checkpoint_every=30, val_fraction=0.2)
    result = train_policy(eps, cfg, tiny_metadata(), tc, tmp_path / "run", policy_id="t", show_progress=False)
    lines = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    losses = [x["train_loss"] for x in lines if "train_loss" in x]
    assert losses[-1] < losses[0]
    assert result.final_val_loss is not None
    assert [p.name for p in sorted((tmp_path / "run" / "checkpoints").iterdir())] == [
        "step_0000030",
        "step_0000060",
    ]
    policy = load_policy(tmp_path / "run")
    assert policy.spec.digest == result.digest == read_spec(tmp_path / "run").digest
    chunk, feature = policy.predict_chunk(_obs_from(eps[0]))
    assert chunk.shape == (CHUNK, ACTION_DIM)
    assert feature.shape == (cfg.d_model,)


def _obs_from(e: Episode):

    return Observation(state=e.states[0], images={k: v[0] for k, v in e.images.items()})


def test_resume_matches_uninterrupted_run(tmp_path: Path, episodes: list[Episode]) -> None:
    cfg = tiny_config(PolicyKind.ACT_CVAE)
    meta = tiny_metadata()
    kw = {
        "batch_size": 4,
        "lr": 1e-3,
        "log_every": 5,
        "checkpoint_every": 10,
        "seed": 1,
        "val_fraction": 0.25,
    }
    full = train_policy(
        episodes,
        cfg,
        meta,
        TrainConfig(steps=20, **kw),
        tmp_path / "full",
        policy_id="t",
        show_progress=False,
    )
    train_policy(
        episodes,
        cfg,
        meta,
        TrainConfig(steps=10, **kw),
        tmp_path / "part",
        policy_id="t",
        show_progress=False,
    )
    with pytest.raises(FileExistsError):
        train_policy(
            episodes,
            cfg,
            meta,
            TrainConfig(steps=20, **kw),
            tmp_path / "part",
            policy_id="t",
            show_progress=False,
        )
    resumed = train_policy(
        episodes,
        cfg,
        meta,
        TrainConfig(steps=20, **kw),
        tmp_path / "part",
        policy_id="t",
        resume=True,
        show_progress=False,
    )
    assert resumed.steps == 20
    assert resumed.digest == full.digest


def test_random_shift_moves_each_image_rigidly_with_a_replicated_border() -> None:
    images = torch.randint(0, 256, (3, 2, 3, 6, 8), dtype=torch.uint8)
    assert random_shift(images, 0, torch.Generator().manual_seed(0)) is images
    shifted = random_shift(images, 2, torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape
    assert shifted.dtype == torch.uint8
    torch.testing.assert_close(shifted, random_shift(images, 2, torch.Generator().manual_seed(0)))
    offsets = set()
    for b in range(3):
        for c in range(2):
            matches = [
                (dy, dx)
                for dy in range(-2, 3)
                for dx in range(-2, 3)
                if torch.equal(
                    images[b, c][:, (torch.arange(6) + dy).clamp(0, 5)][
                        :, :, (torch.arange(8) + dx).clamp(0, 7)
                    ],
                    shifted[b, c],
                )
            ]
            assert matches, f"image {b},{c} is not a shifted copy"
            offsets.add(matches[0])
    assert len(offsets) > 1  # independent offsets per image


def test_image_shift_changes_training_and_an_old_run_without_the_field_still_resumes(tmp_path: Path) -> None:
    eps = synthetic_episodes(4, vision=True)
    cfg = tiny_config(PolicyKind.ACT_CVAE, vision=True)
    kw = {"steps": 6, "batch_size": 4, "lr": 1e-3, "log_every": 3, "checkpoint_every": 3, "val_fraction": 0.0}
    plain = train_policy(
        eps, cfg, tiny_metadata(), TrainConfig(**kw), tmp_path / "a", policy_id="t", show_progress=False
    )
    aug = train_policy(
        eps,
        cfg,
        tiny_metadata(),
        TrainConfig(**kw, image_shift=2),
        tmp_path / "b",
        policy_id="t",
        show_progress=False,
    )
    assert plain.digest != aug.digest
    with pytest.raises(ValueError, match="image_shift"):
        TrainConfig(image_shift=-1)
    # A training state written before image_shift existed records no such key: same run.
    new = _fingerprint(cfg, TrainConfig(**kw), 4)
    old = json.loads(new)
    del old["train"]["image_shift"]
    assert _same_run(json.dumps(old), new)
    assert not _same_run(json.dumps(old), _fingerprint(cfg, TrainConfig(**kw, image_shift=2), 4))
