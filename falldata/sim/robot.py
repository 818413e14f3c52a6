"""The simulated robot: the G1 MJCF turned into what the fall generator needs.

`build_robot` loads an MJCF (default: Menagerie G1 scene) through MjSpec and
- replaces the position actuators by a torque PD with the policy's kp/kd
  (tau = kp*(target - q) - kd*dq, evaluated by MuJoCo at every 5 ms step = 200 Hz,
  clipped to each joint's actuatorfrcrange);
- adds sensors read at every sim step: per-body ground contact (count + net force),
  per-protected-geom ground contact, actuator torque and joint-limit torque per joint;
- adds disabled slots for trip geometry (boxes and one heightfield) that the foot-trip
  factor moves into place per episode without recompiling;
- matches the joint dynamics of the model the walking policy was trained on (holosoma's
  G1 config): per-joint armature from TRAINING_ARMATURE and no joint friction loss
  (the Menagerie G1 has armature 0.01 and frictionloss 0.3 on every joint).
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from falldata.assets import default_scene_xml
from falldata.errors import FalldataError
from falldata.contracts.walking import PolicyContract

SIM_DT_S = 0.005            # 200 Hz physics and PD
SUBSTEPS = 4                # per 50 Hz control step
FOOT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link")
ROOT_BODY = "pelvis"
#: Protected parts (paper: head and hands), keyed by collision geom: the head is a geom on
#: torso_link, the hands are geoms on the wrist yaw links. Each entry lists mesh names (full
#: Menagerie model) and geom names (capsule model, scene_mjx.xml).
PROTECTED_GEOMS = {
    "head": ("head_link", "head_collision"),
    "left_hand": ("left_wrist_yaw_link", "left_rubber_hand", "left_hand_collision"),
    "right_hand": ("right_wrist_yaw_link", "right_rubber_hand", "right_hand_collision"),
}
N_OBSTACLE_SLOTS = 6
HFIELD_ROWS = 48
HFIELD_HALF_SIZE_M = 1.2     # heightfield patch is 2.4 m x 2.4 m
HFIELD_MAX_HEIGHT_M = 0.15
DISABLED_Z_M = -5.0
#: Rotor armature (kg m^2) per G1 joint kind in holosoma's robot config
#: (src/holosoma/holosoma/config_values/robot.py, `g1_29dof`, `dof_armature_list`; IsaacGym
#: applies it per joint). holosoma's training URDF has no <dynamics> tags, so passive joint
#: damping and friction were 0 in training: JOINT_FRICTIONLOSS = 0 matches that.
#: Keyed by the joint-name suffix after "left_"/"right_"; the same on both sides.
TRAINING_ARMATURE = {
    "hip_pitch_joint": 0.010177520, "hip_roll_joint": 0.025101925, "hip_yaw_joint": 0.010177520,
    "knee_joint": 0.025101925, "ankle_pitch_joint": 0.007219450, "ankle_roll_joint": 0.007219450,
    "waist_yaw_joint": 0.010177520, "waist_roll_joint": 0.007219450, "waist_pitch_joint": 0.007219450,
    "shoulder_pitch_joint": 0.003609725, "shoulder_roll_joint": 0.003609725, "shoulder_yaw_joint": 0.003609725,
    "elbow_joint": 0.003609725, "wrist_roll_joint": 0.003609725, "wrist_pitch_joint": 0.00425,
    "wrist_yaw_joint": 0.00425,
}
JOINT_FRICTIONLOSS = 0.0


@dataclass
class RobotModel:
    """A compiled model plus the index maps that the simulator and recorders use."""

    model: mujoco.MjModel
    xml_path: Path
    model_sha256: str                      # hash of the *unmodified* compiled MJCF
    joint_names: tuple[str, ...]           # policy (= actuator) order
    qpos_adr: np.ndarray                   # [29] index into qpos per joint
    dof_adr: np.ndarray                    # [29] index into qvel per joint
    body_names: tuple[str, ...]            # robot bodies (excludes world), recording order
    body_ids: np.ndarray
    foot_body_ids: np.ndarray
    torso_body_id: int
    protected_names: tuple[str, ...]       # parts: head, left_hand, right_hand
    protected_geom_ids: dict[str, list[int]]
    obstacle_geom_ids: np.ndarray
    hfield_geom_id: int
    hfield_id: int
    # sensordata slices
    body_contact_adr: np.ndarray           # [nbody, 4]: found, fx, fy, fz
    protected_contact_adr: np.ndarray      # [n protected geoms, 4]: found, fx, fy, fz
    protected_contact_part: np.ndarray     # [n protected geoms] index into protected_names
    actuator_torque_adr: np.ndarray        # [29]
    limit_torque_adr: np.ndarray           # [29]
    joint_range: np.ndarray                # [29, 2] rad
    torque_limit: np.ndarray               # [29] N*m
    body_mass: np.ndarray                  # [nbody] kg
    geom_names: tuple[str, ...] = field(default_factory=tuple)
    #: With `touch_sensors` (build_robot): found + net force of *every* contact (ground, obstacles
    #: and other robot links) of each robot body, [nbody, 4] in body_names order, and of each
    #: protected geom, {geom id: [4]}; the protective env reads its per-part forces from them.
    body_touch_adr: np.ndarray | None = None
    geom_touch_adr: dict[int, np.ndarray] = field(default_factory=dict)
    #: With `touch_sensors`: found + force of the strongest contact between two robot links, [4].
    self_contact_adr: np.ndarray | None = None
    #: With `floor_gap_sensors` and a FLOOR_GEOM in the scene: each protected geom's signed distance
    #: to the floor plane (m, capped at FLOOR_GAP_CUTOFF_M), {geom id: sensordata address}.
    geom_floor_gap_adr: dict[int, int] = field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


def model_hash(model: mujoco.MjModel) -> str:
    size = mujoco.mj_sizeModel(model)
    buffer = np.zeros(size, dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def _load_spec(xml_path: Path) -> mujoco.MjSpec:
    if not xml_path.is_file():
        raise FalldataError(f"robot model not found: {xml_path}")
    try:
        return mujoco.MjSpec.from_file(str(xml_path))
    except Exception as exc:
        raise FalldataError(f"robot model {xml_path} is not valid MJCF: {str(exc).splitlines()[0]}") from None


def _name_collision_geoms(spec: mujoco.MjSpec) -> None:
    """Give every colliding geom a unique name (mesh name where there is one)."""
    used = {g.name for g in spec.geoms if g.name}
    for index, geom in enumerate(spec.geoms):
        if geom.name or not (geom.contype or geom.conaffinity):
            continue
        base = geom.meshname or f"{geom.parent.name}_geom"
        name = base if base not in used else f"{base}_{index}"
        geom.name = name
        used.add(name)


def _training_joint_dynamics(spec: mujoco.MjSpec) -> int:
    """Set armature and friction loss of the G1 joints to holosoma's training values; returns how many."""
    changed = 0
    for joint in spec.joints:
        kind = joint.name.removeprefix("left_").removeprefix("right_")
        if kind in TRAINING_ARMATURE:
            joint.armature = TRAINING_ARMATURE[kind]
            joint.frictionloss = JOINT_FRICTIONLOSS
            changed += 1
    return changed


def _pd_actuators(spec: mujoco.MjSpec, policy: PolicyContract) -> None:
    by_joint = {a.target: a for a in spec.actuators}
    for delete in list(spec.actuators):
        spec.delete(delete)
    for name, kp, kd in zip(policy.dof_names, policy.kp, policy.kd):
        if name not in by_joint:
            raise FalldataError(f"robot model has no actuated joint {name!r} that the policy drives")
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[:3] = [kp, 0, 0]
        act.biasprm[:3] = [0, -kp, -kd]
        act.ctrllimited = False


def _add_trip_slots(spec: mujoco.MjSpec) -> None:
    world = spec.worldbody
    for k in range(N_OBSTACLE_SLOTS):
        world.add_geom(
            name=f"trip_box_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5, 0.5, 0.5],
            pos=[0, 0, DISABLED_Z_M], contype=1, conaffinity=1, rgba=[0.8, 0.5, 0.2, 1],
        )
    spec.add_hfield(
        name="trip_terrain", nrow=HFIELD_ROWS, ncol=HFIELD_ROWS,
        size=[HFIELD_HALF_SIZE_M, HFIELD_HALF_SIZE_M, HFIELD_MAX_HEIGHT_M, 0.05],
        userdata=[0.0] * (HFIELD_ROWS * HFIELD_ROWS),
    )
    world.add_geom(
        name="trip_terrain", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="trip_terrain",
        pos=[0, 0, DISABLED_Z_M], contype=1, conaffinity=1, rgba=[0.5, 0.6, 0.4, 1],
    )


def _disable_trip_slots(model: mujoco.MjModel, slot_ids: list[int]) -> None:
    """Turn the compiled trip slots into movable, disabled geoms.

    MuJoCo treats world-body geoms as static: only geoms compiled as colliding enter the
    world body's collision BVH, their BVH boxes are fixed at compile time, and a geom
    compiled at identity orientation keeps the world's orientation whatever geom_quat says
    (geom_sameframe). The slots are therefore compiled colliding, then disabled here; their
    frame is recomputed from geom_pos/geom_quat, and the world BVH boxes are unbounded so
    that moved slots are never culled.
    """
    model.geom_contype[slot_ids] = 0
    model.geom_conaffinity[slot_ids] = 0
    model.geom_sameframe[slot_ids] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
    start, count = model.body_bvhadr[0], model.body_bvhnum[0]
    model.bvh_aabb[start:start + count] = [0.0, 0.0, 0.0, 1e10, 1e10, 1e10]


def _add_ground_contact_sensor(spec: mujoco.MjSpec, name: str, objtype, objname: str) -> None:
    """Contact count and net force between `objname` and anything on the world body (dim 4)."""
    spec.add_sensor(
        name=name, type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=objtype, objname=objname,
        reftype=mujoco.mjtObj.mjOBJ_BODY, refname="world",
        intprm=[_contact_dataspec("found force"), 3, 1],   # reduce = net force, 1 slot
    )


#: The scene's ground plane (the Menagerie scene's, and the protective stages').
FLOOR_GEOM = "floor"
#: Floor-gap sensors report distances up to this (m); beyond it they read this value.
FLOOR_GAP_CUTOFF_M = 0.5


def _add_touch_sensors(spec: mujoco.MjSpec, body_names, protected_geoms, floor_gaps: bool = False) -> None:
    """Contact count and net force of all contacts of each body and protected geom (dim 4): with
    no reference object a sensor matches contacts with anything, other robot links included.
    With `floor_gaps` and a FLOOR_GEOM, also each protected geom's signed distance to it (dim 1;
    MuJoCo's collision distance of the geom's convex hull, computed in C every step like the
    contacts). MuJoCo Warp puts what these sensors collide into its contact list, so models for
    the Warp engine go without them."""
    def add(name: str, objtype, objname: str) -> None:
        spec.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=objtype, objname=objname,
                        intprm=[_contact_dataspec("found force"), 3, 1])
    for name in body_names:
        add(f"touch_{name}", mujoco.mjtObj.mjOBJ_BODY, name)
    for geoms in protected_geoms.values():
        for geom in geoms:
            add(f"touchg_{geom}", mujoco.mjtObj.mjOBJ_GEOM, geom)
    # The largest single contact between two parts of the robot (the root body's subtree on both
    # sides: links that MuJoCo lets collide, i.e. not the same or parent/child links).
    root = ROOT_BODY
    spec.add_sensor(name="self_contact_max", type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=mujoco.mjtObj.mjOBJ_XBODY,
                    objname=root, reftype=mujoco.mjtObj.mjOBJ_XBODY, refname=root,
                    intprm=[_contact_dataspec("found force"), 2, 1])     # reduce = max force, 1 slot
    if floor_gaps and any(g.name == FLOOR_GEOM for g in spec.geoms):
        for geoms in protected_geoms.values():
            for geom in geoms:
                spec.add_sensor(name=f"floorgap_{geom}", type=mujoco.mjtSensor.mjSENS_GEOMDIST,
                                objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=geom,
                                reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=FLOOR_GEOM, cutoff=FLOOR_GAP_CUTOFF_M)


def _add_sensors(spec: mujoco.MjSpec, body_names, protected_geoms, joint_names) -> None:
    for name in body_names:
        _add_ground_contact_sensor(spec, f"contact_{name}", mujoco.mjtObj.mjOBJ_BODY, name)
    for part, geoms in protected_geoms.items():
        for geom in geoms:
            _add_ground_contact_sensor(spec, f"protected_{part}_{geom}", mujoco.mjtObj.mjOBJ_GEOM, geom)
    for name in joint_names:
        spec.add_sensor(name=f"tau_{name}", type=mujoco.mjtSensor.mjSENS_JOINTACTFRC,
                        objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=name)
    for name in joint_names:
        spec.add_sensor(name=f"limit_{name}", type=mujoco.mjtSensor.mjSENS_JOINTLIMITFRC,
                        objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=name)


def _contact_dataspec(fields: str) -> int:
    bits = {"found": mujoco.mjtConDataField.mjCONDATA_FOUND, "force": mujoco.mjtConDataField.mjCONDATA_FORCE}
    return sum(1 << int(bits[f]) for f in fields.split())


#: Robots built in this process, by (model file and its mtime and size, contract): worker
#: processes forked after the parent's first build inherit them.
_BUILT: dict[tuple, RobotModel] = {}


def build_robot(policy: PolicyContract, xml_path: Path | None = None, touch_sensors: bool = False,
                floor_gap_sensors: bool = False) -> RobotModel:
    """The instrumented model for `policy` from `xml_path` (default: Menagerie G1); with
    `touch_sensors`, also the all-contacts sensors of RobotModel.body_touch_adr (the protective env's),
    and with `floor_gap_sensors` as well the protected geoms' floor gaps (RobotModel.geom_floor_gap_adr).

    Compiled once per process and input (~1 s); every call returns its own copy (~0.06 s), so
    that no caller sees another's edits."""
    xml_path = Path(xml_path) if xml_path is not None else default_scene_xml()
    try:
        stat = xml_path.stat()
    except OSError:
        return _compile_robot(policy, xml_path, touch_sensors, floor_gap_sensors)   # its error message is _compile_robot's
    key = (str(xml_path.resolve()), stat.st_mtime_ns, stat.st_size, policy.sha256, policy.dof_names,
           policy.kp.tobytes(), policy.kd.tobytes(), np.asarray(policy.default_joint_pos).tobytes(), touch_sensors,
           floor_gap_sensors)
    if key not in _BUILT:
        _BUILT[key] = _compile_robot(policy, xml_path, touch_sensors, floor_gap_sensors)
    return copy.deepcopy(_BUILT[key])


def _compile_robot(policy: PolicyContract, xml_path: Path, touch_sensors: bool = False,
                   floor_gap_sensors: bool = False) -> RobotModel:
    spec = _load_spec(xml_path)
    try:
        base_hash = model_hash(spec.copy().compile() if hasattr(spec, "copy") else spec.compile())
    except Exception as exc:
        raise FalldataError(f"robot model {xml_path} does not compile: {str(exc).splitlines()[0]}") from None
    spec = _load_spec(xml_path)
    spec.option.timestep = SIM_DT_S
    _training_joint_dynamics(spec)
    _name_collision_geoms(spec)
    _pd_actuators(spec, policy)
    robot_bodies = [b.name for b in spec.bodies if b.name != "world" and b.name]
    if ROOT_BODY not in robot_bodies or any(f not in robot_bodies for f in FOOT_BODIES):
        raise FalldataError(f"robot model {xml_path} lacks {ROOT_BODY!r} or the foot bodies {FOOT_BODIES}")
    collision_geoms = {}
    for g in spec.geoms:
        if g.contype or g.conaffinity or g.classname.name == "collision":
            for key in (g.meshname, g.name):
                if key:
                    collision_geoms.setdefault(key, g.name)
    protected = {
        part: sorted({collision_geoms[k] for k in keys if k in collision_geoms})
        for part, keys in PROTECTED_GEOMS.items()
    }
    protected = {part: geoms for part, geoms in protected.items() if geoms}
    _add_trip_slots(spec)
    _add_sensors(spec, robot_bodies, protected, policy.dof_names)
    if touch_sensors:
        _add_touch_sensors(spec, robot_bodies, protected, floor_gaps=floor_gap_sensors)
    try:
        model = spec.compile()
    except Exception as exc:
        raise FalldataError(f"robot model {xml_path} does not compile: {str(exc).splitlines()[0]}") from None

    _disable_trip_slots(model, [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"trip_box_{k}")
                                for k in range(N_OBSTACLE_SLOTS)]
                        + [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "trip_terrain")])

    def sensor_adr(name: str, width: int) -> np.ndarray:
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        start = model.sensor_adr[sid]
        return np.arange(start, start + width)

    joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in policy.dof_names]
    body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in robot_bodies])
    protected_names = tuple(protected)
    protected_geom_ids = {
        part: [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms]
        for part, geoms in protected.items()
    }
    return RobotModel(
        model=model,
        xml_path=xml_path,
        model_sha256=base_hash,
        joint_names=tuple(policy.dof_names),
        qpos_adr=model.jnt_qposadr[joint_ids].copy(),
        dof_adr=model.jnt_dofadr[joint_ids].copy(),
        body_names=tuple(robot_bodies),
        body_ids=body_ids,
        foot_body_ids=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f) for f in FOOT_BODIES]),
        torso_body_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
        if "torso_link" in robot_bodies else int(body_ids[0]),
        protected_names=protected_names,
        protected_geom_ids=protected_geom_ids,
        obstacle_geom_ids=np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"trip_box_{k}") for k in range(N_OBSTACLE_SLOTS)]
        ),
        hfield_geom_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "trip_terrain"),
        hfield_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "trip_terrain"),
        body_contact_adr=np.stack([sensor_adr(f"contact_{n}", 4) for n in robot_bodies]),
        protected_contact_adr=np.array(
            [sensor_adr(f"protected_{part}_{g}", 4) for part in protected_names for g in protected[part]],
            dtype=np.int64,
        ).reshape(-1, 4),
        protected_contact_part=np.array(
            [k for k, part in enumerate(protected_names) for _ in protected[part]], dtype=np.int64
        ),
        actuator_torque_adr=np.concatenate([sensor_adr(f"tau_{n}", 1) for n in policy.dof_names]),
        limit_torque_adr=np.concatenate([sensor_adr(f"limit_{n}", 1) for n in policy.dof_names]),
        joint_range=model.jnt_range[joint_ids].copy(),
        torque_limit=model.jnt_actfrcrange[joint_ids, 1].copy(),
        body_mass=model.body_mass[body_ids].copy(),
        geom_names=tuple(model.geom(i).name for i in range(model.ngeom)),
        body_touch_adr=np.stack([sensor_adr(f"touch_{n}", 4) for n in robot_bodies]) if touch_sensors else None,
        geom_touch_adr={mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g): sensor_adr(f"touchg_{g}", 4)
                        for geoms in protected.values() for g in geoms} if touch_sensors else {},
        self_contact_adr=sensor_adr("self_contact_max", 4) if touch_sensors else None,
        geom_floor_gap_adr={mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g): int(sensor_adr(f"floorgap_{g}", 1)[0])
                            for geoms in protected.values() for g in geoms
                            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"floorgap_{g}") >= 0},
    )
