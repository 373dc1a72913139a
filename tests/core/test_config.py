"""Config: the embedded default loads; every kind of mistake is an error naming file, key and line."""
import subprocess
import sys
import textwrap

import pytest

from cellctl.config import ConfigError, load_config, parse_config


def errors_of(text, tmp_path, name="cell.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    return ei.value.messages


def test_embedded_default_is_valid_and_complete():
    cfg = load_config()
    assert cfg.cell.id == "sim1"
    assert cfg.robot.type == "ur_rtde" and cfg.gripper.type == "ur_tool_io"
    assert "overhead" in cfg.cameras
    assert cfg.calibration[0].camera == "overhead"


def test_unknown_key_names_file_path_and_line(tmp_path):
    msgs = errors_of("""
        cell:
          id: a
        robot:
          type: ur_rtde
          hots: 127.0.0.1
        """, tmp_path)
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{tmp_path / 'cell.yaml'}:6: robot.hots")
    assert "unknown key" in msgs[0]


def test_wrong_type_and_out_of_range_reported_together(tmp_path):
    msgs = errors_of("""
        robot:
          type: ur_rtde
          payload_kg: -2
          limits:
            max_speed_l: fast
        """, tmp_path)
    joined = "\n".join(msgs)
    assert ":4: robot.payload_kg" in joined and "greater than or equal to 0" in joined
    assert ":6: robot.limits.max_speed_l" in joined and "'fast'" in joined


def test_unknown_device_type_is_an_error(tmp_path):
    msgs = errors_of("""
        robot:
          type: kuka_rsi
        """, tmp_path)
    assert "robot" in msgs[0] and "kuka_rsi" in msgs[0]


def test_missing_file_and_missing_referenced_file(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "nope.yaml")
    assert "not found" in ei.value.messages[0]
    msgs = errors_of("""
        cameras:
          c1: {type: replay, path: frames}
        """, tmp_path)
    assert "cameras.c1.path" in msgs[0] and "not found" in msgs[0]


def test_bad_yaml_and_bad_transform(tmp_path):
    msgs = errors_of("cell: [unclosed\n", tmp_path)
    assert "not valid YAML" in msgs[0]
    msgs = errors_of("""
        cameras:
          c: {type: replay, path: .}
        calibration:
          - camera: c
            fixed_T_base_camera: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]
        """, tmp_path)
    assert "calibration[0].fixed_T_base_camera" in msgs[0] and "rotation" in msgs[0]


def test_workspace_min_below_max(tmp_path):
    msgs = errors_of("""
        workspace: {min: [0, 0, 0], max: [1, -1, 1]}
        """, tmp_path)
    assert "workspace" in msgs[0] and "min must be below max" in msgs[0]


def test_overrides_apply_before_validation():
    cfg = load_config(None, ["robot.host=127.0.0.9", "bus.listen=[tcp/127.0.0.1:7999]"])
    assert cfg.robot.host == "127.0.0.9" and cfg.bus.listen == ["tcp/127.0.0.1:7999"]
    with pytest.raises(ConfigError):
        load_config(None, ["robot.payload_kg=-1"])


def test_check_config_cli_exit_codes(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("cell: {id: c1}\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: {id: c1, colour: red}\n")
    ok = subprocess.run([sys.executable, "-m", "cellctl", "check-config", str(good)], capture_output=True, text=True)
    assert ok.returncode == 0
    ko = subprocess.run([sys.executable, "-m", "cellctl", "check-config", str(bad)], capture_output=True, text=True)
    assert ko.returncode == 2 and "cell.colour" in ko.stderr and "unknown key" in ko.stderr


def test_dump_config_round_trips():
    out = subprocess.run([sys.executable, "-m", "cellctl", "dump-config"], capture_output=True, text=True, check=True)
    cfg = parse_config(out.stdout)
    assert cfg.cell.id == "sim1" and cfg.sim.enabled
