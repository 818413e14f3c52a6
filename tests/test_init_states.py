"""Stage I/II initial states, their validity filter, and eval-damage over them."""

from __future__ import annotations

import json
import shutil

import mujoco
import numpy as np
import polars as pl
import pytest

from falldata.damage import adjacent_bodies
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.eval_damage import eval_damage
from falldata.features import PHYSICS_STATE_SPEC
from falldata.init_states import (
    REJECT_PENETRATION, REJECT_SELF_COLLISION, ValidityConfig, open_init_states, rejection_reason, sample_init,
)
from falldata.replay import episode_model, restore_step
from falldata.simulator import reset_pose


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


def test_eval_damage_rows_and_bad_input(trained_small, tmp_path):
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


def test_state_that_does_not_restore_is_refused(robot):
    with pytest.raises(FalldataError, match="does not restore"):
        restore_step(robot.model, np.zeros(10))
    bad = np.zeros(mujoco.mj_stateSize(robot.model, PHYSICS_STATE_SPEC))
    bad[3] = np.nan
    with pytest.raises(FalldataError, match="does not restore"):
        restore_step(robot.model, bad)
