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
