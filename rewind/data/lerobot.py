"""LeRobot dataset format v3.0: a streaming writer and a reader into typed ``Episode``s.

Layout (as lerobot 0.6.x writes it: the v3.0 path templates ``DEFAULT_DATA_PATH``,
``DEFAULT_VIDEO_PATH`` and ``DEFAULT_EPISODES_PATH`` in LeRobot's ``src/lerobot/datasets/utils.py``)::

    meta/info.json  meta/stats.json  meta/tasks.parquet
    meta/episodes/chunk-000/file-000.parquet     one row per episode
    data/chunk-000/file-000.parquet              many episodes per file

    videos/<video_key>/chunk-000/file-000.mp4    many episodes per file (video datasets)

Cameras are written by default as ``image`` features stored inside the data parquet as
``{bytes: PNG, path: null}`` structs (lossless). With ``video_codec=...`` the writer stores them
instead as ``video`` features: one mp4 per camera (and file index) shared by many episodes, each
episode's frames at presentation times ``[from_timestamp, to_timestamp)`` as recorded in the
``videos/<key>/...`` columns of ``meta/episodes``. Video is lossy (yuv420p chroma subsampling and
the codec's quantisation), so frames read back are close to, not equal to, what was written.

The reader loads both ``image`` and ``video`` features; decoding/encoding video needs PyAV
(``av``, in the ``sim`` extra), imported only when a video feature is met.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from rewind.data.episode import Episode

if TYPE_CHECKING:
    from av.container import OutputContainer
    from av.video.stream import VideoStream

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PREFIX = "observation.images."
STATE, ENV_STATE, ACTION, PHASE = "observation.state", "observation.environment_state", "action", "phase"


_EPISODE_COLUMNS = (
    "episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index",
)  # fmt: skip
_FRAME_FEATURES = (STATE, ACTION, ENV_STATE, PHASE)


class DatasetError(ValueError):
    """A dataset file is missing something, malformed or unreadable; ``path`` names the file."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(
            path, f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from exc
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"not UTF-8 text ({exc.reason})") from exc


def _read_parquet(path: Path) -> pa.Table:
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "missing (the dataset's metadata names it)", str(path))
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        # pyarrow repeats the path in its message; the reason is what follows it.
        reason = str(exc).split(": ", 1)[-1] if str(path) in str(exc) else str(exc)
        raise DatasetError(path, f"not a readable parquet file ({reason})") from exc


_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
VIDEO_PIX_FMT = "yuv420p"
# Encoder options per codec: near-transparent quality for training data (a few grey levels of error).
_VIDEO_OPTIONS: Mapping[str, Mapping[str, str]] = MappingProxyType(
    {
        "mpeg4": {"qmin": "1", "qmax": "4"},
        "libx264": {"crf": "18"},
        "libsvtav1": {"crf": "30"},
    }
)


# ---------------------------------------------------------------------------------------------
# Schema values


@dataclass(frozen=True, slots=True)
class FeatureInfo:
    """One ``info.json`` feature: dtype (e.g. "float32", "int64", "image", "video"), shape, names.

    info: the ``info`` block lerobot attaches to ``video`` features (``video.codec``, ``video.fps``,
    ``video.pix_fmt``, ...), or None.
    """

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None
    info: Mapping[str, object] | None = None

    def __post_init__(self) -> None:
        if not self.dtype:
            raise ValueError("feature dtype must be non-empty")
        if any(s <= 0 for s in self.shape):
            raise ValueError(f"feature shape must be positive, got {self.shape}")

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "names": None if self.names is None else list(self.names),
        }
        if self.info is not None:
            out["info"] = dict(self.info)
        return out

    @staticmethod
    def from_json(raw: Mapping[str, object]) -> FeatureInfo:
        shape = raw.get("shape", [1])
        names = raw.get("names")
        if not isinstance(shape, list):
            raise ValueError(f"feature shape must be a list, got {shape!r}")
        # lerobot sometimes nests names per axis ({"motors": [...]}); keep the flat list when it can.
        flat: tuple[str, ...] | None = None
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            flat = tuple(names)
        elif isinstance(names, dict) and len(names) == 1:
            only = next(iter(names.values()))
            if isinstance(only, list):
                flat = tuple(str(n) for n in only)
        info = raw.get("info")
        return FeatureInfo(
            str(raw["dtype"]),
            tuple(int(s) for s in shape),
            flat,
            MappingProxyType(dict(info)) if isinstance(info, dict) else None,
        )


@dataclass(frozen=True, slots=True)
class DatasetFeatures:
    """The features a Rewind dataset carries.

    cameras: camera name -> (height, width); stored as ``observation.images.<name>``.
    with_phase: store the per-frame subtask label column ``phase`` (int64).
    """

    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    env_state_names: tuple[str, ...] | None = None
    cameras: Mapping[str, tuple[int, int]] = field(default_factory=lambda: MappingProxyType({}))
    with_phase: bool = True

    def __post_init__(self) -> None:
        if not self.state_names or not self.action_names:
            raise ValueError("state_names and action_names must be non-empty")
        if self.env_state_names is not None and not self.env_state_names:
            raise ValueError("env_state_names must be None or non-empty")
        for cam, (h, w) in self.cameras.items():
            if not cam or "." in cam or h <= 0 or w <= 0:
                raise ValueError(f"bad camera {cam!r} {h}x{w}")

    def info_features(self) -> dict[str, FeatureInfo]:
        out = {STATE: FeatureInfo("float32", (len(self.state_names),), self.state_names)}
        if self.env_state_names is not None:
            out[ENV_STATE] = FeatureInfo("float32", (len(self.env_state_names),), self.env_state_names)
        out[ACTION] = FeatureInfo("float32", (len(self.action_names),), self.action_names)
        for cam, (h, w) in self.cameras.items():
            out[IMAGE_PREFIX + cam] = FeatureInfo("image", (h, w, 3), ("height", "width", "channels"))
        if self.with_phase:
            out[PHASE] = FeatureInfo("int64", (1,), None)
        for name in _BOOKKEEPING:
            out[name] = FeatureInfo("float32" if name == "timestamp" else "int64", (1,), None)
        return out


@dataclass(frozen=True, slots=True)
class DatasetInfo:
    """The parsed ``meta/info.json``."""

    codebase_version: str
    fps: float
    robot_type: str | None
    total_episodes: int
    total_frames: int
    total_tasks: int
    chunks_size: int
    data_path: str
    video_path: str | None
    features: Mapping[str, FeatureInfo]


@dataclass(frozen=True, slots=True)
class FeatureStats:
    """Statistics of one feature over the dataset; arrays have the feature's stat shape
    ((n,) for vectors, (3, 1, 1) for images in [0, 1], as lerobot stores them)."""

    mean: npt.NDArray[np.float64] = field(compare=False)
    std: npt.NDArray[np.float64] = field(compare=False)
    min: npt.NDArray[np.float64] = field(compare=False)
    max: npt.NDArray[np.float64] = field(compare=False)
    count: int = 0


@dataclass(frozen=True, slots=True)
class EpisodeMetadata:
    """Extra per-episode facts Rewind records (all optional for foreign datasets).

    seed: the env seed that produced the episode; perturbation and perturbed_at_step: the
    disturbance applied and the control step it fired at.
    """

    seed: int | None = None
    perturbation: str | None = None
    perturbed_at_step: int | None = None


@dataclass(frozen=True, slots=True)
class VideoSegment:
    """Where one episode's frames of one video feature live: the mp4 at (chunk_index, file_index),
    frames whose presentation time (seconds) lies in ``[from_timestamp, to_timestamp)``."""

    chunk_index: int
    file_index: int
    from_timestamp: float
    to_timestamp: float


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """One row of ``meta/episodes``: where an episode lives and what is known about it.

    videos: video feature key -> its segment (empty for datasets without video features).
    """

    episode_index: int
    tasks: tuple[str, ...]
    length: int
    data_chunk_index: int
    data_file_index: int
    dataset_from_index: int
    dataset_to_index: int
    success: bool | None
    metadata: EpisodeMetadata
    videos: Mapping[str, VideoSegment] = field(default_factory=lambda: MappingProxyType({}))


# ---------------------------------------------------------------------------------------------
# Statistics


class _RunningStats:
    """Exact pooled mean/std/min/max over episodes; quantiles as the frame-weighted mean of the
    per-episode quantiles (what lerobot's aggregate_stats does; exact quantiles would need all data)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.count = 0
        self.sum = np.zeros(shape)
        self.sumsq = np.zeros(shape)
        self.min = np.full(shape, np.inf)
        self.max = np.full(shape, -np.inf)
        self.qsum = {q: np.zeros(shape) for q in _QUANTILES}

    def episode_stats(
        self, values: npt.NDArray[np.float64], axes: tuple[int, ...]
    ) -> dict[str, npt.NDArray[np.float64]]:
        """Fold one episode in and return its own stats. values reduce over ``axes`` to the stat shape."""
        n = int(np.prod([values.shape[a] for a in axes]))
        s = values.sum(axis=axes, keepdims=True)
        sq = np.square(values).sum(axis=axes, keepdims=True)
        mn = values.min(axis=axes, keepdims=True)
        mx = values.max(axis=axes, keepdims=True)
        shape = self.sum.shape
        s, sq, mn, mx = (x.reshape(shape) for x in (s, sq, mn, mx))
        mean = s / n
        ep = {
            "min": mn,
            "max": mx,
            "mean": mean,
            "std": np.sqrt(np.maximum(sq / n - mean**2, 0.0)),
            "count": np.array([n]),
        }
        qs = np.quantile(values, list(_QUANTILES), axis=axes, keepdims=True)
        for i, q in enumerate(_QUANTILES):
            ep[f"q{round(q * 100):02d}"] = qs[i].reshape(shape)
            self.qsum[q] += qs[i].reshape(shape) * n
        self.count += n
        self.sum += s
        self.sumsq += sq
        self.min = np.minimum(self.min, mn)
        self.max = np.maximum(self.max, mx)
        return ep

    def final(self) -> dict[str, list[object]]:
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sumsq / self.count - mean**2, 0.0))
        out: dict[str, list[object]] = {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
            "count": [self.count],
        }
        for q in _QUANTILES:
            out[f"q{round(q * 100):02d}"] = (self.qsum[q] / self.count).tolist()
        return out


# ---------------------------------------------------------------------------------------------
# Writer


def _png(frame: npt.NDArray[np.uint8]) -> bytes:
    buf = io.BytesIO()
    # compress_level 1: ~3x faster than the default at 96x128 for a few % more bytes.
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _fixed_list(values: npt.NDArray[np.float32]) -> pa.FixedSizeListArray:
    d = values.shape[1]
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=pa.float32()), d)


def _tasks_table(tasks: Sequence[str]) -> pa.Table:
    """tasks.parquet as pandas writes it from lerobot: the task string is the (named) index."""
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _import_av() -> Any:
    try:
        import av
    except ImportError as exc:  # pragma: no cover - av is in the sim extra
        raise ImportError(
            "video features need PyAV: pip install 'av>=12' (or the rewind-il[sim] extra)"
        ) from exc
    return av


def _video_rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1_000_000)


class _VideoFile:
    """One open mp4 of one video feature: frames appended at pts = frame count / fps."""

    def __init__(self, path: Path, codec: str, fps: float, height: int, width: int) -> None:
        av = _import_av()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.frames = 0
        self._container: OutputContainer = av.open(str(path), mode="w")
        rate = _video_rate(fps)
        self._stream: VideoStream = self._container.add_stream(codec, rate=rate)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = VIDEO_PIX_FMT
        self._stream.time_base = 1 / rate
        self._stream.options = dict(_VIDEO_OPTIONS.get(codec, {}))
        self._av = av

    def append(self, frames: npt.NDArray[np.uint8]) -> None:
        for rgb in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts = self.frames
            self._container.mux(self._stream.encode(frame))
            self.frames += 1

    def size(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        try:
            self._container.mux(self._stream.encode(None))
        finally:
            self._container.close()


class LeRobotWriter:
    """Streams episodes into a LeRobot v3.0 dataset; nothing but the current episode stays in memory.

    Writes into ``<root>.partial`` and moves it to ``root`` on ``close()``, so a crashed run never
    leaves something that looks like a finished dataset.

    video_codec: None (default) stores cameras losslessly as PNG ``image`` features in the data
    parquet. A codec name (e.g. ``"mpeg4"``, which every FFmpeg build has, or ``"libx264"`` /
    ``"libsvtav1"`` where the PyAV build has them) stores them as ``video`` features: lossy mp4
    (yuv420p, so height and width must be even) under ``videos/``, many episodes per file, a new
    file once one reaches ``video_file_size_mb``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        fps: float,
        robot_type: str,
        features: DatasetFeatures,
        data_file_size_mb: float = 100.0,
        chunks_size: int = 1000,
        overwrite: bool = False,
        video_codec: str | None = None,
        video_file_size_mb: float = 500.0,
    ) -> None:
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps}")
        if data_file_size_mb <= 0 or chunks_size <= 0 or video_file_size_mb <= 0:
            raise ValueError("data_file_size_mb, video_file_size_mb and chunks_size must be positive")
        video_info: dict[str, object] = {}
        if video_codec is not None:
            av = _import_av()
            try:
                codec = av.codec.Codec(video_codec, "w")
            except Exception as exc:
                raise ValueError(f"video codec {video_codec!r} is not available in this PyAV build") from exc
            if codec.type != "video":
                raise ValueError(f"{video_codec!r} is not a video codec")
            for cam, (h, w) in features.cameras.items():
                if h % 2 or w % 2:
                    raise ValueError(f"camera {cam!r} is {h}x{w}: {VIDEO_PIX_FMT} video needs even sizes")
            # lerobot records the stream's codec name as probed back (e.g. "h264" for libx264).
            video_info = {"codec": codec.canonical_name, "fps": int(fps) if float(fps).is_integer() else fps}
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
        self._tmp = self.root.with_name(self.root.name + ".partial")
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        (self._tmp / "meta").mkdir(parents=True)
        self._fps = float(fps)
        self._robot_type = robot_type
        self._features = features
        self._info_features = features.info_features()
        self._video_codec = video_codec
        self._video_keys: tuple[str, ...] = ()
        if video_codec is not None:
            for cam, (h, w) in features.cameras.items():
                self._info_features[IMAGE_PREFIX + cam] = FeatureInfo(
                    "video",
                    (h, w, 3),
                    ("height", "width", "channels"),
                    {
                        "video.height": h,
                        "video.width": w,
                        "video.codec": video_info["codec"],
                        "video.pix_fmt": VIDEO_PIX_FMT,
                        "video.is_depth_map": False,
                        "video.fps": video_info["fps"],
                        "video.channels": 3,
                        "has_audio": False,
                    },
                )
            self._video_keys = tuple(IMAGE_PREFIX + cam for cam in features.cameras)
        self._video_max_bytes = int(video_file_size_mb * 1024 * 1024)
        # video key -> (chunk_index, file_index) of its current mp4, and the open file.
        self._video_pos = dict.fromkeys(self._video_keys, (0, 0))
        self._videos: dict[str, _VideoFile] = {}
        self._max_bytes = int(data_file_size_mb * 1024 * 1024)
        self._chunks_size = chunks_size
        self._schema = self._make_schema()
        self._writer: pq.ParquetWriter | None = None
        self._chunk = 0
        self._file = 0
        self._tasks: list[str] = []
        self._episode_rows: list[dict[str, object]] = []
        self._frames = 0
        self._stats = {
            name: _RunningStats((3, 1, 1) if f.dtype in ("image", "video") else f.shape)
            for name, f in self._info_features.items()
            if f.dtype in ("float32", "image", "video", "int64")
        }
        self._closed = False

    def _make_schema(self) -> pa.Schema:
        fields = []
        for name, f in self._info_features.items():
            if f.dtype == "video":
                continue  # stored in videos/, not in the data parquet
            if f.dtype == "image":
                fields.append(pa.field(name, _IMAGE_STRUCT))
            elif name in (STATE, ENV_STATE, ACTION):
                fields.append(pa.field(name, pa.list_(pa.float32(), f.shape[0])))
            else:
                fields.append(pa.field(name, pa.float32() if f.dtype == "float32" else pa.int64()))
        return pa.schema(fields)

    @property
    def num_episodes(self) -> int:
        return len(self._episode_rows)

    def _check(self, ep: Episode) -> None:
        f = self._features
        if ep.index != self.num_episodes:
            raise ValueError(
                f"episodes must be added in order: expected index {self.num_episodes}, got {ep.index}"
            )
        if abs(ep.fps - self._fps) > 1e-9:
            raise ValueError(f"episode fps {ep.fps} != dataset fps {self._fps}")
        if ep.length == 0:
            raise ValueError("empty episode")
        if ep.states.shape[1] != len(f.state_names) or ep.actions.shape[1] != len(f.action_names):
            raise ValueError(
                f"state/action width {ep.states.shape[1]}/{ep.actions.shape[1]} do not match the features"
            )
        if (ep.environment_states is None) != (f.env_state_names is None):
            raise ValueError("environment_states presence does not match the features")
        if (
            ep.environment_states is not None
            and f.env_state_names is not None
            and ep.environment_states.shape[1] != len(f.env_state_names)
        ):
            raise ValueError("environment_states width does not match the features")
        if set(ep.images) != set(f.cameras):
            raise ValueError(f"episode cameras {sorted(ep.images)} != dataset cameras {sorted(f.cameras)}")
        for cam, (h, w) in f.cameras.items():
            if ep.images[cam].shape[1:] != (h, w, 3) or ep.images[cam].dtype != np.uint8:
                raise ValueError(f"camera {cam!r} frames must be (T, {h}, {w}, 3) uint8")
        if f.with_phase and ep.phases is None:
            raise ValueError("the dataset stores phases but the episode has none")
        for name, arr in ((STATE, ep.states), (ACTION, ep.actions), (ENV_STATE, ep.environment_states)):
            if arr is not None and not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains NaN or inf")

    def add_episode(self, episode: Episode, metadata: EpisodeMetadata | None = None) -> None:
        """Append one episode (its ``index`` must be the next one). Bad input changes nothing."""
        if self._closed:
            raise RuntimeError("writer is closed")
        self._check(episode)
        meta = metadata or EpisodeMetadata()
        n = episode.length
        task_index = self._tasks.index(episode.task) if episode.task in self._tasks else len(self._tasks)
        columns: dict[str, pa.Array] = {}
        columns[STATE] = _fixed_list(episode.states.astype(np.float32))
        if episode.environment_states is not None:
            columns[ENV_STATE] = _fixed_list(episode.environment_states.astype(np.float32))
        columns[ACTION] = _fixed_list(episode.actions.astype(np.float32))
        for cam in self._features.cameras if self._video_codec is None else ():
            frames = episode.images[cam]
            columns[IMAGE_PREFIX + cam] = pa.array(
                [{"bytes": _png(frames[t]), "path": None} for t in range(n)], type=_IMAGE_STRUCT
            )
        if self._features.with_phase and episode.phases is not None:
            columns[PHASE] = pa.array(episode.phases.astype(np.int64), pa.int64())
        frame_index = np.arange(n, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / self._fps).astype(np.float32), pa.float32())
        columns["frame_index"] = pa.array(frame_index, pa.int64())
        columns["episode_index"] = pa.array(np.full(n, episode.index, np.int64), pa.int64())
        columns["index"] = pa.array(frame_index + self._frames, pa.int64())
        columns["task_index"] = pa.array(np.full(n, task_index, np.int64), pa.int64())
        table = pa.table([columns[name] for name in self._schema.names], schema=self._schema)

        # Validated and encoded: from here on we mutate state.
        if episode.task not in self._tasks:
            self._tasks.append(episode.task)
        if self._writer is not None and self._current_path().stat().st_size >= self._max_bytes:
            self._writer.close()
            self._writer = None
            self._file += 1
            if self._file >= self._chunks_size:
                self._chunk, self._file = self._chunk + 1, 0
        if self._writer is None:
            path = self._current_path()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, self._schema)
        self._writer.write_table(table)
        video_columns: dict[str, object] = {}
        for key in self._video_keys:
            video = self._video_file(key)
            start = video.frames
            video.append(episode.images[key[len(IMAGE_PREFIX) :]])
            chunk_index, file_index = self._video_pos[key]
            video_columns[f"videos/{key}/chunk_index"] = chunk_index
            video_columns[f"videos/{key}/file_index"] = file_index
            video_columns[f"videos/{key}/from_timestamp"] = start / self._fps
            video_columns[f"videos/{key}/to_timestamp"] = (start + n) / self._fps

        row: dict[str, object] = {
            "episode_index": episode.index,
            "tasks": [episode.task],
            "length": n,
            "data/chunk_index": self._chunk,
            "data/file_index": self._file,
            "dataset_from_index": self._frames,
            "dataset_to_index": self._frames + n,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
            "success": episode.success,
            "seed": meta.seed,
            "perturbation": meta.perturbation,
            "perturbed_at_step": meta.perturbed_at_step,
            **video_columns,
        }
        for name, values, axes in self._stat_inputs(episode, frame_index, task_index):
            for stat, value in self._stats[name].episode_stats(values, axes).items():
                row[f"stats/{name}/{stat}"] = value.tolist()
        self._episode_rows.append(row)
        self._frames += n

    def _stat_inputs(
        self, ep: Episode, frame_index: npt.NDArray[np.int64], task_index: int
    ) -> Iterator[tuple[str, npt.NDArray[np.float64], tuple[int, ...]]]:
        n = ep.length
        yield STATE, ep.states.astype(np.float64), (0,)
        if ep.environment_states is not None:
            yield ENV_STATE, ep.environment_states.astype(np.float64), (0,)
        yield ACTION, ep.actions.astype(np.float64), (0,)
        for cam in self._features.cameras:
            # (T, H, W, 3) -> (T, 3, H, W) in [0, 1], per-channel stats like lerobot's.
            frames = np.moveaxis(ep.images[cam], 3, 1).astype(np.float64) / 255.0
            yield IMAGE_PREFIX + cam, frames, (0, 2, 3)
        if self._features.with_phase and ep.phases is not None:
            yield PHASE, ep.phases.astype(np.float64)[:, None], (0,)
        yield "timestamp", (frame_index / self._fps)[:, None], (0,)
        yield "frame_index", frame_index.astype(np.float64)[:, None], (0,)
        yield "episode_index", np.full((n, 1), float(ep.index)), (0,)
        yield "index", (frame_index + self._frames).astype(np.float64)[:, None], (0,)
        yield "task_index", np.full((n, 1), float(task_index)), (0,)

    def _video_file(self, key: str) -> _VideoFile:
        """The mp4 the next episode of ``key`` goes into (a new one once the current is full)."""
        video = self._videos.get(key)
        if video is not None and video.size() >= self._video_max_bytes:
            video.close()
            chunk_index, file_index = self._video_pos[key]
            file_index += 1
            if file_index >= self._chunks_size:
                chunk_index, file_index = chunk_index + 1, 0
            self._video_pos[key] = (chunk_index, file_index)
            video = None
        if video is None:
            chunk_index, file_index = self._video_pos[key]
            path = self._tmp / VIDEO_PATH.format(
                video_key=key, chunk_index=chunk_index, file_index=file_index
            )
            h, w, _ = self._info_features[key].shape
            assert self._video_codec is not None
            video = _VideoFile(path, self._video_codec, self._fps, h, w)
            self._videos[key] = video
        return video

    def _current_path(self) -> Path:
        return self._tmp / DATA_PATH.format(chunk_index=self._chunk, file_index=self._file)

    def close(self) -> None:
        """Write the metadata and publish the dataset at ``root``."""
        if self._closed:
            return
        if not self._episode_rows:
            raise ValueError("no episodes were added")
        if self._writer is not None:
            self._writer.close()
        for video in self._videos.values():
            video.close()
        self._videos.clear()
        meta = self._tmp / "meta"
        pq.write_table(_tasks_table(self._tasks), meta / "tasks.parquet")
        episodes_path = self._tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episode_rows), episodes_path)
        stats = {name: s.final() for name, s in self._stats.items() if s.count > 0}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2))
        n_ep = len(self._episode_rows)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self._robot_type,
            "total_episodes": n_ep,
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self._chunks_size,
            "data_files_size_in_mb": self._max_bytes / (1024 * 1024),
            "video_files_size_in_mb": self._video_max_bytes / (1024 * 1024),
            "fps": int(self._fps) if self._fps.is_integer() else self._fps,
            "splits": {"train": f"0:{n_ep}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self._video_keys else None,
            "features": {name: f.to_json() for name, f in self._info_features.items()},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        if self.root.exists():
            shutil.rmtree(self.root)
        os.replace(self._tmp, self.root)
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far."""
        if self._writer is not None:
            self._writer.close()
        for video in self._videos.values():
            with contextlib.suppress(Exception):  # dropping the files anyway
                video.close()
        self._videos.clear()
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._closed = True

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_dataset(
    root: str | os.PathLike[str],
    episodes: Sequence[Episode],
    *,
    fps: float,
    robot_type: str,
    features: DatasetFeatures,
    overwrite: bool = False,
    video_codec: str | None = None,
) -> None:
    """Write in-memory episodes (indices 0..N-1) as one dataset (``video_codec``: see ``LeRobotWriter``)."""
    with LeRobotWriter(
        root,
        fps=fps,
        robot_type=robot_type,
        features=features,
        overwrite=overwrite,
        video_codec=video_codec,
    ) as w:
        for ep in episodes:
            w.add_episode(ep)


# ---------------------------------------------------------------------------------------------
# Reader


def _to_numpy_matrix(column: pa.ChunkedArray | pa.Array, width: int) -> npt.NDArray[np.float32]:
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if (
        pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        return flat.astype(np.float32).reshape(len(arr), width)
    # A shape-[1] feature stored as a scalar column.
    return arr.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(arr), width)


def _decode_images(column: pa.ChunkedArray) -> npt.NDArray[np.uint8]:
    arr = column.combine_chunks()
    blobs = arr.field("bytes").to_pylist()
    frames = [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in blobs]
    return np.stack(frames).astype(np.uint8)


def _decode_video(
    path: Path, segment: VideoSegment, fps: float, length: int, shape: tuple[int, ...], key: str
) -> npt.NDArray[np.uint8]:
    """The frames of ``path`` whose presentation time lies in [from_timestamp, to_timestamp), as
    (T, H, W, 3) uint8 RGB; exactly ``length`` of them or a ValueError."""
    if not path.is_file():
        raise FileNotFoundError(f"{key}: video file {path} not found")
    av = _import_av()
    # Timestamps are multiples of 1/fps written as floats: compare with half a frame of slack.
    slack = 0.5 / fps
    start, end = segment.from_timestamp - slack, segment.to_timestamp - slack
    frames: list[npt.NDArray[np.uint8]] = []
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise ValueError(f"{key}: {path} has no video stream")
        stream = container.streams.video[0]
        time_base = stream.time_base
        if time_base is None:  # pragma: no cover - mp4 streams always have one
            raise ValueError(f"{key}: {path} has no time base")
        if start > 0:
            # Lands on the keyframe at or before ``start``; frames before it are skipped below.
            container.seek(int(start / time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.pts is None:
                raise ValueError(f"{key}: {path} has a frame without a presentation timestamp")
            t = float(frame.pts * time_base)
            if t < start:
                continue
            if t >= end:
                break
            frames.append(frame.to_ndarray(format="rgb24"))
    if len(frames) != length:
        raise ValueError(
            f"{key}: {len(frames)} frames in [{segment.from_timestamp:.6g}, {segment.to_timestamp:.6g}) s "
            f"of {path} at {fps:g} fps, but the episode has {length}"
        )
    out = np.stack(frames).astype(np.uint8, copy=False)
    if len(shape) == 3 and out.shape[1:] != tuple(shape):
        raise ValueError(f"{key}: decoded frames are {out.shape[1:]}, info.json says {tuple(shape)}")
    return out


def _optional_int(value: object) -> int | None:
    return None if value is None else int(value)  # type: ignore[call-overload]


class LeRobotDataset:
    """A LeRobot v3.0 dataset on disk, read episode by episode into ``Episode`` values."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not self.root.is_dir():
            raise FileNotFoundError(errno.ENOENT, "no such dataset directory", str(self.root))
        if not info_path.is_file():
            raise FileNotFoundError(errno.ENOENT, "not a LeRobot dataset (no meta/info.json)", str(self.root))
        raw = _read_json(info_path)
        if not isinstance(raw, dict):
            raise DatasetError(info_path, f"expected a JSON object, got {type(raw).__name__}")
        version = str(raw.get("codebase_version", ""))
        if not version.startswith("v3."):
            raise ValueError(f"{self.root}: codebase_version {version!r} is not v3.x")
        try:
            self.info = self._parse_info(raw)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            what = f"no {exc} entry" if isinstance(exc, KeyError) else f"malformed ({exc})"
            raise DatasetError(info_path, what) from exc
        self.stats = MappingProxyType(self._read_stats())
        tasks_path = self.root / "meta" / "tasks.parquet"
        tasks = _read_parquet(tasks_path)
        task_col = "task" if "task" in tasks.column_names else "__index_level_0__"
        if "task_index" not in tasks.column_names or task_col not in tasks.column_names:
            raise DatasetError(tasks_path, "needs a task_index column and the task strings")
        pairs = sorted(zip(tasks["task_index"].to_pylist(), tasks[task_col].to_pylist(), strict=True))
        self.tasks: tuple[str, ...] = tuple(str(t) for _, t in pairs)
        self._records = self._read_episodes()
        self._cache: tuple[Path, pa.Table] | None = None

    @staticmethod
    def _parse_info(raw: dict[str, Any]) -> DatasetInfo:
        version = str(raw.get("codebase_version", ""))
        return DatasetInfo(
            codebase_version=version,
            fps=float(raw["fps"]),
            robot_type=raw.get("robot_type"),
            total_episodes=int(raw["total_episodes"]),
            total_frames=int(raw["total_frames"]),
            total_tasks=int(raw.get("total_tasks", 0)),
            chunks_size=int(raw.get("chunks_size", 1000)),
            data_path=str(raw.get("data_path", DATA_PATH)),
            video_path=raw.get("video_path"),
            features=MappingProxyType({k: FeatureInfo.from_json(v) for k, v in raw["features"].items()}),
        )

    def _read_stats(self) -> dict[str, FeatureStats]:
        path = self.root / "meta" / "stats.json"
        if not path.is_file():
            return {}
        out = {}
        raw = _read_json(path)
        if not isinstance(raw, dict):
            raise DatasetError(path, f"expected a JSON object, got {type(raw).__name__}")
        for name, s in raw.items():
            if not all(k in s for k in ("mean", "std", "min", "max")):
                continue
            count = s.get("count", [0])
            out[name] = FeatureStats(
                mean=np.asarray(s["mean"], np.float64),
                std=np.asarray(s["std"], np.float64),
                min=np.asarray(s["min"], np.float64),
                max=np.asarray(s["max"], np.float64),
                count=int(np.asarray(count).ravel()[0]) if np.size(count) else 0,
            )
        return out

    def _read_episodes(self) -> tuple[EpisodeRecord, ...]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{self.root}/meta/episodes has no parquet files")
        rows: list[dict[str, object]] = []
        for f in files:
            table = _read_parquet(f)
            missing = [c for c in _EPISODE_COLUMNS if c not in table.column_names]
            if missing:
                raise DatasetError(f, f"no {', '.join(missing)} column")
            rows.extend(table.to_pylist())
        video_keys = [k for k, f in self.info.features.items() if f.dtype == "video"]
        records = []
        for r in sorted(rows, key=lambda r: int(r["episode_index"])):  # type: ignore[call-overload]
            tasks = r.get("tasks") or []
            videos = {}
            for key in video_keys:
                cols = [
                    f"videos/{key}/{c}"
                    for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
                ]
                missing = [c for c in cols if r.get(c) is None]
                if missing:
                    raise ValueError(
                        f"{self.root}: episode {r['episode_index']} has no {', '.join(missing)} in meta/episodes"
                    )
                videos[key] = VideoSegment(
                    chunk_index=int(r[cols[0]]),  # type: ignore[call-overload]
                    file_index=int(r[cols[1]]),  # type: ignore[call-overload]
                    from_timestamp=float(r[cols[2]]),  # type: ignore[arg-type]
                    to_timestamp=float(r[cols[3]]),  # type: ignore[arg-type]
                )
            records.append(
                EpisodeRecord(
                    episode_index=int(r["episode_index"]),  # type: ignore[call-overload]
                    tasks=tuple(str(t) for t in tasks),  # type: ignore[attr-defined]
                    length=int(r["length"]),  # type: ignore[call-overload]
                    data_chunk_index=int(r["data/chunk_index"]),  # type: ignore[call-overload]
                    data_file_index=int(r["data/file_index"]),  # type: ignore[call-overload]
                    dataset_from_index=int(r["dataset_from_index"]),  # type: ignore[call-overload]
                    dataset_to_index=int(r["dataset_to_index"]),  # type: ignore[call-overload]
                    success=None if r.get("success") is None else bool(r["success"]),
                    metadata=EpisodeMetadata(
                        seed=_optional_int(r.get("seed")),
                        perturbation=None if r.get("perturbation") is None else str(r["perturbation"]),
                        perturbed_at_step=_optional_int(r.get("perturbed_at_step")),
                    ),
                    videos=MappingProxyType(videos),
                )
            )
        if [r.episode_index for r in records] != list(range(len(records))):
            raise ValueError(f"{self.root}: episode indices are not 0..N-1")
        return tuple(records)

    @property
    def num_episodes(self) -> int:
        return len(self._records)

    def __len__(self) -> int:
        return self.num_episodes

    def record(self, index: int) -> EpisodeRecord:
        """The metadata row of episode ``index``."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"episode {index} out of range 0..{self.num_episodes - 1}")
        return self._records[index]

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(
            k[len(IMAGE_PREFIX) :] for k, f in self.info.features.items() if k.startswith(IMAGE_PREFIX)
        )

    def _data_table(self, rec: EpisodeRecord) -> pa.Table:
        path = self.root / self.info.data_path.format(
            chunk_index=rec.data_chunk_index, file_index=rec.data_file_index
        )
        if self._cache is None or self._cache[0] != path:
            table = _read_parquet(path)
            needed = ["episode_index", "frame_index", "task_index"]
            needed += [
                k for k, f in self.info.features.items() if f.dtype != "video" and k in _FRAME_FEATURES
            ]
            needed += [
                k for k, f in self.info.features.items() if k.startswith(IMAGE_PREFIX) and f.dtype != "video"
            ]
            missing = [c for c in dict.fromkeys(needed) if c not in table.column_names]
            if missing:
                cols = ", ".join(repr(c) for c in missing)
                raise DatasetError(path, f"no {cols} column (meta/info.json lists it as a feature)")
            self._cache = (path, table)
        return self._cache[1]

    def _video_frames(self, rec: EpisodeRecord, key: str, feature: FeatureInfo) -> npt.NDArray[np.uint8]:
        if not self.info.video_path:
            raise ValueError(f"{self.root}: {key} is a video feature but info.json has no video_path")
        seg = rec.videos[key]
        path = self.root / self.info.video_path.format(
            video_key=key, chunk_index=seg.chunk_index, file_index=seg.file_index
        )
        return _decode_video(path, seg, self.info.fps, rec.length, feature.shape, key)

    def episode(self, index: int) -> Episode:
        """Episode ``index`` as typed arrays (images and videos decoded to (T, H, W, 3) uint8 RGB)."""
        rec = self.record(index)
        table = self._data_table(rec)
        rows = table.filter(pc.equal(table["episode_index"], rec.episode_index))
        if rows.num_rows != rec.length:
            data_path = self._cache[0] if self._cache is not None else self.root
            raise DatasetError(
                data_path, f"episode {index}: {rows.num_rows} rows, meta/episodes says {rec.length}"
            )
        order = np.argsort(rows["frame_index"].to_numpy())
        if not np.array_equal(order, np.arange(len(order))):
            rows = rows.take(pa.array(order))
        feats = self.info.features
        for required in (STATE, ACTION):
            if required not in feats:
                raise DatasetError(self.root / "meta" / "info.json", f"no {required!r} feature")
        images = {}
        for key, f in feats.items():
            if not key.startswith(IMAGE_PREFIX):
                continue
            if f.dtype == "video":
                images[key[len(IMAGE_PREFIX) :]] = self._video_frames(rec, key, f)
            else:
                images[key[len(IMAGE_PREFIX) :]] = _decode_images(rows[key])
        return Episode(
            index=rec.episode_index,
            task=rec.tasks[0] if rec.tasks else self.tasks[int(rows["task_index"][0].as_py())],
            fps=self.info.fps,
            states=_to_numpy_matrix(rows[STATE], feats[STATE].shape[0]),
            actions=_to_numpy_matrix(rows[ACTION], feats[ACTION].shape[0]),
            environment_states=(
                _to_numpy_matrix(rows[ENV_STATE], feats[ENV_STATE].shape[0]) if ENV_STATE in feats else None
            ),
            images=MappingProxyType(images),
            phases=rows[PHASE].to_numpy().astype(np.int64).reshape(-1) if PHASE in feats else None,
            success=rec.success,
        )

    def __iter__(self) -> Iterator[Episode]:
        for i in range(self.num_episodes):
            yield self.episode(i)


def read_dataset(root: str | os.PathLike[str]) -> LeRobotDataset:
    """Open a LeRobot v3.0 dataset directory."""
    return LeRobotDataset(root)
