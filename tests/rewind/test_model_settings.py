"""A model's own safeguard settings (``safeguard.json``, rewind.model_settings): they load,
apply on top of a config, refuse what a session would refuse, and the shipped files are valid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rewind.model_settings import FILENAME, ModelSettings
from rewind.safeguard import RespawnTarget, SafeguardConfig

ARTIFACTS = Path("rewind/artifacts")


def _doc(**kw: object) -> dict[str, object]:
    return {"format": "rewind.safeguard_settings/1", "overrides": {"respawn_target": "ladder"}, **kw}


def test_settings_apply_on_top_of_a_config_and_round_trip(tmp_path: Path) -> None:
    s = ModelSettings.from_dict(_doc(overrides={"respawn_target": "ladder", "scene_match_m": 0.035},
                                     scene_frame="objects", why="w", command="c"))  # fmt: skip
    config = s.apply(SafeguardConfig(control_hz=20.0))
    assert config.respawn_target is RespawnTarget.LADDER
    assert config.scene_match_m == 0.035
    assert config.control_hz == 20.0  # the base's own values stay
    s.save(tmp_path / FILENAME)
    assert ModelSettings.of_model(tmp_path) == s
    assert ModelSettings.of_model(tmp_path / "elsewhere") is None  # a model without a file


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"overrides": {}}, "not a rewind.safeguard_settings/1"),
        (_doc(overrides={"no_such_setting": 1}), "unknown safeguard setting"),
        (_doc(overrides={"scene_match_m": -1}), "scene_match_m"),
        (_doc(overrides={"respawn_target": "ladder"}, scene_frame="objects"), "without scene_match_m"),
        (_doc(overrides={"scene_match_m": 0.03}, scene_frame="camera"), "scene_frame"),
        (_doc(extra=1), "unknown key"),
        (_doc(overrides={"max_respawns": [3]}), "strings, numbers or booleans"),
    ],
)
def test_a_malformed_file_is_refused_naming_it(tmp_path: Path, doc: dict[str, object], message: str) -> None:
    p = tmp_path / FILENAME
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message) as err:
        ModelSettings.load(p)
    assert str(p) in str(err.value)


def test_settings_pinned_to_a_policy_refuse_another() -> None:
    s = ModelSettings.from_dict(_doc(policy_digest="ab" * 32))
    s.check_policy("ab" * 32)
    with pytest.raises(ValueError, match="chosen for policy abababababab, not cdcdcdcdcdcd"):
        s.check_policy("cd" * 32)
    ModelSettings.from_dict(_doc()).check_policy("cd" * 32)  # unpinned: any policy
    assert ModelSettings.from_dict(s.to_dict()) == s


def test_every_shipped_settings_file_loads_and_pins_its_own_model() -> None:
    files = sorted(ARTIFACTS.glob(f"*/*/{FILENAME}"))
    for f in files:
        s = ModelSettings.load(f)
        digest = json.loads((f.parent / "manifest.json").read_text())["digest"]
        assert s.policy_digest == digest, f
        assert s.why, f  # the measurement
        assert s.command, f  # and the command that made it
    assert ARTIFACTS / "drawer" / "act" / FILENAME in files
