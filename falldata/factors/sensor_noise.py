"""Sensor noise: uniform noise on the policy observation, 2-10x the training noise."""

from __future__ import annotations

from dataclasses import dataclass


from falldata.factors.base import EnvContext, FailureFactor, Proprioception


@dataclass(frozen=True)
class TrainingNoise:
    """1x level: the paper's observation-noise table (uniform half-widths)."""

    joint_pos_rad: float = 0.01
    joint_vel_rad_s: float = 1.5
    base_ang_vel_rad_s: float = 0.2
    projected_gravity: float = 0.05


@dataclass(frozen=True)
class SensorNoiseConfig:
    scale_range: tuple[float, float] = (2.0, 10.0)   # multiple of the training noise
    training_noise: TrainingNoise = TrainingNoise()


class SensorNoise(FailureFactor):
    name = "sensor_noise"
    index = 0

    def __init__(self, config: SensorNoiseConfig = SensorNoiseConfig()):
        self.config = config

    def sample(self, rng):
        return {"scale": float(rng.uniform(*self.config.scale_range))}

    def corrupt_proprioception(self, ctx: EnvContext, params, proprio: Proprioception) -> None:
        k, base, rng = params["scale"], self.config.training_noise, ctx.rng
        proprio.joint_pos = proprio.joint_pos + rng.uniform(-1, 1, proprio.joint_pos.shape) * k * base.joint_pos_rad
        proprio.joint_vel = proprio.joint_vel + rng.uniform(-1, 1, proprio.joint_vel.shape) * k * base.joint_vel_rad_s
        proprio.base_ang_vel = proprio.base_ang_vel + rng.uniform(-1, 1, 3) * k * base.base_ang_vel_rad_s
        proprio.projected_gravity = proprio.projected_gravity + rng.uniform(-1, 1, 3) * k * base.projected_gravity
