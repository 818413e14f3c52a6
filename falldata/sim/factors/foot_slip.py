"""Foot slip: the stance foot on a slippery patch, kicked 1 m/s horizontally (paper's table).

Two parts, both at the onset (which waits for a foot on the ground):

1. Low friction for a limited window: the stance foot's collision geoms get a sliding
   friction mu ~ U[0.05, 0.2] for U[0.2, 0.5] s, then their own value again. The G1's
   foot spheres have geom priority 1 in the Menagerie model, so their friction (0.6), not
   the floor's, is the contact's: lowering it is a slippery floor under that foot alone.
   The window is limited because a permanently slippery foot is not a slip: with the
   stance foot at mu 0.2 for the rest of the episode, 16 of 16 test episodes fell.
2. The paper's 1 m/s horizontal velocity change of that foot in a random direction,
   mapped through the stance leg's own six joints (dq_leg = pinv(J_leg) dv, J_leg the
   foot's translational Jacobian restricted to them): the foot moves, the pelvis does not
   get a share of the kick. Without the friction window, friction stops such a kick
   within ~15 ms (0.5-1.5 cm of travel); with it the foot slides (tested: >= 5 cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from falldata.sim.factors.base import EnvContext, FailureFactor
from falldata.sim.robot import RobotModel


@dataclass(frozen=True)
class FootSlipConfig:
    speed_m_s: float = 1.0
    friction: tuple[float, float] = (0.05, 0.2)         # sliding friction of the stance foot
    window_s: tuple[float, float] = (0.2, 0.5)          # how long the friction stays low


SIDES = ("left", "right")


def stance_foot(ctx: EnvContext) -> int | None:
    """Index (0 left, 1 right) of the foot carrying the most ground force, or None if airborne."""
    robot, sensordata = ctx.robot, ctx.data.sensordata
    rows = [list(robot.body_ids).index(b) for b in robot.foot_body_ids]
    found = sensordata[robot.body_contact_adr[rows, 0]]
    if not np.any(found > 0):
        return None
    force = np.linalg.norm(sensordata[robot.body_contact_adr[rows, 1:4]], axis=1)
    return int(np.argmax(force))


def foot_geoms(robot: RobotModel, model: mujoco.MjModel, foot: int) -> np.ndarray:
    """Colliding geom ids of foot `foot` (0 left, 1 right)."""
    body = int(robot.foot_body_ids[foot])
    ids = np.flatnonzero((model.geom_bodyid == body) & ((model.geom_contype != 0) | (model.geom_conaffinity != 0)))
    return ids


def leg_dofs(robot: RobotModel, foot: int) -> np.ndarray:
    """qvel addresses of the hip, knee and ankle joints of leg `foot`."""
    side = SIDES[foot]
    return np.array([adr for name, adr in zip(robot.joint_names, robot.dof_adr)
                     if name.startswith(side) and any(k in name for k in ("hip", "knee", "ankle"))])


def apply_slip_friction(robot: RobotModel, model: mujoco.MjModel, realized: dict) -> None:
    """Lower the slipping foot's friction as recorded in `realized` (used at onset and to rebuild a step's model)."""
    model.geom_friction[realized["foot_geoms"], 0] = realized["friction"]


class FootSlip(FailureFactor):
    name = "foot_slip"
    index = 2

    def __init__(self, config: FootSlipConfig = FootSlipConfig()):
        self.config = config

    def sample(self, rng):
        c = self.config
        return {"direction_rad": float(rng.uniform(-np.pi, np.pi)), "speed_m_s": c.speed_m_s,
                "friction": float(rng.uniform(*c.friction)), "window_s": float(rng.uniform(*c.window_s))}

    def ready(self, ctx, params):
        return stance_foot(ctx) is not None

    def on_onset(self, ctx: EnvContext, params):
        foot = stance_foot(ctx)
        foot = 0 if foot is None else foot
        robot = ctx.robot
        realized = {"stance_foot": robot.model.body(int(robot.foot_body_ids[foot])).name,
                    "foot_geoms": foot_geoms(robot, ctx.model, foot).tolist(), "friction": params["friction"]}
        apply_slip_friction(robot, ctx.model, realized)
        jacp = np.zeros((3, ctx.model.nv))
        mujoco.mj_jacBody(ctx.model, ctx.data, jacp, None, int(robot.foot_body_ids[foot]))
        dofs = leg_dofs(robot, foot)
        angle, speed = params["direction_rad"], params["speed_m_s"]
        delta_v = np.array([np.cos(angle), np.sin(angle), 0.0]) * speed
        ctx.data.qvel[dofs] += np.linalg.pinv(jacp[:, dofs]) @ delta_v
        realized["delta_world_m_s"] = delta_v.tolist()
        self._geoms = realized["foot_geoms"]
        return realized

    def duration_s(self, params):
        return params["window_s"]

    def on_end(self, ctx: EnvContext, params):
        ctx.model.geom_friction[self._geoms, 0] = ctx.robot.model.geom_friction[self._geoms, 0]
