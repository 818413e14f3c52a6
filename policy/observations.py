"""Actor and critic observations.

Actor ("policy" group): the protective observation contract (falldata.contracts.protective), exactly:
per frame roll/pitch (2), base angular velocity (3, pelvis frame), projected gravity (3),
q - q_default (29), dq (29), previous action (29) = 95; 5 frames oldest first = 475.
Training adds the paper's observation noise to the measured terms (not to the action).
Critic ("critic" group, privileged): the noise-free actor history plus root position (3),
root linear velocity (3, world), whole-body centre of mass (3, world) and the episode
progress t / T (1) = 485.
"""

from __future__ import annotations

import mujoco
import numpy as np

from falldata.contracts.attitude import roll_pitch_gravity
from falldata.contracts.protective import (
    FRAME_SLICES, PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY, frame_from_data,
)
from policy.config import NoiseConfig

CRITIC_EXTRA_TERMS = (("root_pos", 3), ("root_lin_vel", 3), ("com_pos", 3), ("progress", 1))
CRITIC_DIM = PROTECTIVE_FRAME_DIM * PROTECTIVE_HISTORY + sum(s for _, s in CRITIC_EXTRA_TERMS)


def clean_frame(data: mujoco.MjData, qpos_adr, dof_adr, default_q, action) -> np.ndarray:
    """The noise-free contract frame: what the deployed controller builds (frame_from_data)."""
    return frame_from_data(data, qpos_adr, dof_adr, default_q, action)


def noisy_frame(data: mujoco.MjData, qpos_adr, dof_adr, default_q, action, noise: NoiseConfig,
                rng: np.random.Generator) -> np.ndarray:
    if not noise.enabled:
        return clean_frame(data, qpos_adr, dof_adr, default_q, action)
    noisy, _ = frames_batch(data.qpos[None], data.qvel[None], qpos_adr, dof_adr, default_q,
                            np.asarray(action)[None], noise, [rng])
    return noisy[0]


def _noise_bounds(noise: NoiseConfig, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high - low) of one frame's uniform draws, in their order: quaternion (4), angular
    velocity (3), joint position (J), joint velocity (J), projected gravity (3)."""
    half = np.concatenate([np.full(4, noise.quat), np.full(3, noise.ang_vel_rad_s), np.full(n_joints, noise.joint_pos_rad),
                           np.full(n_joints, noise.joint_vel_rad_s), np.full(3, noise.gravity)])
    return -half, half - (-half)


def _unit_quat(quat: np.ndarray) -> np.ndarray:
    """quat [..., 4] / |quat|, the same operations for any leading shape."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return quat / np.sqrt(w * w + x * x + y * y + z * z)[..., None]


def frames_batch(qpos: np.ndarray, qvel: np.ndarray, qpos_adr, dof_adr, default_q, actions: np.ndarray,
                 noise: NoiseConfig, rngs) -> tuple[np.ndarray, np.ndarray]:
    """(noisy [n, 95], clean [n, 95]) frames of n envs from qpos [n, nq], qvel [n, nv] and the
    previous actions [n, 29]: row k is noisy_frame / clean_frame of env k with `rngs[k]` (the
    same draws in the same order, the frame arithmetic done for all envs at once)."""
    def frames(quat, ang_vel, q_rel, dq):
        rp, gravity = roll_pitch_gravity(quat)
        return np.concatenate([rp, ang_vel, gravity, q_rel, dq, actions], axis=1)

    q_rel, dq, ang_vel = qpos[:, qpos_adr] - default_q, qvel[:, dof_adr], qvel[:, 3:6]
    clean = frames(qpos[:, 3:7], ang_vel, q_rel, dq)
    if not noise.enabled:
        return clean.copy(), clean
    n, j = len(qpos), len(qpos_adr)
    low, width = _noise_bounds(noise, j)
    u = np.empty((n, len(low)))
    for k, rng in enumerate(rngs):         # each env's own generator: one call per env and frame
        rng.random(out=u[k])
    draws = low + width * u                # what rng.uniform(low, high) gives: low + (high - low) * u
    d_quat, d_ang, d_q, d_dq, d_g = np.split(draws, np.cumsum([4, 3, j, j]), axis=1)
    quat = _unit_quat(qpos[:, 3:7] + d_quat)
    noisy = frames(quat, ang_vel + d_ang, q_rel + d_q, dq + d_dq)
    noisy[:, FRAME_SLICES["projected_gravity"]] += d_g
    return noisy, clean


def add_frame_noise(frames: np.ndarray, noise: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Noise on stored frames [T, 95] (roll/pitch get the quaternion's scale as an angle)."""
    if not noise.enabled:
        return frames.copy()
    out = frames.copy()
    t = len(frames)
    for name, scale in (("roll_pitch", noise.quat), ("base_ang_vel", noise.ang_vel_rad_s),
                        ("projected_gravity", noise.gravity), ("dof_pos", noise.joint_pos_rad),
                        ("dof_vel", noise.joint_vel_rad_s)):
        s = FRAME_SLICES[name]
        out[:, s] += rng.uniform(-scale, scale, (t, s.stop - s.start))
    return out


def critic_extras(qpos: np.ndarray, qvel: np.ndarray, root_com: np.ndarray, progress) -> np.ndarray:
    """The critic's privileged extras [..., 10]: root position, root linear velocity, the root
    body's subtree CoM (world frame) and episode progress, from qpos [..., nq], qvel [..., nv],
    root_com [..., 3] and progress (a float, or [..., 1])."""
    progress = np.broadcast_to(np.asarray(progress, dtype=np.float64), (*root_com.shape[:-1], 1))
    return np.concatenate([qpos[..., 0:3], qvel[..., 0:3], root_com, progress], axis=-1)
