"""Slot timestamps: where in each demonstration the recovery checkpoints are.

Three sources, one value (``SlotAnnotations``, frame indices per episode):
(a) a manual annotation file per dataset (JSON, ``load_annotations`` / ``SlotAnnotations.save``);
(b) a heuristic from recorded signals: gripper close/open events and subtask phase transitions
    (``heuristic_slots``);
(c) a VLM behind an OpenAI-compatible chat-completions endpoint, shown sampled frames
    (``VlmKeyframeClient``). Never needed by tests or the default path; request building and
    answer parsing are pure functions and tested.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import re
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from rewind.data.episode import Episode

ANNOTATIONS_FORMAT = "rewind.keyframes/1"


@dataclass(frozen=True, slots=True)
class SlotAnnotations:
    """Slot timestamps for a dataset.

    slot_names: S names in task order.
    frames: episode index -> S non-decreasing frame indices (one per slot).
    source: "manual", "heuristic" or "vlm".
    """

    slot_names: tuple[str, ...]
    frames: Mapping[int, tuple[int, ...]] = field(default_factory=lambda: MappingProxyType({}))
    source: str = "manual"

    def __post_init__(self) -> None:
        names = tuple(self.slot_names)
        if not names or len(set(names)) != len(names) or any(not n for n in names):
            raise ValueError(f"slot_names must be distinct non-empty strings, got {names!r}")
        frozen: dict[int, tuple[int, ...]] = {}
        for ep, fr in self.frames.items():
            f = tuple(int(x) for x in fr)
            if len(f) != len(names):
                raise ValueError(f"episode {ep}: {len(f)} timestamps for {len(names)} slots")
            if any(x < 0 for x in f) or any(b < a for a, b in itertools.pairwise(f)):
                raise ValueError(f"episode {ep}: timestamps must be non-negative and non-decreasing, got {f}")
            frozen[int(ep)] = f
        object.__setattr__(self, "slot_names", names)
        object.__setattr__(self, "frames", MappingProxyType(frozen))
        if self.source not in ("manual", "heuristic", "vlm"):
            raise ValueError(f"source must be manual, heuristic or vlm, got {self.source!r}")

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": ANNOTATIONS_FORMAT,
                "source": self.source,
                "slot_names": list(self.slot_names),
                "episodes": {str(k): list(v) for k, v in sorted(self.frames.items())},
            },
            indent=1,
        )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")


def load_annotations(path: str | Path) -> SlotAnnotations:
    """Read a manual annotation file::

    {"format": "rewind.keyframes/1", "source": "manual", "slot_names": ["grasp", "lift"],
     "episodes": {"0": [41, 97], "1": [38, 102]}}
    """
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != ANNOTATIONS_FORMAT:
        raise ValueError(f"{path}: not a {ANNOTATIONS_FORMAT} document")
    try:
        episodes = doc["episodes"]
        if not isinstance(episodes, dict):
            raise TypeError("episodes must be an object")
        return SlotAnnotations(
            slot_names=tuple(str(n) for n in doc["slot_names"]),
            frames={int(k): tuple(int(x) for x in v) for k, v in episodes.items()},
            source=str(doc.get("source", "manual")),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: malformed annotations: {exc!r}") from exc


# --- (b) heuristic --------------------------------------------------------------------------
def gripper_events(
    gripper: npt.ArrayLike, settle_frames: int = 5, min_range: float = 1e-3
) -> list[tuple[int, str]]:
    """Close and open events of a gripper signal (T,), with hysteresis, as (frame, "close"|"open").

    The frame reported is ``settle_frames`` after the crossing (just after the grasp closes),
    clipped to the episode. Thresholds sit at 30% / 70% of the signal's range, so sensor noise
    around one level does not produce events; a signal with less range than ``min_range`` has none.
    """
    g = np.asarray(gripper, dtype=np.float64)
    if g.ndim != 1:
        raise ValueError(f"gripper signal must be (T,), got {g.shape}")
    lo, hi = float(g.min(initial=0.0)), float(g.max(initial=0.0))
    if g.size == 0 or hi - lo < min_range:
        return []
    low, high = lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo)
    closed = g[0] < low
    events = []
    for t in range(1, g.size):
        if not closed and g[t] < low:
            closed = True
            events.append((min(t + settle_frames, g.size - 1), "close"))
        elif closed and g[t] > high:
            closed = False
            events.append((min(t + settle_frames, g.size - 1), "open"))
    return events


def phase_transitions(phases: npt.ArrayLike) -> list[int]:
    """Frames where a recorded subtask phase label changes (unknown labels, -1, are skipped)."""
    p = np.asarray(phases, dtype=np.int64)
    known = np.flatnonzero(p >= 0)
    return [int(known[i]) for i in range(1, known.size) if p[known[i]] != p[known[i - 1]]]


def heuristic_slots(
    episode: Episode,
    n_slots: int,
    gripper_dim: int | None = 6,
    settle_frames: int = 5,
) -> tuple[int, ...] | None:
    """Slot frames for one episode: phase transitions when recorded, else gripper events.

    Returns the first ``n_slots`` candidates in time order, or None if the episode has fewer
    (such an episode is then left out of the database rather than padded with guesses).
    """
    if n_slots < 1:
        raise ValueError(f"n_slots must be >= 1, got {n_slots}")
    candidates: list[int] = []
    if episode.phases is not None:
        candidates = [min(t + settle_frames, episode.length - 1) for t in phase_transitions(episode.phases)]
    if len(candidates) < n_slots and gripper_dim is not None:
        if not 0 <= gripper_dim < episode.actions.shape[1]:
            raise ValueError(f"gripper_dim {gripper_dim} out of range for actions {episode.actions.shape}")
        candidates = [t for t, _ in gripper_events(episode.actions[:, gripper_dim], settle_frames)]
    if len(candidates) < n_slots:
        return None
    return tuple(sorted(candidates)[:n_slots])


def heuristic_annotations(
    episodes: Sequence[Episode],
    slot_names: Sequence[str],
    gripper_dim: int | None = 6,
    settle_frames: int = 5,
) -> tuple[SlotAnnotations, tuple[int, ...]]:
    """Annotations for every episode the heuristic can label, and the indices it could not."""
    frames: dict[int, tuple[int, ...]] = {}
    missing = []
    for ep in episodes:
        f = heuristic_slots(ep, len(slot_names), gripper_dim, settle_frames)
        if f is None:
            missing.append(ep.index)
        else:
            frames[ep.index] = f
    return SlotAnnotations(tuple(slot_names), frames, "heuristic"), tuple(missing)


def recovery_slots(
    episode: Episode,
    gripper_dims: Sequence[int] = (6,),
    lead_frames: int = 15,
    settle_frames: int = 5,
) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """Slots that make valid respawn targets as well as progress markers, from gripper events.

    For every close event of every gripper: ``pre_grasp`` (``lead_frames`` before the gripper
    starts to close: the arm at the object with the gripper still open, a state any placement of
    the object is compatible with) and ``grasped`` (just after it closed); for every open event:
    ``released`` (just after it opened). Names carry the event's ordinal per gripper and, with
    several grippers, the gripper's index: ``pre_grasp_1``, ``g1_released_2``. Returns the names
    and frames in time order (ties: the order above).
    """
    if lead_frames < 0 or settle_frames < 0:
        raise ValueError("lead_frames and settle_frames must be >= 0")
    found: list[tuple[int, int, str]] = []
    for g, dim in enumerate(gripper_dims):
        if not 0 <= dim < episode.actions.shape[1]:
            raise ValueError(f"gripper_dim {dim} out of range for actions {episode.actions.shape}")
        prefix = f"g{g}_" if len(gripper_dims) > 1 else ""
        closes = opens = 0
        for frame, kind in gripper_events(episode.actions[:, dim], settle_frames):
            if kind == "close":
                closes += 1
                crossing = frame - settle_frames
                found.append((max(0, crossing - lead_frames), 0, f"{prefix}pre_grasp_{closes}"))
                found.append((frame, 1, f"{prefix}grasped_{closes}"))
            else:
                opens += 1
                found.append((frame, 2, f"{prefix}released_{opens}"))
    found.sort()
    return tuple(n for _, _, n in found), tuple(f for f, _, _ in found)


def recovery_annotations(
    episodes: Sequence[Episode],
    gripper_dims: Sequence[int] = (6,),
    lead_frames: int = 15,
    settle_frames: int = 5,
) -> tuple[SlotAnnotations, tuple[int, ...]]:
    """`recovery_slots` for every episode; episodes whose slot names differ from the most common
    sequence are left out (returned as the second value)."""
    per: dict[int, tuple[tuple[str, ...], tuple[int, ...]]] = {
        e.index: recovery_slots(e, gripper_dims, lead_frames, settle_frames) for e in episodes
    }
    counts: dict[tuple[str, ...], int] = {}
    for names, _ in per.values():
        if names:
            counts[names] = counts.get(names, 0) + 1
    if not counts:
        raise ValueError("no gripper events in any episode: recovery keyframes need a gripper signal")
    common = max(counts, key=lambda k: (counts[k], len(k)))
    frames = {i: f for i, (n, f) in per.items() if n == common}
    missing = tuple(i for i, (n, _) in per.items() if n != common)
    return SlotAnnotations(common, frames, "heuristic"), missing


# --- (c) VLM ----------------------------------------------------------------------------------
PROMPT = (
    "You are shown {n} frames of a robot manipulation demonstration{task}, each labelled with its "
    "frame index. Choose exactly {k} frames at which the robot is in an unambiguous, "
    "task-consistent intermediate state that is safe to return to, for instance immediately after a "
    "grasp closes or at the transition between sub-goals{hints}. The frames must be in time order. "
    'Answer with JSON only: {{"timestamps": [<frame index>, ...]}} using {k} of the labelled frame indices.'
)


def encode_png(image: npt.NDArray[np.uint8]) -> str:
    """(H, W, 3) uint8 RGB -> base64 PNG (needs Pillow: the sim/services extras)."""
    from PIL import Image  # imported here: Pillow is optional for the core

    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def build_request(
    model: str,
    frames_png_b64: Sequence[str],
    frame_indices: Sequence[int],
    n_slots: int,
    task: str = "",
    slot_hints: Sequence[str] = (),
) -> dict[str, object]:
    """The chat-completions JSON body: one text prompt, then each frame's label and image."""
    if len(frames_png_b64) != len(frame_indices) or not frame_indices:
        raise ValueError("need one frame index per frame, and at least one frame")
    if n_slots < 1 or n_slots > len(frame_indices):
        raise ValueError(f"n_slots must be in [1, {len(frame_indices)}], got {n_slots}")
    hints = f" (in order: {', '.join(slot_hints)})" if slot_hints else ""
    text = PROMPT.format(
        n=len(frame_indices), task=f' of the task "{task}"' if task else "", k=n_slots, hints=hints
    )
    content: list[dict[str, object]] = [{"type": "text", "text": text}]
    for idx, b64 in zip(frame_indices, frames_png_b64, strict=True):
        content.append({"type": "text", "text": f"frame {int(idx)}:"})
        content.append({"type": "image_url", "image_url": {"url": f"data:image/png;base64,{b64}"}})
    return {"model": model, "temperature": 0, "messages": [{"role": "user", "content": content}]}


_JSON_OBJECT = re.compile(r"\{.*\}", re.DOTALL)


def parse_answer(text: str, n_slots: int, frame_indices: Sequence[int]) -> tuple[int, ...]:
    """Validate the model's answer: a JSON object (possibly in a code fence) with ``n_slots``
    non-decreasing integer timestamps, each one of the frame indices it was shown."""
    m = _JSON_OBJECT.search(text)
    if m is None:
        raise ValueError(f"VLM answer has no JSON object: {text[:200]!r}")
    try:
        doc = json.loads(m.group(0))
    except json.JSONDecodeError as exc:
        raise ValueError(f"VLM answer is not valid JSON: {exc}") from exc
    ts = doc.get("timestamps") if isinstance(doc, dict) else None
    if not isinstance(ts, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in ts):
        raise ValueError(f"VLM answer needs an integer list 'timestamps', got {ts!r}")
    if len(ts) != n_slots:
        raise ValueError(f"VLM returned {len(ts)} timestamps, expected {n_slots}")
    shown = {int(i) for i in frame_indices}
    if any(x not in shown for x in ts):
        raise ValueError(f"VLM timestamps {ts} are not all among the frames shown")
    if any(b < a for a, b in itertools.pairwise(ts)):
        raise ValueError(f"VLM timestamps {ts} are not in time order")
    return tuple(ts)


def sample_frames(length: int, count: int) -> list[int]:
    """``count`` evenly spaced frame indices over an episode of ``length`` frames."""
    if length < 1 or count < 1:
        raise ValueError("length and count must be >= 1")
    return sorted({round(x) for x in np.linspace(0, length - 1, min(count, length))})


@dataclass(frozen=True, slots=True)
class VlmKeyframeClient:
    """An OpenAI-compatible chat-completions endpoint (URL, model and key configurable).

    url: full endpoint, e.g. ``https://api.openai.com/v1/chat/completions``.
    """

    url: str
    model: str
    api_key: str = field(default="", repr=False)
    timeout_s: float = 60.0
    n_frames: int = 24

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"url must be http(s), got {self.url!r}")
        if self.timeout_s <= 0 or self.n_frames < 1:
            raise ValueError("timeout_s must be > 0 and n_frames >= 1")

    def slots_for(
        self, images: npt.NDArray[np.uint8], n_slots: int, task: str = "", slot_hints: Sequence[str] = ()
    ) -> tuple[int, ...]:
        """Ask for ``n_slots`` recovery frames of one episode's (T, H, W, 3) camera stream."""
        if images.ndim != 4:
            raise ValueError(f"images must be (T, H, W, 3), got {images.shape}")
        idx = sample_frames(images.shape[0], self.n_frames)
        body = build_request(self.model, [encode_png(images[i]) for i in idx], idx, n_slots, task, slot_hints)
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(self.url, data=json.dumps(body).encode(), headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
            reply = json.loads(resp.read().decode("utf-8"))
        try:
            text = reply["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError) as exc:
            raise ValueError(f"unexpected chat-completions reply: {str(reply)[:200]}") from exc
        return parse_answer(str(text), n_slots, idx)
