"""Foot slip: a 1 m/s horizontal velocity change of the stance foot, in a random direction.

The desired foot velocity change dv is mapped to generalised velocities through the foot
body's translational Jacobian: dqvel = pinv(J) dv, the smallest joint-space change that
produces exactly dv at the foot.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from falldata.factors.base import EnvContext, FailureFactor


@dataclass(frozen=True)
class FootSlipConfig:
    speed_m_s: float = 1.0


def stance_foot(ctx: EnvContext) -> int | None:
    """Index (0 left, 1 right) of the foot carrying the most ground force, or None if airborne."""
    robot, sensordata = ctx.robot, ctx.data.sensordata
    rows = [list(robot.body_ids).index(b) for b in robot.foot_body_ids]
    found = sensordata[robot.body_contact_adr[rows, 0]]
    if not np.any(found > 0):
        return None
    force = np.linalg.norm(sensordata[robot.body_contact_adr[rows, 1:4]], axis=1)
    return int(np.argmax(force))


class FootSlip(FailureFactor):
    name = "foot_slip"
    index = 2

    def __init__(self, config: FootSlipConfig = FootSlipConfig()):
        self.config = config

    def sample(self, rng):
        return {"direction_rad": float(rng.uniform(-np.pi, np.pi)), "speed_m_s": self.config.speed_m_s}

    def ready(self, ctx, params):
        return stance_foot(ctx) is not None

    def on_onset(self, ctx: EnvContext, params):
        foot = stance_foot(ctx)
        foot = 0 if foot is None else foot
        body = int(ctx.robot.foot_body_ids[foot])
        jacp = np.zeros((3, ctx.model.nv))
        mujoco.mj_jacBody(ctx.model, ctx.data, jacp, None, body)
        angle, speed = params["direction_rad"], params["speed_m_s"]
        delta_v = np.array([np.cos(angle), np.sin(angle), 0.0]) * speed
        ctx.data.qvel[:] += np.linalg.pinv(jacp) @ delta_v
        return {"stance_foot": ctx.robot.model.body(body).name, "delta_world_m_s": delta_v.tolist()}
