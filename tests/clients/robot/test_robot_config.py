"""The robot config file: YAML and JSON, validated, with clear errors."""

import json

import pytest

from clients.robot.cameras import CameraError, OpenCVCamera
from clients.robot.config import CameraConfig, ConfigError, load_config

YAML = """
robot_id: piper-bimanual-01
arms:
  - {name: left, channel: can_left}
  - {name: right, channel: can_right, interface: slcan, bitrate: 1000000, bus_options: {tty_baudrate: 115200}}
control: {rate_hz: 30, decision_deadline_ms: 25, feedback_timeout_ms: 100}
safeguard: {target: "dns:///safeguard:50052", checkpoint_db: cube_transfer, calibration: cube_transfer@production}
"""


def test_yaml_and_json_configs_load(tmp_path):
    y = tmp_path / "robot.yaml"
    y.write_text(YAML)
    cfg = load_config(y)
    assert [a.name for a in cfg.arms] == ["left", "right"]
    assert (cfg.arms[0].interface, cfg.arms[0].bitrate) == ("socketcan", 1_000_000)
    assert cfg.arms[1].bus_options == {"tty_baudrate": 115200}
    assert cfg.control.period_s == pytest.approx(1 / 30)
    assert cfg.safeguard.mode == "guard"
    j = tmp_path / "robot.json"
    j.write_text(json.dumps({"robot_id": "r", "arms": [{"name": "arm", "channel": "can0"}]}))
    assert load_config(j).arms[0].channel == "can0"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("robot_id: r\narms: []\n", "non-empty list"),
        ("robot_id: r\narms: [{name: a, channel: can0, bitrat: 5}]\n", "unknown key"),
        ("robot_id: r\narms: [{name: a, channel: can0}, {name: b, channel: can0}]\n", "own CAN channel"),
        ("robot_id: r\narms: [{name: a, channel: can0, interface: carrier_pigeon}]\n", "interface"),
        (
            "robot_id: r\narms: [{name: a, channel: can0}]\ncontrol: {decision_deadline_ms: 40}\n",
            "one period",
        ),
        ("robot_id: r\narms: [{name: a, channel: can0}]\nsafeguard: {mode: yolo}\n", "mode"),
        ("robot_id: r\narms: [{name: a, channel: can0, speed_percent: 0}]\n", "speed_percent"),
        ("robot_id: r\narms: [{name: a}]\n", "channel"),
        ("arms: [{", "invalid YAML"),
    ],
)
def test_bad_configs_are_clear_errors(tmp_path, text, match):
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(path)


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")
    toml = tmp_path / "robot.toml"
    toml.write_text("")
    with pytest.raises(ConfigError, match=r"\.yaml, \.yml or \.json"):
        load_config(toml)


def test_token_comes_from_the_named_environment_variable(tmp_path, monkeypatch):
    path = tmp_path / "robot.json"
    path.write_text(
        json.dumps(
            {"robot_id": "r", "arms": [{"name": "a", "channel": "c"}], "safeguard": {"token_env": "MY_TOKEN"}}
        )
    )
    monkeypatch.setenv("MY_TOKEN", "t0k")
    assert load_config(path).safeguard.token() == "t0k"
    monkeypatch.delenv("MY_TOKEN")
    assert load_config(path).safeguard.token() is None


def test_cameras_without_opencv_are_a_clear_error():
    # OpenCV is deliberately not a dependency; cameras are optional.
    try:
        import cv2  # noqa: F401
    except ImportError:
        with pytest.raises(CameraError, match="opencv-python-headless"):
            OpenCVCamera(CameraConfig(name="cam_high"))
    else:
        pytest.skip("OpenCV is installed here; the missing-OpenCV error cannot be shown")


def test_cli_reports_a_bad_config_and_exits_2(tmp_path, caplog):
    from clients.robot.__main__ import main

    path = tmp_path / "robot.json"
    path.write_text(json.dumps({"robot_id": "r", "arms": []}))
    assert main(["--config", str(path)]) == 2
    assert "non-empty list" in caplog.text
    with pytest.raises(ConfigError, match="non-empty list"):
        main(["--config", str(path), "--debug"])  # the traceback, on request


def test_the_example_in_docs_robot_md_is_a_valid_config():
    import re
    from pathlib import Path

    import yaml

    from clients.robot.config import config_from_mapping

    doc = (Path(__file__).resolve().parents[3] / "docs" / "robot.md").read_text()
    (block,) = [b for b in re.findall(r"```yaml\n(.*?)```", doc, re.S) if "robot_id" in b]
    cfg = config_from_mapping(yaml.safe_load(block))
    assert [a.name for a in cfg.arms] == ["left", "right"]
    assert cfg.cameras[0].name == "cam_high"
    assert cfg.objects is not None
    assert (cfg.objects.address, cfg.objects.names) == (("127.0.0.1", 5600), ("cube_x", "cube_y", "cube_z"))


def _settings(path, **fields):
    from rewind.model_settings import ModelSettings

    ModelSettings(**fields).save(path)
    return path


def test_a_models_settings_and_overrides_open_the_session(tmp_path):
    (tmp_path / "models").mkdir()
    _settings(
        tmp_path / "models" / "safeguard.json", overrides={"respawn_target": "ladder", "peak_gap_s": 2.0}
    )
    path = tmp_path / "robot.yaml"
    path.write_text(
        "robot_id: r\narms: [{name: a, channel: can0}]\n"
        "safeguard: {settings: models/safeguard.json, overrides: {peak_gap_s: 0.5, preset: default}}\n"
    )
    sg = load_config(path).safeguard  # the settings path is taken from the file's folder
    assert sg.model_settings is not None
    # The file's overrides first, the config's own after them (they win on a shared key).
    assert sg.config_overrides == (("respawn_target", "ladder"), ("peak_gap_s", 0.5), ("preset", "default"))
    assert (
        load_config(
            _write(tmp_path, "robot_id: r\narms: [{name: a, channel: can0}]\n")
        ).safeguard.config_overrides
        == ()
    )


def _write(tmp_path, text, name="plain.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("safeguard", "match"),
    [
        ("{overrides: [peak_gap_s]}", "overrides must be a mapping"),
        (
            "{overrides: {peak_gap_s: [1, 2]}}",
            r"overrides\.peak_gap_s: a value must be a string, number or boolean",
        ),
        ("{overrides: {peak_gap_s: .nan}}", "must be finite"),
        ("{settings: missing.json}", r"safeguard\.settings: .*missing\.json"),
        ("{settings: scene.json}", "needs a scene each step"),
        ("{model_settings: x}", "unknown key"),
    ],
)
def test_bad_safeguard_settings_are_clear_errors(tmp_path, safeguard, match):
    _settings(
        tmp_path / "scene.json",
        overrides={"respawn_target": "ladder", "scene_match_m": 0.035},
        scene_frame="objects",
    )
    path = _write(tmp_path, f"robot_id: r\narms: [{{name: a, channel: can0}}]\nsafeguard: {safeguard}\n")
    with pytest.raises(ConfigError, match=match):
        load_config(path)
