"""External force: a velocity perturbation of the pelvis (root) in the heading frame."""

from __future__ import annotations

from dataclasses import dataclass

from falldata.sim.factors.base import EnvContext, FailureFactor, heading_rotation


@dataclass(frozen=True)
class ExternalForceConfig:
    forward_m_s: tuple[float, float] = (-2.0, 2.0)   # x, heading frame
    lateral_m_s: tuple[float, float] = (-1.0, 1.0)   # y, heading frame


class ExternalForce(FailureFactor):
    name = "external_force"
    index = 1

    def __init__(self, config: ExternalForceConfig = ExternalForceConfig()):
        self.config = config

    def sample(self, rng):
        return {
            "delta_vx_m_s": float(rng.uniform(*self.config.forward_m_s)),
            "delta_vy_m_s": float(rng.uniform(*self.config.lateral_m_s)),
        }

    def on_onset(self, ctx: EnvContext, params):
        delta_world = heading_rotation(ctx.data.qpos[3:7]) @ [params["delta_vx_m_s"], params["delta_vy_m_s"]]
        ctx.data.qvel[0:2] += delta_world       # free joint: qvel[0:3] is world-frame linear velocity
        return {"delta_world_m_s": [float(v) for v in delta_world]}
