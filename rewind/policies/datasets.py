"""Training data for `rewind train`: episodes plus the names a checkpoint records.

Episodes come from a LeRobot v3 dataset through `rewind.data.lerobot.read_dataset`; the state
and action names come from its feature names, the control rate from its fps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rewind.data.episode import Episode
from rewind.policies.base import CameraSpec
from rewind.policies.checkpoint import PolicyMetadata


@dataclass(frozen=True, slots=True)
class TrainingData:
    """episodes: all episodes (the trainer splits off validation); cameras: those selected."""

    episodes: list[Episode]
    metadata: PolicyMetadata
    cameras: tuple[CameraSpec, ...]
    environment_state_dim: int
    task: str | None


def _select_cameras(available: dict[str, tuple[int, int]], selection: str) -> tuple[CameraSpec, ...]:
    if selection == "none":
        return ()
    names = (
        sorted(available) if selection == "all" else [s.strip() for s in selection.split(",") if s.strip()]
    )
    missing = [n for n in names if n not in available]
    if missing:
        raise ValueError(f"cameras {missing} are not in the dataset (have {sorted(available)})")
    if not names:
        raise ValueError("no cameras selected")
    return tuple(CameraSpec(n, *available[n]) for n in names)


POSITIONAL = "positional"


def parse_action_names_map(text: str | None) -> dict[str, str] | str | None:
    """``--action-names-map``: None, ``"positional"`` or ``"ACTION=STATE,..."`` -> {action: state}."""
    if text is None:
        return None
    if text.strip() == POSITIONAL:
        return POSITIONAL
    pairs: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        action, sep, state = (x.strip() for x in part.partition("="))
        if not sep or not action or not state:
            raise ValueError(f"--action-names-map: {part!r} is not ACTION=STATE")
        if action in pairs:
            raise ValueError(f"--action-names-map names {action!r} twice")
        pairs[action] = state
    if not pairs:
        raise ValueError("--action-names-map is empty")
    return pairs


def metadata_from_names(
    state_names: tuple[str, ...],
    action_names: tuple[str, ...],
    control_hz: float,
    action_names_map: dict[str, str] | str | None = None,
) -> PolicyMetadata:
    """The position layout: action entry i -> the state entry that holds the same joint's position.

    By name by default (``joint1.pos`` in both, as LeRobot robots and the sim name them);
    ``action_names_map`` ``{action: state}`` pairs override it entry by entry, and ``"positional"``
    maps action i to state i (a dataset whose action and state names differ but whose first
    entries line up, e.g. ``joint_1`` targets and ``joint_1.pos`` readings).
    """
    if action_names_map == POSITIONAL:
        if len(action_names) > len(state_names):
            raise ValueError(
                f"positional --action-names-map: {len(action_names)} actions but only "
                f"{len(state_names)} state entries"
            )
        positions = tuple(range(len(action_names)))
        return PolicyMetadata(state_names, action_names, positions, control_hz)
    pairs = action_names_map if isinstance(action_names_map, dict) else {}
    unknown_a = [a for a in pairs if a not in action_names]
    unknown_s = [s for s in pairs.values() if s not in state_names]
    if unknown_a or unknown_s:
        raise ValueError(
            f"--action-names-map names actions {unknown_a} / state entries {unknown_s} the dataset does not have "
            f"(actions {list(action_names)}, observation.state {list(state_names)})"
        )
    index = {n: i for i, n in enumerate(state_names)}
    target = [pairs.get(n, n) for n in action_names]
    missing = [a for a, t in zip(action_names, target, strict=True) if t not in index]
    if missing:
        raise ValueError(
            f"action entries {missing} have no same-named observation.state entry "
            f"(actions {list(action_names)}, observation.state {list(state_names)}); "
            f"map them with --action-names-map ACTION=STATE,... or --action-names-map positional"
        )
    return PolicyMetadata(state_names, action_names, tuple(index[t] for t in target), control_hz)


def load_training_data(
    path: str | Path,
    *,
    cameras: str = "none",
    task: str | None = None,
    action_names_map: dict[str, str] | str | None = None,
) -> TrainingData:
    """Read every episode of a LeRobot dataset; ``cameras`` is 'none', 'all' or 'a,b'.

    task: the sim task the dataset was recorded in (for closed-loop evaluation), if any.
    action_names_map: how actions map to state positions (`metadata_from_names`).
    """
    from rewind.data.lerobot import read_dataset

    ds = read_dataset(path)
    if ds.num_episodes == 0:
        raise ValueError(f"{path}: dataset has no episodes")
    feats = ds.info.features
    try:
        state_names = feats["observation.state"].names
        action_names = feats["action"].names
    except KeyError as exc:
        raise ValueError(f"{path}: dataset lacks feature {exc}") from exc
    if not state_names or not action_names:
        raise ValueError(f"{path}: observation.state and action need per-entry names")
    try:
        meta = metadata_from_names(tuple(state_names), tuple(action_names), ds.info.fps, action_names_map)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    prefix = "observation.images."
    available = {
        k[len(prefix) :]: (int(f.shape[0]), int(f.shape[1])) for k, f in feats.items() if k.startswith(prefix)
    }
    selected = _select_cameras(available, cameras)
    keep = {c.name for c in selected}
    episodes = []
    for i in range(ds.num_episodes):
        e = ds.episode(i)
        episodes.append(e if len(keep) == len(e.images) else _drop_images(e, keep))
    env = feats.get("observation.environment_state")
    env_dim = int(env.shape[0]) if env is not None else 0
    return TrainingData(episodes, meta, selected, env_dim, task)


def _drop_images(e: Episode, keep: set[str]) -> Episode:
    return Episode(
        index=e.index,
        task=e.task,
        fps=e.fps,
        states=e.states,
        actions=e.actions,
        environment_states=e.environment_states,
        images={k: v for k, v in e.images.items() if k in keep},
        phases=e.phases,
        success=e.success,
    )
