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


def tilt_gravity(g: np.ndarray, a: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rows of gravity `g` [n, 3] rotated (Rodrigues) about the horizontal unit axes `a` [n, 3] by
    angles of cosine `c` and sine `s` [n, 1]. axis x gravity and axis . gravity are written out:
    np.cross's and np.dot's own operations in their order, for all rows at once (this runs every
    control step of every noisy episode)."""
    (a0, a1, a2), (b0, b1, b2) = a.T, g.T
    cross = np.empty_like(g)
    cross[:, 0] = a1 * b2 - a2 * b1
    cross[:, 1] = a2 * b0 - a0 * b2
    cross[:, 2] = a0 * b1 - a1 * b0
    dot = (a0 * b0 + a1 * b1 + a2 * b2)[:, None]
    return g * c + cross * s + a * dot * (1.0 - c)


class SensorNoise(FailureFactor):
    name = "sensor_noise"
    index = 0

    def __init__(self, config: SensorNoiseConfig = SensorNoiseConfig()):
        self.config = config
        self._terms = None                  # (params, sizes, _episode_terms' result) of its episode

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
        one = Proprioception(*(np.asarray(getattr(proprio, name))[None] for name in
                               ("base_ang_vel", "projected_gravity", "joint_pos", "joint_vel")))
        self.corrupt_batch([self], [ctx], [params], one)
        proprio.base_ang_vel, proprio.projected_gravity = one.base_ang_vel[0], one.projected_gravity[0]
        proprio.joint_pos, proprio.joint_vel = one.joint_pos[0], one.joint_vel[0]

    def _episode_terms(self, params, n_pos: int, n_vel: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(half-widths [n_pos + n_vel + 6] of the per-step draw: joint pos, joint vel, ang vel,
        gravity; the tilt as [axis x, axis y, 0, cos, sin] of its angle, None without one): fixed
        for the episode, so kept (a factor instance serves one episode)."""
        cached = self._terms
        if cached is not None and cached[0] is params and cached[1] == (n_pos, n_vel):
            return cached[2]
        k, base = params["scale"], params["training_noise"]
        # Draws recorded before the IMU terms existed (and hand-written ones) may lack them: 0 = off.
        ang_vel_hw = k * base.get("base_ang_vel", 0.0) + params.get("imu_ang_vel_noise_rad_s", 0.0)
        gravity_hw = k * base.get("projected_gravity", 0.0) + params.get("imu_gravity_noise", 0.0)
        half_widths = np.concatenate([np.full(n_pos, k * base.get("dof_pos", 0.0)),
                                      np.full(n_vel, k * base.get("dof_vel", 0.0)),
                                      np.full(3, ang_vel_hw), np.full(3, gravity_hw)])
        bias, direction = params.get("imu_tilt_bias_rad", 0.0), params.get("imu_tilt_axis_rad", 0.0)
        tilt = np.array([np.cos(direction), np.sin(direction), 0.0, np.cos(bias), np.sin(bias)]) if bias else None
        terms = (half_widths, tilt)
        self._terms = (params, (n_pos, n_vel), terms)
        return terms

    @classmethod
    def corrupt_batch(cls, factors, ctxs, params, proprio: Proprioception) -> None:
        """Per env and step one uniform draw from its own RNG for all its terms (joint pos, joint
        vel, angular velocity, gravity: the numbers of one draw per term in that order), the
        gravity tilted by the episode's bias before its noise; the arithmetic for all envs at once."""
        n_pos, n_vel = proprio.joint_pos.shape[-1], proprio.joint_vel.shape[-1]
        terms = [factor._episode_terms(draw, n_pos, n_vel) for factor, draw in zip(factors, params)]
        half_widths = np.empty((len(terms), n_pos + n_vel + 6))
        draws = np.empty_like(half_widths)
        for row, (t, ctx) in enumerate(zip(terms, ctxs)):
            half_widths[row] = t[0]
            ctx.rng.random(out=draws[row])               # the doubles rng.uniform(-1, 1) scales
        # rng.uniform(-1, 1)'s own arithmetic, low + (high - low) * u, on all rows at once.
        noise = (-1.0 + 2.0 * draws) * half_widths
        v, g = n_pos + n_vel, n_pos + n_vel + 3
        proprio.joint_pos = proprio.joint_pos + noise[:, :n_pos]
        proprio.joint_vel = proprio.joint_vel + noise[:, n_pos:v]
        proprio.base_ang_vel = proprio.base_ang_vel + noise[:, v:g]
        gravity = proprio.projected_gravity
        tilted = [row for row, t in enumerate(terms) if t[1] is not None]
        if tilted:
            gravity = np.array(gravity, dtype=np.float64)
            tilt = np.stack([terms[row][1] for row in tilted])               # [m, 5]
            gravity[tilted] = tilt_gravity(gravity[tilted], tilt[:, :3], tilt[:, 3:4], tilt[:, 4:5])
        proprio.projected_gravity = gravity + noise[:, g:]
