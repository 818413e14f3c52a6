"""Sensor noise: the paper's "2-10x the training configuration" of the nominal policy, plus
two terms of its own for what the policy was never trained with.

Three documented terms, each sampled per episode and recorded in its parameters:

1. `scale` x the policy's own training noise (uniform, per step, per element, raw units
   before the observation scaling). The 1x level is read from the policy contract
   (`PolicyContract.training_noise`: ONNX metadata `observation_noise`, or the table of
   shipped policies in falldata.contracts.walking). For holosoma's G1 policies it is joint position
   0.01 rad and joint velocity 0.1 rad/s, and nothing on the IMU, so `scale` leaves the
   IMU signals clean.
2. IMU noise the policy never saw: uniform per-step noise on the base angular velocity
   (half-width U[0, 0.1] rad/s) and on projected gravity (half-width U[0, 0.02]), the
   order of a MEMS IMU's noise after a 50 Hz filter.
3. IMU tilt bias: projected gravity rotated by U[0, 0.03] rad (~0-1.7 deg) about a random
   horizontal axis, constant over the episode (mounting or estimator bias).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from falldata.sim.factors.base import EnvContext, FailureFactor, Proprioception


@dataclass(frozen=True)
class SensorNoiseConfig:
    scale_range: tuple[float, float] = (2.0, 10.0)   # multiple of the policy's training noise
    #: The policy's training noise half-widths (falldata.contracts.walking.NOISY_TERMS -> raw units);
    #: filled from the policy contract by GenerateConfig.
    training_noise: dict = field(default_factory=dict)
    imu_ang_vel_noise_rad_s: tuple[float, float] = (0.0, 0.1)   # half-width range
    imu_gravity_noise: tuple[float, float] = (0.0, 0.02)        # half-width range (unit vector)
    imu_tilt_bias_rad: tuple[float, float] = (0.0, 0.03)        # constant tilt of projected gravity


def tilt_gravity(gravity: np.ndarray, bias_rad: float, axis_direction_rad: float) -> np.ndarray:
    """`gravity` rotated by `bias_rad` about the horizontal axis at `axis_direction_rad` (Rodrigues)."""
    axis = np.array([np.cos(axis_direction_rad), np.sin(axis_direction_rad), 0.0])
    c, s = np.cos(bias_rad), np.sin(bias_rad)
    # axis x gravity written out: np.cross's own operations, without its ~0.2 ms of axis handling
    # (this runs every control step of every noisy episode).
    (a0, a1, a2), (b0, b1, b2) = axis, gravity
    cross = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    return gravity * c + cross * s + axis * (axis @ gravity) * (1.0 - c)


class SensorNoise(FailureFactor):
    name = "sensor_noise"
    index = 0

    def __init__(self, config: SensorNoiseConfig = SensorNoiseConfig()):
        self.config = config

    def sample(self, rng):
        c = self.config
        return {
            "scale": float(rng.uniform(*c.scale_range)),
            "training_noise": {k: float(v) for k, v in sorted(c.training_noise.items())},
            "imu_ang_vel_noise_rad_s": float(rng.uniform(*c.imu_ang_vel_noise_rad_s)),
            "imu_gravity_noise": float(rng.uniform(*c.imu_gravity_noise)),
            "imu_tilt_bias_rad": float(rng.uniform(*c.imu_tilt_bias_rad)),
            "imu_tilt_axis_rad": float(rng.uniform(-np.pi, np.pi)),
        }

    def corrupt_proprioception(self, ctx: EnvContext, params, proprio: Proprioception) -> None:
        k, base, rng = params["scale"], params["training_noise"], ctx.rng
        joint_pos_hw = k * base.get("dof_pos", 0.0)
        joint_vel_hw = k * base.get("dof_vel", 0.0)
        # Draws recorded before the IMU terms existed (and hand-written ones) may lack them: 0 = off.
        ang_vel_hw = k * base.get("base_ang_vel", 0.0) + params.get("imu_ang_vel_noise_rad_s", 0.0)
        gravity_hw = k * base.get("projected_gravity", 0.0) + params.get("imu_gravity_noise", 0.0)
        proprio.joint_pos = proprio.joint_pos + rng.uniform(-1, 1, proprio.joint_pos.shape) * joint_pos_hw
        proprio.joint_vel = proprio.joint_vel + rng.uniform(-1, 1, proprio.joint_vel.shape) * joint_vel_hw
        proprio.base_ang_vel = proprio.base_ang_vel + rng.uniform(-1, 1, 3) * ang_vel_hw
        gravity = proprio.projected_gravity
        if params.get("imu_tilt_bias_rad", 0.0):
            gravity = tilt_gravity(gravity, params["imu_tilt_bias_rad"], params["imu_tilt_axis_rad"])
        proprio.projected_gravity = gravity + rng.uniform(-1, 1, 3) * gravity_hw
