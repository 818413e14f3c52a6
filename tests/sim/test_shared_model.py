"""SharedModel: many simulations stepping one model, each with its own edited fields."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from falldata.sim.shared_model import SharedModel

XML = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 .1"/>
    <body name="box" pos="0 0 0.3"><freejoint/><geom name="box" type="box" size=".1 .1 .1" mass="2"/>
      <body name="arm" pos="0.1 0 0"><joint name="hinge" axis="0 1 0"/><geom type="capsule" size=".02" fromto="0 0 0 .2 0 0" mass=".3"/></body>
    </body>
  </worldbody>
  <actuator><general name="hinge" joint="hinge" gainprm="20" biasprm="0 -20 -1" biastype="affine"/></actuator>
</mujoco>"""
FIELDS = ("geom_friction", "actuator_gainprm", "actuator_biasprm", "geom_size")


def _edited(base: mujoco.MjModel, k: int) -> mujoco.MjModel:
    model = copy.deepcopy(base)
    model.geom_friction[:, 0] = 0.2 + 0.3 * k
    model.actuator_gainprm[0, 0] = model.actuator_biasprm[0, 1] * -1 + 10 * k
    model.geom_size[1] *= 1.0 + 0.1 * k
    return model


@pytest.mark.unit
def test_interleaved_simulations_on_one_model_equal_each_on_its_own_copy():
    base = mujoco.MjModel.from_xml_string(XML)
    own = [_edited(base, k) for k in range(3)]
    alone = []
    for model in own:
        data = mujoco.MjData(model)
        data.qvel[0], data.ctrl[0] = 1.5, 0.7
        for _ in range(200):
            mujoco.mj_step(model, data)
        alone.append(data)
    shared = SharedModel(base, 3, FIELDS)
    datas = []
    for k, model in enumerate(own):
        shared.load_from(k, model)
        data = mujoco.MjData(model)
        data.qvel[0], data.ctrl[0] = 1.5, 0.7
        datas.append(data)
    for _ in range(200):
        for k, data in enumerate(datas):                   # a different simulation every step
            mujoco.mj_step(shared.use(k), data)
    for a, b in zip(alone, datas):
        np.testing.assert_array_equal(a.qpos, b.qpos)
        np.testing.assert_array_equal(a.qvel, b.qvel)
    assert not np.array_equal(alone[0].qpos, alone[2].qpos)   # the edits do change the motion
    assert np.array_equal(base.geom_friction, mujoco.MjModel.from_xml_string(XML).geom_friction)  # base untouched


@pytest.mark.unit
def test_edits_through_a_view_reach_the_next_step():
    base = mujoco.MjModel.from_xml_string(XML)
    shared = SharedModel(base, 2, FIELDS)
    model = shared.use(1)
    assert model.actuator_gainprm[0, 0] == 20.0
    view = shared.view(1, ("actuator_gainprm",))
    view.actuator_gainprm[0, 0] = 55.0
    assert shared.use(1).actuator_gainprm[0, 0] == 55.0       # reloaded, not the stale values
    assert shared.use(0).actuator_gainprm[0, 0] == 20.0       # simulation 0 keeps its own
    no_copy = SharedModel(base, 2, FIELDS, copy=False)
    assert no_copy.model is base and shared.model is not base


def test_envs_without_a_model_copy_give_the_copies_data():
    """A batch's envs keep no model of their own: their edited fields live in the batch's shared
    model (trip geometry and heightfields, dynamics mismatch, a slip window's friction and its
    end). The same episodes on envs that each hold a model copy (what reading `env.model` gives
    an env) must give the same frames and outcomes, to the bit."""
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim import simulator as S
    from falldata.sim.config import GenerateConfig
    from falldata.sim.episode import sample_episode
    from falldata.sim.factors.cooccurrence import load_table
    from falldata.sim.robot import build_robot

    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    config = GenerateConfig(seed=7)
    table = load_table()
    wanted = {"foot_trip": 3, "dynamics_mismatch": 2, "foot_slip": 2}
    specs = []
    for i in range(400):
        spec = sample_episode(config, table, policy.contract.command_ranges, i)
        names = {d.name for d in spec.factors} & set(wanted)
        if any(wanted[n] > 0 for n in names):
            specs.append(spec)
            for n in names:
                wanted[n] -= 1
        if not any(wanted.values()):
            break
    assert not any(wanted.values())
    # Episode 74 of this config: its slip window ends while a contact's confirmation window is
    # open (the path on which a missed reload once left the shared model with the low friction).
    specs.append(sample_episode(config, table, policy.contract.command_ranges, 74))
    shared = S.FallSimulator(robot, policy, config, 3)
    copies = S.FallSimulator(robot, policy, config, 3)
    for env in copies.envs:
        env.model                                               # each env takes a model copy
    assert all(env._shared is not None for env in shared.envs) and all(env._shared is None for env in copies.envs)
    a, b = shared.run(specs), copies.run(specs)
    for x, y in zip(a, b):
        assert (x.outcome, x.length, x.impact_sim_step, x.impact_geom) == (y.outcome, y.length, y.impact_sim_step, y.impact_geom)
        for name in x.frames:
            np.testing.assert_array_equal(x.frames[name], y.frames[name], err_msg=name)
    assert any("foot_slip" in r.realized for r in a)           # a slip window opened (and ended)
    kinds = {d.params.get("kind") for spec in specs for d in spec.factors if d.name == "foot_trip"}
    assert kinds == {"obstacles", "heightfield"}                # both trip geometries were in force


def test_batch_physics_gives_the_serial_steps_data():
    """FallSimulator steps its envs on mujoco.batch (BatchPhysics): a heightfield trip on serial
    mj_step, a step that opens a contact window or raises a warning again on serial mj_step from
    its start. The same episodes with every env on serial mj_step give the same frames and
    outcomes, to the bit, over two run() calls on one simulator (the second after a bad-qacc
    episode left its slot's simulation stopped)."""
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim import simulator as S
    from falldata.sim.config import GenerateConfig
    from falldata.sim.episode import sample_episode
    from falldata.sim.factors.cooccurrence import load_table
    from falldata.sim.robot import build_robot

    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    config = GenerateConfig(seed=11)                 # its episode 6 diverges (MuJoCo's bad-qacc warning)
    table = load_table()
    first = [sample_episode(config, table, policy.contract.command_ranges, i) for i in range(0, 8)]
    second = [sample_episode(config, table, policy.contract.command_ranges, i) for i in range(16, 24)]
    batched, serial = S.FallSimulator(robot, policy, config, 8), S.FallSimulator(robot, policy, config, 8)
    assert batched._physics is not None
    serial._physics = None                            # step_physics_serial for every env
    outcomes = []
    for specs in (first, second):
        for x, y in zip(batched.run(specs), serial.run(specs)):
            assert (x.outcome, x.length, x.impact_sim_step, x.impact_geom, x.invalid_reason) == \
                   (y.outcome, y.length, y.impact_sim_step, y.impact_geom, y.invalid_reason)
            for name in x.frames:
                np.testing.assert_array_equal(x.frames[name], y.frames[name], err_msg=name)
            outcomes.append(x.outcome)
    kinds = {d.params.get("kind") for spec in first + second for d in spec.factors if d.name == "foot_trip"}
    assert {"invalid", "fall"} <= set(outcomes) and "heightfield" in kinds, (outcomes, kinds)
    # Both control paths of BatchPhysics: envs whose targets go straight into ctrl and envs
    # whose targets wait in a latency queue (system_delay) step side by side in each run().
    for specs in (first, second):
        delayed = ["system_delay" in {d.name for d in spec.factors} for spec in specs]
        assert any(delayed) and not all(delayed)


def test_state_subset_index_picks_mj_getStates_subset_out_of_a_larger_state():
    """The recorded physics state of a batch simulation is gathered from its BATCH_STATE row
    (falldata.sim.batch.state_subset_index): the same numbers as mj_getState of that subset."""
    from falldata.sim.batch import BATCH_STATE, state_subset_index
    from falldata.sim.columns import PHYSICS_STATE_SPEC

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
        "<body pos='1 0 0'><joint name='hinge'/><geom size='.1'/></body></worldbody>"
        "<actuator><motor joint='hinge'/></actuator></mujoco>")
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = rng.normal(size=model.nq)
    data.qvel[:] = rng.normal(size=model.nv)
    data.ctrl[:] = rng.normal(size=model.nu)
    data.qacc_warmstart[:] = rng.normal(size=model.nv)
    data.time = 1.25
    data.xfrc_applied[:] = rng.normal(size=data.xfrc_applied.shape)
    full = np.zeros(mujoco.mj_stateSize(model, BATCH_STATE))
    mujoco.mj_getState(model, data, full, BATCH_STATE)
    subset = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
    mujoco.mj_getState(model, data, subset, PHYSICS_STATE_SPEC)
    index = state_subset_index(model, BATCH_STATE, PHYSICS_STATE_SPEC)
    np.testing.assert_array_equal(full[index], subset)
    assert len(index) < len(full)                    # the applied forces are left out
    with pytest.raises(ValueError):
        state_subset_index(model, PHYSICS_STATE_SPEC, BATCH_STATE)
