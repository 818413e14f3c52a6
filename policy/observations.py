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
    FRAME_SLICES, PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY, frame_from_data, protective_frame,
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
    n = len(qpos_adr)
    quat = data.qpos[3:7] + rng.uniform(-noise.quat, noise.quat, 4)
    quat /= np.linalg.norm(quat)
    out = protective_frame(quat, data.qvel[3:6] + rng.uniform(-noise.ang_vel_rad_s, noise.ang_vel_rad_s, 3),
                           data.qpos[qpos_adr] - default_q + rng.uniform(-noise.joint_pos_rad, noise.joint_pos_rad, n),
                           data.qvel[dof_adr] + rng.uniform(-noise.joint_vel_rad_s, noise.joint_vel_rad_s, n), action)
    out[FRAME_SLICES["projected_gravity"]] += rng.uniform(-noise.gravity, noise.gravity, 3)
    return out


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
    quat, d_ang, d_q, d_dq, d_g = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, j)), np.empty((n, j)), np.empty((n, 3))
    for k, rng in enumerate(rngs):         # noisy_frame's draws, in its order
        quat[k] = qpos[k, 3:7] + rng.uniform(-noise.quat, noise.quat, 4)
        quat[k] /= np.linalg.norm(quat[k])
        d_ang[k] = rng.uniform(-noise.ang_vel_rad_s, noise.ang_vel_rad_s, 3)
        d_q[k] = rng.uniform(-noise.joint_pos_rad, noise.joint_pos_rad, j)
        d_dq[k] = rng.uniform(-noise.joint_vel_rad_s, noise.joint_vel_rad_s, j)
        d_g[k] = rng.uniform(-noise.gravity, noise.gravity, 3)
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
