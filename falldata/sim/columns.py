"""The per-step (50 Hz) columns of a falldata dataset: dtype, shape, element names, units.

One table drives the simulator's buffers, the Parquet schema and `meta/info.json`
`features`, so the three cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from falldata.contracts.walking import OBS_DIM
from falldata.errors import FalldataError
from falldata.sim.factors import FACTOR_NAMES
from falldata.sim.robot import RobotModel

#: MuJoCo state components stored per step: enough to restore a step exactly.
PHYSICS_STATE_SPEC = (
    mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART | mujoco.mjtState.mjSTATE_CTRL
)


@dataclass(frozen=True)
class Feature:
    dtype: str            # numpy/LeRobot dtype name
    shape: tuple[int, ...]
    names: tuple[str, ...] | None
    unit: str
    description: str


def frame_features(robot: RobotModel) -> dict[str, Feature]:
    joints, bodies = robot.joint_names, robot.body_names
    state_size = mujoco.mj_stateSize(robot.model, PHYSICS_STATE_SPEC)
    return {
        "observation.state": Feature("float32", (len(joints),), joints, "rad", "joint positions q"),
        "observation.joint_vel": Feature("float32", (len(joints),), joints, "rad/s", "joint velocities dq"),
        "observation.pelvis_roll_pitch": Feature("float32", (2,), ("roll", "pitch"), "rad", "pelvis roll and pitch, world frame"),
        "observation.base_ang_vel": Feature("float32", (3,), ("x", "y", "z"), "rad/s", "pelvis angular velocity, pelvis frame"),
        "observation.projected_gravity": Feature("float32", (3,), ("x", "y", "z"), "1", "gravity direction in the pelvis frame"),
        "observation.policy_input": Feature("float32", (OBS_DIM,), None, "mixed", "the observation the nominal policy saw (after noise)"),
        "action": Feature("float32", (len(joints),), joints, "1", "raw nominal-policy action (clipped to +-100)"),
        "pd_target": Feature("float32", (len(joints),), joints, "rad", "PD joint target = default + scale * action, as applied (after delay)"),
        "command": Feature("float32", (3,), ("vx", "vy", "yaw_rate"), "m/s, m/s, rad/s", "velocity command, heading frame"),
        "factor_active": Feature("bool", (len(FACTOR_NAMES),), FACTOR_NAMES, "1", "whether each failure factor is active"),
        "privileged.root_pos": Feature("float32", (3,), ("x", "y", "z"), "m", "pelvis position, world frame"),
        "privileged.root_quat": Feature("float32", (4,), ("w", "x", "y", "z"), "1", "pelvis orientation, world frame"),
        "privileged.root_lin_vel": Feature("float32", (3,), ("x", "y", "z"), "m/s", "pelvis linear velocity, world frame"),
        "physics_state": Feature("float64", (state_size,), None, "mixed",
                                 "mj_getState(FULLPHYSICS|WARMSTART|CTRL) at the step start; restores the step exactly"),
        "peak.joint_torque_nm": Feature("float32", (len(joints),), joints, "N*m", "max |actuator torque| over the step's 4 substeps"),
        "peak.joint_limit_torque_nm": Feature("float32", (len(joints),), joints, "N*m", "max |joint-limit constraint torque| over substeps"),
        "peak.contact_force_n": Feature("float32", (len(bodies),), bodies, "N", "max |net ground contact force| per body over substeps"),
        "peak.joint_reaction_force_n": Feature("float32", (len(bodies),), bodies, "N",
                                               "max |cfrc_int force| per body (force from its parent) over substeps"),
        "peak.protected_contact_force_n": Feature("float32", (len(robot.protected_names),), robot.protected_names, "N",
                                                  "max |ground contact force| on protected geoms (head, hands)"),
        "peak.ground_impulse_ns": Feature("float32", (1,), ("impulse",), "N*s",
                                          "J_step of the step: max over its substeps of |vector sum of all ground contact forces| * dt"),
    }


#: Recording profiles (`generate --record`): the frame columns each one leaves out.
#: `lean` drops what can be recomputed exactly by re-simulating the episode from its
#: (seed, index, config) (falldata.resimulate): the float64 physics state, the nominal
#: policy's noised input and the applied PD target (latency and actuator factors act on it).
#: It keeps what labels, the predictor, the report and the damage tables read.
RECORD_PROFILES: dict[str, tuple[str, ...]] = {
    "full": (),
    "lean": ("physics_state", "observation.policy_input", "pd_target"),
}


def check_record_profile(profile: str) -> str:
    if profile not in RECORD_PROFILES:
        raise FalldataError(f"--record must be one of {', '.join(RECORD_PROFILES)}, got {profile!r}")
    return profile


def recorded_features(robot: RobotModel, profile: str = "full") -> dict[str, Feature]:
    """The frame columns a dataset of recording `profile` stores (frame_features less the dropped ones)."""
    dropped = RECORD_PROFILES[check_record_profile(profile)]
    return {name: f for name, f in frame_features(robot).items() if name not in dropped}


#: Columns every LeRobot v3 frame table has (scalars).
INDEX_FEATURES = {
    "timestamp": Feature("float32", (1,), None, "s", "time since episode start"),
    "frame_index": Feature("int64", (1,), None, "1", "step index within the episode"),
    "episode_index": Feature("int64", (1,), None, "1", "episode id"),
    "index": Feature("int64", (1,), None, "1", "global frame index"),
    "task_index": Feature("int64", (1,), None, "1", "LeRobot task (always 0: perturbed walking)"),
}


def step_buffers(robot: RobotModel, extra: dict[str, Feature] | None = None) -> dict[str, Feature]:
    """What the simulator fills per step: `frame_features` plus `extra`, and the timestamp.

    The timestamp is INDEX_FEATURES's, held as one scalar per step ([T], not [T, 1]) as the
    dataset writer reads it.
    """
    stamp = INDEX_FEATURES["timestamp"]
    return {**frame_features(robot), **(extra or {}), "timestamp": Feature(stamp.dtype, (), None, stamp.unit,
                                                                             stamp.description)}
