"""Config loading: typed values, overrides, and one clear line for every kind of bad input."""

from pathlib import Path

import pytest
import yaml

from cell.cli import main
from cell.config import apply_override, load_config, shipped_config_path
from cell.core.errors import ConfigError

REAL = shipped_config_path("aubo-real.yaml")


def _write(tmp_path: Path, data) -> Path:
    p = tmp_path / "cell.yaml"
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def _real_data() -> dict:
    return yaml.safe_load(REAL.read_text())


def test_shipped_real_template_loads_typed():
    """The real-cell template loads into typed dataclasses with the registered driver settings."""
    cfg = load_config(REAL)
    assert cfg.devices["arm"].type == "aubo"
    assert cfg.devices["arm"].settings.port == 30004
    assert cfg.devices["gripper"].type == "ag95"
    assert cfg.robot.speed_scale == pytest.approx(0.2)
    assert len(cfg.robot.home_rad) == 6
    assert cfg.workspace.fixtures[0].name == "tripod"
    assert not cfg.is_sim


def test_override_sets_nested_value():
    """--set key.path=value reaches the typed config, parsed as YAML."""
    cfg = load_config(REAL, ["robot.speed_scale=0.3", "devices.arm.host=127.0.0.1"])
    assert cfg.robot.speed_scale == pytest.approx(0.3)
    assert cfg.devices["arm"].settings.host == "127.0.0.1"


def test_paths_resolve_against_config_folder(tmp_path):
    """Relative calibration paths are relative to the config file, not to the working directory."""
    cfg = load_config(_write(tmp_path, _real_data()))
    assert cfg.calibration_path == tmp_path / "calibration.yaml"


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda d: d["robot"].update(speed_scle=0.3), ["robot.speed_scle", "unknown key", "speed_scale"]),
        (lambda d: d["robot"].update(speed_scale="fast"), ["robot.speed_scale", "a number", "'fast'"]),
        (lambda d: d["robot"].update(speed_scale=1.5), ["robot.speed_scale", "<= 1.0", "1.5"]),
        (lambda d: d["robot"].update(speed_scale=0), ["robot.speed_scale", "> 0.0"]),
        (lambda d: d["robot"].update(home_deg=[0, 0, 0]), ["robot.home_deg", "6 values"]),
        (lambda d: d["robot"].update(home_deg=[0, 0, 200, 0, 0, 0]), ["robot.home_deg[2]", "200"]),
        (lambda d: d["devices"]["arm"].update(type="ur5"), ["devices.arm.type", "aubo", "'ur5'"]),
        (lambda d: d["devices"]["arm"].update(prot=1), ["devices.arm.prot", "unknown key", "port"]),
        (lambda d: d["devices"]["arm"].update(port=70000), ["devices.arm.port", "<= 65535"]),
        (lambda d: d["devices"].pop("camera"), ["devices.camera", "missing"]),
        (lambda d: d["task"].update(scene="crowd"), ["task.scene", "'single'", "'crowd'"]),
        (lambda d: d["workspace"]["fixtures"][0].pop("size_m"), ["workspace.fixtures[0].size_m", "missing"]),
    ],
)
def test_bad_values_name_file_key_expected_and_found(tmp_path, mutate, expected):
    """Each bad value gives one line naming the file, the key, what was expected and what was found."""
    data = _real_data()
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    msg = str(e.value)
    assert "\n" not in msg
    assert str(path) in msg
    for part in expected:
        assert part in msg


def test_yaml_syntax_error_gives_line_and_column(tmp_path):
    """A YAML syntax error names the line and column."""
    path = _write(tmp_path, "robot:\n  speed_scale: [0.3\nplanning: {}\n")
    with pytest.raises(ConfigError, match=r"line \d+, column \d+"):
        load_config(path)


def test_missing_file_is_one_line(tmp_path):
    """A missing config file is named, with how to pass one."""
    with pytest.raises(ConfigError, match=r"config file not found.*--config FILE or --sim"):
        load_config(tmp_path / "nope.yaml")


def test_bad_override_syntax():
    """--set without '=' explains the expected form."""
    with pytest.raises(ConfigError, match=r"key\.path=value"):
        apply_override({}, "robot.speed_scale")


def test_limits_must_be_ordered(tmp_path):
    """A lower joint limit above the upper one is refused with both keys named."""
    data = _real_data()
    data["robot"]["joint_lower_deg"][1] = 100
    data["robot"]["joint_upper_deg"][1] = 90
    with pytest.raises(ConfigError, match=r"joint_lower_deg\[1\].*joint_upper_deg\[1\]"):
        load_config(_write(tmp_path, data))


@pytest.mark.parametrize(
    "argv_tail",
    [
        ["--config", "/nonexistent/cell.yaml"],
        ["--config", str(REAL), "--set", "robot.speed_scale=7"],
        ["--config", str(REAL), "--set", "nonsense"],
    ],
)
def test_cli_config_errors_exit_2_without_traceback(capsys, argv_tail):
    """The CLI turns config errors into one stderr line and exit code 2."""
    code = main(["check", *argv_tail])
    out, err = capsys.readouterr()
    assert code == 2
    assert "Traceback" not in out + err
    lines = [ln for ln in (out + err).splitlines() if "FAIL" in ln or "error" in ln]
    assert len(lines) == 1
