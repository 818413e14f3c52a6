"""Dynamics mismatch: PD stiffness/damping scaled, and the torso's CoM moved horizontally.

It acts from the factor's onset, like every other factor, not from the episode start. A
mismatch is a property of the robot, but a robot that is mismatched from its first step
would spend the 1-2.5 s warm-up (meant as nominal walking) already perturbed, and its
falls would have no defined onset for the labels (t1 >= onset) and the per-factor tables.
Switching at onset models a change the controller did not expect (a payload shifted, an
actuator's gains drifting after a thermal limit, a firmware gain table swapped). Once
applied it stays for the rest of the episode, and a protective episode started from one
of its states keeps it: the protective controller's gains are scaled by the same factors
(falldata.sim.pd.GainScale), the CoM offset is part of the restored model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from falldata.sim.factors.base import EnvContext, FailureFactor
from falldata.sim.robot import RobotModel


@dataclass(frozen=True)
class DynamicsMismatchConfig:
    stiffness_scale: tuple[float, float] = (0.2, 3.0)
    damping_scale: tuple[float, float] = (0.2, 3.0)
    com_offset_m: float = 0.1      # horizontal, random direction, on the torso link


class DynamicsMismatch(FailureFactor):
    name = "dynamics_mismatch"
    index = 5

    def __init__(self, config: DynamicsMismatchConfig = DynamicsMismatchConfig()):
        self.config = config

    def sample(self, rng):
        return {
            "stiffness_scale": float(rng.uniform(*self.config.stiffness_scale)),
            "damping_scale": float(rng.uniform(*self.config.damping_scale)),
            "com_direction_rad": float(rng.uniform(-np.pi, np.pi)),
            "com_offset_m": self.config.com_offset_m,
        }

    def on_onset(self, ctx: EnvContext, params):
        offset = apply_dynamics_mismatch(ctx.robot, ctx.model, params)
        return {"torso_com_offset_m": offset.tolist()}


def apply_dynamics_mismatch(robot: RobotModel, model, params) -> np.ndarray:
    """Scale the PD gains and move the torso CoM (used at onset and to rebuild a step's model)."""
    # tau = gain*ctrl + bias1*q + bias2*dq with gain = kp, bias1 = -kp, bias2 = -kd.
    model.actuator_gainprm[:, 0] *= params["stiffness_scale"]
    model.actuator_biasprm[:, 1] *= params["stiffness_scale"]
    model.actuator_biasprm[:, 2] *= params["damping_scale"]
    angle = params["com_direction_rad"]
    offset = params["com_offset_m"] * np.array([np.cos(angle), np.sin(angle), 0.0])
    model.body_ipos[robot.torso_body_id] += offset   # torso frame ~ heading frame when upright
    return offset
