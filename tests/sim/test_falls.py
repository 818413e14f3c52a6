"""Fall confirmation (falldata.sim.falls): a non-foot contact is a fall only if the robot is down
1 s later. The state machine on its own, then constructed MuJoCo situations on the real G1:
a shank graze that recovers, a kneel that becomes a fall, a trip onto the hands.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from falldata.sim.falls import FallConfirmConfig, FallConfirmer, pelvis_tilt_rad
from falldata.sim.robot import SIM_DT_S, SUBSTEPS

CONTROL_DT_S = SIM_DT_S * SUBSTEPS


# ------------------------------------------------------------------------------------
# The state machine
# ------------------------------------------------------------------------------------

def _feed(confirmer, start_s, states):
    """Feed (pelvis height, tilt deg, non-foot contact) per control step from `start_s`; last verdict."""
    verdict = None
    for k, (height, tilt_deg, contact) in enumerate(states):
        verdict = confirmer.update(start_s + (k + 1) * CONTROL_DT_S, height, np.deg2rad(tilt_deg), contact)
        if verdict is not None:
            return verdict, k + 1
    return verdict, len(states)


@pytest.mark.unit
def test_a_deep_dip_that_comes_back_is_not_a_fall():
    """Seen in real episodes: pelvis 0.37 m or 70 deg of tilt after a knee contact, standing 1 s later."""
    c = FallConfirmer()
    c.open(sim_step=400, sim_dt_s=SIM_DT_S, body="right_knee_link", geom="right_knee_link")
    dip = [(0.37, 70.0, True)] * 10 + [(0.74, 8.0, False)] * 45
    verdict, steps = _feed(c, 2.0, dip)
    assert verdict == "recovered" and steps == 50              # decided at the window's end, not before
    assert c.fall is None and not c.is_open
    (event,) = c.events
    assert event.min_pelvis_height_m == pytest.approx(0.37) and not event.became_fall


@pytest.mark.parametrize("state, reason", [
    ((0.20, 80.0, True), "pelvis_height"),          # lying on the floor
    ((0.55, 75.0, False), "tilt"),                  # over on its side, pelvis still high-ish
    ((0.47, 10.0, True), "resting_contact"),        # an upright kneel: knee still down
])
def test_down_at_the_end_of_the_window_is_a_fall_at_the_first_contact(state, reason):
    c = FallConfirmer()
    c.open(sim_step=601, sim_dt_s=SIM_DT_S, body="left_knee_link", geom="left_knee_link")
    verdict, _ = _feed(c, 3.0, [state] * 60)
    assert verdict == "fall"
    assert c.fall.confirmed_by == reason and c.fall.became_fall
    assert c.fall.time_s == pytest.approx(601 * SIM_DT_S)     # T is the contact, not the confirmation


@pytest.mark.unit
def test_up_only_at_the_last_instant_is_still_a_fall():
    """A robot thrashing on the ground, momentarily upright at the window's end: down 0.1 s before it."""
    c = FallConfirmer()
    c.open(sim_step=300, sim_dt_s=SIM_DT_S, body="left_shoulder_yaw_link", geom=None)
    states = [(0.08, 95.0, True)] * 44 + [(0.55, 30.0, False)] * 6          # up for the last 0.12 s only
    verdict, _ = _feed(c, 1.5, states)
    assert verdict == "fall" and c.fall.confirmed_by == "pelvis_height"
    c2 = FallConfirmer()
    c2.open(sim_step=300, sim_dt_s=SIM_DT_S, body="left_shoulder_yaw_link", geom=None)
    states = [(0.08, 95.0, True)] * 35 + [(0.74, 5.0, False)] * 15          # up for the last 0.3 s
    assert _feed(c2, 1.5, states)[0] == "recovered"


@pytest.mark.unit
def test_leaning_on_an_obstacle_while_standing_is_not_resting_on_it():
    c = FallConfirmer()
    c.open(sim_step=100, sim_dt_s=SIM_DT_S, body="left_knee_link", geom=None)
    verdict, _ = _feed(c, 0.5, [(0.72, 5.0, True)] * 60)
    assert verdict == "recovered"


@pytest.mark.unit
def test_a_later_contact_opens_its_own_window():
    c = FallConfirmer()
    c.open(sim_step=200, sim_dt_s=SIM_DT_S, body="left_ankle_pitch_link", geom=None)
    assert _feed(c, 1.0, [(0.75, 5.0, False)] * 50)[0] == "recovered"
    c.open(sim_step=500, sim_dt_s=SIM_DT_S, body="pelvis", geom=None)
    assert _feed(c, 2.5, [(0.12, 90.0, True)] * 50)[0] == "fall"
    assert [e.became_fall for e in c.events] == [False, True]
    assert c.fall.time_s == pytest.approx(2.5) and c.fall.body == "pelvis"


@pytest.mark.unit
def test_pelvis_tilt_is_the_angle_of_the_pelvis_z_axis():
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.array([0.6, 0.8, 0.0]), 1.1)
    assert pelvis_tilt_rad(quat) == pytest.approx(1.1)
    mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 0.0, 1.0]), 2.0)     # yaw alone is upright
    assert pelvis_tilt_rad(quat) == pytest.approx(0.0, abs=1e-7)


# ------------------------------------------------------------------------------------
# Constructed situations on the G1 (PD holding a pose, the confirmer fed as the simulator does)
# ------------------------------------------------------------------------------------

def _rollout(robot, default_q, pose=None, gain=1.0, seconds=2.5, obstacle=None):
    """Hold a pose with the PD (gains x `gain`), feed the confirmer at 50 Hz; (confirmer, pelvis heights).

    `obstacle(model, data, step)` may move a trip box each control step.
    """
    model = copy.deepcopy(robot.model)
    data = mujoco.MjData(model)
    model.actuator_gainprm[:, 0] *= gain
    model.actuator_biasprm[:, 1] *= gain
    mujoco.mj_resetData(model, data)
    data.qpos[2] = 0.78
    data.qpos[3:7] = (1, 0, 0, 0)
    data.qpos[robot.qpos_adr] = default_q
    if pose is not None:
        pose(robot, data)
    data.ctrl[:] = data.qpos[robot.qpos_adr]
    mujoco.mj_forward(model, data)
    feet = set(robot.foot_body_ids.tolist())
    rows = [i for i, b in enumerate(robot.body_ids) if b not in feet]
    found = robot.body_contact_adr[rows, 0]
    confirmer, watching, heights = FallConfirmer(), True, []
    for k in range(int(round(seconds / CONTROL_DT_S))):
        if obstacle is not None:
            obstacle(model, data, k)
        for s in range(SUBSTEPS):
            mujoco.mj_step(model, data)
            touching = np.flatnonzero(data.sensordata[found])
            if watching and len(touching):
                confirmer.open(k * SUBSTEPS + s, SIM_DT_S, robot.body_names[rows[touching[0]]], None)
                watching = False
        if confirmer.is_open:
            verdict = confirmer.update((k + 1) * CONTROL_DT_S, float(data.qpos[2]), pelvis_tilt_rad(data.qpos[3:7]),
                                       bool(np.count_nonzero(data.sensordata[found])))
            watching = verdict == "recovered"
        heights.append(float(data.qpos[2]))
    return confirmer, np.array(heights)


@pytest.mark.unit
def test_a_shank_graze_that_recovers(robot, policy):
    """In the simulator, the walking policy standing: a box brushes the front of the left shank
    for 0.1 s at t = 1 s, then is gone. A recovered episode with one contact event."""
    from falldata.sim.config import EpisodeConfig, GenerateConfig
    from falldata.sim.episode import EpisodeSpec
    from falldata.sim.simulator import FallSimulator

    config = GenerateConfig(episode=EpisodeConfig(recovery_window_s=2.0))
    sim = FallSimulator(robot, policy, config, n_envs=1)
    env = sim.envs[0]
    env.start(EpisodeSpec(0, 3, np.zeros((1, 3)), float("inf"), 0.0, 1.0, []), policy.contract.default_joint_pos)
    sim.phase.reset([0])
    model, box = env.model, int(robot.obstacle_geom_ids[0])
    shank = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "left_knee_link")
    height_m, place = 0.2, None
    while not env.done:
        if env.step == 50:                      # find the shank's front surface with a ray
            origin = np.array([env.data.xpos[shank, 0] + 0.5, env.data.xpos[shank, 1], height_m])
            geomid = np.zeros(1, np.int32)
            distance = mujoco.mj_ray(model, env.data, origin, np.array([-1.0, 0, 0]), None, 1, -1, geomid)
            assert model.geom_bodyid[geomid[0]] == shank, "the ray from the front meets the left shank"
            place = (origin[0] - distance + 0.02 - 0.003, origin[1], height_m)     # 3 mm into the shank
        on = 50 <= env.step < 55
        model.geom_size[box] = (0.02, 0.02, 0.02)
        model.geom_pos[box] = place if on else (0.0, 0.0, -5.0)
        model.geom_contype[box] = model.geom_conaffinity[box] = int(on)
        env.observe(sim.phase.phase[0], sim.obs[0])
        env.act_and_step(policy.act(sim.obs)[0], policy.contract.action_scale)
        sim.phase.advance(env.command[None])
    res = env.result()
    assert res.valid and not res.fell and res.outcome == "recovered_contact"
    (event,) = res.contact_events
    assert event["body"] == "left_knee_link" and not event["became_fall"]
    assert event["time_s"] == pytest.approx(1.0, abs=0.025)
    assert event["peak_force_n"] > 0.0
    assert res.frames["privileged.root_pos"][-1, 2] > 0.7


@pytest.mark.unit
def test_a_kneel_that_becomes_a_fall(robot, default_q):
    """Leg PD at 15% of its gains: the robot sags onto a knee, then over."""
    confirmer, heights = _rollout(robot, default_q, gain=0.15, seconds=2.5)
    fall = confirmer.fall
    assert fall is not None and "knee" in fall.body
    assert fall.confirmed_by in ("pelvis_height", "tilt")
    assert heights[-1] < 0.45


@pytest.mark.unit
def test_a_trip_onto_the_hands_is_a_fall_at_the_hand_contact(robot, default_q):
    """Bent forward with the arms reaching down: the hands touch first, then the robot goes down."""
    def bent_over(robot, data):
        data.qpos[2] = 0.72
        mujoco.mju_axisAngle2Quat(data.qpos[3:7], np.array([0.0, 1.0, 0.0]), 0.6)
        joint = {name: adr for name, adr in zip(robot.joint_names, robot.qpos_adr)}
        for side in ("left", "right"):
            data.qpos[joint[f"{side}_hip_pitch_joint"]] = -0.912
            data.qpos[joint[f"{side}_shoulder_pitch_joint"]] = -0.9
            data.qpos[joint[f"{side}_elbow_joint"]] = 0.0
        data.qpos[joint["waist_pitch_joint"]] = 0.5

    confirmer, heights = _rollout(robot, default_q, pose=bent_over, seconds=2.0)
    fall = confirmer.fall
    assert fall is not None and fall.body in ("left_wrist_yaw_link", "right_wrist_yaw_link")
    assert heights[-1] < FallConfirmConfig().min_pelvis_height_m
