"""A model's own safeguard settings: ``<model>/safeguard.json`` beside its calibration and DBs.

Some choices are right for one policy and wrong for another, and are made on that policy's tuning
seeds (never its evaluation seeds): the drawer's policy recovers better when the ladder skips a
checkpoint whose scene moved, pick-and-place's does not. The file records such a choice, the
measurement that made it, and the command that measured it:

```json
{
  "format": "rewind.safeguard_settings/1",
  "policy_digest": "2eb53d4b...",
  "overrides": {"respawn_target": "ladder", "scene_match_m": 0.035},
  "scene_frame": "objects",
  "why": "...",
  "command": "python tools/tune_recovery.py ..."
}
```

``policy_digest`` pins the policy the choice was measured on (as a calibration does): a
retrained policy is a new one, whose settings are chosen again on its own tuning seeds.
``overrides`` are `SafeguardConfig` settings, as a session's ``config_overrides`` carries them
on the wire (a service session takes them there: OpenSessionRequest.config_overrides).
``scene_frame`` (optional) says which points of the environment state form the scene a step
passes (`rewind.scene.scene_points`; ``world``, ``fixture`` or ``objects``); a robot
client computes the same points from its object tracker. The product default of `rewind eval
success` is the default `SafeguardConfig` with the model's file applied when it has one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rewind.safeguard import SafeguardConfig

FORMAT = "rewind.safeguard_settings/1"
FILENAME = "safeguard.json"
SCENE_FRAMES = ("world", "fixture", "objects")


@dataclass(frozen=True)
class ModelSettings:
    """What ``safeguard.json`` holds (see the module docstring)."""

    overrides: dict[str, str | float | int | bool] = field(default_factory=dict)
    scene_frame: str | None = None
    why: str = ""
    command: str = ""
    policy_digest: str = ""

    def __post_init__(self) -> None:
        if self.scene_frame is not None and self.scene_frame not in SCENE_FRAMES:
            raise ValueError(f"scene_frame must be one of {SCENE_FRAMES} or absent, got {self.scene_frame!r}")
        config = self.apply(SafeguardConfig())  # unknown or malformed settings raise here
        if self.scene_frame is not None and config.scene_match_m is None:
            raise ValueError("scene_frame without scene_match_m: the scene would never be read")

    def check_policy(self, digest: str) -> None:
        """Refuse settings measured on another policy (ValueError)."""
        if self.policy_digest and self.policy_digest != digest:
            raise ValueError(
                f"these settings were chosen for policy {self.policy_digest[:12]}, not {digest[:12]}"
            )

    def apply(self, base: SafeguardConfig) -> SafeguardConfig:
        """``base`` with the overrides applied."""
        return base.with_overrides(self.overrides)

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"format": FORMAT}
        if self.policy_digest:
            doc["policy_digest"] = self.policy_digest
        doc["overrides"] = dict(self.overrides)
        if self.scene_frame is not None:
            doc["scene_frame"] = self.scene_frame
        doc["why"], doc["command"] = self.why, self.command
        return doc

    @classmethod
    def from_dict(cls, doc: Any) -> ModelSettings:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} document")
        unknown = set(doc) - {"format", "policy_digest", "overrides", "scene_frame", "why", "command"}
        if unknown:
            raise ValueError(f"unknown key(s) {sorted(unknown)}")
        overrides = doc.get("overrides", {})
        if not isinstance(overrides, dict) or not all(
            isinstance(v, str | int | float | bool) for v in overrides.values()
        ):
            raise ValueError("overrides must map setting names to strings, numbers or booleans")
        frame = doc.get("scene_frame")
        if frame is not None and not isinstance(frame, str):
            raise ValueError("scene_frame must be a string")
        return cls(
            dict(overrides), frame, str(doc.get("why", "")), str(doc.get("command", "")),
            str(doc.get("policy_digest", "")),
        )  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> ModelSettings:
        """Read one file; a malformed one raises ValueError naming it."""
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError, ValueError, TypeError) as exc:
            raise ValueError(f"{p}: {exc}") from None

    @classmethod
    def of_model(cls, model_dir: str | Path) -> ModelSettings | None:
        """The model's ``safeguard.json``, None when it has none."""
        p = Path(model_dir) / FILENAME
        return cls.load(p) if p.exists() else None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")
