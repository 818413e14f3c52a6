"""The protective-policy environment, reward terms and training (policy/).

Reward terms on constructed situations (small MJCF scenes and hand-built samples), the
env's reset / observation contract / domain randomisation on the capsule G1, the ONNX
export under falldata.contracts.protective's contract, and one PPO update.
"""

from __future__ import annotations

import json
from pathlib import Path
from dataclasses import replace

import mujoco
import numpy as np
import pytest
import torch

from falldata.contracts.protective import PROTECTIVE_OBS_DIM
from falldata.sim.pd import GainScale, nominal_gains
from falldata.protect.controllers import OnnxController, default_joint_pos, joint_velocity_limits
from falldata.damage.metrics import DamageLayout
from falldata.errors import FalldataError
from falldata.sim.columns import PHYSICS_STATE_SPEC
from policy.config import EnvConfig, NoiseConfig, PPOConfig, RandomizationConfig, RewardConfig
from policy.env import FallEnv, leg_and_waist_joints
from policy.export import export_actor
from policy.init_sets import stage_one_pool
from policy.observations import CRITIC_DIM
from policy.randomization import restitution_to_damping_ratio
from policy.rewards import (
    GRAVITY_M_S2, ControlSample, SubstepSample, measure_substep, r_action_rate, r_contact, r_joint,
    r_joint_acc, r_joint_limit, r_joint_vel, r_peak_contact, r_peak_torque, r_protected_clearance, r_protected_touch, r_torque, reward_spec,
)
from policy.scene import capsule_scene_with_floor_pairs, stage_robot
from policy.vulnerability import contact_parts

BOXES = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="torso" pos="0 0 0.1">
      <freejoint/>
      <geom name="head" type="box" size="0.1 0.1 0.1" mass="2"/>
      <body name="shin" pos="0 0 0.2">
        <joint name="knee" type="hinge" axis="0 1 0" range="-1 1"/>
        <geom name="shin_geom" type="box" size="0.05 0.05 0.12" mass="1"/>
      </body>
    </body>
    <body name="crate" pos="1 0 0.1">
      <freejoint/>
      <geom name="crate_geom" type="box" size="0.1 0.1 0.1" mass="4"/>
    </body>
  </worldbody>
</mujoco>
"""
VMAP = """
[levels]
high = 1000.0
medium = 1.0
low = 0.5
default = "low"
[geoms]
head = "high"
[bodies]
shin = "medium"
"""


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    path = tmp_path_factory.mktemp("vmap") / "v.toml"
    path.write_text(VMAP)
    model = mujoco.MjModel.from_xml_string(BOXES)
    layout = DamageLayout.from_model(model, protected_geoms={"head": ["head"]})
    parts = contact_parts(model, layout, path)
    return model, layout, parts, reward_spec(layout, parts, RewardConfig(vulnerability_file=path))


@pytest.fixture(scope="module")
def capsule_robot(tmp_path_factory):
    xml, _ = capsule_scene_with_floor_pairs(tmp_path_factory.mktemp("scene"))
    return stage_robot(1, xml=xml)


@pytest.fixture(scope="module")
def pool(capsule_robot):
    return stage_one_pool(capsule_robot, 24, 0, default_joint_pos(capsule_robot))


def quiet_config(**kw) -> EnvConfig:
    return EnvConfig(stage=1, num_envs=2, threads=1, stored_history_prob=0.0,
                     randomization=RandomizationConfig(enabled=False), noise=NoiseConfig(enabled=False), **kw)


# -- reward terms --------------------------------------------------------------------------------
def test_contact_parts_follow_the_vulnerability_map(boxes):
    model, _, parts, _ = boxes
    weight = dict(zip(parts.names, parts.weight))
    assert weight == {"head": 1000.0, "shin": 1.0, "crate": 0.5}


def test_contact_term_is_sensitivity_weighted_excess_force(boxes):
    _, _, parts, spec = boxes
    force = np.zeros(len(parts.names))
    i = {n: k for k, n in enumerate(parts.names)}
    force[i["head"]], force[i["crate"]] = 3000.0, 500.0
    active = force > 0
    s = SubstepSample(force, active, np.zeros(1), np.zeros(1))
    head = 1000.0 * (3000.0 - parts.mass_kg[i["head"]] * GRAVITY_M_S2) / 1000.0
    crate = 0.5 * (500.0 - parts.mass_kg[i["crate"]] * GRAVITY_M_S2) / 1000.0
    assert r_contact(s, spec) == pytest.approx((head + crate) / 2 + 0.3 * head)
    assert r_contact(SubstepSample(force, np.zeros_like(active), np.zeros(1), np.zeros(1)), spec) == 0.0


def test_peak_contact_term_is_the_largest_part_force_beyond_the_threshold_whatever_its_weight(boxes):
    _, _, parts, spec = boxes
    i = {n: k for k, n in enumerate(parts.names)}
    force = np.zeros(len(parts.names))
    force[i["head"]], force[i["crate"]] = 300.0, 2500.0          # the low-weight crate carries the peak
    s = SubstepSample(force, force > 0, np.zeros(1), np.zeros(1))
    assert spec.peak_force_threshold_n == 343.0
    assert r_peak_contact(s, spec) == pytest.approx((2500.0 - 343.0) / 1000.0)
    force[i["crate"]] = 200.0                                      # every part below the threshold
    assert r_peak_contact(SubstepSample(force, force > 0, np.zeros(1), np.zeros(1)), spec) == 0.0
    force[i["crate"]] = 5000.0                                     # a force on a part not in contact is ignored
    assert r_peak_contact(SubstepSample(force, np.zeros_like(force, bool), np.zeros(1), np.zeros(1)), spec) == 0.0


def test_resting_bodies_cost_nothing_and_adjacent_contact_is_filtered(boxes):
    model, _, parts, spec = boxes
    data = mujoco.MjData(model)
    for _ in range(500):                      # settle: torso on the floor, shin resting on the torso
        mujoco.mj_step(model, data)
    s = measure_substep(model, data, spec)
    crate = parts.names.index("crate")
    assert s.part_force_n[crate] == pytest.approx(4 * GRAVITY_M_S2, rel=0.02)   # its weight: no excess
    only_crate = SubstepSample(s.part_force_n, np.arange(len(parts.names)) == crate, s.joint_reaction_n,
                               s.joint_torque_nm)
    assert r_contact(only_crate, spec) < 1e-3
    # m_i g is the link's own weight (paper): the head carries the shin's 1 kg too, w_s = 1000.
    head_excess = 1000.0 * GRAVITY_M_S2 / 1000.0
    assert r_contact(s, spec) == pytest.approx(head_excess / 2 + 0.3 * head_excess, rel=0.03)
    assert not s.part_active[parts.names.index("shin")]          # shin-torso contact: adjacent, filtered


def test_protected_touch_counts_the_protected_parts_in_contact_however_light(boxes):
    model, _, parts, spec = boxes
    assert dict(zip(parts.names, parts.protected)) == {"head": True, "shin": False, "crate": False}
    data = mujoco.MjData(model)
    for _ in range(500):                      # settled: the head (torso's geom) rests on the floor
        mujoco.mj_step(model, data)
    s = measure_substep(model, data, spec)
    head = parts.names.index("head")
    # Below the head's own weight r_contact sees nothing of a head alone on the floor; the touch term does.
    light = np.where(np.arange(len(parts.names)) == head, 0.5 * 2 * GRAVITY_M_S2, s.part_force_n)
    only_head = SubstepSample(light, np.arange(len(parts.names)) == head, s.joint_reaction_n, s.joint_torque_nm)
    assert r_contact(only_head, spec) == 0.0
    assert r_protected_touch(only_head, spec) == 1.0
    both = np.stack([s.part_active, np.zeros_like(s.part_active)])
    np.testing.assert_array_equal(r_protected_touch(SubstepSample(np.stack([light, light]), both, s.joint_reaction_n,
                                                                  s.joint_torque_nm), spec), [1.0, 0.0])


def test_protected_clearance_grows_from_the_margin_to_the_floor_on_protected_parts_only(boxes):
    _, _, parts, spec = boxes
    assert spec.clearance_margin_m == 0.1
    i = {n: k for k, n in enumerate(parts.names)}
    idle = np.zeros(len(parts.names), bool)

    def clearance(head_gap_m, crate_gap_m=0.0):
        gaps = np.full(len(parts.names), np.inf)
        gaps[i["head"]], gaps[i["crate"]] = head_gap_m, crate_gap_m      # the crate is not protected
        return r_protected_clearance(SubstepSample(np.zeros(len(gaps)), idle, np.zeros(1), np.zeros(1), gaps), spec)

    assert clearance(0.25) == 0.0 and clearance(0.1) == 0.0
    assert clearance(0.05) == pytest.approx(0.5)
    assert clearance(0.0) == 1.0 and clearance(-0.01) == 1.0             # penetrating: capped at 1
    assert r_protected_clearance(SubstepSample(np.zeros(3), idle, np.zeros(1), np.zeros(1)), spec) == 0.0


def test_floor_gap_sensors_measure_the_protected_geoms_distance_to_the_floor():
    """The mesh G1's head and hands: MuJoCo's geom distance to the floor, moving one for one with
    the robot, capped at the cutoff; and a protected part in contact is at the floor (gap ~0)."""
    from falldata.sim.robot import FLOOR_GAP_CUTOFF_M
    from policy.vulnerability import PartTouch

    robot = stage_robot(2, floor_gaps=True)
    model = robot.model
    assert len(robot.geom_floor_gap_adr) == 3 and not stage_robot(2).geom_floor_gap_adr
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert all(data.sensordata[a] == FLOOR_GAP_CUTOFF_M for a in robot.geom_floor_gap_adr.values())   # standing
    hand = next(g for g in robot.geom_floor_gap_adr if "left_wrist" in model.geom(g).name)
    for drop_m in (0.65, 0.7, 0.75):
        data.qpos[2] = model.qpos0[2] - drop_m
        mujoco.mj_forward(model, data)
        gap = data.sensordata[robot.geom_floor_gap_adr[hand]]
        assert gap == pytest.approx(mujoco.mj_geomDistance(model, data, hand, floor, 1.0, None), abs=1e-9)
        assert gap == pytest.approx(data.geom_xpos[hand, 2] - 0.0307, abs=0.003)   # the hand's lowest point
    parts = stage_env_parts(robot)
    touch = PartTouch.from_robot(robot, parts)
    gaps = touch.floor_gaps(data.sensordata[None])[0]
    assert np.isfinite(gaps[parts.protected]).all() and np.isinf(gaps[~parts.protected]).all()
    assert gaps[parts.names.index("left_wrist_yaw_link")] == data.sensordata[robot.geom_floor_gap_adr[hand]]
    # Lowered into the floor: the hands penetrate (negative gap) and the clearance term is 1 on each.
    data.qpos[2] = model.qpos0[2] - 0.88            # a geometric check: the pelvis is in the floor too
    mujoco.mj_forward(model, data)
    gaps = touch.floor_gaps(data.sensordata)
    hands = [parts.names.index(f"{side}_wrist_yaw_link") for side in ("left", "right")]
    assert (gaps[hands] < 0).all()
    spec = reward_spec(DamageLayout.from_robot(robot), parts, RewardConfig())
    sample = SubstepSample(np.zeros(len(gaps)), np.zeros(len(gaps), bool), np.zeros(1), np.zeros(1), gaps)
    assert r_protected_clearance(sample, spec) == pytest.approx(2.0 + max(0.0, 1 - gaps[parts.names.index("head_link")] / 0.1))


def stage_env_parts(robot):
    layout = DamageLayout.from_robot(robot)
    return contact_parts(robot.model, layout, RewardConfig().vulnerability_file)


def test_impact_of_a_dropped_box_is_penalised(boxes):
    model, _, parts, spec = boxes
    data = mujoco.MjData(model)
    data.qpos[9] = 0.3
    data.qvel[8] = -6.0                       # the crate hits the floor at 6 m/s
    peak = 0.0
    for _ in range(100):
        mujoco.mj_step(model, data)
        peak = max(peak, r_contact(measure_substep(model, data, spec), spec))
    assert peak > 0.5 * 1.3 * 0.05             # > 50 N excess at w_s = 0.5, in kN, mean + 0.3 max


def test_joint_and_torque_terms_penalise_only_beyond_their_limits(boxes):
    _, layout, _, spec = boxes
    n_links, n_joints = len(layout.link_body_ids), len(layout.dof_adr)
    reaction = np.full(n_links, 1000.0)
    reaction[0] = spec.joint_force_threshold_n[0] + 500.0
    s = SubstepSample(np.zeros(1), np.zeros(1, bool), reaction, np.zeros(n_joints))
    assert r_joint(s, spec) == pytest.approx(0.5)
    rated = layout.torque_limit_nm
    torque = np.where(np.isfinite(rated), 2.5 * rated, 1e9)
    s = SubstepSample(np.zeros(1), np.zeros(1, bool), reaction, torque)
    assert r_torque(s, spec) == pytest.approx(1.5 * np.isfinite(rated).sum())


def test_peak_torque_term_is_the_largest_joint_torque_beyond_the_threshold_whatever_its_rating(boxes):
    _, layout, _, spec = boxes
    n_joints = len(layout.dof_adr)
    torque = np.zeros((2, n_joints))
    torque[0, 0] = -450.0                     # sign does not matter: a load either way
    torque[1, :] = 30.0                       # every joint below the 50 N*m threshold
    s = SubstepSample(np.zeros((2, 1)), np.zeros((2, 1), bool), np.zeros((2, 1)), torque)
    assert spec.peak_torque_threshold_nm == 50.0
    np.testing.assert_allclose(r_peak_torque(s, spec), [(450.0 - 50.0) / 100.0, 0.0])


def test_regulation_terms(boxes):
    _, _, _, spec = boxes
    q = spec.soft_high + 0.1
    c = ControlSample(q, np.array([2.0]), np.array([10.0]), np.array([1.0]), np.array([0.5]))
    assert r_joint_limit(c, spec) == pytest.approx(0.1)
    assert r_joint_vel(c, spec) == 4.0 and r_joint_acc(c, spec) == 100.0 and r_action_rate(c, spec) == 0.25


# -- scene, env ---------------------------------------------------------------------------------------
def test_capsule_scene_collides_every_collision_geom_with_the_floor(capsule_robot):
    m = capsule_robot.model
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    paired = {int(a if b == floor else b) for a, b in zip(m.pair_geom1, m.pair_geom2) if floor in (a, b)}
    collision = {g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and m.geom_group[g] in (3, 4)}
    assert collision and collision <= paired
    assert set(capsule_robot.protected_names) == {"head", "left_hand", "right_hand"}


def _touch_and_contact_list_samples(robot, pool, n_envs: int, steps: int):
    """Step a FallEnv's envs with the PD held at the default pose (they fall), and give, per
    substep, the impact inputs from the touch sensors and from the contact list of the same step."""
    from falldata.damage.metrics import capture_step
    from falldata.sim.robot import SUBSTEPS
    from policy.rewards import measure_captured_substeps, touch_substep_samples

    env = FallEnv(replace(quiet_config(), num_envs=n_envs, episode_steps=steps + 1), pool, robot)
    model = robot.model
    sensordata = np.zeros((SUBSTEPS, n_envs, model.nsensordata))
    qfrc, cfrc = np.zeros((SUBSTEPS, n_envs, model.nv)), np.zeros((SUBSTEPS, n_envs, model.nbody, 6))
    pairs = []
    for _ in range(steps):
        captured = [[None] * n_envs for _ in range(SUBSTEPS)]
        for k, data in enumerate(env.datas):
            data.ctrl[env.ids] = env.default_q
            for s in range(SUBSTEPS):
                model = env.models[k]
                mujoco.mj_step(model, data)
                sensordata[s, k], qfrc[s, k], cfrc[s, k] = data.sensordata, data.qfrc_constraint, data.cfrc_int
                captured[s][k] = capture_step(model, data, env.layout)
        touch = touch_substep_samples(env.touch, sensordata, qfrc, cfrc, env.spec)
        pairs += [(touch[s], measure_captured_substeps(robot.model, captured[s], env.spec)) for s in range(SUBSTEPS)]
    return env, pairs


@pytest.mark.parametrize("which", ["capsule", "g1"])
def test_touch_sensors_give_the_contact_lists_part_forces(which, capsule_robot, pool):
    """The env measures part forces from the touch sensors: the contact list's numbers, on the
    capsule G1 (floor pairs) and on the mesh G1 (its head is a geom on torso_link, a part of its own)."""
    if which == "g1":
        robot = stage_robot(2)
        pool = stage_one_pool(robot, 8, 1, default_joint_pos(robot))
    else:
        robot = capsule_robot
    env, pairs = _touch_and_contact_list_samples(robot, pool, 4, 30)
    peak = {}
    for touch, listed in pairs:
        np.testing.assert_allclose(touch.part_force_n, listed.part_force_n, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(touch.part_active, listed.part_active)
        np.testing.assert_array_equal(touch.joint_reaction_n, listed.joint_reaction_n)
        np.testing.assert_array_equal(touch.joint_torque_nm, listed.joint_torque_nm)
        for p in np.flatnonzero(listed.part_active.any(axis=0)):
            peak[env.parts.names[p]] = max(peak.get(env.parts.names[p], 0.0), float(listed.part_force_n[:, p].max()))
    # The falls hit the ground with more than the feet, hard: the comparison covers impacts.
    assert len(peak) >= 4 and max(peak.values()) > 500.0, peak
    if which == "g1":
        assert "torso_link" in env.parts.names and "head_link" in env.parts.names
        torso = env.parts.names.index("torso_link")
        assert (env.touch.matrix[torso] < 0).any()          # the torso's sensor less the head geom's


def _with_terrain_trips(pool, rows):
    """`pool` whose states `rows` carry a foot trip's heightfield (bumps ahead of the robot)."""
    from falldata.sim.robot import HFIELD_ROWS

    bumps = np.zeros((HFIELD_ROWS, HFIELD_ROWS), dtype=np.float32)
    bumps[20:28, 20:28] = 1.0
    trip = json.dumps([{"name": "foot_trip", "onset_s": 0.0, "params": {}, "realized": {"geometry": {
        "boxes": [], "heightfield": {"pos": [0.3, 0.0, 0.0], "quat": [1.0, 0.0, 0.0, 0.0], "max_height_m": 0.1,
                                     "bumps": bumps.ravel().tolist()}}}}])
    factors = list(pool.factors_json)
    for r in rows:
        factors[r] = trip
    return replace(pool, factors_json=factors, time_s=np.ones(len(pool)))


def test_batch_stepping_gives_the_serial_steps_numbers(capsule_robot, pool):
    """mujoco.batch steps the envs (a terrain-trip env on the serial mj_step, its heightfield being
    the batch's shared asset data): observations, rewards and peaks bit for bit those of
    stepping every env on mj_step, over whole episodes and the resets after them."""
    config = replace(quiet_config(), num_envs=6, episode_steps=12, randomization=RandomizationConfig())
    mixed = _with_terrain_trips(pool, range(0, len(pool), 3))
    env, serial = FallEnv(config, mixed, capsule_robot), FallEnv(config, mixed, capsule_robot)
    assert 0 < env.on_batch.sum() < env.num_envs                # both engines at work
    serial.on_batch[:] = False                                  # every env on mj_step (the reset state is in datas)
    generator = torch.Generator().manual_seed(0)
    for step in range(30):
        if step == 12:                                          # after the first resets
            assert 0 < env.on_batch.sum() < env.num_envs
        actions = torch.randn(6, 29, generator=generator)
        obs, rewards, dones, _ = env.step(actions)
        obs_s, rewards_s, dones_s, _ = serial.step(actions)
        serial.on_batch[:] = False                              # a reset puts envs back on the batch
        np.testing.assert_array_equal(rewards.numpy(), rewards_s.numpy())
        np.testing.assert_array_equal(obs["critic"].numpy(), obs_s["critic"].numpy())
        np.testing.assert_array_equal(env.episode_peak_force, serial.episode_peak_force)
        np.testing.assert_array_equal(env.penalties, serial.penalties)
    assert env.episode_peak_force.max() > 100.0                 # the falls hit the ground


def test_env_reset_reproduces_the_stored_state(capsule_robot, pool):
    env = FallEnv(quiet_config(), pool, capsule_robot)
    for k in range(env.num_envs):
        state = np.zeros(mujoco.mj_stateSize(env.models[k], PHYSICS_STATE_SPEC))
        mujoco.mj_getState(env.models[k], env.datas[k], state, PHYSICS_STATE_SPEC)
        np.testing.assert_array_equal(state, pool.physics_state[env.init_index[k]])
    obs = env.get_observations()
    assert obs["policy"].shape == (2, PROTECTIVE_OBS_DIM) and obs["critic"].shape == (2, CRITIC_DIM)
    for _ in range(env.max_episode_length - 1):
        _, rew, done, _ = env.step(torch.zeros(2, 29))
        assert not done.any() and (rew <= 0).all()
    assert (env.qpos()[:, 2] > 0.05).all()                  # fallen, not through the floor
    _, _, done, _ = env.step(torch.zeros(2, 29))
    assert done.all() and (env.episode_length_buf == 0).all()


def test_domain_randomisation_stays_within_the_table(capsule_robot, pool):
    cfg = replace(quiet_config(), num_envs=6, randomization=RandomizationConfig())
    env = FallEnv(cfg, pool, capsule_robot)
    base = capsule_robot.model
    root = env.root_body
    for r, m in zip(env.randomizations, env.models):
        assert 0.3 <= r.friction <= 1.0 and np.all(m.geom_friction[:, 0] == r.friction)
        assert 0.0 <= r.restitution <= 0.5 and restitution_to_damping_ratio(0.5) <= r.damping_ratio <= 1.0
        assert -1.0 <= m.body_mass[root] - base.body_mass[root] <= 3.0
        offset = m.body_ipos[root] - base.body_ipos[root]
        assert np.all(np.abs(offset[:2]) <= 0.05) and abs(offset[2]) <= 0.01
        assert np.all((r.kp_scale >= 0.7) & (r.kp_scale <= 1.5)) and np.all((r.kd_scale >= 0.5) & (r.kd_scale <= 3.0))
        np.testing.assert_allclose(m.actuator_gainprm[env.ids, 0], env.kp * r.kp_scale)
        legs = leg_and_waist_joints(capsule_robot)                  # damping mode's kd = 10 on legs and waist
        np.testing.assert_allclose(m.actuator_biasprm[env.ids, 2], -np.where(legs, 10.0, env.kd) * r.kd_scale)
        assert np.abs(m.jnt_range[env.joint_ids] - base.jnt_range[env.joint_ids]).max() < 0.2
    assert restitution_to_damping_ratio(0.0) == 1.0
    assert restitution_to_damping_ratio(0.5) == pytest.approx(0.2155, abs=1e-3)


def test_exported_onnx_acts_like_the_torch_actor_under_the_contract(capsule_robot, pool, tmp_path):
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    env = FallEnv(quiet_config(), pool, capsule_robot)
    obs = env.get_observations()
    actor = MLPModel(obs, {"actor": ["policy"], "critic": ["critic"]}, "actor", 29, hidden_dims=[64, 32, 16],
                     obs_normalization=True, distribution_cfg={"class_name": "GaussianDistribution"})
    actor.update_normalization(obs)
    torch.manual_seed(0)
    for p in actor.mlp.parameters():
        p.data.normal_(0.0, 0.5)
    path = export_actor(actor, env, tmp_path / "policy.onnx")
    controller = OnnxController(path)
    model, data = env.models[0], env.datas[0]
    controller.reset(model, data, capsule_robot)
    command = controller.targets_and_gains(model, data, capsule_robot)
    # OnnxController's observation is the env's own first observation (history = switch frame).
    np.testing.assert_allclose(controller.last_observation, obs["policy"][0].numpy(), atol=1e-6)
    with torch.no_grad():
        action = env.bounded_action(actor(TensorDict({"policy": obs["policy"][:1]}, batch_size=[1])).numpy())[0]
    # The same target as the env's: position-bounded action, then the velocity bound at this q.
    np.testing.assert_allclose(command.target_rad, env.bounded_target(data, action), atol=1e-5)
    assert np.all(command.target_rad >= capsule_robot.joint_range[:, 0] - 1e-6)
    assert np.all(command.target_rad <= capsule_robot.joint_range[:, 1] + 1e-6)
    np.testing.assert_array_equal(command.kp_nm_per_rad, env.kp)
    legs, nominal_kd = leg_and_waist_joints(capsule_robot), nominal_gains(capsule_robot)[1]
    assert legs.sum() == 15                                          # 12 leg + 3 waist joints; 14 arm joints
    np.testing.assert_array_equal(command.kd_nms_per_rad, np.where(legs, 10.0, nominal_kd))  # the env's kd, via ONNX
    nominal_env = FallEnv(replace(quiet_config(), leg_waist_kd_nms_per_rad=None), pool, capsule_robot)
    np.testing.assert_array_equal(nominal_env.kd, nominal_kd)


def test_env_targets_are_bounded_by_the_joint_velocity_limits(capsule_robot, pool):
    env = FallEnv(quiet_config(), pool, capsule_robot)
    robot = capsule_robot
    q = env.qpos()[0, robot.qpos_adr]
    v = joint_velocity_limits(robot)
    env.step(torch.full((2, 29), 100.0))                  # far beyond both bounds
    target = env.pd_targets()[0]
    low, high = robot.joint_range[:, 0], robot.joint_range[:, 1]
    np.testing.assert_array_equal(target, np.clip(q + v * 0.02, low, high))
    free = q + v * 0.02 <= high
    assert free.sum() >= 15
    np.testing.assert_array_equal(target[free], (q + v * 0.02)[free])      # exactly q + v_max * dt
    q = env.qpos()[0, robot.qpos_adr]
    env.step(torch.full((2, 29), -100.0))
    np.testing.assert_array_equal(env.pd_targets()[0], np.clip(q - v * 0.02, low, high))


def test_env_keeps_the_dynamics_mismatch_gain_scale(capsule_robot, pool):
    mismatch = json.dumps([{"name": "dynamics_mismatch", "onset_s": 0.1, "params": {
        "stiffness_scale": 0.5, "damping_scale": 2.0, "com_direction_rad": 0.0, "com_offset_m": 0.1}}])
    n = len(pool)
    mixed = replace(pool, factors_json=[mismatch] * n, time_s=np.full(n, 1.0),
                    gain_scales=[GainScale(0.5, 2.0)] * n)
    env = FallEnv(quiet_config(), mixed, capsule_robot)
    plain = FallEnv(quiet_config(), pool, capsule_robot)
    for model in env.models:
        np.testing.assert_allclose(model.actuator_gainprm[env.ids, 0], 0.5 * env.kp, rtol=1e-12)
        np.testing.assert_allclose(model.actuator_biasprm[env.ids, 1], -0.5 * env.kp, rtol=1e-12)
        np.testing.assert_allclose(model.actuator_biasprm[env.ids, 2], -2.0 * env.kd, rtol=1e-12)
        torso = capsule_robot.torso_body_id
        offset = model.body_ipos[torso] - capsule_robot.model.body_ipos[torso]
        np.testing.assert_allclose(offset, [0.1, 0.0, 0.0], atol=1e-12)          # the CoM offset stays too
    np.testing.assert_allclose(plain.models[0].actuator_gainprm[plain.ids, 0], plain.kp, rtol=1e-12)


def test_one_ppo_update_changes_the_actor(capsule_robot, pool, tmp_path):
    from rsl_rl.runners import OnPolicyRunner

    env = FallEnv(replace(quiet_config(), num_envs=4, episode_steps=8), pool, capsule_robot)
    ppo = PPOConfig(actor_hidden=(32, 32, 32), critic_hidden=(32, 32, 32), num_learning_epochs=1, num_mini_batches=1)
    runner = OnPolicyRunner(env, ppo.train_cfg(8), log_dir=str(tmp_path), device="cpu")
    before = [p.detach().clone() for p in runner.alg.get_policy().mlp.parameters()]
    runner.learn(1)
    after = list(runner.alg.get_policy().mlp.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    assert list(tmp_path.glob("events.out.tfevents.*")) and list(tmp_path.glob("model_*.pt"))


def test_train_policy_cli_exports_the_gains_it_trained_with(capsule_robot, tmp_path):
    import onnx
    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["train-policy", "--out", str(out), "--stage", "1", "--iterations", "1",
                                      "--envs", "2", "--leg-waist-kd", "5", "--leg-waist-kp-scale", "0.5"])
    assert result.exit_code == 0, result.output
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(out / "policy.onnx")).metadata_props}
    legs, (nominal_kp, nominal_kd) = leg_and_waist_joints(capsule_robot), nominal_gains(capsule_robot)
    np.testing.assert_allclose(meta["kd"], np.where(legs, 5.0, nominal_kd))
    np.testing.assert_allclose(meta["kp"], np.where(legs, 0.5 * nominal_kp, nominal_kp))   # arms stay nominal
    env_config = json.loads((out / "config.json").read_text())["env"]
    assert env_config["leg_waist_kd_nms_per_rad"] == 5.0 and env_config["leg_waist_kp_scale"] == 0.5
    curve = sorted((out / "curve").glob("*.onnx"))            # 1 iteration x 40 steps x 2 envs
    assert [p.name for p in curve] == ["policy_0000000080.onnx"]
    curve_meta = {p.key: json.loads(p.value) for p in onnx.load(str(curve[0])).metadata_props}
    assert curve_meta["training"]["env_steps"] == 80 and curve_meta["kd"] == meta["kd"]
    bad = CliRunner().invoke(app, ["train-policy", "--out", str(tmp_path / "bad"), "--leg-waist-kd", "-1"])
    assert bad.exit_code != 0 and not (tmp_path / "bad").exists()


def test_reward_terms_of_a_batch_are_each_envs_terms(boxes):
    """The env evaluates every term once for all envs: row k must be env k's penalty alone."""
    from policy.rewards import IMPACT_TERMS, impact_penalties, regulation_penalties

    _, _, parts, spec = boxes
    rng = np.random.default_rng(0)
    n, n_parts, n_links, n_joints = 5, len(parts.names), len(spec.layout.link_body_ids), len(spec.layout.dof_adr)
    force = rng.uniform(0, 4000, (n, n_parts))
    active = rng.random((n, n_parts)) < 0.5
    active[0] = False                                                   # one env without contact
    s = SubstepSample(force, active, rng.uniform(0, 3000, (n, n_links)), rng.normal(0, 50, (n, n_joints)))
    c = ControlSample(*(rng.normal(size=(n, n_joints)) for _ in range(5)))
    batch_impact, batch_regulation = impact_penalties(s, spec), regulation_penalties(c, spec)
    assert batch_impact.shape == (n, len(IMPACT_TERMS)) and batch_impact[0, 0] == 0.0
    for k in range(n):
        one = SubstepSample(force[k], active[k], s.joint_reaction_n[k], s.joint_torque_nm[k])
        np.testing.assert_allclose(batch_impact[k], impact_penalties(one, spec), rtol=1e-12)
        one_c = ControlSample(c.q[k], c.dq[k], c.ddq[k], c.action[k], c.previous_action[k])
        np.testing.assert_allclose(batch_regulation[k], regulation_penalties(one_c, spec), rtol=1e-12)


@pytest.mark.unit
def test_reward_weight_overrides_replace_only_the_named_terms_and_refuse_bad_ones():
    from falldata.errors import FalldataError
    from policy.config import RewardWeights, reward_weights

    weights = reward_weights({"torque": -0.5, "joint": -0.25})
    assert (weights.torque, weights.joint) == (-0.5, -0.25)
    assert weights.peak_contact == RewardWeights().peak_contact and weights.contact == RewardWeights().contact
    for bad in ({"torq": -1.0}, {"torque": 0.5}, {"torque": float("nan")}):
        with pytest.raises(FalldataError):
            reward_weights(bad)


def test_train_policy_cli_takes_reward_weights_into_its_config(tmp_path):
    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["train-policy", "--out", str(out), "--stage", "1", "--iterations", "1",
                                      "--envs", "2", "--reward-weight", "torque=-0.5", "--entropy-coef", "0.001"])
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["env"]["reward"]["weights"]["torque"] == -0.5 and config["ppo"]["entropy_coef"] == 0.001
    for bad in ("torque", "torque=x", "nosuch=-1"):
        failed = CliRunner().invoke(app, ["train-policy", "--out", str(tmp_path / "bad"), "--reward-weight", bad])
        assert failed.exit_code != 0 and not (tmp_path / "bad").exists()


def test_split_init_cli_puts_each_episode_on_one_side_and_refuses_to_overwrite(trained_small, tmp_path):
    from typer.testing import CliRunner

    from cli.main import app
    from falldata.protect.init_states import open_init_states, sample_init

    dataset_dir, run = trained_small
    init = tmp_path / "s2"
    sample_init(dataset_dir, init, predictor_run=run, stage=2, threshold=0.05, max_per_episode=3)
    parent = open_init_states(init).states()
    args = ["split-init", str(init), "--train", str(tmp_path / "fit"), "--select", str(tmp_path / "select"),
            "--fraction", "0.3"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    fit, select = (open_init_states(tmp_path / name).states() for name in ("fit", "select"))
    fit_episodes, select_episodes = set(fit["episode_index"].tolist()), set(select["episode_index"].tolist())
    assert fit_episodes and select_episodes and not fit_episodes & select_episodes
    assert len(fit["episode_index"]) + len(select["episode_index"]) == len(parent["episode_index"])
    n_episodes = len(set(parent["episode_index"].tolist()))
    assert len(select_episodes) == max(1, round(0.3 * n_episodes))
    # The selection states are the parent's states of those episodes, bit for bit.
    mask = np.isin(parent["episode_index"], sorted(select_episodes))
    np.testing.assert_array_equal(np.stack(select["physics_state"]), np.stack(parent["physics_state"][mask]))
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "already holds" in again.output
    # Only the selection side exists: refused before the training side is written.
    half = ["split-init", str(init), "--train", str(tmp_path / "new_fit"), "--select", str(tmp_path / "select")]
    assert CliRunner().invoke(app, half).exit_code != 0 and not (tmp_path / "new_fit").exists()


@pytest.mark.unit
def test_frames_of_all_envs_at_once_are_each_envs_frame_with_its_own_draws():
    # The env builds every env's actor (noisy) and critic (clean) frames in one pass; row k must
    # be noisy_frame / clean_frame of env k with its own generator, drawn in the same order.
    from falldata.contracts.protective import FRAME_SLICES, protective_frame
    from policy.observations import clean_frame, frames_batch, noisy_frame

    model = mujoco.MjModel.from_xml_string("""
<mujoco><worldbody><body><freejoint/><geom size=".1" mass="1"/>
  <body pos="0 0 .3"><joint type="hinge" axis="1 0 0"/><geom size=".05" mass=".2"/></body>
  <body pos="0 0 -.3"><joint type="hinge" axis="0 1 0"/><geom size=".05" mass=".2"/></body>
</body></worldbody></mujoco>""")
    qpos_adr, dof_adr, default_q = np.array([7, 8]), np.array([6, 7]), np.array([0.1, -0.2])
    rng = np.random.default_rng(3)
    datas = []
    for _ in range(5):
        d = mujoco.MjData(model)
        d.qpos[:] = rng.normal(size=model.nq)
        d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
        d.qvel[:] = rng.normal(size=model.nv)
        datas.append(d)
    actions = rng.normal(size=(5, 2))
    noise = NoiseConfig()
    qpos, qvel = np.stack([d.qpos for d in datas]), np.stack([d.qvel for d in datas])
    noisy, clean = frames_batch(qpos, qvel, qpos_adr, dof_adr, default_q, actions, noise,
                                [np.random.default_rng(10 + k) for k in range(5)])
    for k, d in enumerate(datas):
        alone = noisy_frame(d, qpos_adr, dof_adr, default_q, actions[k], noise, np.random.default_rng(10 + k))
        assert np.array_equal(noisy[k], alone)
        # The paper's noise drawn term by term, one rng.uniform call each (the draws' order).
        rng = np.random.default_rng(10 + k)
        quat = d.qpos[3:7] + rng.uniform(-noise.quat, noise.quat, 4)
        quat = quat / np.sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3])
        ang_vel = d.qvel[3:6] + rng.uniform(-noise.ang_vel_rad_s, noise.ang_vel_rad_s, 3)
        q_rel = d.qpos[qpos_adr] - default_q + rng.uniform(-noise.joint_pos_rad, noise.joint_pos_rad, 2)
        dq = d.qvel[dof_adr] + rng.uniform(-noise.joint_vel_rad_s, noise.joint_vel_rad_s, 2)
        expected = protective_frame(quat, ang_vel, q_rel, dq, actions[k])
        expected[FRAME_SLICES["projected_gravity"]] += rng.uniform(-noise.gravity, noise.gravity, 3)
        np.testing.assert_array_equal(noisy[k], expected)
        assert np.array_equal(clean[k], clean_frame(d, qpos_adr, dof_adr, default_q, actions[k]))
    assert not np.array_equal(noisy, clean)            # the noise is on
    off = replace(noise, enabled=False)
    noisy_off, clean_off = frames_batch(qpos, qvel, qpos_adr, dof_adr, default_q, actions, off, [None] * 5)
    assert np.array_equal(noisy_off, clean_off)


def test_an_exported_actor_loads_back_and_acts_the_same(capsule_robot, pool, tmp_path):
    # train-policy --init-actor: an ONNX actor's weights go back into a fresh rsl_rl actor, whose
    # own export then gives the same actions (float32 rounding of the folded std + eps aside).
    import onnxruntime as ort
    from rsl_rl.models import MLPModel

    from falldata.errors import FalldataError
    from policy.export import load_actor_onnx

    env = FallEnv(quiet_config(), pool, capsule_robot)
    obs = env.get_observations()

    def fresh_actor():
        return MLPModel(obs, {"actor": ["policy"], "critic": ["critic"]}, "actor", 29, hidden_dims=[64, 32, 16],
                        obs_normalization=True, distribution_cfg={"class_name": "GaussianDistribution"})

    source = fresh_actor()
    source.update_normalization(obs)
    torch.manual_seed(0)
    for p in source.mlp.parameters():
        p.data.normal_(0.0, 0.5)
    src_path = export_actor(source, env, tmp_path / "source.onnx", training={"env_steps": 1234})
    loaded = fresh_actor()
    assert not torch.equal(loaded.mlp[0].weight, source.mlp[0].weight)
    meta = load_actor_onnx(loaded, src_path)
    assert meta["env_steps"] == 1234 and int(loaded.obs_normalizer.count) == 1234
    for a, b in zip(loaded.mlp.parameters(), source.mlp.parameters()):
        assert torch.equal(a, b)
    np.testing.assert_allclose(loaded.obs_normalizer._std.numpy(), source.obs_normalizer._std.numpy(), rtol=1e-6, atol=1e-6)
    again = export_actor(loaded, env, tmp_path / "again.onnx")
    x = obs["policy"].numpy()
    run = lambda p: ort.InferenceSession(str(p)).run(None, {"obs": x})[0]      # noqa: E731
    np.testing.assert_allclose(run(again), run(src_path), rtol=1e-5, atol=1e-5)
    wrong = MLPModel(obs, {"actor": ["policy"], "critic": ["critic"]}, "actor", 29, hidden_dims=[32, 32],
                     obs_normalization=True, distribution_cfg={"class_name": "GaussianDistribution"})
    with pytest.raises(FalldataError, match="architecture"):
        load_actor_onnx(wrong, src_path)


def test_train_policy_cli_starts_from_an_onnx_actor_and_refuses_it_with_resume(tmp_path):
    import onnx
    from typer.testing import CliRunner

    from cli.main import app

    first = tmp_path / "first"
    args = ["train-policy", "--stage", "1", "--iterations", "1", "--envs", "2"]
    assert CliRunner().invoke(app, args + ["--out", str(first)]).exit_code == 0
    second = tmp_path / "second"
    result = CliRunner().invoke(app, args + ["--out", str(second), "--init-actor", str(first / "policy.onnx")])
    assert result.exit_code == 0, result.output
    assert json.loads((second / "config.json").read_text())["init_actor"] == str(first / "policy.onnx")
    # One PPO iteration from the loaded actor moves its weights a little, not from a random start.
    w = lambda p: {i.name: onnx.numpy_helper.to_array(i) for i in onnx.load(str(p)).graph.initializer}  # noqa: E731
    a, b = w(first / "policy.onnx"), w(second / "policy.onnx")
    assert np.abs(a["mlp.0.weight"] - b["mlp.0.weight"]).max() < 0.05
    both = CliRunner().invoke(app, args + ["--out", str(tmp_path / "both"), "--init-actor", str(first / "policy.onnx"),
                                           "--resume", str(first / "final.pt")])
    assert both.exit_code != 0 and "not both" in both.output


def test_critic_warmup_keeps_the_actor_fixed_then_trains_it(tmp_path):
    import onnx

    from policy.train import CURVE_DIR, train_policy

    first = train_policy(tmp_path / "first", stage=1, iterations=1, num_envs=2, env_config=quiet_config())
    w = lambda p: {i.name: onnx.numpy_helper.to_array(i) for i in onnx.load(str(p)).graph.initializer}  # noqa: E731
    start = w(first["onnx"])
    run = train_policy(tmp_path / "warm", stage=1, iterations=2, num_envs=2, env_config=quiet_config(),
                       ppo=PPOConfig(save_interval=1), init_actor=Path(first["onnx"]), critic_warmup_iterations=1)
    curve = sorted((Path(run["run_dir"]) / CURVE_DIR).glob("policy_*.onnx"))
    assert len(curve) == 2
    after_warmup, after_one_ppo_step = w(curve[0]), w(curve[1])
    for name in ("mlp.0.weight", "mlp.6.weight"):
        np.testing.assert_array_equal(after_warmup[name], start[name])       # only the critic learned
    assert not np.array_equal(after_one_ppo_step["mlp.0.weight"], start["mlp.0.weight"])
    with pytest.raises(FalldataError, match="warm-up"):
        train_policy(tmp_path / "bad", stage=1, iterations=1, num_envs=2, critic_warmup_iterations=1)


def test_actor_start_lr_sets_the_first_actor_steps_size_after_the_warmup(tmp_path):
    """Adam's first step moves each weight by about the learning rate whatever the gradient: with one
    update per iteration, the actor after the warm-up and one PPO step differs from the start by at
    most actor_start_lr per weight, and by about 1e-3 (the schedule's start) without it."""
    import onnx

    from policy.train import CURVE_DIR, train_policy

    first = train_policy(tmp_path / "first", stage=1, iterations=1, num_envs=2, env_config=quiet_config())
    w = lambda p: {i.name: onnx.numpy_helper.to_array(i) for i in onnx.load(str(p)).graph.initializer}  # noqa: E731
    start = w(first["onnx"])

    def largest_step(name: str, **kw) -> float:
        ppo = PPOConfig(save_interval=1, num_learning_epochs=1, num_mini_batches=1, **kw)
        run = train_policy(tmp_path / name, stage=1, iterations=2, num_envs=2, env_config=quiet_config(), ppo=ppo,
                           init_actor=Path(first["onnx"]), critic_warmup_iterations=1)
        after = w(sorted((Path(run["run_dir"]) / CURVE_DIR).glob("policy_*.onnx"))[1])
        return max(float(np.abs(after[k] - start[k]).max()) for k in start if k.startswith("mlp."))

    assert 0.0 < largest_step("slow", actor_start_lr=1e-6) <= 1.01e-6
    assert 0.5e-3 < largest_step("default") <= 1.01e-3


def test_reward_scale_multiplies_the_step_reward_ppo_sees_and_leaves_the_logged_terms(capsule_robot, pool):
    actions = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (10, 2, 29)), dtype=torch.float32)

    def rollout(scale: float):
        env = FallEnv(replace(quiet_config(), reward=RewardConfig(scale=scale)), pool, capsule_robot)
        steps = [env.step(a) for a in actions]
        env.close()
        return np.stack([r.numpy() for _, r, _, _ in steps]), [e["log"]["/reward/peak_contact"] for *_, e in steps]

    full, full_log = rollout(1.0)
    scaled, scaled_log = rollout(0.02)
    assert (full < 0).any()
    np.testing.assert_allclose(scaled, 0.02 * full, rtol=1e-5)
    assert scaled_log == full_log


def test_the_clearance_term_refuses_a_robot_without_floor_gap_sensors(capsule_robot, pool):
    assert not capsule_robot.geom_floor_gap_adr
    weights = replace(RewardConfig().weights, protected_clearance=-1.0)
    with pytest.raises(FalldataError, match="floor-gap sensors"):
        FallEnv(replace(quiet_config(), reward=RewardConfig(weights=weights)), pool, capsule_robot)
