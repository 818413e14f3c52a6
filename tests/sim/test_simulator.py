"""The simulator's guarantees, on the real G1 + nominal policy (no mocks).

- the unperturbed robot stands; a hard push makes it fall, with impact detection at sim-step
  resolution and the impact recorded in the peak columns;
- an episode's frames depend on its spec alone (not on batch slot, batch mates or what the
  slot ran before);
- `physics_state` restores a step exactly, and the peak columns are what MuJoCo computed in
  the step's substeps.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.sim.episode import EpisodeSpec, FactorDraw
from falldata.sim.factors import FACTORS
from falldata.sim.factors.foot_trip import apply_trip_geometry
from falldata.damage.metrics import DamageLayout, contact_forces, ground_impulse_ns, link_ground_forces
from falldata.sim.falls import FallConfirmConfig
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.contracts.walking import CONTROL_DT_S
from falldata.sim.robot import SIM_DT_S, SUBSTEPS
from falldata.sim.simulator import FallSimulator

G = 9.81
POST_IMPACT_S = 0.3


def _config(recovery_s: float = 2.0) -> GenerateConfig:
    return GenerateConfig(episode=EpisodeConfig(recovery_window_s=recovery_s, post_impact_s=POST_IMPACT_S))


def _run(robot, policy, specs, n_envs=1, recovery_s=2.0):
    return FallSimulator(robot, policy, _config(recovery_s), n_envs=n_envs).run(specs)


def _spec(index, command=(0.0, 0.0, 0.0), yaw=0.0, warmup=1.0, factors=()):
    return EpisodeSpec(index, 11, np.array([command], dtype=np.float64), float("inf"), yaw, warmup, list(factors))


def _push(dvx, dvy=0.0, onset=1.0):
    return FactorDraw("external_force", {"delta_vx_m_s": dvx, "delta_vy_m_s": dvy}, onset)


# Episodes shared by several tests (each simulated once per module).
STAND = _spec(0, yaw=0.5)
# The paper's largest backward push (-2 m/s) alone is recovered by this policy (the pelvis
# dips to ~0.5 m, no impact); -3 m/s reliably knocks it over onto the pelvis.
FALL = _spec(1, yaw=-0.7, factors=[_push(-3.0)])
WALK = _spec(2, command=(0.6, 0.1, 0.2), yaw=0.5, warmup=0.6,
             factors=[FactorDraw("sensor_noise", {"scale": 4.0, "training_noise": {"dof_pos": 0.01, "dof_vel": 0.1}}, 0.6),
                      _push(1.0, 0.5, onset=0.7)])
MODIFYING = _spec(3, command=(0.5, 0.0, 0.0), yaw=-0.5, warmup=0.4, factors=[
    FactorDraw("dynamics_mismatch", {"stiffness_scale": 0.5, "damping_scale": 2.5, "com_direction_rad": 1.0,
                                     "com_offset_m": 0.1}, 0.4),
    FactorDraw("system_delay", {"latency_s": 0.06}, 0.4),
    FactorDraw("foot_trip", {"kind": "obstacles", "obstacles": [
        {"height_m": 0.12, "depth_m": 0.15, "width_m": 1.0, "distance_ahead_m": 0.35, "lateral_m": 0.0}]}, 0.45),
])


@pytest.fixture(scope="module")
def episodes(robot, policy):
    """STAND, FALL, WALK, MODIFYING run together on 2 envs (slots refilled as episodes end)."""
    results = _run(robot, policy, [STAND, FALL, WALK, MODIFYING], n_envs=2)
    return {r.spec.episode_index: r for r in results}


def _row(robot, body_name: str) -> int:
    return robot.body_names.index(body_name)


def _state_parts(model, data, state):
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    return data.qpos.copy(), data.qvel.copy(), data.ctrl.copy()


# ------------------------------------------------------------------------------------
# (a) standing, (b) falling
# ------------------------------------------------------------------------------------

def test_unperturbed_standing_robot_stays_up_for_3_s(robot, episodes):
    res = episodes[STAND.episode_index]
    f = res.frames
    assert res.valid and not res.fell
    assert res.impact_time_s is None and res.impact_body is None
    assert res.duration_s >= 3.0 - 1e-9
    assert f["privileged.root_pos"][:, 2].min() > 0.6
    assert np.abs(f["observation.pelvis_roll_pitch"]).max() < 0.2
    drift = np.linalg.norm(f["privileged.root_pos"][:, :2] - f["privileged.root_pos"][0, :2], axis=1)
    assert drift.max() < 0.2
    # nothing but the feet ever touches the ground ...
    feet = [_row(robot, robot.model.body(int(b)).name) for b in robot.foot_body_ids]
    others = [i for i in range(len(robot.body_names)) if i not in feet]
    assert f["peak.contact_force_n"][:, others].max() == 0.0
    assert f["peak.protected_contact_force_n"].max() == 0.0
    # ... and, standing still at the end, the feet carry the robot's weight
    weight = robot.model.body_subtreemass[robot.body_ids[0]] * G
    late = f["peak.contact_force_n"][-25:, feet].sum(axis=1)
    assert np.median(late) == pytest.approx(weight, rel=0.25)
    assert np.abs(f["privileged.root_lin_vel"][-25:]).max() < 0.2
    assert not f["factor_active"].any()


def test_hard_backward_push_makes_the_robot_fall(robot, policy, episodes):
    res = episodes[FALL.episode_index]
    f = res.frames
    onset = FALL.factors[0].onset_s
    assert res.valid and res.fell
    assert res.factor_onsets_s == {"external_force": onset}
    assert onset < res.impact_time_s < onset + 2.0
    assert res.impact_time_s == pytest.approx(res.impact_sim_step * SIM_DT_S)
    foot_names = {robot.model.body(int(b)).name for b in robot.foot_body_ids}
    assert res.impact_body in robot.body_names and res.impact_body not in foot_names
    geom = robot.geom_names.index(res.impact_geom)
    assert robot.model.body(int(robot.model.geom_bodyid[geom])).name == res.impact_body
    # the push went backwards in the heading frame (yaw -0.7), i.e. this world direction:
    k_on = int(round(onset / CONTROL_DT_S))
    backward = -np.array([np.cos(-0.7), np.sin(-0.7)])
    assert (f["privileged.root_lin_vel"][k_on, :2] - f["privileged.root_lin_vel"][k_on - 1, :2]) @ backward > 2.5
    # after the impact the robot is down, and it fell backwards
    k_imp = res.impact_sim_step // SUBSTEPS
    assert f["privileged.root_pos"][k_imp:, 2].max() < 0.6
    travel = f["privileged.root_pos"][k_imp, :2] - f["privileged.root_pos"][k_on, :2]
    assert travel @ backward > 0.2
    # the impact shows in the peak columns at the impact step, and not before
    row = _row(robot, res.impact_body)
    assert f["peak.contact_force_n"][k_imp, row] > 0.0
    feet = [_row(robot, n) for n in foot_names]
    others = [i for i in range(len(robot.body_names)) if i not in feet]
    assert f["peak.contact_force_n"][:k_imp, others].max() == 0.0
    # the fall is confirmed 1 s after the contact (the robot is down then), and the episode
    # ends at the later of that and post_impact_s after the impact
    assert res.outcome == "fall"
    (event,) = res.contact_events
    assert event["became_fall"] and event["confirmed_by"] == "pelvis_height"
    assert event["time_s"] == res.impact_time_s and event["body"] == res.impact_body
    end = res.impact_time_s + max(POST_IMPACT_S, FallConfirmConfig().window_s)
    assert res.duration_s >= end - 1e-9 and (res.length - 1) * CONTROL_DT_S < end - 1e-9


def test_impact_is_detected_at_the_right_sim_step(robot, policy, episodes, helpers):
    """Replaying the impact control step substep by substep: the first non-foot ground contact
    appears exactly at impact_sim_step."""
    res = episodes[FALL.episode_index]
    k = res.impact_sim_step // SUBSTEPS
    model, data = helpers.fresh_copy(robot)
    _, _, ctrl = _state_parts(model, data, res.frames["physics_state"][k + 1])
    mujoco.mj_setState(model, data, res.frames["physics_state"][k], PHYSICS_STATE_SPEC)
    data.ctrl[:] = ctrl
    feet = set(robot.foot_body_ids.tolist())
    nonfoot_found = robot.body_contact_adr[[i for i, b in enumerate(robot.body_ids) if b not in feet], 0]
    first = None
    for sub in range(SUBSTEPS):
        mujoco.mj_step(model, data)
        if first is None and data.sensordata[nonfoot_found].any():
            first = SUBSTEPS * k + sub
    assert first == res.impact_sim_step


# ------------------------------------------------------------------------------------
# (c) determinism
# ------------------------------------------------------------------------------------

def _assert_same_frames(a, b, skip=()):
    assert a.length == b.length
    assert a.frames.keys() == b.frames.keys()
    for name in a.frames:
        if name in skip:
            continue
        assert a.frames[name].dtype == b.frames[name].dtype
        np.testing.assert_array_equal(a.frames[name], b.frames[name], err_msg=name)
    assert (a.fell, a.impact_sim_step, a.impact_body, a.impact_geom) == (b.fell, b.impact_sim_step, b.impact_body,
                                                                         b.impact_geom)
    assert json.dumps(a.realized, sort_keys=True) == json.dumps(b.realized, sort_keys=True)
    assert a.factor_onsets_s == b.factor_onsets_s


def test_same_spec_gives_identical_frames_alone_twice_and_in_another_slot(robot, policy, episodes):
    alone = _run(robot, policy, [WALK], n_envs=1)[0]
    again = _run(robot, policy, [WALK], n_envs=1)[0]
    _assert_same_frames(alone, again)
    # in the module run WALK shared a 2-env batch and started in a slot refilled mid-run
    _assert_same_frames(alone, episodes[WALK.episode_index])
    # third slot of three, next to a falling episode, with an idle-by-the-end batch
    batch = _run(robot, policy, [FALL, STAND, WALK], n_envs=3)
    _assert_same_frames(alone, batch[2])
    _assert_same_frames(episodes[FALL.episode_index], batch[0])
    assert alone.fell == episodes[WALK.episode_index].fell


def test_slot_reuse_after_a_model_modifying_episode_is_clean(robot, policy, episodes):
    """A slot that ran dynamics mismatch + foot trip + delay runs the next episode on the pristine model."""
    after = _run(robot, policy, [MODIFYING, WALK], n_envs=1)
    assert after[0].realized.keys() >= {"dynamics_mismatch", "foot_trip"}
    _assert_same_frames(episodes[WALK.episode_index], after[1], skip=("factor_active",))
    _assert_same_frames(episodes[MODIFYING.episode_index], after[0])


def test_factor_active_does_not_leak_from_a_previous_episode_in_the_slot(robot, policy, episodes):
    """The env buffers are reused: flags of the previous episode's factors must not stay set."""
    after = _run(robot, policy, [MODIFYING, WALK], n_envs=1)
    np.testing.assert_array_equal(after[1].frames["factor_active"], episodes[WALK.episode_index].frames["factor_active"])


def test_factor_active_marks_exactly_the_active_factors(episodes):
    res = episodes[WALK.episode_index]
    active = res.frames["factor_active"]
    t = res.frames["timestamp"]
    for name, onset in res.factor_onsets_s.items():
        np.testing.assert_array_equal(active[:, FACTORS[name].index], t >= onset - 1e-9)
    others = [c.index for n, c in FACTORS.items() if n not in res.factor_onsets_s]
    assert not active[:, others].any()


# ------------------------------------------------------------------------------------
# (d) exact restore from physics_state
# ------------------------------------------------------------------------------------

def test_physics_state_restores_every_step_exactly(robot, policy, episodes, helpers):
    """mj_setState(state[k]) on fresh data of a fresh model copy, ctrl = target of step k (the CTRL
    part of state[k+1]), 4 mj_step -> state[k+1], bit for bit. At the push onset the recorded
    state additionally carries the kick."""
    res = episodes[WALK.episode_index]
    states = res.frames["physics_state"]
    assert states.dtype == np.float64
    assert states.shape[1] == mujoco.mj_stateSize(robot.model, PHYSICS_STATE_SPEC)
    default, scale = policy.contract.default_joint_pos, policy.contract.action_scale
    targets = default + scale * res.frames["action"].astype(np.float64)
    kick_step = int(round(res.factor_onsets_s["external_force"] / CONTROL_DT_S))
    kick = np.asarray(res.realized["external_force"]["delta_world_m_s"])
    model, _ = helpers.fresh_copy(robot)
    probe = mujoco.MjData(model)
    checked = 0
    for k in range(res.length - 1):
        qpos1, qvel1, ctrl1 = _state_parts(model, probe, states[k + 1])
        np.testing.assert_array_equal(ctrl1, targets[k])          # no delay: the target of step k
        data = mujoco.MjData(model)
        mujoco.mj_setState(model, data, states[k], PHYSICS_STATE_SPEC)
        data.ctrl[:] = ctrl1
        for _ in range(SUBSTEPS):
            mujoco.mj_step(model, data)
        if k + 1 == kick_step:
            np.testing.assert_array_equal(data.qpos, qpos1)
            np.testing.assert_array_equal(data.qvel[0:2] + kick, qvel1[0:2])
            np.testing.assert_array_equal(data.qvel[2:], qvel1[2:])
        else:
            np.testing.assert_array_equal(data.qpos, qpos1, err_msg=f"step {k}")
            np.testing.assert_array_equal(data.qvel, qvel1, err_msg=f"step {k}")
            after = np.zeros_like(states[k + 1])
            mujoco.mj_getState(model, data, after, PHYSICS_STATE_SPEC)
            np.testing.assert_array_equal(after, states[k + 1], err_msg=f"step {k}")
        checked += 1
    assert checked >= 60
    # the recorded observations are the restored state's
    _state_parts(model, probe, states[40])
    np.testing.assert_array_equal(probe.qpos[robot.qpos_adr].astype(np.float32), res.frames["observation.state"][40])
    np.testing.assert_array_equal(probe.qpos[0:3].astype(np.float32), res.frames["privileged.root_pos"][40])


def test_foot_trip_episode_restores_on_the_rebuilt_scene(robot, policy, episodes, helpers):
    """After a foot-trip onset the state restores only on a model rebuilt from the recorded
    geometry (and dynamics); the trip box is really in the robot's way."""
    from falldata.sim.factors.dynamics_mismatch import apply_dynamics_mismatch

    res = episodes[MODIFYING.episode_index]
    states = res.frames["physics_state"]
    trip_step = int(np.ceil(res.factor_onsets_s["foot_trip"] / CONTROL_DT_S - 1e-9))
    model, data = helpers.fresh_copy(robot)
    params = next(d.params for d in MODIFYING.factors if d.name == "dynamics_mismatch")
    apply_dynamics_mismatch(robot, model, params)
    apply_trip_geometry(robot, model, json.loads(json.dumps(res.realized["foot_trip"]["geometry"])))
    n_delay = int(round(0.06 / SIM_DT_S))
    default, scale = policy.contract.default_joint_pos, policy.contract.action_scale
    targets = default + scale * res.frames["action"].astype(np.float64)
    onset_delay = int(round(res.factor_onsets_s["system_delay"] / CONTROL_DT_S))

    def ctrl_at(s):
        # targets before the delay onset apply at once; from the onset on, n_delay sim steps late
        ready = [j for j in range(len(targets)) if SUBSTEPS * j + (n_delay if j >= onset_delay else 0) <= s]
        return targets[max(ready)] if ready else default

    slot = int(robot.obstacle_geom_ids[0])
    touched_box = False
    for k in range(trip_step, res.length - 1):
        mujoco.mj_setState(model, data, states[k], PHYSICS_STATE_SPEC)
        for s in range(SUBSTEPS):
            data.ctrl[:] = ctrl_at(SUBSTEPS * k + s)
            mujoco.mj_step(model, data)
            touched_box |= any(slot in (c.geom1, c.geom2) for c in data.contact[: data.ncon])
        got = np.zeros_like(states[k + 1])
        mujoco.mj_getState(model, data, got, PHYSICS_STATE_SPEC)
        np.testing.assert_array_equal(got, states[k + 1], err_msg=f"step {k}")
    assert touched_box, "the walking robot never touched the 12 cm box placed in its path"


# ------------------------------------------------------------------------------------
# (e) peak columns
# ------------------------------------------------------------------------------------

def test_peak_columns_are_the_substep_maxima_and_torques_respect_limits(robot, policy, episodes, helpers):
    res = episodes[FALL.episode_index]
    f = res.frames
    limit = robot.torque_limit
    assert np.all(f["peak.joint_torque_nm"] <= limit + 1e-6)
    # the fall drives joints into saturation, so the bound is actually exercised
    assert np.any(f["peak.joint_torque_nm"] >= limit * (1 - 1e-6))
    assert np.all(f["peak.joint_torque_nm"] >= 0) and np.all(f["peak.contact_force_n"] >= 0)
    # replay each step: the recorded peaks are the maxima over its 4 substeps
    default, scale = policy.contract.default_joint_pos, policy.contract.action_scale
    targets = default + scale * f["action"].astype(np.float64)
    model, data = helpers.fresh_copy(robot)
    layout = DamageLayout.from_robot(robot)
    for k in range(res.length):
        mujoco.mj_setState(model, data, f["physics_state"][k], PHYSICS_STATE_SPEC)
        data.ctrl[:] = targets[k]
        tau, lim, contact, j_step = [], [], [], []
        for _ in range(SUBSTEPS):
            mujoco.mj_step(model, data)
            tau.append(np.abs(data.qfrc_actuator[robot.dof_adr]))
            lim.append(np.abs(data.sensordata[robot.limit_torque_adr]))
            contact.append(np.linalg.norm(data.sensordata[robot.body_contact_adr[:, 1:4]], axis=1))
            # J_step as falldata.damage.metrics computes it, from MuJoCo's contact list (not the sensors)
            links = link_ground_forces(contact_forces(model, data), layout, len(layout.link_names))
            j_step.append(ground_impulse_ns(links, SIM_DT_S))
        assert f["peak.ground_impulse_ns"][k, 0] == pytest.approx(max(j_step), rel=1e-4, abs=1e-6)
        np.testing.assert_array_equal(f["peak.joint_torque_nm"][k], np.max(tau, axis=0).astype(np.float32))
        np.testing.assert_array_equal(f["peak.joint_limit_torque_nm"][k], np.max(lim, axis=0).astype(np.float32))
        np.testing.assert_array_equal(f["peak.contact_force_n"][k], np.max(contact, axis=0).astype(np.float32))
        assert np.all(np.max(tau, axis=0) <= limit + 1e-9)


def test_quiet_step_end_is_the_full_check(robot, policy, episodes, monkeypatch):
    """The shortcut for quiet envs (no window, no fall, constant command, no serial step: the end
    is one comparison with _quiet_end_step) ends every episode where the full check ends it."""
    from falldata.sim.simulator import SimEnv

    monkeypatch.setattr(SimEnv, "_is_quiet", lambda self: False)       # the full check every step
    full = _run(robot, policy, [STAND, FALL, WALK, MODIFYING], n_envs=2)
    for result in full:
        quick = episodes[result.spec.episode_index]
        _assert_same_frames(result, quick)
        assert result.contact_events == quick.contact_events
    assert episodes[STAND.episode_index].length == int(round((1.0 + 2.0) / CONTROL_DT_S))   # warm-up + window


@pytest.mark.unit
def test_window_measures_of_a_batch_are_each_envs_own(robot):
    """_window_measures over several slots gives, per slot, the per-env formulas: pelvis height,
    falls.pelvis_tilt_rad, any non-foot contact at the last substep, the largest non-foot force."""
    from types import SimpleNamespace

    from falldata.sim.falls import pelvis_tilt_rad
    from falldata.sim.simulator import _nonfoot_rows, _window_measures

    rng = np.random.default_rng(3)
    n_slots, model = 5, robot.model
    sensor = rng.normal(size=(n_slots, SUBSTEPS, model.nsensordata)) * 300.0
    rows = _nonfoot_rows(robot)
    found, force = robot.body_contact_adr[rows, 0], robot.body_contact_adr[rows, 1:4]
    sensor[:, :, found] = rng.random((n_slots, SUBSTEPS, len(rows))) < 0.05
    sensor[1, -1, found] = 0.0                                          # slot 1: no contact at the end
    qpos = rng.normal(size=(n_slots, model.nq))
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    slots = [4, 1, 2]
    got = _window_measures(SimpleNamespace(qpos=qpos, sensor=sensor), slots, found, force)
    for (height, tilt, contact, force_n), k in zip(got, slots):
        assert height == qpos[k, 2]
        assert tilt == pelvis_tilt_rad(qpos[k, 3:7])
        assert contact == bool(np.count_nonzero(sensor[k, -1, found]))
        assert force_n == float(np.sqrt((sensor[k][:, force] ** 2).sum(axis=2)).max())
    assert got[1][2] is False and isinstance(got[0][3], float)
