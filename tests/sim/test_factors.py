"""Each failure factor's physical effect on the real G1 model, and the co-occurrence table.

The factors are exercised on the instrumented Menagerie G1 (no mocks): velocities are read
back with mj_objectVelocity, torques from MuJoCo's actuator pipeline, contacts from the
collision pipeline, terrain heights with mj_ray. Ranges are the paper's (Table
"Technical Causes of Humanoid Falls").
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.sim.episode import EpisodeSpec, FactorDraw, sample_episode
from falldata.errors import FalldataError
from falldata.sim.factors import FACTOR_NAMES, FACTORS, Proprioception
from falldata.sim.factors.base import heading_rotation
from falldata.sim.factors.cooccurrence import load_table
from falldata.sim.factors.dynamics_mismatch import DynamicsMismatch
from falldata.sim.factors.external_force import ExternalForce
from falldata.sim.factors.foot_slip import FootSlip, stance_foot
from falldata.sim.factors.foot_trip import FootTrip, apply_trip_geometry
from falldata.sim.factors.sensor_noise import SensorNoise
from falldata.sim.factors.system_delay import SystemDelay
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.contracts.walking import CONTROL_DT_S
from falldata.sim.robot import HFIELD_HALF_SIZE_M, SIM_DT_S, SUBSTEPS
from falldata.sim.restore import MUTABLE_MODEL_FIELDS
from falldata.sim.simulator import FallSimulator

G = 9.81


def _yaw_pitch_quat(yaw: float, pitch: float) -> np.ndarray:
    """q = Rz(yaw) * Ry(pitch), wxyz."""
    qz = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    qy = np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qz, qy)
    return out


def _rot2(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


# ------------------------------------------------------------------------------------
# Sampling ranges: the paper's table
# ------------------------------------------------------------------------------------

@pytest.mark.unit
def test_sampled_parameters_cover_the_paper_ranges():
    rng = np.random.default_rng(0)
    n = 3000
    noise = np.array([SensorNoise().sample(rng)["scale"] for _ in range(n)])
    push = np.array([[p["delta_vx_m_s"], p["delta_vy_m_s"]] for p in (ExternalForce().sample(rng) for _ in range(n))])
    slip = [FootSlip().sample(rng) for _ in range(n)]
    delay = np.array([SystemDelay().sample(rng)["latency_s"] for _ in range(n)])
    dyn = [DynamicsMismatch().sample(rng) for _ in range(n)]
    for values, lo, hi in (
        (noise, 2.0, 10.0), (push[:, 0], -2.0, 2.0), (push[:, 1], -1.0, 1.0), (delay, 0.0, 0.2),
        (np.array([d["stiffness_scale"] for d in dyn]), 0.2, 3.0),
        (np.array([d["damping_scale"] for d in dyn]), 0.2, 3.0),
        (np.array([s["direction_rad"] for s in slip]), -np.pi, np.pi),
        (np.array([d["com_direction_rad"] for d in dyn]), -np.pi, np.pi),
    ):
        assert values.min() >= lo and values.max() <= hi
        # uniform over the whole range: both ends are reached
        span = hi - lo
        assert values.min() < lo + 0.01 * span and values.max() > hi - 0.01 * span
    assert all(s["speed_m_s"] == 1.0 for s in slip)
    assert all(0.05 <= s["friction"] <= 0.2 and 0.2 <= s["window_s"] <= 0.5 for s in slip)
    assert all(d["com_offset_m"] == 0.1 for d in dyn)


# ------------------------------------------------------------------------------------
# External force
# ------------------------------------------------------------------------------------

@pytest.mark.parametrize("yaw, pitch", [(0.9, 0.0), (-2.4, 0.0), (0.9, 0.35)])
def test_external_force_changes_pelvis_velocity_by_heading_rotated_vector(robot, default_q, helpers, yaw, pitch):
    model, data = helpers.standing(robot, default_q, yaw_rad=yaw)
    data.qpos[3:7] = _yaw_pitch_quat(yaw, pitch)       # heading must ignore the tilt
    data.qvel[:] = np.random.default_rng(1).normal(0, 0.3, model.nv)   # the kick adds to any motion
    mujoco.mj_forward(model, data)
    pelvis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    before = helpers.body_velocity_world(model, data, pelvis)
    qvel_before = data.qvel.copy()

    realized = ExternalForce().on_onset(helpers.context(robot, model, data), {"delta_vx_m_s": 1.5, "delta_vy_m_s": -0.5})
    mujoco.mj_forward(model, data)
    after = helpers.body_velocity_world(model, data, pelvis)

    expected = _rot2(yaw) @ [1.5, -0.5]
    np.testing.assert_allclose(after[3:] - before[3:], [*expected, 0.0], atol=1e-9)
    np.testing.assert_allclose(after[:3], before[:3], atol=1e-9)       # no spin
    np.testing.assert_array_equal(data.qvel[6:], qvel_before[6:])      # joints untouched
    np.testing.assert_allclose(realized["delta_world_m_s"], expected, atol=1e-12)
    assert np.hypot(*realized["delta_world_m_s"]) == pytest.approx(np.hypot(1.5, 0.5), abs=1e-12)


@pytest.mark.unit
def test_heading_rotation_is_the_yaw_of_a_tilted_base():
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        for pitch in (0.0, 0.4, -0.6):
            np.testing.assert_allclose(heading_rotation(_yaw_pitch_quat(yaw, pitch)), _rot2(yaw), atol=1e-12)


# ------------------------------------------------------------------------------------
# Foot slip
# ------------------------------------------------------------------------------------

def _foot_ground_force(model, data, foot_body: int) -> np.ndarray:
    """Net world-frame ground force on one foot body, summed from the contact list."""
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        bodies = (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2])
        if foot_body in bodies and 0 in bodies:
            mujoco.mj_contactForce(model, data, i, f6)
            total += c.frame.reshape(3, 3).T @ f6[:3]
    return total


SLIP = {"speed_m_s": 1.0, "friction": 0.1, "window_s": 0.4}


@pytest.mark.parametrize("direction", [2.2, -0.7])
def test_foot_slip_kicks_the_stance_foot_by_1_m_s_through_its_leg(robot, default_q, helpers, direction):
    model, data = helpers.standing(robot, default_q, yaw_rad=0.3, settle_steps=60)
    ctx = helpers.context(robot, model, data)
    forces = [np.linalg.norm(_foot_ground_force(model, data, int(b))) for b in robot.foot_body_ids]
    assert min(forces) > 20.0, "both feet should be loaded after settling"
    assert sum(forces) == pytest.approx(model.body_subtreemass[1] * G, rel=0.35)
    foot = stance_foot(ctx)
    assert foot == int(np.argmax(forces))
    assert FootSlip().ready(ctx, {})

    body, other = int(robot.foot_body_ids[foot]), int(robot.foot_body_ids[1 - foot])
    before = helpers.body_velocity_world(model, data, body)
    other_before = helpers.body_velocity_world(model, data, other)
    qpos_before = data.qpos.copy()
    qvel_before = data.qvel.copy()
    realized = FootSlip().on_onset(ctx, {"direction_rad": direction, **SLIP})
    mujoco.mj_forward(model, data)
    after = helpers.body_velocity_world(model, data, body)

    expected = np.array([np.cos(direction), np.sin(direction), 0.0])
    dv = after[3:] - before[3:]
    np.testing.assert_allclose(dv, expected, atol=1e-6)
    np.testing.assert_array_equal(data.qpos, qpos_before)               # a velocity change only
    assert realized["stance_foot"] == model.body(body).name
    np.testing.assert_allclose(realized["delta_world_m_s"], expected, atol=1e-12)
    # only the stance leg's six joints move: the pelvis gets no share of the kick
    dq = data.qvel - qvel_before
    changed = np.flatnonzero(dq)
    side = ("left", "right")[foot]
    leg = {adr for name, adr in zip(robot.joint_names, robot.dof_adr) if name.startswith(side)
           and any(k in name for k in ("hip", "knee", "ankle"))}
    assert len(leg) == 6 and set(changed.tolist()) <= leg
    np.testing.assert_array_equal(dq[:6], 0.0)
    # it is the stance foot that slips, not the other one
    other_dv = helpers.body_velocity_world(model, data, other) - other_before
    assert np.abs(other_dv).max() < 1e-9
    # and that foot's geoms are slippery now (the foot's geom priority makes its friction the contact's)
    geoms = realized["foot_geoms"]
    assert len(geoms) == 4 and np.all(model.geom_friction[geoms, 0] == 0.1)
    assert np.all(model.geom_priority[geoms] > model.geom_priority[0])


def _foot_travel_m(robot, policy, friction, seed_index):
    """Horizontal travel of the slipping foot from the onset to the window's end + 0.1 s, in a run."""
    onset = 1.0
    spec = EpisodeSpec(seed_index, 5, np.array([[0.0, 0.0, 0.0]]), float("inf"), 0.4, onset,
                       [FactorDraw("foot_slip", {"direction_rad": 0.8, "speed_m_s": 1.0, "friction": friction,
                                                 "window_s": 0.4}, onset)])
    (res,) = _run(robot, policy, [spec], recovery_s=1.0)
    realized = json.loads(json.dumps(res.realized["foot_slip"]))
    body = mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_BODY, realized["stance_foot"])
    start = int(round(res.factor_onsets_s["foot_slip"] / CONTROL_DT_S))
    model, data = robot.model, mujoco.MjData(robot.model)
    positions = []
    for k in (start, start + 25):
        mujoco.mj_setState(model, data, res.frames["physics_state"][k], PHYSICS_STATE_SPEC)
        mujoco.mj_forward(model, data)
        positions.append(data.xpos[body, :2].copy())
    return float(np.linalg.norm(positions[1] - positions[0])), res


@pytest.mark.unit
def test_foot_slip_slides_the_foot_while_friction_is_low_then_restores_it(robot, policy):
    """The paper's 1 m/s kick on a slippery patch slides the foot >= 5 cm; on the foot's own
    friction the same kick is a scuff."""
    slid, res = _foot_travel_m(robot, policy, friction=0.1, seed_index=0)
    scuff, _ = _foot_travel_m(robot, policy, friction=0.6, seed_index=0)
    assert slid >= 0.05
    assert scuff < 0.5 * slid
    # the window ends on time: the recorded episode's model is pristine again afterwards
    assert res.valid


@pytest.mark.unit
def test_foot_slip_friction_is_part_of_the_restored_model(robot):
    """A state inside the slip window replays on the slippery model, one after it on the pristine one."""
    from falldata.sim.restore import episode_model

    factors = json.dumps([{"name": "foot_slip", "params": {"window_s": 0.3}, "onset_s": 2.0,
                           "realized": {"foot_geoms": [int(g) for g in np.flatnonzero(
                               robot.model.geom_bodyid == robot.foot_body_ids[0])][:4], "friction": 0.07}}])
    inside, after = episode_model(robot, factors, 2.2), episode_model(robot, factors, 2.3)
    geoms = json.loads(factors)[0]["realized"]["foot_geoms"]
    assert np.all(inside.geom_friction[geoms, 0] == 0.07)
    assert after is robot.model


@pytest.mark.parametrize("lifted", [0, 1])
def test_stance_foot_is_the_loaded_one(robot, default_q, helpers, lifted):
    model, data = helpers.standing(robot, default_q, settle_steps=60)
    side = ("left", "right")[lifted]
    for joint, delta in ((f"{side}_hip_pitch_joint", -0.4), (f"{side}_knee_joint", 0.8)):
        data.qpos[robot.qpos_adr[robot.joint_names.index(joint)]] += delta
    mujoco.mj_forward(model, data)
    assert np.linalg.norm(_foot_ground_force(model, data, int(robot.foot_body_ids[lifted]))) == 0.0
    assert stance_foot(helpers.context(robot, model, data)) == 1 - lifted


@pytest.mark.unit
def test_stance_foot_is_none_when_airborne(robot, default_q, helpers):
    model, data = helpers.standing(robot, default_q, height_m=1.2)
    ctx = helpers.context(robot, model, data)
    assert data.ncon == 0
    assert stance_foot(ctx) is None
    assert not FootSlip().ready(ctx, {})


# ------------------------------------------------------------------------------------
# Foot trip
# ------------------------------------------------------------------------------------

TRIP_YAW = 0.6
TRIP_COMMAND = (0.3, -0.4, 0.2)        # heading frame; 0.5 m/s


def _obstacle_params(obstacles):
    return {"kind": "obstacles", "obstacles": obstacles}


def _trip_onset(robot, default_q, helpers, params, command=TRIP_COMMAND, yaw=TRIP_YAW):
    model, data = helpers.standing(robot, default_q, yaw_rad=yaw)
    data.qpos[0:2] = (0.4, -0.3)        # not at the origin: placement is relative to the pelvis
    mujoco.mj_forward(model, data)
    ctx = helpers.context(robot, model, data, command=command)
    realized = FootTrip().on_onset(ctx, params)
    mujoco.mj_forward(model, data)
    return model, data, realized


def test_foot_trip_samples_are_in_range():
    rng = np.random.default_rng(3)
    samples = [FootTrip().sample(rng) for _ in range(2000)]
    kinds = [s["kind"] for s in samples]
    assert kinds.count("heightfield") / len(kinds) == pytest.approx(0.4, abs=0.05)
    heights = [o["height_m"] for s in samples if s["kind"] == "obstacles" for o in s["obstacles"]]
    heights += [s["max_height_m"] for s in samples if s["kind"] == "heightfield"]
    assert 0.0 <= min(heights) < 0.005 and 0.145 < max(heights) <= 0.15
    counts = {len(s["obstacles"]) for s in samples if s["kind"] == "obstacles"}
    assert counts == {1, 2, 3, 4}
    bumps = np.array([s["bumps"] for s in samples if s["kind"] == "heightfield"])
    assert bumps.min() >= 0.0 and bumps.max() <= 1.0


@pytest.mark.unit
def test_foot_trip_places_colliding_boxes_ahead_along_the_walking_direction(robot, default_q, helpers):
    obstacles = [
        {"height_m": 0.15, "depth_m": 0.1, "width_m": 0.5, "distance_ahead_m": 0.4, "lateral_m": 0.1},
        {"height_m": 0.03, "depth_m": 0.2, "width_m": 0.9, "distance_ahead_m": 0.9, "lateral_m": -0.2},
        {"height_m": 0.0, "depth_m": 0.05, "width_m": 0.3, "distance_ahead_m": 0.25, "lateral_m": 0.0},
    ]
    model, data, realized = _trip_onset(robot, default_q, helpers, _obstacle_params(obstacles))
    walk = _rot2(TRIP_YAW) @ TRIP_COMMAND[:2]
    direction = walk / np.linalg.norm(walk)
    side = np.array([-direction[1], direction[0]])
    origin = np.array([0.4, -0.3])
    boxes = realized["geometry"]["boxes"]
    assert len(boxes) == len(obstacles)
    for slot, ob in zip(robot.obstacle_geom_ids, obstacles):
        pos, half = model.geom_pos[slot], model.geom_size[slot]
        rel = pos[:2] - origin
        assert rel @ direction == pytest.approx(ob["distance_ahead_m"], abs=1e-9)     # ahead, in world
        assert rel @ side == pytest.approx(ob["lateral_m"], abs=1e-9)
        top = pos[2] + half[2]
        assert 0.0 <= top <= 0.15 + 1e-12
        assert top == pytest.approx(max(ob["height_m"], 1e-4), abs=1e-12)
        assert pos[2] - half[2] == pytest.approx(0.0, abs=1e-12)                       # rests on the floor
        np.testing.assert_allclose(2 * half[:2], [ob["depth_m"], ob["width_m"]])
        # the box's depth axis points along the walking direction
        xmat = data.geom_xmat[slot].reshape(3, 3)
        np.testing.assert_allclose(xmat[:2, 0], direction, atol=1e-9)
        # MuJoCo's collision filter lets the box collide with every foot geom
        for foot_geom in _foot_geoms(model, int(robot.foot_body_ids[0])):
            assert (model.geom_contype[slot] & model.geom_conaffinity[foot_geom]) or \
                (model.geom_contype[foot_geom] & model.geom_conaffinity[slot])
    # unused slots stay disabled and out of the way
    for slot in robot.obstacle_geom_ids[len(obstacles):]:
        assert model.geom_contype[slot] == 0 and model.geom_conaffinity[slot] == 0
        assert model.geom_pos[slot][2] < -1.0


def _foot_geoms(model, foot_body: int) -> list[int]:
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == foot_body and model.geom_contype[g]]


def _drop(robot, default_q, model, data, xy, yaw, z_offset, steps, geom):
    """Reset the PD-held default pose at `xy`, 0.78 m + z_offset high, run `steps` sim steps.

    Returns the robot geoms touching `geom` and the mean height of the two foot bodies.
    """
    mujoco.mj_resetData(model, data)
    data.qpos[0:2] = xy
    data.qpos[2] = 0.78 + z_offset
    data.qpos[3:7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
    data.qpos[robot.qpos_adr] = default_q
    data.ctrl[:] = default_q
    for _ in range(steps):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    touching = set()
    for i in range(data.ncon):
        c = data.contact[i]
        if geom in (c.geom1, c.geom2):
            touching.add(int(c.geom2 if c.geom1 == geom else c.geom1))
    return touching, float(np.mean(data.xpos[robot.foot_body_ids, 2]))


@pytest.mark.unit
def test_robot_collides_with_and_stands_on_a_trip_box(robot, default_q, helpers):
    """A box 12 cm high under both feet: contacts appear, and the robot ends up standing 12 cm higher."""
    height = 0.12
    obstacle = {"height_m": height, "depth_m": 0.2, "width_m": 1.0, "distance_ahead_m": 0.6, "lateral_m": 0.0}
    command = (0.5, 0.0, 0.0)
    model, data, realized = _trip_onset(robot, default_q, helpers, _obstacle_params([obstacle]), command=command)
    slot = int(robot.obstacle_geom_ids[0])
    box_center = np.array(realized["geometry"]["boxes"][0]["pos"][:2])
    heading = _rot2(TRIP_YAW)[:, 0]
    feet_geoms = {g for b in robot.foot_body_ids for g in _foot_geoms(model, int(b))}

    def drop(z_offset: float, steps: int) -> tuple[set, float]:
        return _drop(robot, default_q, model, data, box_center - 0.035 * heading, TRIP_YAW, z_offset, steps, slot)

    # at reset height 0.78 m the foot spheres' bottoms are 2.3 cm above the floor: 3 cm lower
    # sinks them 7 mm into the box top, and the collision pipeline reports foot/box contacts
    touching, _ = drop(height - 0.03, 0)
    assert touching and touching <= feet_geoms
    # dropped from 2.3 cm above, the PD-held robot rests on the box
    touching, foot_z_on_box = drop(height, 60)
    assert touching & feet_geoms
    rows = [list(robot.body_ids).index(b) for b in robot.foot_body_ids]
    assert np.all(data.sensordata[robot.body_contact_adr[rows, 0]] > 0), "trip geometry counts as ground"
    # same drop with the trip slots disabled: feet on the floor, 12 cm lower
    for name in ("geom_contype", "geom_conaffinity"):
        getattr(model, name)[slot] = 0
    touching, foot_z_on_floor = drop(0.0, 60)
    assert not touching
    assert foot_z_on_box - foot_z_on_floor == pytest.approx(height, abs=0.01)


def _ray_height(model, data, xy) -> float:
    geomid = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, np.array([xy[0], xy[1], 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
    assert dist >= 0
    return 1.0 - dist


@pytest.mark.unit
def test_foot_trip_heightfield_raises_the_terrain_ahead(robot, default_q, helpers):
    rng = np.random.default_rng(5)
    params = None
    while params is None or params["kind"] != "heightfield":
        params = FootTrip().sample(rng)
    params["max_height_m"] = 0.12
    params["distance_ahead_m"] = 0.5
    model, data, realized = _trip_onset(robot, default_q, helpers, params)
    walk = _rot2(TRIP_YAW) @ TRIP_COMMAND[:2]
    direction = walk / np.linalg.norm(walk)
    side = np.array([-direction[1], direction[0]])
    origin = np.array([0.4, -0.3])
    geom = robot.hfield_geom_id
    assert model.geom_contype[geom] and model.geom_conaffinity[geom]
    # heights sampled across the patch: raised, never above max_height_m
    inside = [_ray_height(model, data, origin + direction * a + side * b)
              for a in np.linspace(0.55, 0.45 + 2 * HFIELD_HALF_SIZE_M, 25) for b in np.linspace(-1.1, 1.1, 9)]
    inside = np.array(inside)
    assert inside.max() <= 0.12 + 1e-6
    assert inside.min() >= -1e-3
    bumps = np.array(params["bumps"])
    assert inside.max() > 0.5 * 0.12 * bumps.max()
    assert inside.mean() == pytest.approx(0.12 * bumps.mean(), rel=0.3)
    # behind the patch's near edge (and behind the robot) the floor is flat
    for a in (-0.5, 0.0, 0.3):
        assert _ray_height(model, data, origin + direction * a + side * 0.5) == pytest.approx(0.0, abs=1e-9)
    # a flat plateau: bumps of 1 everywhere is exactly max_height_m high
    params["bumps"] = [1.0] * len(params["bumps"])
    model, data, _ = _trip_onset(robot, default_q, helpers, params)
    assert _ray_height(model, data, origin + direction * 1.5) == pytest.approx(0.12, abs=2e-4)
    # ... and the robot collides with it: dropped on the plateau it stands 12 cm higher
    touching, on_plateau = _drop(robot, default_q, model, data, origin + direction * 1.5, TRIP_YAW, 0.12, 60, geom)
    assert touching
    _, on_floor = _drop(robot, default_q, model, data, origin - direction * 1.0, TRIP_YAW, 0.0, 60, geom)
    assert on_plateau - on_floor == pytest.approx(0.12, abs=0.01)


@pytest.mark.parametrize("kind", ["obstacles", "heightfield"])
def test_recorded_trip_geometry_rebuilds_the_same_model(robot, default_q, helpers, kind):
    rng = np.random.default_rng(11)
    params = FootTrip().sample(rng)
    while params["kind"] != kind:
        params = FootTrip().sample(rng)
    model, _, realized = _trip_onset(robot, default_q, helpers, params)
    recorded = json.loads(json.dumps(realized))           # as stored in the episode metadata
    rebuilt, _ = helpers.fresh_copy(robot)
    apply_trip_geometry(robot, rebuilt, recorded["geometry"])
    changed = 0
    for name in MUTABLE_MODEL_FIELDS:
        np.testing.assert_array_equal(getattr(rebuilt, name), getattr(model, name), err_msg=name)
        changed += not np.array_equal(getattr(rebuilt, name), getattr(robot.model, name))
    assert changed >= 3          # and the geometry really differs from the pristine model


@pytest.mark.unit
def test_foot_trip_enforces_a_minimum_walking_speed():
    trip = FootTrip()
    np.testing.assert_allclose(trip.adjust_command({}, np.zeros(3)), [0.4, 0.0, 0.0])
    slow = trip.adjust_command({}, np.array([0.1, -0.1, 0.3]))
    assert np.hypot(*slow[:2]) == pytest.approx(0.4)
    assert slow[0] > 0 and slow[1] < 0 and slow[0] == pytest.approx(-slow[1])   # direction kept
    assert slow[2] == 0.3
    fast = np.array([-0.6, 0.2, -0.5])
    np.testing.assert_array_equal(trip.adjust_command({}, fast), fast)
    # through sample_episode: every episode with a foot trip walks at >= 0.4 m/s
    from falldata.sim.factors.cooccurrence import CooccurrenceTable
    only_trip = CooccurrenceTable({1: 1.0}, {f: float(f == "foot_trip") for f in FACTOR_NAMES}, {})
    config = GenerateConfig(episode=EpisodeConfig(stand_probability=0.5))
    for index in range(40):
        spec = sample_episode(config, only_trip, {"lin_vel_x": (-1, 1), "lin_vel_y": (-1, 1)}, index)
        assert [d.name for d in spec.factors] == ["foot_trip"]
        assert np.all(np.hypot(spec.commands[:, 0], spec.commands[:, 1]) >= 0.4 - 1e-12)


# ------------------------------------------------------------------------------------
# System delay (through the real simulator loop)
# ------------------------------------------------------------------------------------

def _run(robot, policy, specs, n_envs=1, recovery_s=1.0, post_impact_s=0.3):
    config = GenerateConfig(episode=EpisodeConfig(recovery_window_s=recovery_s, post_impact_s=post_impact_s))
    return FallSimulator(robot, policy, config, n_envs=n_envs).run(specs)


def _ctrl_of(model, data, state) -> np.ndarray:
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    return data.ctrl.copy()


def _replay(model, data, state, ctrls) -> np.ndarray:
    """Restore `state`, run one sim step per ctrl vector, return qpos|qvel."""
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    for ctrl in ctrls:
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


@pytest.mark.parametrize("latency_s", [0.012, 0.0376, 0.1])
def test_system_delay_applies_the_target_round_latency_sim_steps_later(robot, policy, helpers, latency_s):
    """Replaying the recorded states with the expected sim-step ctrl schedule reproduces them bit for bit."""
    n_delay = int(round(latency_s / SIM_DT_S))      # 2, 8, 20 sim steps
    spec = EpisodeSpec(0, 0, np.array([[0.5, 0.0, 0.0]]), float("inf"), 0.2, 0.0,
                       [FactorDraw("system_delay", {"latency_s": latency_s}, 0.0)])
    (res,) = _run(robot, policy, [spec], recovery_s=0.6)
    states, actions = res.frames["physics_state"], res.frames["action"].astype(np.float64)
    default, scale = policy.contract.default_joint_pos, policy.contract.action_scale
    targets = default + scale * actions                 # the target computed at control step j
    model, data = helpers.fresh_copy(robot)

    def ctrl_at(sim_step: int, delay: int) -> np.ndarray:
        """What ctrl holds during `sim_step`: the newest target j with 4j + delay <= sim_step."""
        j = (sim_step - delay) // SUBSTEPS
        return default if j < 0 else targets[j]

    assert res.length >= 25
    discriminated = 0
    for k in range(res.length - 1):
        # the ctrl recorded at the start of step k is the one of the last sim step of step k-1
        np.testing.assert_array_equal(_ctrl_of(model, data, states[k]), ctrl_at(SUBSTEPS * k - 1, n_delay))
        want = _qpos_qvel(model, data, states[k + 1])
        schedule = [ctrl_at(SUBSTEPS * k + s, n_delay) for s in range(SUBSTEPS)]
        np.testing.assert_array_equal(_replay(model, data, states[k], schedule), want)
        # the schedule is sharp: one sim step earlier or later does not reproduce the physics
        if 3 <= k <= 10:
            for wrong in (n_delay - 1, n_delay + 1):
                other = [ctrl_at(SUBSTEPS * k + s, wrong) for s in range(SUBSTEPS)]
                if all(np.array_equal(a, b) for a, b in zip(schedule, other)):
                    continue
                assert np.abs(_replay(model, data, states[k], other) - want).max() > 1e-9
                discriminated += 1
    assert discriminated >= 8


def _qpos_qvel(model, data, state) -> np.ndarray:
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    return np.concatenate([data.qpos, data.qvel])


@pytest.mark.unit
def test_system_delay_only_from_its_onset(robot, policy):
    """Before the onset the target reaches ctrl at the next sim step; no latency is recorded."""
    spec = EpisodeSpec(0, 0, np.array([[0.5, 0.0, 0.0]]), float("inf"), 0.0, 0.5,
                       [FactorDraw("system_delay", {"latency_s": 0.1}, 0.5)])
    (res,) = _run(robot, policy, [spec], recovery_s=0.5)
    onset = int(round(0.5 / 0.02))
    pd = res.frames["pd_target"]
    target = (policy.contract.default_joint_pos + policy.contract.action_scale
              * res.frames["action"].astype(np.float64)).astype(np.float32)
    np.testing.assert_array_equal(pd[:onset], target[:onset])           # no delay before onset
    # from the onset on, pd_target at step k is the target of step k - 5 (100 ms = 20 sim steps)
    np.testing.assert_array_equal(pd[onset + 5:], target[onset:-5])
    # ... and during the first 5 delayed steps the last undelayed target is held
    np.testing.assert_array_equal(pd[onset:onset + 5], np.repeat(target[onset - 1][None], 5, axis=0))
    assert res.frames["factor_active"][:, FACTORS["system_delay"].index].tolist() == \
        [False] * onset + [True] * (res.length - onset)


# ------------------------------------------------------------------------------------
# Dynamics mismatch
# ------------------------------------------------------------------------------------

@pytest.mark.unit
def test_dynamics_mismatch_scales_pd_torque(robot, default_q, helpers, policy):
    rng = np.random.default_rng(2)
    params = {"stiffness_scale": 2.3, "damping_scale": 0.45, "com_direction_rad": 0.8, "com_offset_m": 0.1}
    kp, kd = policy.contract.kp, policy.contract.kd

    def torques(model, data, error, dq):
        data.qpos[robot.qpos_adr] = default_q + error
        data.qvel[robot.dof_adr] = dq
        data.ctrl[:] = default_q
        mujoco.mj_forward(model, data)
        return data.actuator_force.copy(), data.qfrc_actuator[robot.dof_adr].copy()

    nominal_model, nominal_data = helpers.standing(robot, default_q, yaw_rad=0.4)
    model, data = helpers.standing(robot, default_q, yaw_rad=0.4)
    DynamicsMismatch().on_onset(helpers.context(robot, model, data), params)
    error = rng.uniform(-0.02, 0.02, robot.n_joints)      # small: no torque clipping
    dq = rng.uniform(-0.5, 0.5, robot.n_joints)
    zero = np.zeros(robot.n_joints)

    stiff0, _ = torques(nominal_model, nominal_data, error, zero)
    stiff1, stiff1_joint = torques(model, data, error, zero)
    np.testing.assert_allclose(stiff0, -kp * error, rtol=1e-12)
    np.testing.assert_allclose(stiff1, 2.3 * stiff0, rtol=1e-12)
    np.testing.assert_allclose(stiff1_joint, stiff1, rtol=1e-12)      # reaches the joints unclipped

    damp0, _ = torques(nominal_model, nominal_data, zero, dq)
    damp1, _ = torques(model, data, zero, dq)
    np.testing.assert_allclose(damp0, -kd * dq, rtol=1e-12)
    np.testing.assert_allclose(damp1, 0.45 * damp0, rtol=1e-12)

    both, _ = torques(model, data, error, dq)
    np.testing.assert_allclose(both, -2.3 * kp * error - 0.45 * kd * dq, rtol=1e-12, atol=1e-12)
    # the shared, pristine model is untouched
    np.testing.assert_allclose(robot.model.actuator_gainprm[:, 0], kp, rtol=1e-12)


@pytest.mark.unit
def test_dynamics_mismatch_torque_is_still_clipped_at_the_joint_limit(robot, default_q, helpers):
    model, data = helpers.standing(robot, default_q)
    DynamicsMismatch().on_onset(helpers.context(robot, model, data),
                                {"stiffness_scale": 3.0, "damping_scale": 3.0, "com_direction_rad": 0.0, "com_offset_m": 0.1})
    data.qpos[robot.qpos_adr] = default_q + 1.0
    data.ctrl[:] = default_q
    mujoco.mj_forward(model, data)
    tau = data.qfrc_actuator[robot.dof_adr]
    assert np.all(np.abs(data.actuator_force) > robot.torque_limit)      # PD asks for more ...
    np.testing.assert_allclose(np.abs(tau), robot.torque_limit, rtol=1e-12)   # ... the joint gets the limit


@pytest.mark.parametrize("yaw, direction", [(0.0, 0.8), (0.0, -2.5), (1.1, 0.8)])
def test_dynamics_mismatch_moves_the_whole_body_com(robot, default_q, helpers, yaw, direction):
    params = {"stiffness_scale": 1.0, "damping_scale": 1.0, "com_direction_rad": direction, "com_offset_m": 0.1}
    model, data = helpers.standing(robot, default_q, yaw_rad=yaw)
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    com_before = data.subtree_com[root].copy()
    realized = DynamicsMismatch().on_onset(helpers.context(robot, model, data), params)
    mujoco.mj_forward(model, data)
    shift = data.subtree_com[root] - com_before
    m_torso, m_total = model.body_mass[robot.torso_body_id], model.body_subtreemass[root]
    assert 0.15 < m_torso / m_total < 0.35
    assert np.hypot(*shift[:2]) == pytest.approx(0.1 * m_torso / m_total, rel=1e-9)
    assert shift[2] == pytest.approx(0.0, abs=1e-12)
    # direction: sampled in the torso frame, which at the default pose is the heading frame
    assert np.arctan2(shift[1], shift[0]) == pytest.approx(np.angle(np.exp(1j * (direction + yaw))), abs=1e-9)
    assert np.linalg.norm(realized["torso_com_offset_m"]) == pytest.approx(0.1)
    # the torso's own CoM moved by the full 0.1 m
    torso_shift = np.linalg.norm(data.xipos[robot.torso_body_id] - data.xpos[robot.torso_body_id]
                                 - data.xmat[robot.torso_body_id].reshape(3, 3) @ robot.model.body_ipos[robot.torso_body_id])
    assert torso_shift == pytest.approx(0.1, rel=1e-9)


# ------------------------------------------------------------------------------------
# Sensor noise
# ------------------------------------------------------------------------------------

HOLOSOMA_NOISE = {"dof_pos": 0.01, "dof_vel": 0.1, "base_ang_vel": 0.0, "projected_gravity": 0.0}


def _noise_params(scale, imu_ang_vel=0.0, imu_gravity=0.0, tilt_bias=0.0, tilt_axis=0.0, base=HOLOSOMA_NOISE):
    return {"scale": scale, "training_noise": dict(base), "imu_ang_vel_noise_rad_s": imu_ang_vel,
            "imu_gravity_noise": imu_gravity, "imu_tilt_bias_rad": tilt_bias, "imu_tilt_axis_rad": tilt_axis}


@pytest.mark.unit
def test_sensor_noise_1x_is_the_shipped_policies_own_training_noise(policy):
    """holosoma's G1 policies were trained with joint pos 0.01 rad, joint vel 0.1 rad/s, no IMU noise."""
    from falldata.contracts.walking import NominalPolicy, _training_noise

    assert policy.contract.training_noise == HOLOSOMA_NOISE
    assert NominalPolicy("fastsac").contract.training_noise == HOLOSOMA_NOISE
    # a policy that declares its own noise in the ONNX metadata is taken at its word ...
    declared = _training_noise({"observation_noise": {"dof_pos": 0.02, "dof_vel": 1.5}}, "0" * 64, "p.onnx")
    assert declared == {"dof_pos": 0.02, "dof_vel": 1.5, "base_ang_vel": 0.0, "projected_gravity": 0.0}
    # ... an unknown policy without it has none, and malformed values are refused
    assert _training_noise({}, "0" * 64, "p.onnx") is None
    with pytest.raises(FalldataError, match="observation_noise"):
        _training_noise({"observation_noise": {"dof_pos": -1}}, "0" * 64, "p.onnx")
    # the generator's factor draws carry the 1x level they scale
    config = GenerateConfig(training_noise=HOLOSOMA_NOISE)
    from falldata.sim.factors import make_factor
    params = make_factor("sensor_noise", config).sample(np.random.default_rng(0))
    assert params["training_noise"] == HOLOSOMA_NOISE and 2.0 <= params["scale"] <= 10.0


def _noise_samples(ctx, params, true, n=3000):
    factor = SensorNoise()
    noise = {name: [] for name in ("joint_pos", "joint_vel", "base_ang_vel", "projected_gravity")}
    for _ in range(n):
        seen = Proprioception(true.base_ang_vel, true.projected_gravity, true.joint_pos, true.joint_vel)
        factor.corrupt_proprioception(ctx, params, seen)
        for name in noise:
            noise[name].append(getattr(seen, name) - getattr(true, name))
    return {name: np.array(v) for name, v in noise.items()}


@pytest.mark.unit
def test_sensor_noise_is_bounded_uniform_at_scale_times_training_level(robot, default_q, helpers):
    scale, imu_ang_vel, imu_gravity = 6.5, 0.05, 0.01
    model, data = helpers.standing(robot, default_q)
    ctx = helpers.context(robot, model, data, seed=4)
    rng = np.random.default_rng(9)
    true = Proprioception(rng.normal(size=3), np.array([0.0, 0.0, -1.0]), default_q + rng.normal(0, 0.1, 29),
                          rng.normal(0, 1, 29))
    frozen = [a.copy() for a in (true.base_ang_vel, true.projected_gravity, true.joint_pos, true.joint_vel)]
    noise = _noise_samples(ctx, _noise_params(scale, imu_ang_vel, imu_gravity), true)
    for got, want in zip(frozen, (true.base_ang_vel, true.projected_gravity, true.joint_pos, true.joint_vel)):
        np.testing.assert_array_equal(got, want)                  # the true values are not modified
    bounds = {"joint_pos": scale * 0.01, "joint_vel": scale * 0.1,   # the policy's training terms, scaled
              "base_ang_vel": imu_ang_vel, "projected_gravity": imu_gravity}   # IMU terms: absolute
    for name, bound in bounds.items():
        values = noise[name]
        assert np.abs(values).max() <= bound * (1 + 1e-12), name
        assert np.abs(values).max() > 0.98 * bound, name                       # the bound is reached
        assert values.std() == pytest.approx(bound / np.sqrt(3), rel=0.05), name   # uniform, not a few spikes
        assert abs(values.mean()) < 0.05 * bound, name
        assert abs(np.corrcoef(values[:, 0], values[:, 1])[0, 1]) < 0.1        # independent across elements
    # without IMU terms, the IMU signals stay clean whatever the scale: the policy never saw IMU noise
    clean = _noise_samples(ctx, _noise_params(10.0), true, n=50)
    assert np.abs(clean["base_ang_vel"]).max() == 0.0 and np.abs(clean["projected_gravity"]).max() == 0.0
    assert np.abs(clean["joint_vel"]).max() > 0.5


@pytest.mark.unit
def test_sensor_noise_of_a_batch_of_envs_is_each_envs_noise_alone(robot, default_q, helpers):
    """The simulator corrupts all noisy envs in one call (SensorNoise.corrupt_batch): each row
    gets, to the bit, what the env gets alone, from its own RNG (with and without a tilt bias),
    and the true rows are left as they were."""
    model, data = helpers.standing(robot, default_q)
    rng = np.random.default_rng(3)
    params = [_noise_params(2.5, 0.05, 0.01, tilt_bias=0.02, tilt_axis=0.7), _noise_params(9.0),
              _noise_params(4.0, 0.1, 0.0, tilt_bias=0.03, tilt_axis=-2.1)]
    true = [Proprioception(rng.normal(size=3), rng.normal(size=3), default_q + rng.normal(0, 0.1, 29),
                           rng.normal(0, 1, 29)) for _ in params]
    names = ("base_ang_vel", "projected_gravity", "joint_pos", "joint_vel")
    alone = []
    for seed, (p, t) in enumerate(zip(params, true)):
        ctx, factor = helpers.context(robot, model, data, seed=seed), SensorNoise()
        steps = []
        for _ in range(3):                                       # three control steps
            seen = Proprioception(*(getattr(t, n).copy() for n in names))
            factor.corrupt_proprioception(ctx, p, seen)
            steps.append(seen)
        alone.append(steps)
    ctxs = [helpers.context(robot, model, data, seed=seed) for seed in range(len(params))]
    factors = [SensorNoise() for _ in params]
    stacked = {n: np.stack([getattr(t, n) for t in true]) for n in names}
    for step in range(3):
        seen = Proprioception(**{n: v.copy() for n, v in stacked.items()})
        SensorNoise.corrupt_batch(factors, ctxs, params, seen)
        for row in range(len(params)):
            for n in names:
                np.testing.assert_array_equal(getattr(seen, n)[row], getattr(alone[row][step], n), err_msg=n)
    for n, v in stacked.items():
        np.testing.assert_array_equal(v, np.stack([getattr(t, n) for t in true]))
    # The draws are rng.uniform(-1, 1)'s, one call per term in the order the factor documents
    # (the numbers datasets made before the batched code hold).
    twin = np.random.default_rng(1)                           # env 1's RNG: no tilt, no IMU terms
    want = [twin.uniform(-1, 1, 29) * (9.0 * 0.01), twin.uniform(-1, 1, 29) * (9.0 * 0.1)]   # draw x half-width
    np.testing.assert_array_equal(alone[1][0].joint_pos, true[1].joint_pos + want[0])
    np.testing.assert_array_equal(alone[1][0].joint_vel, true[1].joint_vel + want[1])


@pytest.mark.parametrize("axis", [0.0, 1.9])
def test_imu_tilt_bias_rotates_gravity_by_a_constant_angle(robot, default_q, helpers, axis):
    model, data = helpers.standing(robot, default_q)
    ctx = helpers.context(robot, model, data, seed=4)
    gravity = np.array([0.0, 0.0, -1.0])                # upright: the tilt axis is perpendicular to gravity
    true = Proprioception(np.zeros(3), gravity, default_q.copy(), np.zeros(29))
    noise = _noise_samples(ctx, _noise_params(1.0, tilt_bias=0.03, tilt_axis=axis), true, n=20)
    seen = gravity + noise["projected_gravity"]
    np.testing.assert_allclose(seen, seen[0:1].repeat(20, axis=0), atol=1e-15)          # constant, not noise
    assert np.linalg.norm(seen[0]) == pytest.approx(1.0, abs=1e-12)                      # still a unit vector
    assert np.arccos(np.clip(seen[0] @ gravity, -1, 1)) == pytest.approx(0.03, rel=1e-6)  # by the bias angle
    rotation_axis = np.cross(gravity, seen[0])
    np.testing.assert_allclose(rotation_axis / np.linalg.norm(rotation_axis), [np.cos(axis), np.sin(axis), 0],
                               atol=1e-9)                                                # about that axis


@pytest.mark.unit
def test_sensor_noise_reaches_the_policy_input_only_after_onset(robot, policy):
    """In the simulator: the observation the policy saw vs the recorded true state."""
    from falldata.contracts.walking import DOF_VEL_SCALE, OBS_SLICES

    scale = 8.0
    spec = EpisodeSpec(3, 0, np.array([[0.4, 0.0, 0.0]]), float("inf"), 0.0, 0.4,
                       [FactorDraw("sensor_noise", _noise_params(scale), 0.4)])
    (res,) = _run(robot, policy, [spec], recovery_s=0.8)
    onset = 20
    f = res.frames
    seen_q = f["observation.policy_input"][:, OBS_SLICES["dof_pos"]].astype(np.float64)
    true_q = (f["observation.state"].astype(np.float64) - policy.contract.default_joint_pos)
    seen_dq = f["observation.policy_input"][:, OBS_SLICES["dof_vel"]].astype(np.float64) / DOF_VEL_SCALE
    true_dq = f["observation.joint_vel"].astype(np.float64)
    seen_w = f["observation.policy_input"][:, OBS_SLICES["base_ang_vel"]].astype(np.float64)
    true_w = f["observation.base_ang_vel"].astype(np.float64) * 0.25
    eps = 1e-5
    assert np.abs(seen_q[:onset] - true_q[:onset]).max() < eps
    assert np.abs(seen_dq[:onset] - true_dq[:onset]).max() < 1e-3
    pos_noise = np.abs(seen_q[onset:] - true_q[onset:])
    assert pos_noise.max() <= scale * 0.01 + eps
    assert pos_noise.max() > 0.9 * scale * 0.01
    vel_noise = np.abs(seen_dq[onset:] - true_dq[onset:])
    assert vel_noise.max() <= scale * 0.1 + 1e-3
    assert vel_noise.max() > 0.9 * scale * 0.1
    assert np.abs(seen_w - true_w).max() < 1e-5         # no IMU term in this draw: the gyro is clean


# ------------------------------------------------------------------------------------
# Co-occurrence table
# ------------------------------------------------------------------------------------

def _table_dict(**changes) -> dict:
    raw = {
        "count_weights": {"1": 0.35, "2": 0.40, "3": 0.25},
        "factor_weights": {"sensor_noise": 1.0, "external_force": 1.5, "foot_slip": 1.0, "foot_trip": 1.0,
                           "system_delay": 1.0, "dynamics_mismatch": 1.0},
        "pair_affinity": {"sensor_noise+external_force": 2.0, "foot_slip+system_delay": 2.0},
    }
    for key, value in changes.items():
        raw[key] = value
    return raw


def _write_toml(path, raw: dict) -> None:
    lines = []
    for section, values in raw.items():
        lines.append(f"[{section}]")
        lines += [f'"{k}" = {v}' for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")


def test_draw_respects_the_factor_limit_and_count_weights():
    table = load_table()
    rng = np.random.default_rng(0)
    n = 12000
    for k in (1, 2, 3):
        draws = [table.draw(rng, k) for _ in range(n if k == 3 else 2000)]
        sizes = np.array([len(d) for d in draws])
        assert sizes.min() >= 1 and sizes.max() <= k
        assert all(len(set(d)) == len(d) and d == sorted(d, key=FACTOR_NAMES.index) for d in draws)
        assert all(set(d) <= set(FACTOR_NAMES) for d in draws)
        weights = {c: w for c, w in table.count_weights.items() if c <= k}
        total = sum(weights.values())
        for count, w in weights.items():
            sigma = np.sqrt(w / total * (1 - w / total) / len(draws))
            assert np.mean(sizes == count) == pytest.approx(w / total, abs=max(5 * sigma, 1e-9))


def test_draw_follows_factor_weights_and_pair_affinity():
    fw = _table_dict()["factor_weights"]
    single = load_table_from(_table_dict(count_weights={"1": 1.0}))
    rng = np.random.default_rng(1)
    draws = [single.draw(rng, 3)[0] for _ in range(13000)]
    total = sum(fw.values())
    for name in FACTOR_NAMES:
        p = fw[name] / total
        assert draws.count(name) / len(draws) == pytest.approx(p, abs=5 * np.sqrt(p * (1 - p) / len(draws)))
    # pairs: exact probability of each unordered pair under the sequential draw with affinities
    pairs_table = load_table_from(_table_dict(count_weights={"2": 1.0}))
    aff = pairs_table.pair_affinity

    def p_pair(a, b):
        def first_then(x, y):
            rest = sum(fw[c] * aff.get(frozenset((x, c)), 1.0) for c in FACTOR_NAMES if c != x)
            return fw[x] / total * fw[y] * aff.get(frozenset((x, y)), 1.0) / rest
        return first_then(a, b) + first_then(b, a)

    draws = [tuple(pairs_table.draw(rng, 3)) for _ in range(15000)]
    assert p_pair("sensor_noise", "external_force") > 1.5 * p_pair("sensor_noise", "foot_trip")
    for i, a in enumerate(FACTOR_NAMES):
        for b in FACTOR_NAMES[i + 1:]:
            p = p_pair(a, b)
            got = draws.count((a, b)) / len(draws)
            assert got == pytest.approx(p, abs=5 * np.sqrt(p * (1 - p) / len(draws))), (a, b)


def load_table_from(raw: dict):
    from falldata.sim.factors.cooccurrence import _parse
    return _parse(raw, "test")


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_override_file_changes_the_draw(tmp_path, suffix):
    raw = _table_dict()
    raw["factor_weights"]["foot_slip"] = 0.0
    raw["factor_weights"]["external_force"] = 10.0
    raw["count_weights"] = {"1": 0.0, "2": 1.0, "3": 0.0}
    path = tmp_path / f"weights{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(raw))
    else:
        _write_toml(path, raw)
    table = load_table(path)
    rng = np.random.default_rng(2)
    draws = [table.draw(rng, 3) for _ in range(3000)]
    assert all(len(d) == 2 for d in draws)
    assert not any("foot_slip" in d for d in draws)
    assert np.mean(["external_force" in d for d in draws]) > 0.8
    default = load_table()
    assert any("foot_slip" in default.draw(rng, 3) for _ in range(200))


@pytest.mark.parametrize("raw, match", [
    ({"factor_weights": _table_dict()["factor_weights"]}, "malformed"),
    (_table_dict(count_weights={"one": 1.0}), "malformed"),
    (_table_dict(count_weights={"4": 1.0}), "counts in 1..3"),
    (_table_dict(count_weights={"1": -1.0}), ">= 0"),
    (_table_dict(count_weights={"1": 0.0, "2": 0.0}), "zero"),
    (_table_dict(factor_weights={**_table_dict()["factor_weights"], "gravity_flip": 1.0}), "unknown factors"),
    (_table_dict(factor_weights={"sensor_noise": 1.0}), "must list all"),
    (_table_dict(pair_affinity={"sensor_noise+warp_drive": 2.0}), "unknown factors"),
    (_table_dict(pair_affinity={"sensor_noise-external_force": 2.0}), "malformed"),
    (_table_dict(count_weights={"1": [0.5]}), "malformed"),
    (_table_dict(count_weights={"1": float("nan")}), "finite"),
    ([1, 2, 3], "malformed"),
])
def test_malformed_or_unknown_factor_files_raise(tmp_path, raw, match):
    path = tmp_path / "weights.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(FalldataError, match=match):
        load_table(path)


@pytest.mark.unit
def test_unreadable_weight_files_raise(tmp_path):
    bad_toml = tmp_path / "w.toml"
    bad_toml.write_text("[count_weights\n1 = 0.3\n")
    bad_json = tmp_path / "w.json"
    bad_json.write_text("{not json")
    for path in (bad_toml, bad_json, tmp_path / "missing.toml"):
        with pytest.raises(FalldataError):
            load_table(path)


@pytest.mark.unit
def test_tables_that_cannot_draw_their_count_raise(tmp_path):
    """Only one factor has weight but 3 distinct factors are requested."""
    raw = _table_dict(count_weights={"3": 1.0})
    raw["factor_weights"] = {name: float(name == "sensor_noise") for name in FACTOR_NAMES}
    path = tmp_path / "w.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(FalldataError):
        table = load_table(path)
        table.draw(np.random.default_rng(0), 3)
    # a count limit that excludes every weighted count
    table = load_table_from(_table_dict(count_weights={"3": 1.0}))
    with pytest.raises(FalldataError):
        table.draw(np.random.default_rng(0), 1)


@pytest.mark.unit
def test_factor_settings_override_ranges_and_refuse_unknown_fields(tmp_path):
    from falldata.sim.factors import factor_settings, make_factor
    from falldata.generate import load_factor_settings

    path = tmp_path / "settings.toml"
    path.write_text("[sensor_noise]\nscale_range = [20, 40]\n[foot_slip]\nwindow_s = [0.3, 0.3]\n")
    settings = load_factor_settings(path)
    config = GenerateConfig(factor_settings=settings)
    rng = np.random.default_rng(0)
    scales = [make_factor("sensor_noise", config).sample(rng)["scale"] for _ in range(200)]
    assert 20.0 <= min(scales) and max(scales) <= 40.0 and max(scales) > 35.0
    assert make_factor("foot_slip", config).sample(rng)["window_s"] == 0.3
    assert factor_settings("foot_slip", {}).window_s == (0.2, 0.5)                    # defaults untouched
    assert GenerateConfig(factor_settings=settings).config_hash() != GenerateConfig().config_hash()
    with pytest.raises(FalldataError, match="no setting 'scale_rang'"):
        load_factor_settings({"sensor_noise": {"scale_rang": [1, 2]}})
    with pytest.raises(FalldataError, match="unknown factor"):
        load_factor_settings({"gravity": {}})
