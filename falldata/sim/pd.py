"""The robot's joint PD, as the simulator and every controller drive it.

Each joint has one torque actuator built by falldata.sim.robot.build_robot:
tau = kp * target - kp * q - kd * dq, clipped to its actuatorfrcrange. A controller sets
gains by editing the model's actuator_gainprm / actuator_biasprm (`apply_pd_gains`).
`GainScale` carries a dynamics mismatch's stiffness / damping scales past a change of
controller (falldata.sim.restore.mismatch_gain_scale).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import mujoco
import numpy as np

from falldata.errors import FalldataError
from falldata.sim.robot import RobotModel


@dataclass(frozen=True, eq=False)
class PdCommand:
    """One control step's PD set-point, per joint in the robot's joint order."""

    target_rad: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nms_per_rad: np.ndarray


@dataclass(frozen=True)
class GainScale:
    """Factors on a controller's kp and kd: the episode's dynamics mismatch (1 = none)."""

    stiffness: float = 1.0
    damping: float = 1.0

    @classmethod
    def of_mismatches(cls, params: Iterable[Mapping]) -> "GainScale":
        """The product of dynamics_mismatch factors' `stiffness_scale` / `damping_scale` params
        (several multiply, as their edits of the model's gains do); (1, 1) for none."""
        stiffness, damping = 1.0, 1.0
        for p in params:
            stiffness *= float(p["stiffness_scale"])
            damping *= float(p["damping_scale"])
        return cls(stiffness, damping)

    def apply(self, command: PdCommand) -> PdCommand:
        """The command with kp * stiffness and kd * damping (the target unchanged)."""
        if self.stiffness == 1.0 and self.damping == 1.0:
            return command
        return PdCommand(command.target_rad, command.kp_nm_per_rad * self.stiffness,
                         command.kd_nms_per_rad * self.damping)


NO_GAIN_SCALE = GainScale()


def actuator_ids(robot: RobotModel, model: mujoco.MjModel) -> np.ndarray:
    """Actuator index per robot joint (build_robot names each PD actuator after its joint)."""
    ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in robot.joint_names])
    if (ids < 0).any():
        raise FalldataError("model lacks a PD actuator per robot joint (build it with falldata.sim.robot.build_robot)")
    return ids


def nominal_gains(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) per joint as compiled into the pristine robot model (the nominal policy's)."""
    ids = actuator_ids(robot, robot.model)
    return robot.model.actuator_gainprm[ids, 0].copy(), -robot.model.actuator_biasprm[ids, 2].copy()


#: The model fields apply_pd_gains edits.
PD_GAIN_FIELDS = ("actuator_gainprm", "actuator_biasprm")


def apply_pd_gains(model: mujoco.MjModel, ids: np.ndarray, command: PdCommand) -> None:
    """tau = kp*ctrl - kp*q - kd*dq: gain kp, bias (0, -kp, -kd)."""
    model.actuator_gainprm[ids, 0] = command.kp_nm_per_rad
    model.actuator_biasprm[ids, 1] = -command.kp_nm_per_rad
    model.actuator_biasprm[ids, 2] = -command.kd_nms_per_rad


def apply_pd_command(model: mujoco.MjModel, data: mujoco.MjData, ids: np.ndarray, command: PdCommand) -> None:
    """The command's gains, and ctrl = its target at once."""
    apply_pd_gains(model, ids, command)
    data.ctrl[ids] = command.target_rad
