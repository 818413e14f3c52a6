"""The protective policy's observation: one implementation, for training and deployment.

The paper's actor inputs (SafeFall, Sec. III). Per frame, in this order, unscaled SI units:
pelvis roll/pitch (2, rad, world frame), base angular velocity (3, rad/s, pelvis frame),
projected gravity (3), q - q_default (29, rad), dq (29, rad/s), previous action (29);
PROTECTIVE_HISTORY frames concatenated oldest first, the history filled with the switch
frame at reset and the previous action zero there. Output: 29 actions; target =
q_default + action_scale * clip(action, +-100), then bounded by the joints' position
range and q +- v_max * 0.02 s (falldata.protect.controllers.bound_targets; the
previous-action term is the unbounded action). ONNX metadata (JSON, all optional):
`default_joint_pos`, `action_scale` (default 0.25), `kp`, `kd` (default: nominal gains).

policy/ trains on these frames (policy.observations adds the training noise),
policy/export.py writes the ONNX, falldata.protect.controllers.OnnxController runs it, and
falldata.protect.init_states stores each init state's history in this layout.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from falldata.contracts.attitude import projected_gravity, roll_pitch

if TYPE_CHECKING:
    import mujoco

PROTECTIVE_FRAME_TERMS = (
    ("roll_pitch", 2), ("base_ang_vel", 3), ("projected_gravity", 3),
    ("dof_pos", 29), ("dof_vel", 29), ("actions", 29),
)
PROTECTIVE_FRAME_DIM = sum(size for _, size in PROTECTIVE_FRAME_TERMS)
PROTECTIVE_HISTORY = 5
PROTECTIVE_OBS_DIM = PROTECTIVE_FRAME_DIM * PROTECTIVE_HISTORY
PROTECTIVE_ACTION_DIM = 29
#: The paper's protective episode: 40 control steps at 50 Hz from the switch state.
PROTECTIVE_EPISODE_STEPS = 40

#: Where each term sits in one frame.
FRAME_SLICES: dict[str, slice] = {}
_start = 0
for _name, _size in PROTECTIVE_FRAME_TERMS:
    FRAME_SLICES[_name] = slice(_start, _start + _size)
    _start += _size


def frame_from_terms(roll_pitch_rad, base_ang_vel_rad_s, gravity, q_rel_rad, dq_rad_s, action) -> np.ndarray:
    """[95] one frame from its terms, in PROTECTIVE_FRAME_TERMS order."""
    return np.concatenate([roll_pitch_rad, base_ang_vel_rad_s, gravity, q_rel_rad, dq_rad_s, action])


def protective_frame(quat: np.ndarray, ang_vel: np.ndarray, q_rel: np.ndarray, dq: np.ndarray,
                     action: np.ndarray) -> np.ndarray:
    """[95] one frame from (possibly noisy) measurements: pelvis quaternion (w, x, y, z), its
    angular velocity, q - q_default, dq and the previous action."""
    return frame_from_terms(roll_pitch(quat), ang_vel, projected_gravity(quat), q_rel, dq, action)


def frame_from_data(data: mujoco.MjData, qpos_adr, dof_adr, default_joint_pos: np.ndarray,
                    previous_action: np.ndarray | None = None) -> np.ndarray:
    """[95] the noise-free frame of a MuJoCo state (previous action zero when None)."""
    action = np.zeros(len(default_joint_pos)) if previous_action is None else previous_action
    return protective_frame(data.qpos[3:7], data.qvel[3:6], data.qpos[qpos_adr] - default_joint_pos,
                            data.qvel[dof_adr], action)


def frames_from_recording(frames: dict[str, np.ndarray], robot_joint_order: np.ndarray,
                          default_joint_pos: np.ndarray, step: int) -> np.ndarray:
    """[5, 95] frames of steps step-4..step from a dataset's recorded columns (history padded
    at the episode start). The previous-action term is zero: the protective policy has not
    acted yet."""
    rows = []
    for k in range(step - PROTECTIVE_HISTORY + 1, step + 1):
        k = max(k, 0)
        rows.append(frame_from_terms(
            frames["observation.pelvis_roll_pitch"][k], frames["observation.base_ang_vel"][k],
            frames["observation.projected_gravity"][k],
            frames["observation.state"][k][robot_joint_order] - default_joint_pos,
            frames["observation.joint_vel"][k][robot_joint_order], np.zeros(len(default_joint_pos)),
        ))
    return np.stack(rows)


#: The recorded dataset columns `frames_from_recording` reads.
RECORDED_FRAME_COLUMNS = (
    "observation.pelvis_roll_pitch", "observation.base_ang_vel", "observation.projected_gravity",
    "observation.state", "observation.joint_vel",
)
