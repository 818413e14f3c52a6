"""The nominal walking policy: an ONNX actor plus its observation contract.

Contract (holosoma G1 29-DoF locomotion, see README "Policy contract"):
- input `actor_obs` [batch, 100] float32, output `action` [batch, 29];
- ONNX metadata (JSON values): `dof_names` (29 joint names, the action order), `kp`, `kd`
  (per joint, N*m/rad and N*m*s/rad), optional `command_ranges`, `default_joint_pos`,
  `action_scale`;
- joint target = default_joint_pos + action_scale * clip(action, -100, 100), at 50 Hz;
- observation = the terms of OBSERVATION_TERMS concatenated in that (alphabetical) order;
- optional metadata `observation_noise`: the uniform noise half-widths the policy was
  trained with, per term, in the term's raw unit before scaling (`dof_pos` rad, `dof_vel`
  rad/s, `base_ang_vel` rad/s, `projected_gravity` unit vector); the sensor-noise factor
  scales these. The shipped holosoma policies carry no such key: their published values
  are in TRAINING_NOISE_BY_SHA256.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from falldata.assets import resolve_policy, sha256_file
from falldata.contracts.onnx import onnx_session, session_metadata
from falldata.errors import FalldataError

#: holosoma's G1 default pose (rad), by joint name; used when the ONNX file has none.
G1_DEFAULT_JOINT_POS = {
    "left_hip_pitch_joint": -0.312, "left_knee_joint": 0.669, "left_ankle_pitch_joint": -0.363,
    "right_hip_pitch_joint": -0.312, "right_knee_joint": 0.669, "right_ankle_pitch_joint": -0.363,
    "left_shoulder_pitch_joint": 0.2, "left_shoulder_roll_joint": 0.2, "left_elbow_joint": 0.6,
    "right_shoulder_pitch_joint": 0.2, "right_shoulder_roll_joint": -0.2, "right_elbow_joint": 0.6,
}

#: The observation terms that carry noise, and the proprioception field each corrupts.
NOISY_TERMS = ("dof_pos", "dof_vel", "base_ang_vel", "projected_gravity")

#: holosoma's G1 29-DoF locomotion observation noise (config_values/loco/g1/observation.py,
#: `g1_29dof_loco_single_wolinvel`, actor terms; uniform, added before scaling, no noise
#: level multiplier): joint position 0.01 rad, joint velocity 0.1 rad/s, and none on the
#: IMU (base angular velocity, projected gravity). Both shipped policies (PPO and FastSAC)
#: were trained with this observation config. Keyed by the ONNX files' SHA-256.
HOLOSOMA_G1_LOCO_NOISE = {"dof_pos": 0.01, "dof_vel": 0.1, "base_ang_vel": 0.0, "projected_gravity": 0.0}
TRAINING_NOISE_BY_SHA256 = {
    "c9d310f479c2da1e86f468de24f64e102a2a275c14eed0fa341473612d942294": HOLOSOMA_G1_LOCO_NOISE,   # ppo
    "8346fd90778439395922a8c7256f24125ae84b8dea949128bac9e23c02bc7717": HOLOSOMA_G1_LOCO_NOISE,   # fastsac
}

#: (name, size) of each observation term, in the order the policy expects (alphabetical).
OBSERVATION_TERMS = (
    ("actions", 29),            # previous raw action
    ("base_ang_vel", 3),        # pelvis angular velocity, body frame, x 0.25
    ("command_ang_vel", 1),     # yaw rate command, rad/s
    ("command_lin_vel", 2),     # vx, vy command, m/s
    ("cos_phase", 2),           # gait phase (left, right)
    ("dof_pos", 29),            # q - q_default, rad
    ("dof_vel", 29),            # dq x 0.05
    ("projected_gravity", 3),   # gravity unit vector in the pelvis frame
    ("sin_phase", 2),
)
OBS_DIM = sum(size for _, size in OBSERVATION_TERMS)
ANG_VEL_SCALE = 0.25
DOF_VEL_SCALE = 0.05
ACTION_CLIP = 100.0
GAIT_PERIOD_S = 1.0
CONTROL_DT_S = 0.02
STAND_COMMAND_NORM = 0.01


def _term_slices() -> dict[str, slice]:
    slices, start = {}, 0
    for name, size in OBSERVATION_TERMS:
        slices[name] = slice(start, start + size)
        start += size
    return slices


OBS_SLICES = _term_slices()


@dataclass(frozen=True)
class PolicyContract:
    """What the simulator needs to know about a nominal policy, read from its ONNX file."""

    path: Path
    sha256: str
    dof_names: tuple[str, ...]
    kp: np.ndarray                  # [29] N*m/rad
    kd: np.ndarray                  # [29] N*m*s/rad
    default_joint_pos: np.ndarray   # [29] rad
    action_scale: float
    command_ranges: dict[str, tuple[float, float]]
    #: Uniform noise half-widths the policy was trained with, per NOISY_TERMS term (raw
    #: units); None when neither the ONNX metadata nor TRAINING_NOISE_BY_SHA256 knows them.
    training_noise: dict[str, float] | None = None


def _metadata(session, path: Path) -> dict:
    raw = session_metadata(session)
    missing = [key for key in ("dof_names", "kp", "kd") if key not in raw]
    if missing:
        raise FalldataError(f"policy {path} lacks ONNX metadata {missing} (see README policy contract)")
    try:
        return {key: json.loads(value) for key, value in raw.items()}
    except json.JSONDecodeError as exc:
        raise FalldataError(f"policy {path}: metadata is not JSON ({exc})") from None


def _training_noise(meta: dict, sha256: str, path: Path) -> dict[str, float] | None:
    """The policy's training observation noise: ONNX metadata first, then the table of shipped policies."""
    raw = meta.get("observation_noise")
    if raw is None:
        known = TRAINING_NOISE_BY_SHA256.get(sha256)
        return dict(known) if known is not None else None
    if not isinstance(raw, dict) or any(k not in NOISY_TERMS for k in raw) or \
            any(not isinstance(v, (int, float)) or v < 0 for v in raw.values()):
        raise FalldataError(f"policy {path}: metadata observation_noise must map {NOISY_TERMS} to half-widths >= 0")
    return {term: float(raw.get(term, 0.0)) for term in NOISY_TERMS}


def _dynamic_batch_model(path: Path) -> bytes:
    """The ONNX graph with its batch dimension made symbolic, so one call serves many envs."""
    import onnx

    model = onnx.load(str(path))
    for value in list(model.graph.input) + list(model.graph.output):
        dims = value.type.tensor_type.shape.dim
        if dims:
            dims[0].dim_param = "batch"
    return model.SerializeToString()


class NominalPolicy:
    """Batched ONNX inference of the nominal walking policy on one CPU thread."""

    def __init__(self, name_or_path: str = "ppo"):
        path = resolve_policy(name_or_path)
        session = onnx_session(path, f"policy {path}")
        meta = _metadata(session, path)
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or inputs[0].shape[-1] != OBS_DIM:
            raise FalldataError(
                f"policy {path}: expected one input of size {OBS_DIM}, got {[(i.name, i.shape) for i in inputs]}"
            )
        dof_names = tuple(meta["dof_names"])
        n = len(dof_names)
        if outputs[0].shape[-1] != n or len(meta["kp"]) != n or len(meta["kd"]) != n:
            raise FalldataError(f"policy {path}: action size, dof_names, kp and kd disagree")
        default = meta.get("default_joint_pos")
        if default is None:
            default = [G1_DEFAULT_JOINT_POS.get(name, 0.0) for name in dof_names]
        ranges = meta.get("command_ranges", {"lin_vel_x": [-1, 1], "lin_vel_y": [-1, 1], "ang_vel_yaw": [-1, 1]})
        sha256 = sha256_file(path)
        self.contract = PolicyContract(
            path=path,
            sha256=sha256,
            dof_names=dof_names,
            kp=np.asarray(meta["kp"], dtype=np.float64),
            kd=np.asarray(meta["kd"], dtype=np.float64),
            default_joint_pos=np.asarray(default, dtype=np.float64),
            action_scale=float(meta.get("action_scale", 0.25)),
            command_ranges={key: (float(lo), float(hi)) for key, (lo, hi) in ranges.items() if key != "heading"},
            training_noise=_training_noise(meta, sha256, path),
        )
        self._session = onnx_session(_dynamic_batch_model(path), f"policy {path}")
        self._input_name = inputs[0].name

    def act(self, observations: np.ndarray) -> np.ndarray:
        """[batch, 100] float32 observations -> [batch, 29] raw actions (float32)."""
        return self._session.run(None, {self._input_name: observations})[0]


class GaitPhase:
    """Per-env gait clock: phases start at (0, pi), advance 2*pi*dt/period, held at pi when standing."""

    def __init__(self, n_envs: int):
        self.phase = np.zeros((n_envs, 2))
        self.reset(np.arange(n_envs))

    def reset(self, env_ids) -> None:
        self.phase[env_ids] = (0.0, np.pi)

    def advance(self, commands: np.ndarray) -> None:
        self.phase += 2.0 * np.pi * CONTROL_DT_S / GAIT_PERIOD_S
        self.phase = np.mod(self.phase + np.pi, 2.0 * np.pi) - np.pi
        standing = np.linalg.norm(commands, axis=1) < STAND_COMMAND_NORM
        self.phase[standing] = np.pi


def build_observation(
    out: np.ndarray,
    last_action: np.ndarray,
    base_ang_vel: np.ndarray,
    command: np.ndarray,
    phase: np.ndarray,
    dof_pos_rel: np.ndarray,
    dof_vel: np.ndarray,
    projected_gravity: np.ndarray,
) -> None:
    """Fill `out` [batch, 100] with the policy observation, term by term."""
    out[:, OBS_SLICES["actions"]] = last_action
    out[:, OBS_SLICES["base_ang_vel"]] = base_ang_vel * ANG_VEL_SCALE
    out[:, OBS_SLICES["command_ang_vel"]] = command[:, 2:3]
    out[:, OBS_SLICES["command_lin_vel"]] = command[:, 0:2]
    out[:, OBS_SLICES["cos_phase"]] = np.cos(phase)
    out[:, OBS_SLICES["dof_pos"]] = dof_pos_rel
    out[:, OBS_SLICES["dof_vel"]] = dof_vel * DOF_VEL_SCALE
    out[:, OBS_SLICES["projected_gravity"]] = projected_gravity
    out[:, OBS_SLICES["sin_phase"]] = np.sin(phase)
