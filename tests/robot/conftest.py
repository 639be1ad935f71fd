import numpy as np
import pytest

from cell.robot.config import PlanningConfig, RobotConfig, WorkspaceConfig
from cell.robot.model import RobotModel
from cell.robot.motion import MotionPlanner


@pytest.fixture(scope="session")
def robot_cfg() -> RobotConfig:
    return RobotConfig()


@pytest.fixture(scope="session")
def model(robot_cfg) -> RobotModel:
    return RobotModel.from_config(robot_cfg, WorkspaceConfig(), margin_m=0.005)


@pytest.fixture(scope="session")
def planner(model, robot_cfg) -> MotionPlanner:
    return MotionPlanner(model, robot_cfg, PlanningConfig())


def random_free_q(model: RobotModel, rng: np.random.Generator) -> np.ndarray:
    while True:
        q = rng.uniform(model.lower_rad, model.upper_rad)
        if not model.in_collision(q):
            return q
