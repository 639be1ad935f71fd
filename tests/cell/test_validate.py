"""The one config validator: sections check themselves on construction, from code as from YAML."""

import pytest

from calibration.config import CalibrationConfig
from cell.core.errors import ConfigError
from cell.core.validate import from_data
from cell.robot.config import RobotConfig
from tasks.config import TaskConfig


def test_a_section_built_in_code_names_the_field_and_its_bounds():
    """RobotConfig(speed_scale=5.0) raises ConfigError naming robot.speed_scale and (0, 1]."""
    with pytest.raises(ConfigError, match=r"robot\.speed_scale: expected a value > 0\.0 and <= 1\.0, found 5\.0"):
        RobotConfig(speed_scale=5.0)


def test_nested_sections_and_cross_field_rules_are_checked_too():
    """A nested section's field and a section's own cross-field rule fail on construction."""
    with pytest.raises(ConfigError, match=r"task\.retries\.attempts"):
        from_data(TaskConfig, {"retries": {"attempts": 0}}, "cell.yaml", "task")
    with pytest.raises(ConfigError, match=r"min_views"):
        CalibrationConfig(poses=4, min_views=8)


def test_values_are_normalised_on_the_way_in():
    """Lists become tuples and integers floats where the field says so."""
    r = RobotConfig(home_deg=[0, 0, 0, 0, 0, 0])
    assert r.home_deg == (0.0,) * 6 and isinstance(r.home_deg[0], float)
