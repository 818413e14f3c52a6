"""Controllers for the protective episode: the paper's baselines and an exported policy.

The protective episode (paper: SafeFall policy) is 40 control steps at 50 Hz after a fall
is detected, with the joint PD evaluated by MuJoCo at 200 Hz (4 substeps of 5 ms). Every
controller has one interface: `reset(model, data, robot)` at the switch, then
`targets_and_gains(model, data, robot) -> PdCommand` once per control step. The PD is the
robot's torque actuator (tau = kp*target - kp*q - kd*dq, clipped to actuatorfrcrange), so a
command's gains are set in the model the env steps on (actuator_gainprm/biasprm, see
falldata.sim.pd): falldata.protect.rollout writes them into the trial's own values of its
shared stepping model, the closed loop into the env's model.
`make_controller(name)` resolves a CLI name (a baseline or PATH.onnx) for every caller.

`step_commands` serves many controllers at once (lockstep trials, the closed loop's envs):
those of one policy share one batched ONNX call per step.

Baselines (paper, Table "Qualitative evaluations"):
- `nominal`: the walking policy simply continues;
- `default-pose`: hold DEFAULT_POSE (below) with the nominal gains;
- `damping`: kp ~ 0 (1e-5), kd = 10, target = q at the switch, zero target velocity.
`OnnxController` runs an exported protective policy (falldata.contracts.protective); its
targets are bounded by the joints' position and velocity limits (`bound_targets`), the
same bound policy/env.py trains under (paper Sec. III: "target joint positions ...
bounded by the robot's joint position and velocity limits").

Dynamics mismatch carries through the switch: an episode whose `dynamics_mismatch`
factor had scaled its PD gains (falldata.sim.factors.dynamics_mismatch) keeps that scale
under every controller, so the rollout (and the closed loop) multiplies each command's kp/kd
by the state's `GainScale` (falldata.sim.restore.mismatch_gain_scale) instead of letting the
controller's own gains overwrite it. The torso CoM offset is in the model and stays anyway.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Protocol, Sequence

import mujoco
import numpy as np

from falldata.errors import FalldataError
from falldata.contracts.walking import (
    ACTION_CLIP, CONTROL_DT_S, G1_DEFAULT_JOINT_POS, OBS_DIM, OBS_SLICES, GaitPhase, NominalPolicy, build_observation,
)
from falldata.contracts.attitude import projected_gravity
from falldata.contracts.onnx import onnx_session, session_metadata
from falldata.contracts.protective import (
    PROTECTIVE_ACTION_DIM, PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY, PROTECTIVE_OBS_DIM,
    frame_from_data,
)
from falldata.sim.pd import (
    PdCommand, actuator_ids, nominal_gains,
)
from falldata.sim.robot import RobotModel

DAMPING_KP_NM_PER_RAD = 1e-5        # paper: "Kp = 10e-5 (~0)"; a hair above 0 keeps the target defined
DAMPING_KD_NMS_PER_RAD = 10.0
#: The default-pose baseline: the G1 default stance with the arms brought to the body.
#: Legs stay at the default (hip roll/yaw 0: together; knees bent 0.669 as in the nominal
#: stance). Arms: shoulder pitch 0.2 -> 0 (upper arm hangs vertically), shoulder roll +-0.2
#: -> 0 (adducted against the torso), elbow 0.6 -> 0.9 (forearm lowered toward the thigh).
#: In the G1 collision meshes this leaves >= 4 cm between hands and hips and 8 mm between
#: upper arm and torso, so the pose itself makes no self-contact.
DEFAULT_POSE_ARM_RAD = {
    "left_shoulder_pitch_joint": 0.0, "right_shoulder_pitch_joint": 0.0,
    "left_shoulder_roll_joint": 0.0, "right_shoulder_roll_joint": 0.0,
    "left_elbow_joint": 0.9, "right_elbow_joint": 0.9,
}


#: Joint velocity limits of the G1 (rad/s), from Unitree's G1 29-DoF URDF
#: (github.com/unitreerobotics/unitree_ros, robots/g1_description/g1_29dof_rev_1_0.urdf,
#: `<limit velocity=...>`, as of commit 5ae4fa5 "update joint limit", 2025-03-27, which
#: lowered ankle pitch/roll and waist roll/pitch from 37 to 30); the MJCF has no velocity
#: limits. Per joint kind, the same for the left_ and right_ joint.
_G1_VELOCITY_LIMIT_BY_KIND_RAD_S = {
    "hip_pitch": 32.0, "hip_roll": 20.0, "hip_yaw": 32.0, "knee": 20.0, "ankle_pitch": 30.0, "ankle_roll": 30.0,
    "shoulder_pitch": 37.0, "shoulder_roll": 37.0, "shoulder_yaw": 37.0, "elbow": 37.0,
    "wrist_roll": 37.0, "wrist_pitch": 22.0, "wrist_yaw": 22.0,
}
#: The one table of joint velocity limits (rad/s), keyed by MuJoCo joint name: what the
#: protective policy's targets are bounded with, in training (policy/env.py) and deployed
#: (OnnxController).
G1_JOINT_VELOCITY_LIMIT_RAD_S: dict[str, float] = {
    **{f"{side}_{kind}_joint": v for side in ("left", "right") for kind, v in _G1_VELOCITY_LIMIT_BY_KIND_RAD_S.items()},
    "waist_yaw_joint": 32.0, "waist_roll_joint": 30.0, "waist_pitch_joint": 30.0,
}


class ProtectiveController(Protocol):
    name: str

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, robot: RobotModel) -> None: ...

    def targets_and_gains(self, model: mujoco.MjModel, data: mujoco.MjData, robot: RobotModel) -> PdCommand: ...


def joint_velocity_limits(robot: RobotModel) -> np.ndarray:
    """[J] velocity limit per robot joint (rad/s), from G1_JOINT_VELOCITY_LIMIT_RAD_S."""
    missing = [n for n in robot.joint_names if n not in G1_JOINT_VELOCITY_LIMIT_RAD_S]
    if missing:
        raise FalldataError(f"no velocity limit for joint(s) {', '.join(missing)} in G1_JOINT_VELOCITY_LIMIT_RAD_S")
    return np.array([G1_JOINT_VELOCITY_LIMIT_RAD_S[n] for n in robot.joint_names])


def bound_targets(target_rad: np.ndarray, q_rad: np.ndarray, joint_range_rad: np.ndarray,
                  velocity_limit_rad_s: np.ndarray, dt_s: float = CONTROL_DT_S) -> np.ndarray:
    """[J] PD targets within [q - v_max*dt, q + v_max*dt] and the joint's position range.

    dt is one control step (0.02 s): a target no farther from q than the joint can move at
    its velocity limit before the next target. The window is applied first and the range
    last, so a joint beyond its (soft) range by more than v_max*dt gets the nearest range
    limit: a target is always inside the range, as the exported ONNX's clamp guarantees.
    """
    reach = velocity_limit_rad_s * dt_s
    windowed = np.clip(target_rad, q_rad - reach, q_rad + reach)
    return np.clip(windowed, joint_range_rad[:, 0], joint_range_rad[:, 1])


def default_joint_pos(robot: RobotModel) -> np.ndarray:
    """The nominal policy's default pose (holosoma G1), in the robot's joint order."""
    return np.array([G1_DEFAULT_JOINT_POS.get(n, 0.0) for n in robot.joint_names])


def default_pose(robot: RobotModel) -> np.ndarray:
    """DEFAULT_POSE_ARM_RAD over the default pose, in the robot's joint order."""
    base = {**G1_DEFAULT_JOINT_POS, **DEFAULT_POSE_ARM_RAD}
    return np.array([base.get(n, 0.0) for n in robot.joint_names])


# -- baselines ---------------------------------------------------------------------------------
class NominalController:
    """The nominal walking policy continues through the fall.

    Its recurrent state (previous action, gait phase, command) comes from
    `observation_history` ([T, 100] policy inputs up to and including the switch step, e.g.
    a dataset's `observation.policy_input[:k+1]`) when given: the policy then continues
    exactly where the recording was. Otherwise from the current state: the previous action
    is the one behind the current PD target (data.ctrl), the phase restarts at (0, pi) and
    the command is `command` (default: stand still).
    """

    name = "nominal"

    def __init__(self, policy: NominalPolicy, command=(0.0, 0.0, 0.0), observation_history: np.ndarray | None = None):
        self.policy = policy
        self.command = np.asarray(command, dtype=np.float64)
        self.history = None if observation_history is None else np.asarray(observation_history, dtype=np.float32)
        if self.history is not None and (self.history.size == 0 or self.history.shape[-1] != OBS_DIM):
            raise FalldataError(f"nominal observation history must be [T, {OBS_DIM}], got {self.history.shape}")

    def reset(self, model, data, robot) -> None:
        c = self.policy.contract
        self._ids = actuator_ids(robot, model)
        self._phase = GaitPhase(1)
        if self.history is not None:
            last = self.history.reshape(-1, OBS_DIM)[-1]
            self._last_action = last[OBS_SLICES["actions"]].copy()
            self._phase.phase[0] = np.arctan2(last[OBS_SLICES["sin_phase"]], last[OBS_SLICES["cos_phase"]])
            self._command = np.concatenate([last[OBS_SLICES["command_lin_vel"]], last[OBS_SLICES["command_ang_vel"]]])
        else:
            self._last_action = ((data.ctrl[self._ids] - c.default_joint_pos) / c.action_scale).astype(np.float32)
            self._command = self.command.copy()
        self._command = self._command.astype(np.float64)
        self._obs = np.zeros((1, OBS_DIM), dtype=np.float32)

    @property
    def batch_key(self) -> int:
        """Controllers with the same key share one batched policy call (`step_commands`)."""
        return id(self.policy)

    def observe(self, model, data, robot) -> np.ndarray:
        """[100] float32: the walking policy's input at this step."""
        c = self.policy.contract
        quat = data.qpos[3:7]
        build_observation(
            self._obs, self._last_action[None], data.qvel[3:6][None], self._command[None], self._phase.phase,
            (data.qpos[robot.qpos_adr] - c.default_joint_pos)[None], data.qvel[robot.dof_adr][None],
            projected_gravity(quat)[None],
        )
        return self._obs[0]

    def act_batch(self, observations: np.ndarray) -> np.ndarray:
        """[n, 100] -> [n, 29] raw actions: one call of the walking policy."""
        return self.policy.act(observations)

    def command_from_action(self, action: np.ndarray, model, data, robot) -> PdCommand:
        """This step's command from the policy's raw `action` [29]."""
        c = self.policy.contract
        action = np.clip(action, -ACTION_CLIP, ACTION_CLIP)
        self._last_action = action.astype(np.float32)
        self._phase.advance(self._command[None])
        return PdCommand(c.default_joint_pos + c.action_scale * action, c.kp.copy(), c.kd.copy())

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self.command_from_action(self.act_batch(self.observe(model, data, robot)[None])[0], model, data, robot)


class DefaultPoseController:
    """Hold DEFAULT_POSE_ARM_RAD over the default stance with the nominal PD gains."""

    name = "default-pose"

    def reset(self, model, data, robot) -> None:
        kp, kd = nominal_gains(robot)
        self._command = PdCommand(default_pose(robot), kp, kd)

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self._command


class DampingController:
    """Damping mode: kp ~ 0, kd = 10, target = the joint positions at the switch.

    Known simulation artifact, kept because the gains are the paper's: on the 5 N*m wrist
    joints (effective inertia ~0.012-0.015 kg*m^2) kd = 10 saturates above 0.5 rad/s, and
    the clamped torque changes the speed by dt*5/I ~ 1.7 rad/s per 5 ms step, more than the
    1 rad/s linear band; such a wrist then chatters at +-0.5-1 rad/s, reversing every step,
    instead of settling (implicitfast integrates the unclamped damper exactly; the clamp
    makes it explicit). Bounded, and its torques stay within the 5 N*m rating.
    """

    name = "damping"

    def __init__(self, kp_nm_per_rad: float = DAMPING_KP_NM_PER_RAD, kd_nms_per_rad: float = DAMPING_KD_NMS_PER_RAD):
        self.kp, self.kd = kp_nm_per_rad, kd_nms_per_rad

    def reset(self, model, data, robot) -> None:
        n = robot.n_joints
        self._command = PdCommand(data.qpos[robot.qpos_adr].copy(), np.full(n, self.kp), np.full(n, self.kd))

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self._command


BASELINES = ("nominal", "default-pose", "damping")


def make_baseline(name: str, policy: NominalPolicy | None = None, **nominal_options) -> ProtectiveController:
    """A baseline by its paper name; `nominal` needs the walking policy."""
    if name == "nominal":
        if policy is None:
            raise FalldataError("the nominal baseline needs the nominal policy")
        return NominalController(policy, **nominal_options)
    if name == "default-pose":
        return DefaultPoseController()
    if name == "damping":
        return DampingController()
    raise FalldataError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")


def make_controller(name: str, policy: NominalPolicy | None = None, **nominal_options) -> ProtectiveController:
    """The controller a CLI name means: a baseline (`nominal` needs the walking policy and takes
    NominalController's options) or an exported protective policy, PATH.onnx."""
    if name in BASELINES:
        return make_baseline(name, policy, **nominal_options)
    if name.endswith(".onnx"):
        return OnnxController(name)
    raise FalldataError(f"unknown controller {name!r}: use {', '.join(BASELINES)} or PATH.onnx")


def check_controller_name(name: str) -> None:
    """Refuse, in one line and before any work starts, a name `make_controller` would not resolve
    (a PATH.onnx is loaded once, so a missing or mismatched file fails now, not in a worker)."""
    if name not in BASELINES:
        make_controller(name)


def step_commands(controllers: Sequence[ProtectiveController], models: Sequence[mujoco.MjModel],
                  datas: Sequence[mujoco.MjData], robot: RobotModel) -> list[PdCommand]:
    """Every controller's `targets_and_gains` for this step, in order. Controllers that run a
    policy (`observe` / `act_batch` / `command_from_action`) and share a `batch_key` share one batched
    call: ONNX Runtime computes each row as it would alone (tests/protect/test_controllers.py),
    so a controller's commands do not depend on the others beside it."""
    commands: list[PdCommand | None] = [None] * len(controllers)
    groups: dict = {}
    for k, controller in enumerate(controllers):
        key = getattr(controller, "batch_key", None)
        if key is None:
            commands[k] = controller.targets_and_gains(models[k], datas[k], robot)
        else:
            groups.setdefault(key, []).append(k)
    for rows in groups.values():
        observations = np.stack([controllers[k].observe(models[k], datas[k], robot) for k in rows])
        actions = controllers[rows[0]].act_batch(observations)
        for k, action in zip(rows, actions):
            commands[k] = controllers[k].command_from_action(action, models[k], datas[k], robot)
    return commands


# -- exported protective policy ---------------------------------------------------------------
class OnnxController:
    """An exported protective policy (ONNX) under the contract above."""

    name = "onnx"

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if not self.path.is_file():
            raise FalldataError(f"protective policy not found: {self.path}")
        self._batch_key = ("onnx", str(self.path.resolve()))
        self._session = onnx_session(self.path, f"protective policy {self.path}")
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1 or not inputs[0].shape or inputs[0].shape[-1] != PROTECTIVE_OBS_DIM:
            raise FalldataError(
                f"protective policy {self.path}: expected one input of size {PROTECTIVE_OBS_DIM} "
                f"({PROTECTIVE_HISTORY} frames x {PROTECTIVE_FRAME_DIM}), got {[(i.name, i.shape) for i in inputs]}"
            )
        if not outputs or not outputs[0].shape or outputs[0].shape[-1] != PROTECTIVE_ACTION_DIM:
            raise FalldataError(f"protective policy {self.path}: expected {PROTECTIVE_ACTION_DIM} actions, "
                                f"got output shape {outputs[0].shape if outputs else None}")
        self._input = inputs[0].name
        try:
            self.metadata = {k: json.loads(v) for k, v in session_metadata(self._session).items()}
        except json.JSONDecodeError as exc:
            raise FalldataError(f"protective policy {self.path}: metadata is not JSON ({exc})") from None
        self.last_observation: np.ndarray | None = None

    def _vector(self, key: str, fallback: np.ndarray, n: int) -> np.ndarray:
        value = np.asarray(self.metadata.get(key, fallback), dtype=np.float64)
        if value.shape != (n,):
            raise FalldataError(f"protective policy {self.path}: metadata {key!r} must have {n} values")
        return value

    def reset(self, model, data, robot) -> None:
        n = robot.n_joints
        if n != PROTECTIVE_ACTION_DIM:
            raise FalldataError(f"protective policy drives {PROTECTIVE_ACTION_DIM} joints, robot has {n}")
        kp, kd = nominal_gains(robot)
        self._default = self._vector("default_joint_pos", default_joint_pos(robot), n)
        self._kp, self._kd = self._vector("kp", kp, n), self._vector("kd", kd, n)
        self._scale = float(self.metadata.get("action_scale", 0.25))
        self._velocity_limit = joint_velocity_limits(robot)
        self._last_action = np.zeros(n)
        frame = self._frame(data, robot)
        self._history = deque([frame] * PROTECTIVE_HISTORY, maxlen=PROTECTIVE_HISTORY)

    def _frame(self, data, robot) -> np.ndarray:
        return frame_from_data(data, robot.qpos_adr, robot.dof_adr, self._default, self._last_action)

    @property
    def batch_key(self) -> tuple:
        """Controllers of the same policy file share one batched ONNX call (`step_commands`)."""
        return self._batch_key

    def observe(self, model, data, robot) -> np.ndarray:
        """[475] float32: this step's frame appended to the history, oldest first."""
        self._history.append(self._frame(data, robot))
        self.last_observation = np.concatenate(self._history).astype(np.float32)
        return self.last_observation

    def act_batch(self, observations: np.ndarray) -> np.ndarray:
        """[n, 475] -> [n, 29] raw actions: one ONNX call."""
        return self._session.run(None, {self._input: np.asarray(observations, dtype=np.float32)})[0]

    def command_from_action(self, action: np.ndarray, model, data, robot) -> PdCommand:
        """This step's command from the policy's raw `action` [29], bounded by the joint limits."""
        action = np.clip(action, -ACTION_CLIP, ACTION_CLIP)
        self._last_action = action.astype(np.float64)
        target = bound_targets(self._default + self._scale * self._last_action, data.qpos[robot.qpos_adr],
                               robot.joint_range, self._velocity_limit)
        return PdCommand(target, self._kp, self._kd)

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self.command_from_action(self.act_batch(self.observe(model, data, robot)[None])[0], model, data, robot)
