"""Protective-episode controllers on the real G1 (Menagerie model, holosoma policy), and the
damage they lead to from falling states of a freshly generated dataset."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from falldata.protect.controllers import (
    BASELINES, DAMPING_KD_NMS_PER_RAD, DAMPING_KP_NM_PER_RAD, G1_JOINT_VELOCITY_LIMIT_RAD_S, DampingController, DefaultPoseController, NominalController, OnnxController, bound_targets, default_joint_pos, default_pose, joint_velocity_limits, make_baseline,
)
from falldata.protect.rollout import rollout_protective_episode
from falldata.contracts.protective import PROTECTIVE_HISTORY, PROTECTIVE_OBS_DIM
from falldata.sim.pd import GainScale, PdCommand, actuator_ids, apply_pd_command, nominal_gains
from falldata.damage.metrics import DamageAccumulator, DamageLayout
from falldata.damage.tables import format_table, summarise
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.generate import generate_dataset
from falldata.contracts.walking import CONTROL_DT_S, NominalPolicy
from falldata.sim.robot import SUBSTEPS, build_robot
from falldata.sim.simulator import reset_pose

SWITCH_BEFORE_IMPACT_S = 0.3


@pytest.fixture(scope="module")
def g1_policy() -> NominalPolicy:
    return NominalPolicy()


@pytest.fixture(scope="module")
def g1(g1_policy):
    return build_robot(g1_policy.contract, touch_sensors=True)


def _env(robot, height_m: float = 0.78, gravity: bool = True):
    model = copy.deepcopy(robot.model)
    if not gravity:
        model.opt.gravity[:] = 0.0
    data = mujoco.MjData(model)
    reset_pose(robot, model, data, default_joint_pos(robot), height_m, 0.0)
    return model, data


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("falls") / "ds"
    generate_dataset(root, episodes=8, workers=2, progress=False)
    return open_dataset(root)


@pytest.fixture(scope="module")
def falling_states(dataset):
    """(episode, physics state, policy inputs so far) 0.3 s before each fall's impact."""
    states = []
    for row in dataset.episodes().rows(named=True):
        if not row["fell"]:
            continue
        frames = dataset.episode_frames(row["episode_index"], ["physics_state", "observation.policy_input"])
        k = max(0, int(round((row["impact_time_s"] - SWITCH_BEFORE_IMPACT_S) / CONTROL_DT_S)))
        states.append((row["episode_index"], frames["physics_state"][k], frames["observation.policy_input"][: k + 1]))
    assert len(states) >= 2, "the 8-episode dataset should contain falls"
    return states


def _restore(robot, state):
    model = copy.deepcopy(robot.model)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    return model, data


# -- damping -------------------------------------------------------------------------------------
def test_damping_torque_is_minus_kd_times_joint_velocity(g1):
    model, data = _env(g1, height_m=2.0, gravity=False)
    rng = np.random.default_rng(0)
    data.qvel[g1.dof_adr] = rng.uniform(-2.0, 2.0, g1.n_joints)
    controller = DampingController()
    controller.reset(model, data, g1)
    q0 = data.qpos[g1.qpos_adr].copy()
    apply_pd_command(model, data, actuator_ids(g1, model), controller.targets_and_gains(model, data, g1))
    dq = data.qvel[g1.dof_adr].copy()
    mujoco.mj_step(model, data)
    expected = DAMPING_KP_NM_PER_RAD * (q0 - q0) - DAMPING_KD_NMS_PER_RAD * dq
    np.testing.assert_allclose(data.qfrc_actuator[g1.dof_adr], np.clip(expected, -g1.torque_limit, g1.torque_limit),
                               rtol=1e-9, atol=1e-9)


def test_damping_makes_joint_velocities_decay_in_the_air(g1):
    model, data = _env(g1, height_m=2.0, gravity=False)
    # Speeds inside each damper's linear band (kd*|dq| below the joint's torque limit).
    band = g1.torque_limit / DAMPING_KD_NMS_PER_RAD
    data.qvel[g1.dof_adr] = np.random.default_rng(1).uniform(-1.0, 1.0, g1.n_joints) * np.minimum(band, 2.0) * 0.9
    start = np.abs(data.qvel[g1.dof_adr]).max()
    gains = model.actuator_gainprm.copy(), model.actuator_biasprm.copy()
    metrics = rollout_protective_episode(g1, model, data, DampingController())
    assert np.abs(data.qvel[g1.dof_adr]).max() < 0.05 * start
    assert metrics.max_contact_force_n == 0.0 and metrics.n_sim_steps == 40 * SUBSTEPS
    # The rollout leaves the env's model with the gains it found.
    np.testing.assert_array_equal(model.actuator_gainprm, gains[0])
    np.testing.assert_array_equal(model.actuator_biasprm, gains[1])


def test_saturated_wrist_dampers_chatter_but_stay_bounded(g1):
    # Known artifact (see DampingController): a 5 N*m wrist pushed past kd*|dq| = 5 N*m
    # alternates between +-5 N*m each 5 ms step instead of settling; it must not grow.
    model, data = _env(g1, height_m=2.0, gravity=False)
    data.qvel[g1.dof_adr] = np.random.default_rng(1).uniform(-2.0, 2.0, g1.n_joints)
    start = np.abs(data.qvel[g1.dof_adr]).copy()
    rollout_protective_episode(g1, model, data, DampingController())
    end = np.abs(data.qvel[g1.dof_adr])
    strong = g1.torque_limit >= 25.0                                # never saturated at 2 rad/s
    # Without joint friction loss (holosoma's training model has none) the chattering wrist
    # keeps its shoulder moving a little (0.13 rad/s after 0.8 s); with 0.3 N*m it was < 0.1.
    assert (end[strong] < 0.1 * start.max()).all()
    assert end.max() <= start.max()


# -- default pose --------------------------------------------------------------------------------
def test_default_pose_is_the_g1_default_with_arms_adducted(g1):
    pose, base = default_pose(g1), default_joint_pos(g1)
    names = list(g1.joint_names)
    for side in ("left", "right"):
        roll = names.index(f"{side}_shoulder_roll_joint")
        assert abs(pose[roll]) < abs(base[roll])                   # arms brought to the body
    legs = [i for i, n in enumerate(names) if any(p in n for p in ("hip", "knee", "ankle"))]
    np.testing.assert_array_equal(pose[legs], base[legs])
    assert ((pose >= g1.joint_range[:, 0]) & (pose <= g1.joint_range[:, 1])).all()
    # The pose itself touches nothing: no link-link contact when standing in it.
    model, data = _env(g1)
    data.qpos[g1.qpos_adr] = pose
    mujoco.mj_forward(model, data)
    bodies = model.geom_bodyid[data.contact.geom]
    assert not ((bodies[:, 0] != 0) & (bodies[:, 1] != 0)).any()


def test_default_pose_holds_its_targets(g1):
    model, data = _env(g1, height_m=2.0, gravity=False)
    rollout_protective_episode(g1, model, data, DefaultPoseController())
    np.testing.assert_allclose(data.qpos[g1.qpos_adr], default_pose(g1), atol=0.02)
    # No joint friction loss (as in training): the nominal PD settles to ~0.14 rad/s in 0.8 s.
    assert np.abs(data.qvel[g1.dof_adr]).max() < 0.2


# -- nominal -------------------------------------------------------------------------------------
def test_nominal_keeps_walking_for_a_protective_episode(g1, g1_policy):
    model, data = _env(g1)
    metrics = rollout_protective_episode(g1, model, data, NominalController(g1_policy, command=(0.5, 0.0, 0.0)))
    feet = {int(np.flatnonzero(g1.body_ids == b)[0]) for b in g1.foot_body_ids}
    others = [i for i in range(len(g1.body_ids)) if i not in feet]
    assert data.qpos[2] > 0.65                                      # pelvis still up
    assert metrics.contact_force_peak_n[others].max() == 0.0        # only the feet touched the ground
    assert not metrics.illegal_contact
    assert data.qpos[0] > 0.02                                      # it moved forward


def test_nominal_from_history_continues_the_recording_exactly(g1, g1_policy, dataset):
    frames = dataset.episode_frames(0, ["physics_state", "observation.policy_input", "pd_target", "factor_active"])
    k = 10                                                          # warm-up: no factor active yet
    assert not frames["factor_active"][k].any()
    model, data = _restore(g1, frames["physics_state"][k])
    controller = NominalController(g1_policy, observation_history=frames["observation.policy_input"][: k + 1])
    controller.reset(model, data, g1)
    command = controller.targets_and_gains(model, data, g1)
    np.testing.assert_allclose(command.target_rad, frames["pd_target"][k], atol=1e-5)
    apply_pd_command(model, data, actuator_ids(g1, model), command)
    for _ in range(SUBSTEPS):
        mujoco.mj_step(model, data)
    state = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
    mujoco.mj_getState(model, data, state, PHYSICS_STATE_SPEC)
    np.testing.assert_allclose(state, frames["physics_state"][k + 1], atol=1e-4)


def test_bad_nominal_history_is_refused(g1_policy):
    with pytest.raises(FalldataError, match="history"):
        NominalController(g1_policy, observation_history=np.zeros((3, 7)))


# -- the three baselines from real falling states -------------------------------------------------
def test_baselines_from_falling_states_measure_plausible_damage(g1, g1_policy, falling_states):
    results = {name: [] for name in BASELINES}
    for _, state, history in falling_states:
        for name in BASELINES:
            model, data = _restore(g1, state)
            options = {"observation_history": history} if name == "nominal" else {}
            results[name].append(rollout_protective_episode(g1, model, data, make_baseline(name, g1_policy, **options)))
    robot_weight_n = g1.body_mass.sum() * 9.81
    for name, trials in results.items():
        for m in trials:
            # A falling 33 kg robot hits the ground: more than its weight, less than ~50x it.
            assert robot_weight_n < m.max_contact_force_n < 50 * robot_weight_n, name
            assert 0.0 < m.max_step_ground_impulse_ns <= m.cumulative_ground_impulse_ns < 2000.0, name
            assert 0.0 < m.max_joint_reaction_force_n < 1e5 and 0.0 < m.max_joint_torque_nm < 1e4, name
            assert m.max_torque_ratio > 0.0 and 0 <= m.max_joint_limit_violations <= g1.n_joints
    print("\n" + format_table({name: summarise(trials) for name, trials in results.items()}))


def test_pretrained_protective_policy_carries_its_gains_and_lands_the_falling_states(g1, falling_states):
    from policy.config import POLICY_DIR
    from policy.env import leg_and_waist_joints

    controller = OnnxController(POLICY_DIR / "pretrained" / "policy.onnx")
    kp, kd = nominal_gains(g1)
    robot_weight_n = g1.body_mass.sum() * 9.81
    for _, state, _ in falling_states:
        model, data = _restore(g1, state)
        controller.reset(model, data, g1)
        command = controller.targets_and_gains(model, data, g1)
        np.testing.assert_allclose(command.kp_nm_per_rad, kp)           # documented in policy/pretrained/README.md
        np.testing.assert_allclose(command.kd_nms_per_rad, np.where(leg_and_waist_joints(g1), 10.0, kd))
        assert np.all(command.target_rad >= g1.joint_range[:, 0] - 1e-6)
        assert np.all(command.target_rad <= g1.joint_range[:, 1] + 1e-6)
        model, data = _restore(g1, state)
        m = rollout_protective_episode(g1, model, data, controller)
        assert robot_weight_n < m.max_contact_force_n < 50 * robot_weight_n
        assert m.max_torque_ratio > 0.0 and np.isfinite(m.max_joint_torque_nm)


def test_g1_layout_protects_head_and_hands(g1):
    layout = DamageLayout.from_robot(g1)
    assert layout.part_names == ("head", "left_hand", "right_hand")
    body = {n: mujoco.mj_name2id(g1.model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("torso_link", "waist_roll_link", "pelvis")}
    assert layout.adjacent[body["torso_link"], body["waist_roll_link"]]
    assert not layout.adjacent[body["torso_link"], body["pelvis"]]
    head = g1.protected_geom_ids["head"][0]
    assert g1.model.geom_bodyid[head] == body["torso_link"] and layout.geom_part[head] == 0
    np.testing.assert_array_equal(layout.torque_limit_nm, g1.torque_limit)
    # Standing still, the ground carries the robot's weight (PD-held, so within a few %).
    model, data = _env(g1)
    acc = DamageAccumulator(layout, model)
    for _ in range(80):
        mujoco.mj_step(model, data)
    step = acc.update(data)
    total = step.link_ground_force_n.sum(axis=0)
    assert total[2] == pytest.approx(g1.body_mass.sum() * 9.81, rel=0.1)


# -- ONNX protective policy -------------------------------------------------------------------------
def _onnx(path, n_in: int, n_out: int = 29, metadata: dict | None = None, bias: float = 0.0):
    """A policy whose action is `bias` on every joint, whatever it observes."""
    import json

    import onnx
    from onnx import TensorProto, helper

    weight = helper.make_tensor("W", TensorProto.FLOAT, [n_in, n_out], np.zeros(n_in * n_out, dtype=np.float32))
    offset = helper.make_tensor("B", TensorProto.FLOAT, [n_out], np.full(n_out, bias, dtype=np.float32))
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["zero"]), helper.make_node("Add", ["zero", "B"], ["action"])],
        "constant_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, n_in])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, n_out])], [weight, offset])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        model.metadata_props.add(key=key, value=json.dumps(value))
    onnx.save(model, str(path))
    return path


@pytest.mark.unit
def test_onnx_controller_with_the_wrong_input_size_is_refused(tmp_path):
    with pytest.raises(FalldataError, match=f"input of size {PROTECTIVE_OBS_DIM}"):
        OnnxController(_onnx(tmp_path / "nominal_sized.onnx", 100))
    with pytest.raises(FalldataError, match="29 actions"):
        OnnxController(_onnx(tmp_path / "short.onnx", PROTECTIVE_OBS_DIM, n_out=12))
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(FalldataError, match="not a valid ONNX"):
        OnnxController(tmp_path / "junk.onnx")
    with pytest.raises(FalldataError, match="not found"):
        OnnxController(tmp_path / "missing.onnx")


def test_onnx_controller_observation_contract(g1, tmp_path):
    # A zero policy: only the interface is exercised here (no protective policy exists yet).
    controller = OnnxController(_onnx(tmp_path / "zero.onnx", PROTECTIVE_OBS_DIM, metadata={"action_scale": 0.5}))
    model, data = _env(g1, height_m=2.0, gravity=False)
    data.qvel[g1.dof_adr] = 0.3
    controller.reset(model, data, g1)
    command = controller.targets_and_gains(model, data, g1)
    np.testing.assert_allclose(command.target_rad, default_joint_pos(g1))     # zero action -> default pose
    frames = controller.last_observation.reshape(PROTECTIVE_HISTORY, -1)
    np.testing.assert_array_equal(frames[0], frames[-1])                      # history filled at the switch
    np.testing.assert_allclose(frames[-1][8 + 29:8 + 58], 0.3, rtol=1e-6)     # dq after rp, w, g, q
    assert frames[-1][2 + 3 + 2] == pytest.approx(-1.0)                       # upright: gravity along -z
    metrics = rollout_protective_episode(g1, model, data, controller, n_steps=3)
    assert metrics.n_sim_steps == 3 * SUBSTEPS


# -- joint velocity limits ------------------------------------------------------------------------
def test_velocity_limit_table_covers_every_g1_joint_by_name(g1):
    v = joint_velocity_limits(g1)
    assert len(G1_JOINT_VELOCITY_LIMIT_RAD_S) == g1.n_joints == 29
    by_name = dict(zip(g1.joint_names, v))
    assert by_name["left_knee_joint"] == by_name["right_knee_joint"] == 20.0
    assert by_name["left_hip_roll_joint"] == 20.0 and by_name["right_hip_pitch_joint"] == 32.0
    assert by_name["waist_yaw_joint"] == 32.0 and by_name["left_wrist_pitch_joint"] == 22.0
    assert by_name["right_elbow_joint"] == 37.0 and by_name["left_ankle_roll_joint"] == 30.0


def test_a_far_target_is_clipped_to_q_plus_minus_v_max_dt(g1):
    q, v, limits = default_joint_pos(g1), joint_velocity_limits(g1), g1.joint_range
    knee, hip_yaw = g1.joint_names.index("left_knee_joint"), g1.joint_names.index("right_hip_yaw_joint")
    up, down = bound_targets(q + 10.0, q, limits, v), bound_targets(q - 10.0, q, limits, v)
    assert up[knee] == q[knee] + 20.0 * 0.02 and down[knee] == q[knee] - 20.0 * 0.02        # 0.669 +- 0.4 rad
    assert up[hip_yaw] == q[hip_yaw] + 32.0 * 0.02 and down[hip_yaw] == q[hip_yaw] - 32.0 * 0.02
    inside = (q + v * 0.02 <= limits[:, 1]) & (q - v * 0.02 >= limits[:, 0])
    assert inside.sum() >= 20
    np.testing.assert_array_equal(up[inside], (q + v * 0.02)[inside])
    np.testing.assert_array_equal(down[inside], (q - v * 0.02)[inside])
    # Where the window reaches past the position range, the range bounds it (ankle roll: +-0.26 rad).
    capped = q + v * 0.02 > limits[:, 1]
    np.testing.assert_array_equal(up[capped], limits[capped, 1])
    ankle = g1.joint_names.index("left_ankle_roll_joint")
    assert up[ankle] == limits[ankle, 1] and down[ankle] == limits[ankle, 0]
    # A near target is untouched; a joint beyond its range gets the nearest range limit.
    np.testing.assert_array_equal(bound_targets(q + 0.01, q, limits, v), q + 0.01)
    beyond = q.copy()
    beyond[knee] = limits[knee, 1] + 1.0
    assert bound_targets(beyond, beyond, limits, v)[knee] == limits[knee, 1]


def test_onnx_controller_bounds_its_targets_by_the_velocity_limits(g1, tmp_path):
    # Action +100 on every joint: target = default + 25 rad before the bound.
    controller = OnnxController(_onnx(tmp_path / "push.onnx", PROTECTIVE_OBS_DIM, bias=100.0))
    model, data = _env(g1, height_m=2.0, gravity=False)
    q = default_joint_pos(g1) + 0.05
    data.qpos[g1.qpos_adr] = q
    controller.reset(model, data, g1)
    command = controller.targets_and_gains(model, data, g1)
    v = joint_velocity_limits(g1)
    np.testing.assert_array_equal(command.target_rad, np.minimum(q + v * 0.02, g1.joint_range[:, 1]))
    knee = g1.joint_names.index("right_knee_joint")
    assert command.target_rad[knee] == pytest.approx(0.669 + 0.05 + 0.4, abs=1e-12)


# -- dynamics mismatch through the switch ------------------------------------------------------------
class _GainSpy:
    """Holds a fixed command and records the model's gains at every later control step."""

    name = "spy"

    def __init__(self, command: PdCommand):
        self.command, self.seen = command, []

    def reset(self, model, data, robot) -> None:
        self._ids = actuator_ids(robot, model)

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        self.seen.append((model.actuator_gainprm[self._ids, 0].copy(), -model.actuator_biasprm[self._ids, 2].copy()))
        return self.command


def test_rollout_multiplies_the_controllers_gains_by_the_mismatch_scale(g1):
    kp, kd = nominal_gains(g1)
    model, data = _env(g1, height_m=2.0, gravity=False)
    spy = _GainSpy(PdCommand(default_joint_pos(g1), kp, kd))
    rollout_protective_episode(g1, model, data, spy, n_steps=3, gain_scale=GainScale(0.5, 2.0))
    for seen_kp, seen_kd in spy.seen[1:]:                 # the gains the previous step applied
        np.testing.assert_allclose(seen_kp, 0.5 * kp, rtol=1e-12)
        np.testing.assert_allclose(seen_kd, 2.0 * kd, rtol=1e-12)
    spy = _GainSpy(PdCommand(default_joint_pos(g1), kp, kd))
    rollout_protective_episode(g1, model, data, spy, n_steps=2)        # no mismatch: the controller's own
    np.testing.assert_allclose(spy.seen[1][0], kp, rtol=1e-12)
    assert GainScale.of_mismatches([{"stiffness_scale": 0.5, "damping_scale": 2.0},
                                    {"stiffness_scale": 3.0, "damping_scale": 0.25}]) == GainScale(1.5, 0.5)


def test_unknown_baseline_is_refused(g1_policy):
    with pytest.raises(FalldataError, match="unknown baseline"):
        make_baseline("flail", g1_policy)
    with pytest.raises(FalldataError, match="needs the nominal policy"):
        make_baseline("nominal")


def test_a_diverging_protective_episode_is_flagged_not_averaged(g1):
    """A controller with absurd gains makes MuJoCo warn of a bad qacc: the trial says so."""
    from falldata.sim.pd import PdCommand

    class Absurd:
        name = "absurd"

        def reset(self, model, data, robot):
            pass

        def targets_and_gains(self, model, data, robot):
            n = robot.n_joints
            return PdCommand(target_rad=robot.joint_range[:, 1].copy(), kp_nm_per_rad=np.full(n, 1e12),
                             kd_nms_per_rad=np.full(n, -1e9))

    model, data = _env(g1, height_m=2.0, gravity=False)
    model.jnt_actfrcrange[:] = 0.0                      # no torque clipping: let it blow up
    model.jnt_actfrclimited[:] = 0
    metrics = rollout_protective_episode(g1, model, data, Absurd(), n_steps=5)
    assert metrics.diverged
    model2, data2 = _env(g1, height_m=2.0, gravity=False)
    assert not rollout_protective_episode(g1, model2, data2, DampingController(), n_steps=5).diverged
    # A batch reused across calls (as eval-damage's workers do) starts each call afresh.
    from mujoco.batch import Batch

    from falldata.protect.rollout import ProtectiveTrial, rollout_protective_episodes

    model, data = _env(g1, height_m=2.0, gravity=False)
    model.jnt_actfrcrange[:] = 0.0
    model.jnt_actfrclimited[:] = 0
    batch = Batch(model, 2, nthread=1, persistent=True)
    start = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
    mujoco.mj_getState(model, data, start, PHYSICS_STATE_SPEC)
    blown = rollout_protective_episodes(g1, [ProtectiveTrial(model, data, Absurd())], n_steps=5, batch=batch)
    assert blown[0].diverged
    calm = mujoco.MjData(model)
    mujoco.mj_setState(model, calm, start, PHYSICS_STATE_SPEC)
    assert not rollout_protective_episodes(g1, [ProtectiveTrial(model, calm, DampingController())], n_steps=5,
                                           batch=batch)[0].diverged


def test_trials_in_lockstep_equal_trials_run_alone(g1, g1_policy, falling_states):
    """rollout_protective_episodes: each trial of a batch (mixed controllers, one with a
    dynamics-mismatch gain scale) gets the numbers it gets alone, to the last bit."""
    from falldata.protect.rollout import ProtectiveTrial, rollout_protective_episodes

    def trials():
        out = []
        for k, (_, state, history) in enumerate(falling_states):
            name = BASELINES[k % len(BASELINES)]
            options = {"observation_history": history} if name == "nominal" else {}
            model, data = _restore(g1, state)
            out.append(ProtectiveTrial(model, data, make_baseline(name, g1_policy, **options),
                                       GainScale(0.8, 1.3) if k == 0 else GainScale()))
        return out

    alone = [rollout_protective_episode(g1, t.model, t.data, t.controller, gain_scale=t.gain_scale) for t in trials()]
    together = rollout_protective_episodes(g1, trials())
    assert len(together) == len(alone) >= 2
    for a, b in zip(alone, together):
        for name, value in vars(a).items():
            assert (value == getattr(b, name)) if isinstance(value, dict) else np.array_equal(value, getattr(b, name)), name


def test_batch_trials_and_serial_trials_get_the_same_numbers(g1, g1_policy, falling_states):
    """rollout_protective_episodes steps its trials on mujoco.batch, except those whose
    heightfield differs from the first trial's (serial mj_step). The same trials, each with a
    heightfield of its own under the (parked, non-colliding) trip terrain geom, so all but the
    first on the serial engine: every metric and the final state are the same, to the bit."""
    from falldata.protect.rollout import ProtectiveTrial, rollout_protective_episodes
    from falldata.sim.restore import PHYSICS_STATE_SPEC

    def trials(own_heightfield: bool):
        out = []
        for k, (_, state, history) in enumerate(falling_states):
            name = BASELINES[k % len(BASELINES)]
            options = {"observation_history": history} if name == "nominal" else {}
            model, data = _restore(g1, state)
            if own_heightfield:             # each its own: all but the first differ from the batch's
                assert model.geom_contype[g1.hfield_geom_id] == 0 == model.geom_conaffinity[g1.hfield_geom_id]
                model.hfield_data[:] = 0.1 * (k + 1)
            out.append(ProtectiveTrial(model, data, make_baseline(name, g1_policy, **options),
                                       GainScale(0.8, 1.3) if k == 0 else GainScale()))
        return out

    batched, serial = trials(False), trials(True)
    a, b = rollout_protective_episodes(g1, batched), rollout_protective_episodes(g1, serial)
    assert max(m.max_contact_force_n for m in a) > 500.0                  # the falls hit the ground
    for x, y in zip(a, b):
        for name, value in vars(x).items():
            assert (value == getattr(y, name)) if isinstance(value, dict) else np.array_equal(value, getattr(y, name)), name
    for t, u in zip(batched, serial):
        size = mujoco.mj_stateSize(t.model, PHYSICS_STATE_SPEC)
        s1, s2 = np.zeros(size), np.zeros(size)
        mujoco.mj_getState(t.model, t.data, s1, PHYSICS_STATE_SPEC)
        mujoco.mj_getState(u.model, u.data, s2, PHYSICS_STATE_SPEC)
        np.testing.assert_array_equal(s1, s2)


def test_damage_from_recorded_arrays_is_the_contact_lists(g1, falling_states):
    """measure_recorded (touch sensors, qfrc_constraint, cfrc_int, qpos) gives measure_captured's
    (contact list) numbers on falling G1 steps: ground forces, impulses, reactions, torques and
    limit torques exactly, the largest self-contact to rounding, the same illegal parts."""
    from falldata.damage.metrics import SensorLayout, capture_step, measure_captured, measure_recorded

    layout = DamageLayout.from_robot(g1)
    sensors = SensorLayout.from_robot(g1, layout)
    seen = {"ground": 0.0, "self": 0.0, "illegal": 0, "limit": 0.0}
    for _, state, _ in falling_states:
        model, data = _restore(g1, state)
        data.ctrl[:] = data.qpos[g1.qpos_adr]                              # the joints held where they are
        for _ in range(120):
            mujoco.mj_step(model, data)
            listed = measure_captured(model, [capture_step(model, data, layout)], layout)
            recorded = measure_recorded(sensors, data.sensordata[None], data.qfrc_constraint[None],
                                        data.cfrc_int[None], data.qpos[None])
            for name in ("link_ground_force_n", "ground_impulse_ns", "joint_torque_nm", "joint_reaction_force_n",
                         "illegal_parts", "n_limit_violations"):
                np.testing.assert_array_equal(getattr(recorded, name), getattr(listed, name), name)
            np.testing.assert_array_equal(np.abs(recorded.joint_limit_torque_nm), np.abs(listed.joint_limit_torque_nm))
            np.testing.assert_allclose(recorded.self_contact_force_n, listed.self_contact_force_n, rtol=1e-12)
            seen["ground"] = max(seen["ground"], float(np.abs(listed.link_ground_force_n).max()))
            seen["self"] = max(seen["self"], float(listed.self_contact_force_n[0]))
            seen["illegal"] += int(listed.illegal_parts.sum())
            seen["limit"] = max(seen["limit"], float(np.abs(listed.joint_limit_torque_nm).max()))
    assert seen["ground"] > 500.0 and seen["limit"] > 0.0, seen              # impacts and joint stops were covered
    assert seen["self"] > 100.0 and seen["illegal"] > 0, seen                # self-contacts, head or hands down


@pytest.mark.unit
def test_policy_rows_of_a_batched_call_are_the_rows_run_alone(g1_policy):
    """step_commands serves many controllers with one ONNX call: each row must be what the
    policy gives that input alone (else a trial's numbers would depend on its neighbours)."""
    from policy.config import POLICY_DIR

    protective = OnnxController(POLICY_DIR / "pretrained" / "policy.onnx")
    rng = np.random.default_rng(0)
    for act, dim in ((protective.act_batch, PROTECTIVE_OBS_DIM), (g1_policy.act, 100)):
        for n in (2, 7, 33):
            inputs = rng.normal(size=(n, dim)).astype(np.float32)
            together = act(inputs)
            for i in range(n):
                assert np.array_equal(act(inputs[i: i + 1])[0], together[i])
