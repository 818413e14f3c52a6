"""Shared fixtures: the real nominal policy and instrumented G1 model, built once per session.

Nothing here is mocked: every test runs MuJoCo on the compiled Menagerie G1 with the
policy's PD actuators, sensors and trip slots (falldata.sim.robot.build_robot).
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from falldata.sim.factors.base import EnvContext
from falldata.contracts.walking import NominalPolicy
from falldata.sim.robot import RobotModel, build_robot
from falldata.sim.simulator import reset_pose


def pytest_collection_modifyitems(config, items):
    """Every test not marked `unit` is `integration` (see pyproject's markers)."""
    for item in items:
        if item.get_closest_marker("unit") is None:
            item.add_marker(pytest.mark.integration)


@pytest.fixture(scope="session")
def policy() -> NominalPolicy:
    return NominalPolicy()


@pytest.fixture(scope="session")
def robot(policy) -> RobotModel:
    # With the touch sensors that the protective rollouts measure damage by (sensors change no
    # physics: generation tests get the same numbers as the default build's).
    return build_robot(policy.contract, touch_sensors=True)


@pytest.fixture(scope="session")
def default_q(policy) -> np.ndarray:
    return policy.contract.default_joint_pos.copy()


def fresh_copy(robot: RobotModel) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """An editable copy of the pristine model, with its own data (factors edit the model)."""
    model = copy.deepcopy(robot.model)
    return model, mujoco.MjData(model)


def standing(robot: RobotModel, default_q: np.ndarray, yaw_rad: float = 0.0, height_m: float = 0.78,
             settle_steps: int = 0) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Default pose at `height_m`/`yaw_rad`; optionally `settle_steps` sim steps of PD holding it.

    PD alone does not balance the robot for long (it tips over after ~1.5 s), so keep
    settle_steps short (60 steps = 0.3 s gives both feet flat on the ground).
    """
    model, data = fresh_copy(robot)
    reset_pose(robot, model, data, default_q, height_m, yaw_rad)
    for _ in range(settle_steps):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    return model, data


def context(robot: RobotModel, model, data, command=(0.0, 0.0, 0.0), seed: int = 0) -> EnvContext:
    return EnvContext(robot, model, data, np.random.default_rng(seed), np.asarray(command, dtype=np.float64))


def body_velocity_world(model, data, body_id: int) -> np.ndarray:
    """[angular(3), linear(3)] velocity of the body frame origin, world frame (needs mj_forward)."""
    out = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, body_id, out, 0)
    return out


@pytest.fixture
def helpers():
    """The module-level helpers, as a fixture so test files need no import path tricks."""
    class H:
        pass

    h = H()
    h.fresh_copy = fresh_copy
    h.standing = standing
    h.context = context
    h.body_velocity_world = body_velocity_world
    return h


@pytest.fixture(scope="session")
def trained_small(tmp_path_factory):
    """A small generated dataset with falls, labelled, and a briefly trained predictor run on it.

    (dataset_dir, run_dir). Two epochs give a weak but real predictor: tests that need
    detections use low thresholds.
    """
    from falldata.generate import generate_dataset
    from falldata.labels import label_dataset
    from predictor.train import train_predictor

    root = tmp_path_factory.mktemp("trained_small")
    dataset = root / "ds"
    generate_dataset(dataset, episodes=12, seed=5, workers=2, episodes_per_shard=6, progress=False)
    label_dataset(dataset)
    run = root / "run"
    train_predictor(dataset, run, epochs=2, batch_size=64)
    return dataset, run
