"""LeRobot v3.0 writer/reader: exact round trip, the published layout, stats, rollover, bad input."""

import json
from types import MappingProxyType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rewind.data.episode import Episode
from rewind.data.lerobot import (
    DatasetFeatures,
    EpisodeMetadata,
    LeRobotWriter,
    read_dataset,
    write_dataset,
)

S, D, E, H, W = 21, 7, 9, 12, 16
TASK = "Pick up the red cube and place it in the blue bin."
FEATURES = DatasetFeatures(
    state_names=tuple(f"s{i}" for i in range(S)),
    action_names=tuple(f"a{i}" for i in range(D)),
    env_state_names=tuple(f"e{i}" for i in range(E)),
    cameras=MappingProxyType({"scene": (H, W), "wrist": (H, W)}),
)


def _episode(index, length, rng, task=TASK, success=True):
    return Episode(
        index=index,
        task=task,
        fps=30.0,
        states=rng.standard_normal((length, S)).astype(np.float32),
        actions=rng.standard_normal((length, D)).astype(np.float32),
        environment_states=rng.standard_normal((length, E)).astype(np.float32),
        images=MappingProxyType(
            {c: rng.integers(0, 256, (length, H, W, 3), dtype=np.uint8) for c in ("scene", "wrist")}
        ),
        phases=rng.integers(0, 3, length).astype(np.int64),
        success=success,
    )


def _episodes(n=3, seed=0):
    rng = np.random.default_rng(seed)
    return [
        _episode(i, int(rng.integers(5, 12)), rng, task=TASK if i != 1 else "other task", success=i != 2)
        for i in range(n)
    ]


def _assert_same(a: Episode, b: Episode):
    assert (a.index, a.task, a.fps, a.success) == (b.index, b.task, b.fps, b.success)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.environment_states, b.environment_states)
    np.testing.assert_array_equal(a.phases, b.phases)
    assert a.phases.dtype == b.phases.dtype == np.int64
    assert set(a.images) == set(b.images)
    for cam in a.images:
        np.testing.assert_array_equal(a.images[cam], b.images[cam])


def test_round_trip_is_exact(tmp_path):
    episodes = _episodes()
    with LeRobotWriter(tmp_path / "ds", fps=30, robot_type="piper", features=FEATURES) as w:
        for i, ep in enumerate(episodes):
            w.add_episode(ep, EpisodeMetadata(seed=100 + i, perturbation="knock_cube", perturbed_at_step=i))
    ds = read_dataset(tmp_path / "ds")
    assert ds.num_episodes == len(ds) == 3
    for original, loaded in zip(episodes, ds, strict=True):
        _assert_same(original, loaded)
    assert ds.tasks == (TASK, "other task")
    assert ds.record(1).metadata == EpisodeMetadata(seed=101, perturbation="knock_cube", perturbed_at_step=1)
    assert ds.camera_names == ("scene", "wrist")
    with pytest.raises(IndexError):
        ds.episode(3)


def test_layout_matches_v3(tmp_path):
    episodes = _episodes()
    write_dataset(tmp_path / "ds", episodes, fps=30, robot_type="piper", features=FEATURES)
    root = tmp_path / "ds"
    for rel in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        assert (root / rel).is_file(), rel
    assert not (root.parent / "ds.partial").exists()
    info = json.loads((root / "meta/info.json").read_text())
    assert {
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    } <= set(info)
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 30
    assert info["chunks_size"] == 1000
    assert info["total_episodes"] == 3
    assert info["total_frames"] == sum(e.length for e in episodes)
    assert info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    feats = info["features"]
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [S],
        "names": list(FEATURES.state_names),
    }
    assert feats["observation.images.scene"]["dtype"] == "image"
    assert feats["observation.images.scene"]["shape"] == [H, W, 3]
    assert feats["phase"]["dtype"] == "int64"
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[name]["shape"] == [1]

    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert schema.field("observation.state").type == pa.list_(pa.float32(), S)
    assert schema.field("observation.environment_state").type == pa.list_(pa.float32(), E)
    assert schema.field("action").type == pa.list_(pa.float32(), D)
    assert schema.field("observation.images.wrist").type == pa.struct(
        [("bytes", pa.binary()), ("path", pa.string())]
    )
    assert schema.field("timestamp").type == pa.float32()
    for name in ("frame_index", "episode_index", "index", "task_index", "phase"):
        assert schema.field(name).type == pa.int64()
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data["index"].to_pylist() == list(range(info["total_frames"]))
    png = data["observation.images.scene"][0].as_py()["bytes"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for col in (
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "success",
        "stats/observation.state/mean",
        "stats/observation.images.scene/std",
    ):
        assert col in eps.column_names, col
    assert eps["success"].to_pylist() == [True, True, False]
    assert eps["tasks"].to_pylist() == [[TASK], ["other task"], [TASK]]
    to = eps["dataset_to_index"].to_pylist()
    assert eps["dataset_from_index"].to_pylist() == [0, *to[:-1]]


def test_stats_are_the_pooled_statistics(tmp_path):
    episodes = _episodes()
    write_dataset(tmp_path / "ds", episodes, fps=30, robot_type="piper", features=FEATURES)
    ds = read_dataset(tmp_path / "ds")
    states = np.concatenate([e.states for e in episodes]).astype(np.float64)
    st = ds.stats["observation.state"]
    np.testing.assert_allclose(st.mean, states.mean(0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(st.std, states.std(0), rtol=1e-7, atol=1e-9)
    np.testing.assert_array_equal(st.min, states.min(0))
    np.testing.assert_array_equal(st.max, states.max(0))
    assert st.count == len(states)
    img = np.concatenate([e.images["scene"] for e in episodes]).astype(np.float64) / 255.0
    im = ds.stats["observation.images.scene"]
    assert im.mean.shape == (3, 1, 1)
    np.testing.assert_allclose(im.mean.ravel(), img.mean(axis=(0, 1, 2)), rtol=1e-9)


def test_episodes_roll_over_into_more_files_and_still_read(tmp_path):
    episodes = _episodes(6, seed=1)
    # A tiny file size limit forces one file per episode or so.
    with LeRobotWriter(
        tmp_path / "ds", fps=30, robot_type="piper", features=FEATURES, data_file_size_mb=0.01
    ) as w:
        for ep in episodes:
            w.add_episode(ep)
    files = sorted((tmp_path / "ds" / "data" / "chunk-000").glob("file-*.parquet"))
    assert len(files) > 1
    ds = read_dataset(tmp_path / "ds")
    assert len({ds.record(i).data_file_index for i in range(6)}) == len(files)
    for original, loaded in zip(episodes, ds, strict=True):
        _assert_same(original, loaded)


def test_bad_episodes_are_rejected_without_changing_the_writer(tmp_path):
    rng = np.random.default_rng(0)
    w = LeRobotWriter(tmp_path / "ds", fps=30, robot_type="piper", features=FEATURES)
    good = _episode(0, 6, rng)
    wrong_width = Episode(
        index=0,
        task=TASK,
        fps=30.0,
        states=good.states[:, :5],
        actions=good.actions,
        environment_states=good.environment_states,
        images=good.images,
        phases=good.phases,
    )
    with pytest.raises(ValueError, match="width"):
        w.add_episode(wrong_width)
    with pytest.raises(ValueError, match="in order"):
        w.add_episode(_episode(3, 6, rng))
    nan_states = good.states.copy()
    nan_states[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        w.add_episode(
            Episode(
                index=0,
                task=TASK,
                fps=30.0,
                states=nan_states,
                actions=good.actions,
                environment_states=good.environment_states,
                images=good.images,
                phases=good.phases,
            )
        )
    assert w.num_episodes == 0
    w.add_episode(good)
    w.close()
    ds = read_dataset(tmp_path / "ds")
    assert ds.num_episodes == 1
    _assert_same(good, ds.episode(0))


def test_refuses_to_overwrite_unless_asked(tmp_path):
    write_dataset(tmp_path / "ds", _episodes(1), fps=30, robot_type="piper", features=FEATURES)
    with pytest.raises(FileExistsError):
        write_dataset(tmp_path / "ds", _episodes(1), fps=30, robot_type="piper", features=FEATURES)
    write_dataset(
        tmp_path / "ds", _episodes(2), fps=30, robot_type="piper", features=FEATURES, overwrite=True
    )
    assert read_dataset(tmp_path / "ds").num_episodes == 2


def _foreign_dataset(root, image_dtype="image"):
    """A dataset laid out per the published v3.0 format by hand (not by our writer): no phase, no
    environment state, nested feature names, two episodes in one file, task string as pandas index."""
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    n0, n1 = 4, 3
    n = n0 + n1
    rng = np.random.default_rng(5)
    state = rng.standard_normal((n, 14)).astype(np.float32)
    action = rng.standard_normal((n, 14)).astype(np.float32)
    cols = {
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 14),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), 14),
        "timestamp": pa.array(np.r_[np.arange(n0), np.arange(n1)] / 50.0, pa.float32()),
        "frame_index": pa.array(np.r_[np.arange(n0), np.arange(n1)], pa.int64()),
        "episode_index": pa.array([0] * n0 + [1] * n1, pa.int64()),
        "index": pa.array(np.arange(n), pa.int64()),
        "task_index": pa.array([0] * n, pa.int64()),
    }
    pq.write_table(pa.table(cols), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["Transfer the cube"]}), root / "meta/tasks.parquet")
    pq.write_table(
        pa.table(
            {
                "episode_index": [0, 1],
                "tasks": [["Transfer the cube"], ["Transfer the cube"]],
                "length": [n0, n1],
                "data/chunk_index": [0, 0],
                "data/file_index": [0, 0],
                "dataset_from_index": [0, n0],
                "dataset_to_index": [n0, n],
            }
        ),
        root / "meta/episodes/chunk-000/file-000.parquet",
    )
    motors = [f"m{i}" for i in range(14)]
    features = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": {"motors": motors}},
        "action": {"dtype": "float32", "shape": [14], "names": {"motors": motors}},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if image_dtype == "video":
        features["observation.images.top"] = {"dtype": "video", "shape": [480, 640, 3], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "aloha",
        "total_episodes": 2,
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": 50,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    return state, action, n0


def test_reads_a_dataset_laid_out_by_the_published_format(tmp_path):
    state, action, n0 = _foreign_dataset(tmp_path)
    ds = read_dataset(tmp_path)
    assert ds.info.fps == 50
    assert ds.info.robot_type == "aloha"
    assert ds.info.features["observation.state"].names == tuple(f"m{i}" for i in range(14))
    e0, e1 = ds.episode(0), ds.episode(1)
    np.testing.assert_array_equal(e0.states, state[:n0])
    np.testing.assert_array_equal(e1.actions, action[n0:])
    assert e1.task == "Transfer the cube"
    assert e0.phases is None
    assert e0.environment_states is None
    assert e0.success is None


def test_video_features_without_their_episode_columns_fail_clearly(tmp_path):
    # A video feature whose meta/episodes rows lack videos/<key>/... (decoding is in test_lerobot_video.py).
    _foreign_dataset(tmp_path, image_dtype="video")
    with pytest.raises(ValueError, match=r"videos/observation\.images\.top/chunk_index"):
        read_dataset(tmp_path)


def test_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_dataset(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match="v3"):
        read_dataset(tmp_path)
