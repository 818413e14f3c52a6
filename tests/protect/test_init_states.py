"""Stage I/II initial states, their validity filter, and eval-damage over them."""

from __future__ import annotations

import json
import shutil

import mujoco
import numpy as np
import polars as pl
import pytest

from falldata.damage.metrics import DamageLayout, adjacent_bodies
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.protect.eval_damage import eval_damage
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.protect.controllers import DefaultPoseController
from falldata.protect.rollout import rollout_protective_episode
from falldata.sim.pd import GainScale, actuator_ids, nominal_gains
from falldata.protect.init_states import (
    REJECT_PENETRATION, REJECT_SELF_COLLISION, Candidate, ValidityConfig, open_init_states, rejection_reason,
    sample_init, state_gain_scales, write_init_set,
)
from falldata.sim.restore import episode_model, mismatch_gain_scale, restore_step
from falldata.sim.simulator import reset_pose


@pytest.mark.unit
def test_validity_filter_on_constructed_states(robot, policy):
    model, adjacent = robot.model, adjacent_bodies(robot.model)
    data = mujoco.MjData(model)
    default = policy.contract.default_joint_pos
    reset_pose(robot, model, data, default, 0.78, 0.0)
    assert rejection_reason(model, data, adjacent, ValidityConfig()) is None
    reset_pose(robot, model, data, default, 0.6, 0.0)           # feet 18 cm into the floor
    assert rejection_reason(model, data, adjacent, ValidityConfig()) == REJECT_PENETRATION
    assert rejection_reason(model, data, adjacent, ValidityConfig(penetration_tolerance_m=0.5)) is None
    q = default.copy()
    q[list(robot.joint_names).index("left_shoulder_roll_joint")] = -1.5   # arm through the torso
    reset_pose(robot, model, data, q, 1.5, 0.0)
    assert rejection_reason(model, data, adjacent, ValidityConfig()) == REJECT_SELF_COLLISION


def test_stage_one_states_are_valid_and_above_ground(tmp_path, robot):
    manifest = sample_init(None, tmp_path / "s1", stage=1, n_states=40, seed=2)
    counts = manifest["counts"]
    assert counts["offered"] == 40 == counts["kept"] + sum(counts["rejected"].values())
    states = open_init_states(tmp_path / "s1").states()
    adjacent = adjacent_bodies(robot.model)
    for state in states["physics_state"][:10]:
        data = restore_step(robot.model, state)
        assert rejection_reason(robot.model, data, adjacent, ValidityConfig()) is None
        ground = [i for i in range(data.ncon) if robot.model.geom_bodyid[data.contact.geom1[i]] == 0
                  or robot.model.geom_bodyid[data.contact.geom2[i]] == 0]
        assert not ground                       # dropped from 2-15 cm: nothing touches yet
    with pytest.raises(FalldataError, match="not empty"):
        sample_init(None, tmp_path / "s1", stage=1, n_states=4)


def test_stage_two_states_come_from_unsafe_pre_impact_steps(trained_small, tmp_path):
    dataset_dir, run = trained_small
    manifest = sample_init(dataset_dir, tmp_path / "s2", predictor_run=run, stage=2, threshold=0.05)
    assert manifest["source"]["threshold"] == 0.05
    states = open_init_states(tmp_path / "s2").states()
    assert len(states["physics_state"]) == manifest["counts"]["kept"] > 0
    assert np.all(states["fall_prob"] >= 0.05)
    assert np.all(states["time_to_impact_s"] > 0)
    dataset = open_dataset(dataset_dir)
    for i in range(min(5, len(states["episode_index"]))):
        frames = dataset.episode_frames(int(states["episode_index"][i]),
                                        ["physics_state", "observation.pelvis_roll_pitch", "observation.joint_vel"])
        k = int(states["frame_index"][i])
        np.testing.assert_array_equal(states["physics_state"][i], frames["physics_state"][k])
        last = states["actor_obs_history"][i].reshape(5, 95)[-1]
        np.testing.assert_allclose(last[:2], frames["observation.pelvis_roll_pitch"][k], atol=1e-6)
        np.testing.assert_allclose(last[37:66], frames["observation.joint_vel"][k], atol=1e-5)


def test_first_alarm_pick_is_each_falls_first_unsafe_step(trained_small, tmp_path):
    dataset_dir, run = trained_small
    every = sample_init(dataset_dir, tmp_path / "all", predictor_run=run, stage=2, threshold=0.05)
    first = sample_init(dataset_dir, tmp_path / "first", predictor_run=run, stage=2, threshold=0.05,
                        first_alarm=True)
    assert (every["source"]["pick"], first["source"]["pick"]) == ("all", "first-alarm")
    all_states, first_states = (open_init_states(tmp_path / d).states() for d in ("all", "first"))
    # Offered states are every fall's earliest unsafe step (rejections may drop some of them).
    earliest = {}
    for e, k in zip(all_states["episode_index"], all_states["frame_index"]):
        earliest[int(e)] = min(int(k), earliest.get(int(e), 1 << 30))
    assert len(set(first_states["episode_index"])) == len(first_states["episode_index"])
    for e, k in zip(first_states["episode_index"], first_states["frame_index"]):
        if int(e) in earliest:
            assert int(k) == earliest[int(e)]
    assert first["counts"]["offered"] <= every["counts"]["offered"]
    with pytest.raises(FalldataError, match="first-alarm"):
        sample_init(dataset_dir, tmp_path / "bad", predictor_run=run, first_alarm=True, max_per_episode=3)


@pytest.mark.unit
def test_split_by_time_to_impact_bins_and_means():
    from falldata.damage.tables import format_split_table, split_by_time_to_impact

    tti = np.array([0.01, 0.04, 0.10, 0.20, 0.50, np.nan])
    trial = lambda f, diverged=False: {"max_contact_force_n": f, "max_joint_torque_nm": 2 * f,  # noqa: E731
                                       "max_joint_reaction_force_n": 3 * f, "illegal_contact": f > 2,
                                       "diverged": diverged}
    per_controller = {"damping": [trial(1), trial(3), trial(5), trial(7), trial(9), trial(11)],
                      "policy": [trial(2), trial(2, diverged=True), trial(4), trial(6), trial(8), trial(10)]}
    split = split_by_time_to_impact(per_controller, tti)
    assert [row["bin"] for row in split] == ["0-0.05 s", "0.05-0.15 s", "0.15-0.3 s", ">= 0.3 s"]
    assert [row["n_states"] for row in split] == [2, 1, 1, 1]            # NaN (Stage I) in no bin
    first = split[0]["controllers"]
    assert first["damping"]["max_contact_force_n"] == 2.0 and first["damping"]["illegal_contact"] == 0.5
    assert first["policy"]["n_trials"] == 1 and first["policy"]["max_joint_torque_nm"] == 4.0  # diverged left out
    assert split[3]["controllers"]["damping"]["max_joint_reaction_force_n"] == 27.0
    table = format_split_table(split)
    assert table.count("\n") == 2 + 4 * 2 - 1 and "| >= 0.3 s | policy | 1 | 8 | 16 | 24 | 100% |" in table


@pytest.mark.unit
def test_peak_locations_count_the_most_frequent_joint_and_link_per_controller():
    from falldata.damage.tables import format_peak_locations, peak_locations

    trial = lambda joint, link, diverged=False: {"tau_joint": joint, "f_contact_link": link,  # noqa: E731
                                                 "diverged": diverged}
    per_controller = {
        "damping": [trial("waist_pitch", "torso"), trial("waist_pitch", "torso"), trial("hip", "knee"),
                    trial("knee", "knee")],
        "policy": [trial("hip", "shoulder"), trial("hip", "shoulder", diverged=True), trial("waist_roll", "torso")],
    }
    locations = peak_locations(per_controller, top=2)
    assert locations["damping"]["tau_joint"] == [("waist_pitch", 0.5), ("hip", 0.25)]
    assert locations["damping"]["f_contact_link"] == [("knee", 0.5), ("torso", 0.5)]
    assert locations["policy"]["tau_joint"] == [("hip", 0.5), ("waist_roll", 0.5)]   # the diverged trial left out
    table = format_peak_locations(locations)
    assert "| damping | waist_pitch 50%, hip 25% | knee 50%, torso 50% |" in table


@pytest.mark.unit
def test_illegal_part_shares_count_each_part_per_trial():
    from falldata.damage.tables import format_illegal_parts, illegal_part_shares

    trial = lambda parts, diverged=False: {"illegal_parts": parts, "diverged": diverged}  # noqa: E731
    per_controller = {
        "damping": [trial("head,left_hand"), trial("left_hand"), trial(""), trial("right_hand")],
        "policy": [trial(""), trial("head", diverged=True), trial("left_hand")],
    }
    shares = illegal_part_shares(per_controller, ("head", "left_hand", "right_hand"))
    assert shares["damping"] == {"head": 0.25, "left_hand": 0.5, "right_hand": 0.25}
    assert shares["policy"] == {"head": 0.0, "left_hand": 0.5, "right_hand": 0.0}    # the diverged trial left out
    table = format_illegal_parts(shares)
    assert "| method | head | left_hand | right_hand |" in table and "| damping | 25% | 50% | 25% |" in table


def test_restored_stage_two_state_continues_the_recording(trained_small, robot):
    dataset = open_dataset(trained_small[0])
    episodes = dataset.episodes()
    # An episode without system delay: with it, a queued target can change ctrl mid-step.
    rows = [r for r in episodes.iter_rows(named=True)
            if r["fell"] and r["valid"] and "system_delay" not in r["factors"]]
    if not rows:
        pytest.skip("no falling episode without system delay in this small dataset")
    row = rows[0]
    frames = dataset.episode_frames(row["episode_index"], ["physics_state"])
    k = int(row["impact_time_s"] / 0.02) - 10
    model = episode_model(robot, row["factors_json"], k * 0.02)
    data = restore_step(model, frames["physics_state"][k])
    nxt = np.zeros_like(frames["physics_state"][k + 1])
    mujoco.mj_getState(model, data, nxt, PHYSICS_STATE_SPEC)
    # ctrl of step k+1's state is the target applied during step k (no delay mid-step here).
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_CTRL)
    data.ctrl[:] = frames["physics_state"][k + 1][-size:]
    for _ in range(4):
        mujoco.mj_step(model, data)
    mujoco.mj_getState(model, data, nxt, PHYSICS_STATE_SPEC)
    np.testing.assert_array_equal(nxt, frames["physics_state"][k + 1])


def test_eval_damage_rows_and_bad_input(trained_small, robot, tmp_path):
    dataset_dir, run = trained_small
    init = tmp_path / "s2"
    sample_init(dataset_dir, init, predictor_run=run, stage=2, threshold=0.05, max_per_episode=2)
    result = eval_damage(init, ["nominal", "damping"], workers=2, limit=6)
    assert set(result["summaries"]) == {"nominal", "damping"}
    for summary in result["summaries"].values():
        assert summary["n_trials"] == min(6, open_init_states(init).manifest["counts"]["kept"])
        assert summary["max_contact_force_n"]["mean"] > 0          # every trial hits the ground
    assert (init / "eval" / "damage.md").read_text().count("|") > 10
    trials = pl.read_parquet(init / "eval" / "trials.parquet")
    n = result["n_states"]
    assert trials.height == 2 * n and trials["state_index"].to_list() == 2 * list(range(n))
    for name in ("nominal", "damping"):        # the table's means are the trials' means
        rows = trials.filter(pl.col("controller") == name)
        assert rows["max_contact_force_n"].mean() == pytest.approx(
            result["summaries"][name]["max_contact_force_n"]["mean"])
    delta = result["paired"]["damping"]["max_contact_force_n"]          # damping - nominal, state by state
    by = {name: trials.filter(pl.col("controller") == name)["max_contact_force_n"].to_numpy()
          for name in ("nominal", "damping")}
    assert delta["mean"] == pytest.approx(float((by["damping"] - by["nominal"]).mean()))
    assert delta["ci95"][0] <= delta["mean"] <= delta["ci95"][1]
    assert "Paired differences" in (init / "eval" / "damage.md").read_text()
    assert "By time to impact" in (init / "eval" / "damage.md").read_text()
    # Where each trial's peaks were: a joint of the robot, a link of the damage layout.
    layout = DamageLayout.from_robot(robot)
    assert set(trials["tau_joint"]) <= set(robot.joint_names)
    assert set(trials["f_contact_link"]) <= set(layout.link_names)
    assert "Where the peaks are" in (init / "eval" / "damage.md").read_text()
    # Which protected parts touched: the trial's names are parts of the layout, and a trial
    # names a part exactly when it counts an illegal contact.
    for parts, illegal in zip(trials["illegal_parts"], trials["illegal_contact"]):
        assert set(filter(None, parts.split(","))) <= set(layout.part_names) and bool(parts) == illegal
    shares = json.loads((init / "eval" / "damage.json").read_text())["illegal_parts"]
    assert set(shares) == {"nominal", "damping"} and set(shares["damping"]) == set(layout.part_names)
    assert "Which protected parts touched" in (init / "eval" / "damage.md").read_text()
    split = json.loads((init / "eval" / "damage.json").read_text())["by_time_to_impact"]
    assert sum(row["n_states"] for row in split) == n                   # every Stage II state has a bin
    # J in both forms: per trial, in the summaries and in the paired differences.
    assert (trials["max_step_ground_impulse_ns"] > 0).all()
    assert (trials["cumulative_ground_impulse_ns"] > trials["max_step_ground_impulse_ns"]).all()
    for column in ("max_step_ground_impulse_ns", "cumulative_ground_impulse_ns"):
        assert column in result["paired"]["damping"] and column in result["summaries"]["nominal"]
    assert "J_step (N*s) | J_cum (N*s)" in (init / "eval" / "damage.md").read_text()
    scales = open_init_states(init).states()
    assert len(scales["stiffness_scale"]) == len(scales["physics_state"])
    with pytest.raises(FalldataError, match="unknown controller"):
        eval_damage(init, ["bogus"])
    not_onnx = tmp_path / "x.onnx"
    not_onnx.write_bytes(b"junk")
    with pytest.raises(FalldataError, match="not a valid ONNX"):
        eval_damage(init, [str(not_onnx)])
    other = tmp_path / "other_robot"
    shutil.copytree(init, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["robot"]["sha256"] = "0" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="another robot model"):
        eval_damage(other, ["damping"], limit=1)
    state_file = other / manifest["files"][0]["file"]
    state_file.write_bytes(b"garbage")
    manifest["robot"]["sha256"] = open_init_states(init).manifest["robot"]["sha256"]
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="cannot read"):
        eval_damage(other, ["damping"], limit=1)


MISMATCH = json.dumps([{"name": "dynamics_mismatch", "onset_s": 0.5, "planned_onset_s": 0.5, "realized": None,
                         "params": {"stiffness_scale": 0.5, "damping_scale": 2.0, "com_direction_rad": 0.0,
                                    "com_offset_m": 0.1}}])


class _Recording(DefaultPoseController):
    """The default-pose baseline, recording the actuator gains each control step finds."""

    def reset(self, model, data, robot) -> None:
        super().reset(model, data, robot)
        self._ids, self.seen = actuator_ids(robot, model), []

    def targets_and_gains(self, model, data, robot):
        self.seen.append((model.actuator_gainprm[self._ids, 0].copy(), -model.actuator_biasprm[self._ids, 2].copy()))
        return super().targets_and_gains(model, data, robot)


def _mismatch_set(robot, default_q, out):
    """Two standing states of one dynamics-mismatch episode: after its onset (1.0 s) and before it (0.2 s)."""
    model = robot.model
    data = mujoco.MjData(model)
    reset_pose(robot, model, data, default_q, 0.78, 0.0)
    state = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
    mujoco.mj_getState(model, data, state, PHYSICS_STATE_SPEC)
    candidates = [Candidate(state, np.zeros((5, 95)), MISMATCH, {"episode_index": 0, "frame_index": k,
                                                                 "time_s": k * 0.02, "fall_prob": 0.9,
                                                                 "time_to_impact_s": 0.5})
                  for k in (50, 10)]
    write_init_set(out, candidates, robot, 2, {"policy": "ppo"}, {"offered": 2, "kept": 2, "rejected": {}})
    return open_init_states(out)


@pytest.mark.unit
def test_init_rows_carry_the_mismatch_gain_scales(robot, default_q, tmp_path):
    states = _mismatch_set(robot, default_q, tmp_path / "mm").states()
    assert states["stiffness_scale"].tolist() == [0.5, 1.0] and states["damping_scale"].tolist() == [2.0, 1.0]
    assert state_gain_scales(states) == [GainScale(0.5, 2.0), GainScale(1.0, 1.0)]
    older = {k: v for k, v in states.items() if k not in ("stiffness_scale", "damping_scale")}
    assert state_gain_scales(older) == [GainScale(0.5, 2.0), GainScale(1.0, 1.0)]      # derived from factors_json
    assert mismatch_gain_scale("[]", 1.0) == GainScale()


def test_restored_mismatch_state_keeps_its_gain_scale_under_the_controller(robot, default_q, tmp_path):
    init = _mismatch_set(robot, default_q, tmp_path / "mm")
    states = init.states()
    model = episode_model(robot, str(states["factors_json"][0]), float(states["time_s"][0]))
    data = restore_step(model, states["physics_state"][0])
    controller = _Recording()
    rollout_protective_episode(robot, model, data, controller, n_steps=3, gain_scale=state_gain_scales(states)[0])
    kp, kd = nominal_gains(robot)                        # the default-pose controller's own gains
    for seen_kp, seen_kd in controller.seen[1:]:
        np.testing.assert_allclose(seen_kp, 0.5 * kp, rtol=1e-12)
        np.testing.assert_allclose(seen_kd, 2.0 * kd, rtol=1e-12)
    # eval-damage reads the scales from the rows: setting them to 1 changes the trial.
    scaled = eval_damage(init.root, ["default-pose"], workers=1, limit=1, out_dir=tmp_path / "e1")
    states_file = init.root / init.manifest["files"][0]["file"]
    pl.read_parquet(states_file).with_columns(
        pl.lit(1.0).alias("stiffness_scale"), pl.lit(1.0).alias("damping_scale")).write_parquet(states_file)
    unscaled = eval_damage(init.root, ["default-pose"], workers=1, limit=1, out_dir=tmp_path / "e2")
    a, b = (r["summaries"]["default-pose"]["max_joint_torque_nm"]["mean"] for r in (scaled, unscaled))
    assert a != pytest.approx(b, rel=1e-3)


@pytest.mark.unit
def test_state_that_does_not_restore_is_refused(robot):
    with pytest.raises(FalldataError, match="does not restore"):
        restore_step(robot.model, np.zeros(10))
    bad = np.zeros(mujoco.mj_stateSize(robot.model, PHYSICS_STATE_SPEC))
    bad[3] = np.nan
    with pytest.raises(FalldataError, match="does not restore"):
        restore_step(robot.model, bad)
