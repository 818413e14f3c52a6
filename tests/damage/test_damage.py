"""Damage metrics on small constructed models whose answers are known from mechanics."""

from __future__ import annotations

import copy
import dataclasses

import mujoco
import numpy as np
import pytest

from falldata.damage.metrics import (
    DamageAccumulator, DamageLayout, adjacent_bodies, contact_forces, joint_limit_torques_nm,
)
from falldata.damage.tables import format_table, paired_difference, summarise
from falldata.errors import FalldataError

G = 9.81
DT = 0.005


def _model(body: str, option: str = "", sensors: str = "", actuators: str = "") -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(f"""
<mujoco>
  <option timestep="{DT}" gravity="0 0 -{G}">{option}</option>
  <worldbody>{body}</worldbody>
  <sensor>{sensors}</sensor>
  <actuator>{actuators}</actuator>
</mujoco>""")


FLOOR = '<geom name="floor" type="plane" size="5 5 .1"/>'


def _box(z: float, mass: float = 2.0, name: str = "box", x: float = 0.0) -> str:
    return f'<body name="{name}" pos="{x} 0 {z}"><freejoint/><geom name="{name}" type="box" size=".1 .1 .1" mass="{mass}"/></body>'


def _run(model, data, accumulator, steps: int) -> None:
    for _ in range(steps):
        mujoco.mj_step(model, data)
        accumulator.update(data)


def _settled(model, steps: int = 400):
    data = mujoco.MjData(model)
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return data


# -- contact force, impulse ---------------------------------------------------------------------
@pytest.mark.unit
def test_resting_box_contact_force_and_impulse_are_its_weight():
    mass = 2.0
    model = _model(FLOOR + _box(0.1, mass))
    data = _settled(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, 50)
    m = acc.metrics()
    assert m.max_contact_force_n == pytest.approx(mass * G, rel=0.01)
    assert m.max_step_ground_impulse_ns == pytest.approx(mass * G * DT, rel=0.01)
    assert m.contact_force_peak_n.tolist() == pytest.approx([mass * G], rel=0.01)
    assert not m.illegal_contact and m.max_self_contact_force_n == 0.0
    assert m.n_sim_steps == 50


@pytest.mark.unit
def test_dropped_box_landing_impulse_is_bounded_by_its_momentum():
    mass, height = 2.0, 0.5
    model = _model(FLOOR + _box(0.1 + height, mass))
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, 200)
    m = acc.metrics()
    momentum = mass * np.sqrt(2 * G * height)
    # The landing is spread over a few soft-contact steps: one step takes a share of m*v
    # (plus that step's weight), never more, and its force is well above the weight.
    assert 0.2 * momentum < m.max_step_ground_impulse_ns <= momentum + mass * G * DT
    assert m.max_contact_force_n > 5 * mass * G
    assert m.max_contact_force_n * DT == pytest.approx(m.max_step_ground_impulse_ns)   # one link only


@pytest.mark.unit
def test_cumulative_impulse_of_a_resting_box_is_its_weight_times_the_time():
    mass, steps = 3.0, 120
    model = _model(FLOOR + _box(0.1, mass))
    data = _settled(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, steps)
    m = acc.metrics()
    assert m.cumulative_ground_impulse_ns == pytest.approx(mass * G * steps * DT, rel=0.01)   # 3.53 N*s
    assert m.max_step_ground_impulse_ns == pytest.approx(mass * G * DT, rel=0.01)             # 0.029 N*s
    # Two boxes: the impulse is of the robot's *total* ground force, summed over steps.
    model = _model(FLOOR + _box(0.1, mass, "a", -0.5) + _box(0.1, 2 * mass, "b", 0.5))
    data = _settled(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, steps)
    m = acc.metrics()
    assert m.cumulative_ground_impulse_ns == pytest.approx(3 * mass * G * steps * DT, rel=0.01)
    assert m.max_step_ground_impulse_ns == pytest.approx(3 * mass * G * DT, rel=0.01)
    acc.reset()                                # a new trial starts from zero
    _run(model, data, acc, 10)
    assert acc.metrics().cumulative_ground_impulse_ns == pytest.approx(3 * mass * G * 10 * DT, rel=0.01)


@pytest.mark.unit
def test_cumulative_impulse_of_a_dropped_box_balances_gravity_over_the_trial():
    # From rest to rest, the ground's (upward) impulse cancels gravity's m*g*t: the landing
    # spike counts in full, unlike the single-step J_step.
    mass, height, steps = 2.0, 0.5, 500
    model = _model(FLOOR + _box(0.1 + height, mass))
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, steps)
    m = acc.metrics()
    assert np.abs(data.qvel).max() < 1e-3                   # at rest again
    assert m.cumulative_ground_impulse_ns == pytest.approx(mass * G * steps * DT, rel=0.01)
    assert m.cumulative_ground_impulse_ns > 10 * m.max_step_ground_impulse_ns


@pytest.mark.parametrize("cone", ["pyramidal", "elliptic"])
def test_vectorised_contact_forces_match_mj_contact_force(cone):
    bodies = "".join(
        f'<body pos="{0.5 * k} 0 0.1"><freejoint/><geom type="{shape}" size=".1 .1 .1" condim="{dim}"/></body>'
        for k, (shape, dim) in enumerate([("box", 1), ("box", 3), ("box", 4), ("sphere", 6)]))
    model = _model(FLOOR + bodies)
    model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    data = mujoco.MjData(model)
    data.qvel[[0, 1, 6, 7, 12, 13, 21, 22]] = [0.3, 0.1, 0.4, -0.2, 0.2, 0.2, 1.0, 2.0]   # sliding, spinning
    for _ in range(30):
        mujoco.mj_step(model, data)
    ours = contact_forces(model, data)
    reference = []
    for i in range(data.ncon):
        f = np.zeros(6)
        mujoco.mj_contactForce(model, data, i, f)
        reference.append(f[:3] @ data.contact.frame[i].reshape(3, 3))
    assert data.ncon >= 4
    np.testing.assert_allclose(ours.force_world_n, np.array(reference), atol=1e-9)


# -- joint torque, limits, torque ratio ------------------------------------------------------------
def _pendulums(n: int) -> mujoco.MjModel:
    # Hinges about the vertical axis: gravity puts no torque on them, only the motor and the stop do.
    body = "".join(f"""
    <body name="arm{k}" pos="{k} 0 1">
      <joint name="hinge{k}" type="hinge" axis="0 0 1" range="-30 30" limited="true" actuatorfrcrange="-5 5"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
    </body>""" for k in range(n))
    motors = "".join(f'<motor joint="hinge{k}"/>' for k in range(n))
    return _model(body, actuators=motors)


@pytest.mark.unit
def test_pendulum_driven_into_its_limit():
    model = _pendulums(2)
    data = mujoco.MjData(model)
    layout = DamageLayout.from_model(model)
    acc = DamageAccumulator(layout, model)
    data.ctrl[:] = [100.0, 0.0]        # clipped to the 5 N*m rating; the second arm is idle
    _run(model, data, acc, 300)
    strike = acc.metrics()
    assert strike.max_joint_limit_violations == 1
    # The swing hits the stop: the impact torque exceeds what the motor alone can give.
    assert strike.max_joint_torque_nm > 5.0
    assert strike.max_torque_ratio > 1.0
    assert strike.max_limit_torque_nm == pytest.approx(strike.max_joint_torque_nm)

    acc.reset()                       # now resting on the stop: the stop holds exactly the motor
    _run(model, data, acc, 50)
    hold = acc.metrics()
    assert hold.max_joint_torque_nm == pytest.approx(5.0, rel=0.01)
    assert hold.max_torque_ratio == pytest.approx(1.0, rel=0.01)
    assert hold.joint_torque_peak_nm[1] == pytest.approx(0.0, abs=1e-9)

    data.ctrl[:] = [100.0, -100.0]     # both against their stops at the same time
    acc.reset()
    _run(model, data, acc, 300)
    assert acc.metrics().max_joint_limit_violations == 2
    # The soft stop is penetrated by a small amount only: a tolerance above it counts none.
    tolerant = DamageAccumulator(DamageLayout.from_model(model, limit_tolerance=0.05), model)
    _run(model, data, tolerant, 10)
    assert tolerant.metrics().max_joint_limit_violations == 0



@pytest.mark.unit
def test_limit_torque_rows_by_position_equal_rows_by_type():
    # joint_limit_torques_nm takes the limit rows by their place (after equality and friction
    # rows, before contacts) when the model has no tendons: the same vector as testing every
    # row's type, with friction-loss rows and contacts around them.
    body = FLOOR + _box(0.3, name="crate", x=3.0) + "".join(f"""
    <body name="arm{k}" pos="{k} 0 1">
      <joint name="hinge{k}" type="hinge" axis="0 0 1" range="-30 30" limited="true" frictionloss="0.2"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
    </body>""" for k in range(2))
    model = _model(body, actuators='<motor joint="hinge0"/><motor joint="hinge1"/>')
    data = mujoco.MjData(model)
    layout = DamageLayout.from_model(model)
    data.ctrl[:] = [100.0, -100.0]
    limit = int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
    seen_limits = 0
    for _ in range(300):
        mujoco.mj_step(model, data)
        by_type = np.zeros(model.nv)
        mujoco.mj_mulJacTVec(model, data, by_type, np.where(data.efc_type == limit, data.efc_force, 0.0))
        got = joint_limit_torques_nm(model, data, layout)
        assert np.array_equal(got, by_type[layout.dof_adr])
        seen_limits += data.nl > 0 and data.nf > 0 and data.ncon > 0
    assert seen_limits > 100               # the case was exercised: limits, friction rows and contacts at once


# -- joint reaction force ----------------------------------------------------------------------
HANGING = """
<body name="upper" pos="0 0 2">
  <joint name="top" type="hinge" axis="0 1 0"/>
  <geom type="sphere" pos="0 0 -0.5" size="0.05" mass="3"/>
  <body name="lower" pos="0 0 -0.5">
    <joint name="middle" type="hinge" axis="0 1 0"/>
    <geom type="sphere" pos="0 0 -0.5" size="0.05" mass="2"/>
    <site name="imu"/>
  </body>
</body>"""


@pytest.mark.parametrize("sensors", ["", '<accelerometer site="imu"/>'], ids=["computed-here", "computed-by-mj_step"])
def test_joint_reaction_force_of_hanging_masses_is_their_weight(sensors):
    model = _model(HANGING, sensors=sensors)
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, 20)
    m = acc.metrics()
    # Each joint carries the weight of everything below it.
    assert m.joint_reaction_peak_n.tolist() == pytest.approx([5 * G, 2 * G], rel=1e-6)
    assert m.max_joint_reaction_force_n == pytest.approx(5 * G, rel=1e-6)
    assert m.max_joint_torque_nm == pytest.approx(0.0, abs=1e-9)   # hanging straight: no load torque


# -- adjacency, illegal contacts ---------------------------------------------------------------
def _chain(with_third: bool) -> mujoco.MjModel:
    # MuJoCo normally drops parent/child contacts itself; disable that so the overlap of
    # adjacent links reaches the solver, as it does for links that are not parent/child.
    third = """
        <body name="link3" pos="0.15 0 0">
          <joint type="hinge" axis="0 0 1"/>
          <geom name="g3" type="sphere" pos="-0.25 0 0" size="0.1"/>
        </body>""" if with_third else ""
    return _model(f"""
    <body name="link1">
      <joint type="hinge" axis="0 0 1"/>
      <geom name="g1" type="sphere" size="0.1"/>
      <body name="link2" pos="0.15 0 0">
        <joint type="hinge" axis="0 0 1"/>
        <geom name="g2" type="sphere" size="0.1"/>{third}
      </body>
    </body>""", option='<flag filterparent="disable" gravity="disable"/>')


def _names(model, contacts) -> set[frozenset]:
    return {frozenset(model.geom(int(g)).name for g in pair) for pair in contacts.geom}


@pytest.mark.unit
def test_adjacent_link_overlap_is_excluded():
    model = _chain(with_third=False)
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model, protected_geoms={"sensor": ["g1"]}), model)
    _run(model, data, acc, 1)
    contacts = contact_forces(model, data)
    assert _names(model, contacts) == {frozenset({"g1", "g2"})}
    assert contacts.normal_force_n.max() > 1.0          # a real, large overlap force ...
    m = acc.metrics()
    assert not m.illegal_contact                        # ... that is not counted anywhere
    assert m.max_self_contact_force_n == 0.0


@pytest.mark.unit
def test_non_adjacent_link_overlap_counts():
    model = _chain(with_third=True)
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model, protected_geoms={"sensor": ["g1"]}), model)
    _run(model, data, acc, 1)
    contacts = contact_forces(model, data)
    assert {frozenset({"g1", "g3"}), frozenset({"g1", "g2"}), frozenset({"g2", "g3"})} <= _names(model, contacts)
    m = acc.metrics()
    assert m.illegal_contact and m.illegal_contact_steps == 1 and m.illegal_steps_by_part == {"sensor": 1}
    pairs = [frozenset(model.geom(int(g)).name for g in pair) for pair in contacts.geom]
    g13 = [i for i, pair in enumerate(pairs) if pair == {"g1", "g3"}]
    assert m.max_self_contact_force_n == pytest.approx(np.linalg.norm(contacts.force_world_n[g13], axis=1).max())


@pytest.mark.unit
def test_adjacency_matrix_is_parent_child_only():
    model = _chain(with_third=True)
    adj = adjacent_bodies(model)
    link1, link2, link3 = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("link1", "link2", "link3"))
    assert adj[link1, link2] and adj[link2, link1] and adj[link2, link3] and adj[link1, link1]
    assert not adj[link1, link3]
    assert not adj[0, link1]                             # the world/ground is adjacent to nothing


@pytest.mark.unit
def test_protected_geom_on_the_floor_is_an_illegal_contact():
    model = _model(FLOOR + _box(0.1, name="head") + _box(0.1, name="foot", x=1.0))
    data = _settled(model, 100)
    protected = DamageAccumulator(DamageLayout.from_model(model, protected_geoms={"head": ["head"]}), model)
    unprotected = DamageAccumulator(DamageLayout.from_model(model), model)
    for _ in range(30):
        mujoco.mj_step(model, data)
        protected.update(data)
        unprotected.update(data)
    m = protected.metrics()
    assert m.illegal_contact and m.illegal_contact_steps == 30 and m.illegal_contact_events == 1
    assert m.illegal_steps_by_part == {"head": 30}
    assert not unprotected.metrics().illegal_contact


@pytest.mark.unit
def test_illegal_contact_events_count_separate_collisions():
    model = _model(FLOOR + _box(0.3, name="head"))
    data = mujoco.MjData(model)
    acc = DamageAccumulator(DamageLayout.from_model(model, protected_geoms={"head": ["head"]}), model)
    for bounce in range(2):
        data.qpos[2], data.qvel[:] = 0.3, 0.0            # drop it twice
        _run(model, data, acc, 80)
    m = acc.metrics()
    assert m.illegal_contact_events == 2
    assert 0 < m.illegal_contact_steps < 160


# -- summary, errors ---------------------------------------------------------------------------
@pytest.mark.unit
def test_summarise_gives_mean_std_and_illegal_share():
    model = _model(FLOOR + _box(0.1))
    data = _settled(model)
    acc = DamageAccumulator(DamageLayout.from_model(model), model)
    _run(model, data, acc, 5)
    base = acc.metrics()
    trials = [dataclasses.replace(base, max_contact_force_n=f, illegal_contact=i)
              for f, i in [(100.0, True), (200.0, False), (300.0, False), (400.0, False)]]
    s = summarise(trials)
    assert s["n_trials"] == 4
    assert s["max_contact_force_n"] == {"mean": 250.0, "std": pytest.approx(np.std([100, 200, 300, 400], ddof=1))}
    assert s["illegal_contact_share"] == 0.25
    table = format_table({"damping": s})
    assert "| damping | 4 |" in table and "25%" in table and "250 ±" in table
    assert "| J_step (N*s) | J_cum (N*s) |" in table.splitlines()[0]
    assert s["cumulative_ground_impulse_ns"]["mean"] == pytest.approx(base.cumulative_ground_impulse_ns)
    assert s["cumulative_ground_impulse_ns"]["mean"] == pytest.approx(5 * base.max_step_ground_impulse_ns, rel=0.01)
    assert summarise(trials[:1])["max_contact_force_n"]["std"] == 0.0


@pytest.mark.unit
def test_bad_use_is_a_falldata_error():
    model = _model(FLOOR + _box(0.1))
    with pytest.raises(FalldataError, match="no geom named"):
        DamageLayout.from_model(model, protected_geoms={"head": ["nope"]})
    with pytest.raises(FalldataError, match="no simulation steps"):
        DamageAccumulator(DamageLayout.from_model(model), model).metrics()
    with pytest.raises(FalldataError, match="no trials"):
        summarise([])


@pytest.mark.unit
def test_paired_difference_interval_covers_a_known_shift_and_is_tighter_than_unpaired():
    rng = np.random.default_rng(3)
    severity = rng.normal(3000.0, 1000.0, 500)             # per-state severity, shared by both controllers
    reference = severity + rng.normal(0.0, 50.0, 500)
    other = severity - 100.0 + rng.normal(0.0, 50.0, 500)  # 100 N better on every state, up to noise
    d = paired_difference(reference, other)
    assert d["ci95"][0] < -100.0 < d["ci95"][1] and d["ci95"][1] < 0.0
    assert d["ci95"][1] - d["ci95"][0] < 30.0             # unpaired, the 1 kN spread would give ~250 N
    assert paired_difference(reference, other) == d       # fixed seed
    with pytest.raises(FalldataError):
        paired_difference(reference, other[:10])


@pytest.mark.unit
def test_batched_measurement_equals_each_simulation_measured_alone():
    """The damage of n simulations measured in one pass (update_batch) is, per simulation, what
    it gets alone: a resting box, a dropped one, one thrown sideways and one still in the air."""
    model = _model(FLOOR + _box(0.1, 2.0, "a", 0.0) + _box(0.1, 1.0, "b", 0.6),
                   option='<flag warmstart="enable"/>')
    starts = []
    for k, (za, zb, vx) in enumerate([(0.1, 0.1, 0.0), (0.6, 0.1, 0.0), (0.1, 0.4, 3.0), (2.0, 2.0, 0.0)]):
        data = mujoco.MjData(model)
        data.qpos[2], data.qpos[9], data.qvel[6] = za, zb, vx
        starts.append(data)
    layout = DamageLayout.from_model(model)
    alone = []
    for start in starts:
        data = copy.deepcopy(start)
        acc = DamageAccumulator(layout, model)
        _run(model, data, acc, 150)
        alone.append(acc.metrics())
    datas = [copy.deepcopy(s) for s in starts]
    batch = DamageAccumulator(layout, model, n_trials=len(datas))
    for _ in range(150):
        for data in datas:
            mujoco.mj_step(model, data)
        batch.update_batch([model] * len(datas), datas, np.arange(len(datas)))
    for k, single in enumerate(alone):
        together = batch.metrics(k)
        for f in dataclasses.fields(single):
            a, b = getattr(single, f.name), getattr(together, f.name)
            assert (a == b) if isinstance(a, dict) else np.array_equal(a, b), (k, f.name)
    assert alone[0].max_contact_force_n != alone[1].max_contact_force_n      # the trials do differ
    assert alone[3].n_sim_steps == 150 and alone[3].max_contact_force_n > 0  # it landed within 0.75 s
