"""LeRobot v3.0 video features: lossy mp4 round trip, the published layout, shared files, bad input."""

import json
from fractions import Fraction
from types import MappingProxyType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rewind.data.episode import Episode
from rewind.data.lerobot import DatasetFeatures, LeRobotWriter, read_dataset, write_dataset

av = pytest.importorskip("av")

H, W, FPS = 32, 48, 30
LENGTHS = (20, 23)
CAMS = ("scene", "wrist")
KEYS = tuple(f"observation.images.{c}" for c in CAMS)
FEATURES = DatasetFeatures(
    state_names=("s0", "s1", "s2"),
    action_names=("a0", "a1"),
    cameras=MappingProxyType(dict.fromkeys(CAMS, (H, W))),
)
# yuv420p halves chroma resolution and the codec quantises: a few grey levels off on smooth images.
MAX_MAE = 8.0


def _frames(n, phase, h=H, w=W):
    """Smooth moving colour gradients: every frame differs visibly from its neighbours."""
    yy, xx = np.mgrid[0:h, 0:w]
    t = np.arange(n)[:, None, None]
    r = 128 + 90 * np.sin(xx / 7 + t / 3 + phase)
    g = 128 + 90 * np.cos(yy / 5 - t / 4 + phase)
    b = np.broadcast_to(60 + 5 * t + 10 * phase, (n, h, w))
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def _episodes(seed=0):
    rng = np.random.default_rng(seed)
    return [
        Episode(
            index=i,
            task="stack the cubes",
            fps=float(FPS),
            states=rng.standard_normal((n, 3)).astype(np.float32),
            actions=rng.standard_normal((n, 2)).astype(np.float32),
            images=MappingProxyType({c: _frames(n, phase=i + 2 * k) for k, c in enumerate(CAMS)}),
            phases=rng.integers(0, 3, n).astype(np.int64),
            success=i == 0,
        )
        for i, n in enumerate(LENGTHS)
    ]


def _mae(a, b):
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def _available(codec):
    try:
        av.codec.Codec(codec, "w")
    except Exception:
        return False
    return True


@pytest.mark.parametrize("codec", ["mpeg4", "libx264"])
def test_video_round_trip_is_close_and_frame_aligned(tmp_path, codec):
    if not _available(codec):
        pytest.skip(f"{codec} not in this PyAV build")
    episodes = _episodes()
    write_dataset(
        tmp_path / "ds", episodes, fps=FPS, robot_type="piper", features=FEATURES, video_codec=codec
    )
    ds = read_dataset(tmp_path / "ds")
    assert ds.camera_names == CAMS
    for original, loaded in zip(episodes, ds, strict=True):
        # Everything but the images is exact.
        np.testing.assert_array_equal(loaded.states, original.states)
        np.testing.assert_array_equal(loaded.actions, original.actions)
        np.testing.assert_array_equal(loaded.phases, original.phases)
        assert (loaded.index, loaded.task, loaded.success) == (
            original.index,
            original.task,
            original.success,
        )
        for cam in CAMS:
            got, want = loaded.images[cam], original.images[cam]
            assert got.shape == want.shape == (original.length, H, W, 3)
            assert got.dtype == np.uint8
            assert _mae(got, want) < MAX_MAE, cam
            # Each decoded frame is nearest to the frame written at the same step (no off-by-one,
            # no frames from the other episode sharing the mp4).
            for t in range(original.length):
                errors = [_mae(got[t], want[u]) for u in range(original.length)]
                assert int(np.argmin(errors)) == t, (cam, t)


def test_video_layout_matches_v3(tmp_path):
    episodes = _episodes()
    write_dataset(
        tmp_path / "ds", episodes, fps=FPS, robot_type="piper", features=FEATURES, video_codec="mpeg4"
    )
    root = tmp_path / "ds"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for key in KEYS:
        feat = info["features"][key]
        assert feat["dtype"] == "video"
        assert feat["shape"] == [H, W, 3]
        assert feat["names"] == ["height", "width", "channels"]
        assert feat["info"] == {
            "video.height": H,
            "video.width": W,
            "video.codec": "mpeg4",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": FPS,
            "video.channels": 3,
            "has_audio": False,
        }
        # Both episodes share one mp4 per camera, holding all their frames at the dataset fps.
        videos = sorted((root / "videos" / key).rglob("*"))
        mp4 = root / "videos" / key / "chunk-000" / "file-000.mp4"
        assert [p for p in videos if p.is_file()] == [mp4]
        with av.open(str(mp4)) as c:
            stream = c.streams.video[0]
            assert (stream.codec_context.width, stream.codec_context.height) == (W, H)
            assert stream.average_rate == FPS
            assert sum(1 for _ in c.decode(stream)) == sum(LENGTHS)
    # Video features are not columns of the data parquet.
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert not any(name.startswith("observation.images.") for name in data.column_names)
    assert data.num_rows == sum(LENGTHS)
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for key in KEYS:
        assert [r[f"videos/{key}/chunk_index"] for r in rows] == [0, 0]
        assert [r[f"videos/{key}/file_index"] for r in rows] == [0, 0]
        assert [r[f"videos/{key}/from_timestamp"] for r in rows] == pytest.approx([0.0, 20 / FPS])
        assert [r[f"videos/{key}/to_timestamp"] for r in rows] == pytest.approx([20 / FPS, 43 / FPS])
    # Image stats are still recorded for video features, per channel in [0, 1].
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.asarray(stats[KEYS[0]]["mean"]).shape == (3, 1, 1)
    assert stats[KEYS[0]]["count"] == [sum(LENGTHS) * H * W]
    segment = read_dataset(root).record(1).videos[KEYS[1]]
    assert (segment.chunk_index, segment.file_index) == (0, 0)
    assert segment.from_timestamp == pytest.approx(20 / FPS)


def test_video_files_roll_over_and_still_read(tmp_path):
    episodes = _episodes()
    with LeRobotWriter(
        tmp_path / "ds",
        fps=FPS,
        robot_type="piper",
        features=FEATURES,
        video_codec="mpeg4",
        video_file_size_mb=1e-6,
    ) as w:
        for ep in episodes:
            w.add_episode(ep)
    root = tmp_path / "ds"
    files = sorted((root / "videos" / KEYS[0] / "chunk-000").glob("file-*.mp4"))
    assert [f.name for f in files] == ["file-000.mp4", "file-001.mp4"]
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r[f"videos/{KEYS[0]}/file_index"] for r in rows] == [0, 1]
    assert [r[f"videos/{KEYS[0]}/from_timestamp"] for r in rows] == [0.0, 0.0]
    ds = read_dataset(root)
    for original, loaded in zip(episodes, ds, strict=True):
        assert _mae(loaded.images["wrist"], original.images["wrist"]) < MAX_MAE


def _rewrite_episode_column(root, column, values):
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index(column)
    pq.write_table(table.set_column(i, column, pa.array(values, table.schema.field(column).type)), path)


def test_wrong_frame_counts_and_missing_files_fail_clearly(tmp_path):
    write_dataset(
        tmp_path / "ds", _episodes(), fps=FPS, robot_type="piper", features=FEATURES, video_codec="mpeg4"
    )
    root = tmp_path / "ds"
    # Episode 1's segment one frame short: 22 frames decoded where the episode has 23.
    _rewrite_episode_column(root, f"videos/{KEYS[0]}/to_timestamp", [20 / FPS, 42 / FPS])
    ds = read_dataset(root)
    assert ds.episode(0).length == 20
    with pytest.raises(ValueError, match=r"22 frames .* but the episode has 23"):
        ds.episode(1)
    (root / "videos" / KEYS[1] / "chunk-000" / "file-000.mp4").unlink()
    with pytest.raises(FileNotFoundError, match="video file"):
        read_dataset(root).episode(0)


def test_bad_video_options_are_rejected_before_writing(tmp_path):
    with pytest.raises(ValueError, match="not available"):
        LeRobotWriter(tmp_path / "a", fps=FPS, robot_type="piper", features=FEATURES, video_codec="nope")
    odd = DatasetFeatures(("s",), ("a",), cameras=MappingProxyType({"scene": (31, 48)}))
    with pytest.raises(ValueError, match="even"):
        LeRobotWriter(tmp_path / "b", fps=FPS, robot_type="piper", features=odd, video_codec="mpeg4")
    assert not list(tmp_path.iterdir())


def test_reads_a_video_dataset_encoded_elsewhere(tmp_path):
    """mp4s written directly with PyAV as lerobot lays them out (50 fps, a stream time base other
    than 1/fps, an episode starting mid-GOP), next to a hand-made parquet layout."""
    n0, n1, fps, key = 9, 7, 50, "observation.images.top"
    frames = _frames(n0 + n1, phase=0.5)
    mp4 = tmp_path / "videos" / key / "chunk-000" / "file-000.mp4"
    mp4.parent.mkdir(parents=True)
    with av.open(str(mp4), "w") as c:
        stream = c.add_stream("mpeg4", rate=Fraction(fps))
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.codec_context.gop_size = 4
        stream.options = {"qmin": "1", "qmax": "4"}
        for t, rgb in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = t  # in the encoder's 1/fps; the mp4 muxer picks its own stream time base
            c.mux(stream.encode(frame))
        c.mux(stream.encode(None))
    with av.open(str(mp4)) as c:
        assert c.streams.video[0].time_base != Fraction(1, fps)
    (tmp_path / "meta/episodes/chunk-000").mkdir(parents=True)
    (tmp_path / "data/chunk-000").mkdir(parents=True)
    n = n0 + n1
    state = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    pq.write_table(
        pa.table(
            {
                "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 2),
                "action": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 2),
                "timestamp": pa.array(np.r_[np.arange(n0), np.arange(n1)] / fps, pa.float32()),
                "frame_index": pa.array(np.r_[np.arange(n0), np.arange(n1)], pa.int64()),
                "episode_index": pa.array([0] * n0 + [1] * n1, pa.int64()),
                "index": pa.array(np.arange(n), pa.int64()),
                "task_index": pa.array([0] * n, pa.int64()),
            }
        ),
        tmp_path / "data/chunk-000/file-000.parquet",
    )
    pq.write_table(pa.table({"task_index": [0], "task": ["look"]}), tmp_path / "meta/tasks.parquet")
    pq.write_table(
        pa.table(
            {
                "episode_index": [0, 1],
                "tasks": [["look"], ["look"]],
                "length": [n0, n1],
                "data/chunk_index": [0, 0],
                "data/file_index": [0, 0],
                "dataset_from_index": [0, n0],
                "dataset_to_index": [n0, n],
                f"videos/{key}/chunk_index": [0, 0],
                f"videos/{key}/file_index": [0, 0],
                f"videos/{key}/from_timestamp": [0.0, n0 / fps],
                f"videos/{key}/to_timestamp": [n0 / fps, n / fps],
            }
        ),
        tmp_path / "meta/episodes/chunk-000/file-000.parquet",
    )
    info = {
        "codebase_version": "v3.0",
        "fps": fps,
        "total_episodes": 2,
        "total_frames": n,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [2], "names": None},
            "action": {"dtype": "float32", "shape": [2], "names": None},
            key: {
                "dtype": "video",
                "shape": [H, W, 3],
                "names": ["height", "width", "channels"],
                "info": {"video.codec": "mpeg4", "video.fps": fps},
            },
        },
    }
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    ds = read_dataset(tmp_path)
    assert ds.info.features[key].info == {"video.codec": "mpeg4", "video.fps": fps}
    e0, e1 = ds.episode(0), ds.episode(1)
    np.testing.assert_array_equal(e1.states, state[n0:])
    assert e0.images["top"].shape == (n0, H, W, 3)
    assert e1.images["top"].shape == (n1, H, W, 3)
    assert _mae(e0.images["top"], frames[:n0]) < MAX_MAE
    assert _mae(e1.images["top"], frames[n0:]) < MAX_MAE
    for t in range(n1):
        errors = [_mae(e1.images["top"][t], frames[u]) for u in range(n)]
        assert int(np.argmin(errors)) == n0 + t
