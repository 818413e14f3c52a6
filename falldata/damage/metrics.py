"""Fall-damage metrics of one trial (paper "Damage Mitigation"), measured from MuJoCo state.

Update a `DamageAccumulator` after every `mj_step`; `metrics()` gives the trial's peaks as
a `DamageMetrics`, and falldata.damage.tables turns many trials into the paper's table.
Each per-step quantity is its own function below, so the protective policy's reward can
reuse them one by one (`DamageAccumulator.update` also returns the step's `StepDamage`).

Definitions (peak over all sim steps of a trial unless said otherwise):
- tau, joint load torque (N*m): per joint, |qfrc_constraint| at its dof, i.e. the torque
  that the constraint reactions put on the joint: contact forces anywhere on the joint's
  subtree mapped through J^T, the joint-limit stop, dof friction loss. The motor output is
  excluded, as the paper's reward defines it ("external torques ... from constraint
  reactions and external loads (excluding motor output)"): adding the motor would cancel
  the very load it resists (a knee holding body weight would read ~0), and the load is
  what R_torque compares with the motor's rating. It can exceed the motor limit by far,
  as the paper's 613 N*m nominal-policy mean does. Gravity on a link's own subtree and
  inertial loads are not constraint reactions and are not counted (a hanging arm's
  ~1 N*m; standing, the knees read the ~18 N*m that the ground puts on them).
- f_joint, joint reaction force (N): per body, |force part of cfrc_int|: the force its
  parent exerts on it through the joint (mj_rnePostConstraint).
- f_contact (N): per link, |vector sum of its ground contact forces|; "ground" is every
  geom of a static body (world-welded): floor, trip obstacles, terrain.
- J, whole-body impulse (N*s), in two named forms, both from the step's ground impulse
  |vector sum of all ground contact forces on the robot| * timestep:
  J_step (`max_step_ground_impulse_ns`): the largest single sim step's, the paper's
  definition ("within a single simulation time step", the instantaneous impact spike);
  J_cum (`cumulative_ground_impulse_ns`): the sum over all sim steps of the trial, the
  paper's "lowest cumulative impulse" (energy dissipated through the ground; a body
  resting for N steps adds m*g*N*dt, so it also grows with the time spent on the ground).
- illegal contact: a protected geom (head, hands) touching anything that is not its own
  or an adjacent (parent/child) link, ground included. Reported per trial as whether any
  occurred, on how many sim steps, and how many separate collisions (contact onsets per
  protected part).
- N_limit: the most joints beyond their position range at one sim step (MuJoCo's stops
  are soft: a joint pressed on its stop sits slightly beyond it and counts, unless
  DamageLayout.limit_tolerance is set).
- R_torque: max over joints of tau / rated torque (the joint's actuatorfrcrange).
Contacts between adjacent links are excluded everywhere: overlapping collision meshes of
articulated neighbours make the solver produce large non-physical forces, and the paper
measures their real interaction through the joint reaction force instead. The filter is
on the metrics only: the solver still resolves such contacts, so they reach f_joint and tau.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, NamedTuple, Sequence

import mujoco
import numpy as np

from falldata.errors import FalldataError

#: A contact whose normal force is at most this is not a collision (solver round-off).
CONTACT_FORCE_EPS_N = 1e-6
#: Sensor types that make mj_step run mj_rnePostConstraint (fills cfrc_int) by itself.
_RNE_POST_SENSORS = {
    int(mujoco.mjtSensor.mjSENS_ACCELEROMETER), int(mujoco.mjtSensor.mjSENS_FORCE),
    int(mujoco.mjtSensor.mjSENS_TORQUE), int(mujoco.mjtSensor.mjSENS_FRAMELINACC),
    int(mujoco.mjtSensor.mjSENS_FRAMEANGACC),
}
_LIMIT_JOINT = int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)   # a plain int: numpy compares it fast
_ELLIPTIC = int(mujoco.mjtCone.mjCONE_ELLIPTIC)
#: Joint types with one dof, the only ones a joint torque and a position limit apply to.
_SCALAR_JOINTS = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}


# -- what is measured -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DamageLayout:
    """Which bodies, joints and geoms the metrics look at, as index maps into one model."""

    link_names: tuple[str, ...]
    link_body_ids: np.ndarray          # [L] body id per link
    body_link: np.ndarray              # [nbody] link row per body, -1 if not a link
    geom_link: np.ndarray              # [ngeom] link row of each geom's body, -1 if none
    geom_is_ground: np.ndarray         # [ngeom] geom belongs to a static (world-welded) body
    geom_part: np.ndarray              # [ngeom] protected part index, -1 if not protected
    part_names: tuple[str, ...]
    adjacent: np.ndarray               # [nbody, nbody] same link or parent/child links
    joint_names: tuple[str, ...]
    dof_adr: np.ndarray                # [J]
    qpos_adr: np.ndarray               # [J]
    joint_range: np.ndarray            # [J, 2] rad (or m for slide joints)
    joint_limited: np.ndarray          # [J] bool
    torque_limit_nm: np.ndarray        # [J] rated torque; inf where the joint has none
    limit_tolerance: float = 0.0       # a joint counts as beyond its range past this margin

    @classmethod
    def from_robot(cls, robot, limit_tolerance: float = 0.0) -> "DamageLayout":
        """The G1 as built by falldata.sim.robot.build_robot: its bodies, 29 joints, head and hands."""
        model = robot.model
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
        return cls._build(
            model, np.asarray(robot.body_ids), robot.protected_geom_ids, list(robot.joint_names),
            np.asarray(ids), np.asarray(robot.torque_limit, dtype=np.float64), limit_tolerance,
        )

    @classmethod
    def from_model(cls, model: mujoco.MjModel, protected_geoms: Mapping[str, Sequence[str]] | None = None,
                   joints: Sequence[str] | None = None, limit_tolerance: float = 0.0) -> "DamageLayout":
        """Any model: links = all non-static bodies, joints = named ones (default all hinge/slide)."""
        links = np.array([b for b in range(1, model.nbody) if model.body_weldid[b] != 0], dtype=np.int64)
        if joints is None:
            joint_ids = np.array([j for j in range(model.njnt) if int(model.jnt_type[j]) in _SCALAR_JOINTS],
                                 dtype=np.int64)
        else:
            joint_ids = np.array([_require_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, "joint") for n in joints],
                                 dtype=np.int64)
        names = [model.joint(int(j)).name for j in joint_ids]
        protected = {part: [_require_id(model, mujoco.mjtObj.mjOBJ_GEOM, g, "geom") for g in geoms]
                     for part, geoms in (protected_geoms or {}).items()}
        rated = np.where(model.jnt_actfrclimited[joint_ids].astype(bool),
                         np.abs(model.jnt_actfrcrange[joint_ids, 1]), np.inf) if len(joint_ids) else np.zeros(0)
        return cls._build(model, links, protected, names, joint_ids, rated, limit_tolerance)

    @classmethod
    def _build(cls, model, links, protected, joint_names, joint_ids, rated, limit_tolerance) -> "DamageLayout":
        body_link = np.full(model.nbody, -1, dtype=np.int64)
        body_link[links] = np.arange(len(links))
        geom_part = np.full(model.ngeom, -1, dtype=np.int64)
        for k, geom_ids in enumerate(protected.values()):
            geom_part[list(geom_ids)] = k
        joint_ids = np.asarray(joint_ids, dtype=np.int64)
        non_scalar = [n for n, j in zip(joint_names, joint_ids)
                      if int(model.jnt_type[j]) not in _SCALAR_JOINTS]
        if non_scalar:
            raise FalldataError(f"damage metrics need hinge or slide joints, got {non_scalar}")
        return cls(
            link_names=tuple(model.body(int(b)).name for b in links),
            link_body_ids=np.asarray(links, dtype=np.int64),
            body_link=body_link,
            geom_link=body_link[model.geom_bodyid],
            geom_is_ground=model.body_weldid[model.geom_bodyid] == 0,
            geom_part=geom_part,
            part_names=tuple(protected),
            adjacent=adjacent_bodies(model),
            joint_names=tuple(joint_names),
            dof_adr=model.jnt_dofadr[joint_ids].copy(),
            qpos_adr=model.jnt_qposadr[joint_ids].copy(),
            joint_range=model.jnt_range[joint_ids].copy(),
            joint_limited=model.jnt_limited[joint_ids].astype(bool),
            torque_limit_nm=np.asarray(rated, dtype=np.float64),
            limit_tolerance=float(limit_tolerance),
        )


def _require_id(model: mujoco.MjModel, obj, name: str, kind: str) -> int:
    index = mujoco.mj_name2id(model, obj, name)
    if index < 0:
        raise FalldataError(f"model has no {kind} named {name!r}")
    return index


def adjacent_bodies(model: mujoco.MjModel) -> np.ndarray:
    """[nbody, nbody] bool: bodies on the same rigid link or on parent/child links.

    Links are weld groups (a body without joints moves with its parent), as in MuJoCo's own
    parent filter. Static bodies (the ground) are adjacent to nothing: ground contact always counts.
    """
    weld = model.body_weldid
    parent_weld = weld[model.body_parentid[weld]]
    same = weld[:, None] == weld[None, :]
    parent_child = (parent_weld[:, None] == weld[None, :]) | (weld[:, None] == parent_weld[None, :])
    moving = weld != 0
    return (same | parent_child) & moving[:, None] & moving[None, :]


# -- per-step quantities -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ContactSet:
    """The step's active contacts of one or more simulations, their force on geom2 (world
    frame, N) and what they touch; `sim` says whose (row in the batch, 0 for one simulation)."""

    geom: np.ndarray          # [k, 2]
    force_world_n: np.ndarray  # [k, 3] force exerted on geom2 (geom1 gets the opposite)
    normal_force_n: np.ndarray  # [k]
    sim: np.ndarray            # [k] int, row of the contact's simulation


def contact_forces(model: mujoco.MjModel, data: mujoco.MjData) -> ContactSet:
    """Forces of all contacts in the constraint solver, decoded without a per-contact loop.

    Same result as mj_contactForce: elliptic cones store the contact-frame force directly;
    pyramidal cones store edge forces f_j, with normal = sum f_j and tangent i =
    (f_2i - f_2i+1) * mu_i (MuJoCo's mju_decodePyramid).
    """
    return decode_contacts(model, [raw_contacts(data)])


class RawContacts(NamedTuple):
    """One simulation's contact list at a step, as MuJoCo holds it (all ncon contacts).

    (A NamedTuple, as CapturedStep: one is made per simulation and sim step, and a frozen
    dataclass's __init__ costs several times as much.)"""

    geom: np.ndarray           # [c, 2]
    efc_address: np.ndarray    # [c], -1 for a contact outside the solver
    dim: np.ndarray            # [c]
    frame: np.ndarray          # [c, 9]
    friction: np.ndarray       # [c, 5]
    efc_force: np.ndarray      # [nefc]


def raw_contacts(data: mujoco.MjData, copy: bool = False) -> RawContacts:
    """`data`'s contacts now (views of MjData, or copies that survive the next step)."""
    ncon, con = data.ncon, data.contact
    if copy:                      # spelled out: this runs once per simulation and sim step
        return RawContacts(con.geom[:ncon].copy(), con.efc_address[:ncon].copy(), con.dim[:ncon].copy(),
                           con.frame[:ncon].copy(), con.friction[:ncon].copy(), data.efc_force.copy())
    return RawContacts(con.geom[:ncon], con.efc_address[:ncon], con.dim[:ncon], con.frame[:ncon],
                       con.friction[:ncon], data.efc_force)


def decode_contacts(model: mujoco.MjModel, raws: Sequence[RawContacts]) -> ContactSet:
    """The forces of the simulations' contacts (`raws`, row k = simulation k), decoded in one
    pass over all of them, so that the numpy work is per step, not per simulation."""
    geoms, adrs, dims, frames, frictions, sims, efcs = [], [], [], [], [], [], []
    offset = 0
    for row, raw in enumerate(raws):
        ncon = len(raw.efc_address)
        if ncon:
            adr = raw.efc_address
            adrs.append(np.where(adr >= 0, adr + offset, -1))
            geoms.append(raw.geom)
            dims.append(raw.dim)
            frames.append(raw.frame)
            frictions.append(raw.friction)
            sims.append(np.full(ncon, row, dtype=np.int64))
        efcs.append(raw.efc_force)
        offset += len(raw.efc_force)
    adr = np.concatenate(adrs) if adrs else np.zeros(0, dtype=np.int64)
    active = adr >= 0
    if not active.any():
        empty = np.zeros((0, 3))
        return ContactSet(np.zeros((0, 2), dtype=np.int32), empty, np.zeros(0), np.zeros(0, dtype=np.int64))
    adr = adr[active]
    geom, dim = np.concatenate(geoms)[active], np.concatenate(dims)[active]
    efc = np.concatenate(efcs) if len(efcs) > 1 else efcs[0]
    k = len(adr)
    local = np.zeros((k, 3))
    if model.opt.cone == _ELLIPTIC:
        for d in np.unique(dim):
            sel = dim == d
            width = min(int(d), 3)
            local[sel, :width] = efc[adr[sel, None] + np.arange(width)]
    else:
        friction = np.concatenate(frictions)[active, :2]
        for d in np.unique(dim):
            sel = dim == d
            if d == 1:
                local[sel, 0] = efc[adr[sel]]
                continue
            edges = efc[adr[sel, None] + np.arange(2 * (int(d) - 1))]
            mu = friction[sel]
            local[sel, 0] = edges.sum(axis=1)
            local[sel, 1] = (edges[:, 0] - edges[:, 1]) * mu[:, 0]
            local[sel, 2] = (edges[:, 2] - edges[:, 3]) * mu[:, 1]
    frame = np.concatenate(frames)[active].reshape(k, 3, 3)   # rows: normal, tangent 1, tangent 2
    world = np.einsum("ki,kij->kj", local, frame)
    return ContactSet(geom=geom, force_world_n=world, normal_force_n=local[:, 0], sim=np.concatenate(sims)[active])


def _norm3(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis of 3, the same floating-point operations for any leading shape."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.sqrt(x * x + y * y + z * z)


def link_ground_forces(contacts: ContactSet, layout: DamageLayout, n_links: int, n_sims: int | None = None) -> np.ndarray:
    """[L, 3] net ground reaction force on each link, world frame (N); [n_sims, L, 3] when
    `n_sims` is given (contacts of several simulations, `contacts.sim`)."""
    out = np.zeros(((n_sims or 1) * n_links, 3))
    g1, g2 = contacts.geom[:, 0], contacts.geom[:, 1]
    base = contacts.sim * n_links
    # geom1 on the ground, geom2 on a link: the link gets +force; the other way round, -force.
    on_g2 = layout.geom_is_ground[g1] & (layout.geom_link[g2] >= 0)
    on_g1 = layout.geom_is_ground[g2] & (layout.geom_link[g1] >= 0)
    np.add.at(out, base[on_g2] + layout.geom_link[g2[on_g2]], contacts.force_world_n[on_g2])
    np.add.at(out, base[on_g1] + layout.geom_link[g1[on_g1]], -contacts.force_world_n[on_g1])
    return out.reshape(n_sims, n_links, 3) if n_sims is not None else out


def ground_impulse_ns(link_forces_n: np.ndarray, timestep_s: float) -> float | np.ndarray:
    """|total ground reaction force on the robot| * dt (N*s), from [L, 3] (a float) or [n, L, 3] ([n])."""
    impulse = _norm3(link_forces_n.sum(axis=-2)) * timestep_s
    return float(impulse) if impulse.ndim == 0 else impulse


def _non_adjacent(contacts: ContactSet, model: mujoco.MjModel, layout: DamageLayout) -> np.ndarray:
    bodies = model.geom_bodyid[contacts.geom]
    return ~layout.adjacent[bodies[:, 0], bodies[:, 1]]


def self_contact_force_n(contacts: ContactSet, model: mujoco.MjModel, layout: DamageLayout,
                         n_sims: int | None = None) -> float | np.ndarray:
    """Largest |force| of one contact between two non-adjacent links of the robot (N); [n_sims]
    for contacts of several simulations."""
    links = layout.geom_link[contacts.geom]
    mask = (links >= 0).all(axis=1) & _non_adjacent(contacts, model, layout)
    out = np.zeros(n_sims or 1)
    np.maximum.at(out, contacts.sim[mask], _norm3(contacts.force_world_n[mask]))
    return out if n_sims is not None else float(out[0])


def illegal_contact_parts(contacts: ContactSet, model: mujoco.MjModel, layout: DamageLayout,
                          n_sims: int | None = None) -> np.ndarray:
    """[parts] bool: the protected part touches the ground or a non-adjacent link this step
    ([n_sims, parts] for contacts of several simulations)."""
    out = np.zeros((n_sims or 1, len(layout.part_names)), dtype=bool)
    parts = layout.geom_part[contacts.geom]                       # [k, 2]
    touching = (contacts.normal_force_n > CONTACT_FORCE_EPS_N) & _non_adjacent(contacts, model, layout)
    for side in (0, 1):
        hit = touching & (parts[:, side] >= 0)
        out[contacts.sim[hit], parts[hit, side]] = True
    return out if n_sims is not None else out[0]


def joint_load_torques_nm(data: mujoco.MjData, layout: DamageLayout) -> np.ndarray:
    """[J] signed torque of all constraint reactions on each joint (qfrc_constraint at its dof)."""
    return data.qfrc_constraint[layout.dof_adr].copy()


def joint_limit_torques_nm(model: mujoco.MjModel, data: mujoco.MjData, layout: DamageLayout) -> np.ndarray:
    """[J] signed torque of the joint-limit stops alone (J^T of the limit rows' forces)."""
    if model.ntendon == 0:
        # MuJoCo orders the constraint rows equality, friction, limit, contact; without
        # tendons the nl limit rows are all joint limits: the same vector as the type test below.
        if data.nl == 0:
            return np.zeros(len(layout.dof_adr))
        first = data.ne + data.nf
        force = np.zeros(data.nefc)
        force[first:first + data.nl] = data.efc_force[first:first + data.nl]
    else:
        rows = data.efc_type == _LIMIT_JOINT
        if not rows.any():
            return np.zeros(len(layout.dof_adr))
        force = np.where(rows, data.efc_force, 0.0)
    qfrc = np.zeros(model.nv)
    mujoco.mj_mulJacTVec(model, data, qfrc, force)
    return qfrc[layout.dof_adr]


def joint_reaction_forces_n(model: mujoco.MjModel, data: mujoco.MjData, layout: DamageLayout) -> np.ndarray:
    """[L] |force| each link receives from its parent through its joint (cfrc_int, N).

    mj_step fills cfrc_int only when the model has an acceleration-stage sensor (the G1 has
    accelerometers). Otherwise it is computed here, after the step: it then uses the new
    qvel with the step's accelerations, a one-step lag in the velocity-product terms only.
    """
    return _norm3(joint_reaction_vectors_n(model, data, layout))


def joint_reaction_vectors_n(model: mujoco.MjModel, data: mujoco.MjData, layout: DamageLayout) -> np.ndarray:
    """[L, 3] the force each link receives from its parent (cfrc_int's force part, a copy)."""
    if not data.flg_rnepost:
        mujoco.mj_rnePostConstraint(model, data)
    return data.cfrc_int[layout.link_body_ids, 3:6]


def joint_limit_violations(q: np.ndarray, layout: DamageLayout) -> np.ndarray:
    """[...] number of limited joints beyond their position range (by more than the tolerance),
    from the layout's joint positions q [..., J]."""
    low = q < layout.joint_range[:, 0] - layout.limit_tolerance
    high = q > layout.joint_range[:, 1] + layout.limit_tolerance
    return ((low | high) & layout.joint_limited).sum(axis=-1)


@dataclass(frozen=True, eq=False)
class StepDamage:
    """Everything the metrics need from one sim step (also the raw material of a reward).

    From `measure_captured` every field has a leading [n] axis, one row per simulation.
    """

    link_ground_force_n: np.ndarray     # [L, 3] world frame
    ground_impulse_ns: float
    self_contact_force_n: float
    illegal_parts: np.ndarray           # [parts] bool
    joint_torque_nm: np.ndarray         # [J] signed constraint load torque
    joint_limit_torque_nm: np.ndarray   # [J] signed
    joint_reaction_force_n: np.ndarray  # [L]
    n_limit_violations: int

    def row(self, k: int) -> "StepDamage":
        """Simulation `k`'s step of a batched StepDamage."""
        return StepDamage(
            self.link_ground_force_n[k], float(self.ground_impulse_ns[k]), float(self.self_contact_force_n[k]),
            self.illegal_parts[k], self.joint_torque_nm[k], self.joint_limit_torque_nm[k],
            self.joint_reaction_force_n[k], int(self.n_limit_violations[k]),
        )


@dataclass(frozen=True, eq=False)
class SensorLayout:
    """Where the damage quantities of a sim step are in MjData arrays that a batch engine records
    (sensordata, qfrc_constraint, cfrc_int, qpos), for a robot built with touch sensors
    (falldata.sim.robot.build_robot(touch_sensors=True)): `measure_recorded` gives
    `measure_captured`'s numbers without the contact list.
    - a link's ground force is minus its body's ground contact sensor (that one gives the
      force on the ground);
    - the self-contact force is the robot-on-robot sensor's strongest contact;
    - a protected part touches when one of its geoms' all-contacts sensor has a net force.
    """

    layout: DamageLayout
    ground_force_adr: np.ndarray       # [L, 3]
    self_contact_adr: np.ndarray       # [3] the strongest robot-robot contact's force
    part_geom_force_adr: np.ndarray    # [G, 3] the protected geoms' net contact force
    part_of_geom: np.ndarray           # [G] their part
    limit_torque_adr: np.ndarray       # [J] the joint-limit force sensors (|J^T f| of the limit rows)
    timestep_s: float

    @classmethod
    def from_robot(cls, robot, layout: DamageLayout) -> "SensorLayout":
        if robot.self_contact_adr is None:
            raise FalldataError("damage from recorded arrays needs the robot's touch sensors: "
                                "build it with build_robot(..., touch_sensors=True)")
        if not np.array_equal(layout.link_body_ids, robot.body_ids):
            raise FalldataError("damage from recorded arrays needs one link per robot body (DamageLayout.from_robot)")
        geoms = [g for g in robot.geom_touch_adr if layout.geom_part[g] >= 0]
        if sorted(geoms) != sorted(np.flatnonzero(layout.geom_part >= 0).tolist()):
            raise FalldataError("every protected geom of the damage layout needs a touch sensor")
        return cls(layout, np.asarray(robot.body_contact_adr)[:, 1:4], np.asarray(robot.self_contact_adr)[1:4],
                   np.array([robot.geom_touch_adr[g][1:4] for g in geoms], dtype=np.int64).reshape(-1, 3),
                   layout.geom_part[np.array(geoms, dtype=np.int64)], np.asarray(robot.limit_torque_adr),
                   float(robot.model.opt.timestep))


def measure_recorded(sensors: SensorLayout, sensordata: np.ndarray, qfrc_constraint: np.ndarray,
                     cfrc_int: np.ndarray, qpos: np.ndarray) -> StepDamage:
    """The damage quantities of n simulations' sim step from what MuJoCo left after it:
    sensordata [n, nsensordata], qfrc_constraint [n, nv], cfrc_int [n, nbody, 6], qpos [n, nq];
    measure_captured's numbers (tests compare them), every field with a leading [n] axis."""
    layout, n = sensors.layout, len(sensordata)
    ground = -sensordata[:, sensors.ground_force_adr]                                   # [n, L, 3]
    geom_force = sensordata[:, sensors.part_geom_force_adr]                             # [n, G, 3]
    touching = _norm3(geom_force) > CONTACT_FORCE_EPS_N
    illegal = np.zeros((n, len(layout.part_names)), dtype=bool)
    for g, part in enumerate(sensors.part_of_geom):
        illegal[:, part] |= touching[:, g]
    return StepDamage(
        link_ground_force_n=ground,
        ground_impulse_ns=ground_impulse_ns(ground, sensors.timestep_s),
        self_contact_force_n=_norm3(sensordata[:, sensors.self_contact_adr]),
        illegal_parts=illegal,
        joint_torque_nm=qfrc_constraint[:, layout.dof_adr],
        joint_limit_torque_nm=sensordata[:, sensors.limit_torque_adr],     # its magnitude: the peaks take |.|
        joint_reaction_force_n=joint_reaction_forces_from_cfrc(cfrc_int, layout),
        n_limit_violations=joint_limit_violations(qpos[:, layout.qpos_adr], layout),
    )


def measure_step(model: mujoco.MjModel, data: mujoco.MjData, layout: DamageLayout) -> StepDamage:
    """The damage quantities of the step mj_step just took (forces are the step's own)."""
    return measure_captured(model, [capture_step(model, data, layout)], layout).row(0)


class CapturedStep(NamedTuple):
    """What the damage metrics (and the policy's impact terms) read of one simulation's sim
    step, copied out of its MjData so that the simulation can step on before a batch of
    such captures is measured (`measure_captured`; `joint_reaction_forces_of` for f_joint)."""

    contacts: RawContacts
    joint_torque_nm: np.ndarray        # [J] signed constraint load torque
    joint_limit_torque_nm: np.ndarray  # [J] signed
    joint_reaction_vector_n: np.ndarray  # [L, 3] (its norm, f_joint, is taken for all at once)
    joint_qpos: np.ndarray             # [J] (limit violations are counted for all at once)


def capture_step(model: mujoco.MjModel, data: mujoco.MjData, layout: DamageLayout) -> CapturedStep:
    """The step mj_step just took, as `measure_captured` needs it (`model`: what it stepped on)."""
    return CapturedStep(
        contacts=raw_contacts(data, copy=True),
        joint_torque_nm=joint_load_torques_nm(data, layout),
        joint_limit_torque_nm=joint_limit_torques_nm(model, data, layout),
        joint_reaction_vector_n=joint_reaction_vectors_n(model, data, layout),
        joint_qpos=data.qpos[layout.qpos_adr],
    )


def joint_reaction_forces_from_cfrc(cfrc_int: np.ndarray, layout: DamageLayout) -> np.ndarray:
    """[..., L] f_joint from MjData.cfrc_int [..., nbody, 6] of any leading shape (the same numbers
    as joint_reaction_forces_of the captured steps)."""
    return _norm3(cfrc_int[..., layout.link_body_ids, 3:6])


def joint_reaction_forces_of(steps: Sequence[CapturedStep]) -> np.ndarray:
    """[n, L] f_joint of n captured steps: joint_reaction_forces_n of each, in one pass."""
    return _norm3(np.stack([s.joint_reaction_vector_n for s in steps]))


def measure_captured(model: mujoco.MjModel, steps: Sequence[CapturedStep], layout: DamageLayout) -> StepDamage:
    """The damage quantities of n captured steps (row k = steps[k]), measured in one pass; the
    same numbers as `measure_step` of each."""
    n = len(steps)
    contacts = decode_contacts(model, [s.contacts for s in steps])
    forces = link_ground_forces(contacts, layout, len(layout.link_body_ids), n)
    return StepDamage(
        link_ground_force_n=forces,
        ground_impulse_ns=ground_impulse_ns(forces, model.opt.timestep),
        self_contact_force_n=self_contact_force_n(contacts, model, layout, n),
        illegal_parts=illegal_contact_parts(contacts, model, layout, n),
        joint_torque_nm=np.stack([s.joint_torque_nm for s in steps]),
        joint_limit_torque_nm=np.stack([s.joint_limit_torque_nm for s in steps]),
        joint_reaction_force_n=joint_reaction_forces_of(steps),
        n_limit_violations=joint_limit_violations(np.stack([s.joint_qpos for s in steps]), layout),
    )


# -- one trial -------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DamageMetrics:
    """Peaks (and the cumulative impulse) of one trial; TABLE_COLUMNS names the table's."""

    max_joint_torque_nm: float              # tau
    max_joint_reaction_force_n: float       # f_joint
    max_contact_force_n: float              # f_contact
    max_step_ground_impulse_ns: float       # J_step: largest single-sim-step ground impulse
    cumulative_ground_impulse_ns: float     # J_cum: sum over the trial's sim steps
    illegal_contact: bool                   # N_illegal: did any occur
    illegal_contact_steps: int              # sim steps with an illegal contact
    illegal_contact_events: int             # separate collisions (onsets per protected part)
    max_joint_limit_violations: int         # N_limit
    max_torque_ratio: float                 # R_torque
    max_limit_torque_nm: float              # the joint-limit stops' share of tau, alone
    max_self_contact_force_n: float         # non-adjacent link-link contacts
    n_sim_steps: int
    joint_torque_peak_nm: np.ndarray = field(repr=False)      # [J]
    joint_reaction_peak_n: np.ndarray = field(repr=False)     # [L]
    contact_force_peak_n: np.ndarray = field(repr=False)      # [L]
    illegal_steps_by_part: dict[str, int] = field(default_factory=dict)
    #: MuJoCo warned of a bad qacc (the simulation diverged, then may have come back finite
    #: with nonsense peaks of MN): such a trial is recorded but left out of the tables.
    diverged: bool = False


class DamageAccumulator:
    """Running peaks of `n_trials` trials (default one) stepped in lockstep.

    One trial: call `update(data)` after every mj_step, then `metrics()`. Several:
    `update_batch(models, datas, rows)` after every substep of the trials in `rows` (the
    models they stepped on and their data), or `update_captured` with their `capture_step`s,
    then `metrics(k)` per trial. All run the same batched code.
    """

    def __init__(self, layout: DamageLayout, model: mujoco.MjModel, n_trials: int = 1):
        self.layout, self.model, self.n_trials = layout, model, n_trials
        self.reset()

    def reset(self, rows=None) -> None:
        """Start trials `rows` (default all) afresh."""
        n, layout = self.n_trials, self.layout
        n_joints, n_links, n_parts = len(layout.dof_adr), len(layout.link_body_ids), len(layout.part_names)
        if rows is None or not hasattr(self, "_torque"):
            self._torque = np.zeros((n, n_joints))
            self._limit_torque = np.zeros((n, n_joints))
            self._reaction = np.zeros((n, n_links))
            self._contact = np.zeros((n, n_links))
            self._impulse = np.zeros(n)
            self._impulse_sum = np.zeros(n)
            self._self_contact = np.zeros(n)
            self._n_limit = np.zeros(n, dtype=np.int64)
            self._illegal_steps = np.zeros(n, dtype=np.int64)
            self._part_steps = np.zeros((n, n_parts), dtype=np.int64)
            self._events = np.zeros(n, dtype=np.int64)
            self._was_illegal = np.zeros((n, n_parts), dtype=bool)
            self._steps = np.zeros(n, dtype=np.int64)
            return
        for array in (self._torque, self._limit_torque, self._reaction, self._contact, self._impulse,
                      self._impulse_sum, self._self_contact, self._n_limit, self._illegal_steps, self._part_steps,
                      self._events, self._was_illegal, self._steps):
            array[rows] = 0

    def update(self, data: mujoco.MjData) -> StepDamage:
        """One trial's step (the accumulator's own model)."""
        return self.update_batch([self.model], [data], np.zeros(1, dtype=np.int64)).row(0)

    def update_batch(self, models: Sequence[mujoco.MjModel], datas: Sequence[mujoco.MjData], rows) -> StepDamage:
        """The step just taken by trials `rows` ([n] indices, in the order of `datas`)."""
        return self.update_captured(models[0], [capture_step(m, d, self.layout) for m, d in zip(models, datas)], rows)

    def update_captured(self, model: mujoco.MjModel, steps: Sequence[CapturedStep], rows) -> StepDamage:
        """A sim step of trials `rows`, captured (`capture_step`) in the order of `rows`."""
        return self.update_step(measure_captured(model, steps, self.layout), rows)

    def update_step(self, step: StepDamage, rows) -> StepDamage:
        """A sim step of trials `rows`, measured (measure_captured or measure_recorded), in their order."""
        rows = np.asarray(rows)
        self._torque[rows] = np.maximum(self._torque[rows], np.abs(step.joint_torque_nm))
        self._limit_torque[rows] = np.maximum(self._limit_torque[rows], np.abs(step.joint_limit_torque_nm))
        self._reaction[rows] = np.maximum(self._reaction[rows], step.joint_reaction_force_n)
        self._contact[rows] = np.maximum(self._contact[rows], _norm3(step.link_ground_force_n))
        self._impulse[rows] = np.maximum(self._impulse[rows], step.ground_impulse_ns)
        self._impulse_sum[rows] += step.ground_impulse_ns
        self._self_contact[rows] = np.maximum(self._self_contact[rows], step.self_contact_force_n)
        self._n_limit[rows] = np.maximum(self._n_limit[rows], step.n_limit_violations)
        illegal = step.illegal_parts
        self._illegal_steps[rows] += illegal.any(axis=1)
        self._part_steps[rows] += illegal
        self._events[rows] += (illegal & ~self._was_illegal[rows]).sum(axis=1)
        self._was_illegal[rows] = illegal
        self._steps[rows] += 1
        return step

    def metrics(self, k: int = 0) -> DamageMetrics:
        """Trial `k`'s peaks."""
        if self._steps[k] == 0:
            raise FalldataError("no simulation steps were measured: call update(data) after each mj_step")
        torque = self._torque[k]
        return DamageMetrics(
            max_joint_torque_nm=float(torque.max(initial=0.0)),
            max_joint_reaction_force_n=float(self._reaction[k].max(initial=0.0)),
            max_contact_force_n=float(self._contact[k].max(initial=0.0)),
            max_step_ground_impulse_ns=float(self._impulse[k]),
            cumulative_ground_impulse_ns=float(self._impulse_sum[k]),
            illegal_contact=bool(self._illegal_steps[k] > 0),
            illegal_contact_steps=int(self._illegal_steps[k]),
            illegal_contact_events=int(self._events[k]),
            max_joint_limit_violations=int(self._n_limit[k]),
            max_torque_ratio=torque_ratio(torque, self.layout.torque_limit_nm),
            max_limit_torque_nm=float(self._limit_torque[k].max(initial=0.0)),
            max_self_contact_force_n=float(self._self_contact[k]),
            n_sim_steps=int(self._steps[k]),
            joint_torque_peak_nm=torque.copy(),
            joint_reaction_peak_n=self._reaction[k].copy(),
            contact_force_peak_n=self._contact[k].copy(),
            illegal_steps_by_part=dict(zip(self.layout.part_names, self._part_steps[k].tolist())),
        )


def torque_ratio(torque_nm: np.ndarray, rated_nm: np.ndarray) -> float:
    """max_i |tau_i| / rated_i; joints without a rating (inf) contribute 0."""
    if len(torque_nm) == 0:
        return 0.0
    return float((np.abs(torque_nm) / rated_nm).max())
