"""The MuJoCo Warp backend (falldata.sim.warp_engine, policy.warp_env) against the CPU path.

Runs on Warp's CPU device, so it needs no GPU; skipped when the `gpu` extra is not installed.
Every test steps the same Stage II G1 model, so Warp compiles its kernels once (~2 min on 2
cores the first time, then cached in KERNEL_CACHE_DIR). Tolerances are float32's: MuJoCo Warp
computes in float32, the CPU path in float64.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
import torch

pytest.importorskip("mujoco_warp", reason="the gpu extra is not installed (pip install 'falldata[gpu]')")

from falldata.errors import FalldataError  # noqa: E402
from falldata.protect.controllers import default_joint_pos  # noqa: E402
from falldata.sim.factors.foot_trip import apply_trip_geometry  # noqa: E402
from falldata.sim.robot import SUBSTEPS  # noqa: E402
from falldata.sim.warp_engine import WarpConfig, WarpEngine  # noqa: E402
from falldata.sim.warp_simulator import WARP_SIM_FIELDS, trip_box_model  # noqa: E402
from policy.config import EnvConfig, PPOConfig  # noqa: E402
from policy.env import FallEnv  # noqa: E402
from policy.init_sets import stage_one_pool  # noqa: E402
from policy.scene import stage_robot  # noqa: E402
from policy.warp_env import WarpFallEnv  # noqa: E402

CPU_DEVICE = WarpConfig(device="cpu")


@pytest.fixture(scope="module")
def g1():
    return stage_robot(2)


def standing(g1, height_m: float) -> mujoco.MjData:
    """The default pose at pelvis height `height_m`, at rest, PD targets at the default."""
    model = g1.model
    data = mujoco.MjData(model)
    data.qpos[2] = height_m
    data.qpos[3] = 1.0
    data.qpos[g1.qpos_adr] = default_joint_pos(g1)
    data.ctrl[:] = default_joint_pos(g1)
    mujoco.mj_forward(model, data)
    return data


def run_cpu(model, data, ctrl, control_steps):
    """qpos after each control step of SUBSTEPS mj_steps with `ctrl` held."""
    data = copy.copy(data)
    data.ctrl[:] = ctrl
    out = []
    for _ in range(control_steps):
        for _ in range(SUBSTEPS):
            mujoco.mj_step(model, data)
        out.append(data.qpos.copy())
    return np.array(out)


def test_worlds_in_flight_follow_the_cpu_engine_and_each_keeps_its_own_gains(g1):
    """3 worlds held 0.6 m above the floor for 48 sim steps (no contact), each with other PD
    targets and world 2 with halved stiffness: each follows MuJoCo's CPU step of the same model
    within float32 error, and world 2's edit acts in world 2 only."""
    model = g1.model
    start = standing(g1, 1.4)
    rng = np.random.default_rng(0)
    ctrl = default_joint_pos(g1) + rng.uniform(-0.3, 0.3, (3, model.nu))
    soft = copy.deepcopy(model)
    soft.actuator_gainprm[:, 0] *= 0.5
    soft.actuator_biasprm[:, 1] *= 0.5
    engine = WarpEngine(model, 3, ("actuator_gainprm", "actuator_biasprm"), CPU_DEVICE)
    engine.set_world_model([2], [soft])
    engine.set_state([0, 1, 2], np.tile(start.qpos, (3, 1)), np.tile(start.qvel, (3, 1)))
    engine.ctrl[:] = torch.as_tensor(ctrl, dtype=engine.ctrl.dtype)
    steps = 12
    warp_q = []
    for _ in range(steps):
        record = engine.step()
        assert int(record.ncontact.max()) == 0                       # still in the air
        warp_q.append(engine.qpos.numpy().astype(np.float64))
    warp_q = np.array(warp_q)                                         # [steps, 3, nq]
    for world, world_model in ((0, model), (1, model), (2, soft)):
        cpu_q = run_cpu(world_model, start, ctrl[world], steps)
        joints = g1.qpos_adr
        moved = np.abs(cpu_q[-1, joints] - start.qpos[joints]).max()
        assert moved > 0.05                                          # the PD really moved the joints
        assert np.abs(warp_q[:, world, joints] - cpu_q[:, joints]).max() < 2e-3
        assert np.abs(warp_q[:, world, 2] - cpu_q[:, 2]).max() < 1e-4    # free fall of the pelvis
    # The halved gains show: world 2 is far from the pristine model's trajectory with its targets.
    pristine_2 = run_cpu(model, start, ctrl[2], steps)
    assert np.abs(warp_q[-1, 2, g1.qpos_adr] - pristine_2[-1, g1.qpos_adr]).max() > 1e-2


def test_a_dropped_robot_lands_with_the_cpu_contact_force_and_then_carries_its_weight(g1):
    """The G1 dropped 5 cm onto its feet: the peak total ground force of the landing and the
    resting force after 0.5 s agree with the CPU engine's, and the resting force is m * g."""
    model = g1.model
    start = standing(g1, 0.80)
    engine = WarpEngine(model, 2, (), CPU_DEVICE)
    engine.set_state([0, 1], np.tile(start.qpos, (2, 1)), np.tile(start.qvel, (2, 1)))
    engine.ctrl[:] = torch.as_tensor(start.ctrl, dtype=engine.ctrl.dtype)
    floor = 0
    warp_total = []
    for _ in range(25):
        record = engine.step()
        for s in range(SUBSTEPS):
            k = int(record.ncontact[s])
            local = record.contact_force[s, :k, :3].numpy().astype(np.float64)
            frame = record.contact_frame[s, :k].numpy().astype(np.float64).reshape(k, 3, 3)
            world = record.contact_world[s, :k].numpy()
            on_floor = (record.contact_geom[s, :k].numpy() == floor).any(axis=1) & (world == 0)
            warp_total.append(np.einsum("ki,kij->kj", local[on_floor], frame[on_floor]).sum(axis=0)[2])
    data = copy.copy(start)
    cpu_total = []
    force = np.zeros(6)
    for _ in range(25 * SUBSTEPS):
        mujoco.mj_step(model, data)
        total = 0.0
        for i in range(data.ncon):
            mujoco.mj_contactForce(model, data, i, force)
            frame = data.contact.frame[i].reshape(3, 3)
            total += (force[:3] @ frame)[2]
        cpu_total.append(total)
    weight = mujoco.mj_getTotalmass(model) * -model.opt.gravity[2]
    warp_total, cpu_total = np.abs(warp_total), np.abs(cpu_total)
    assert cpu_total.max() > 1.5 * weight                               # a real impact
    assert warp_total.max() == pytest.approx(cpu_total.max(), rel=0.10)
    assert np.mean(warp_total[-8:]) == pytest.approx(weight, rel=0.05)
    assert np.mean(cpu_total[-8:]) == pytest.approx(weight, rel=0.05)


def test_a_trip_box_placed_in_one_world_is_hit_in_that_world_only(g1):
    """Both worlds walk the robot (pushed at 1.5 m/s) towards x = 0.3 m; only world 1 has the
    trip box there. MuJoCo Warp poses world-body geoms once, so the engine must move the box's
    geom_xpos / geom_xmat itself: world 1 touches it and is slowed, world 0 passes through."""
    model = trip_box_model(g1)
    engine = WarpEngine(model, 2, WARP_SIM_FIELDS, CPU_DEVICE, SUBSTEPS, ctrl_per_substep=True)
    placed = copy.deepcopy(model)
    apply_trip_geometry(g1, placed, {"boxes": [{"pos": [0.3, 0.0, 0.15], "half_size": [0.1, 0.3, 0.15],
                                                "quat": [1.0, 0.0, 0.0, 0.0]}]})
    engine.set_world_model([1], [{f: getattr(placed, f) for f in WARP_SIM_FIELDS}])
    start = standing(g1, 0.79)
    qvel = start.qvel.copy()
    qvel[0] = 1.5
    engine.set_state([0, 1], np.tile(start.qpos, (2, 1)), np.tile(qvel, (2, 1)))
    engine.ctrl_substeps[:] = torch.as_tensor(np.tile(start.ctrl, (SUBSTEPS, 2, 1)), dtype=engine.ctrl_substeps.dtype)
    box = int(g1.obstacle_geom_ids[0])
    touched = np.zeros(2, dtype=bool)
    for _ in range(20):
        record = engine.step()
        for s in range(SUBSTEPS):
            k = int(record.ncontact[s])
            on_box = (record.contact_geom[s, :k].numpy() == box).any(axis=1)
            touched[np.unique(record.contact_world[s, :k].numpy()[on_box])] = True
    assert touched.tolist() == [False, True]
    x = engine.qpos[:, 0].numpy()
    assert x[0] - x[1] > 0.03                                           # the box held world 1 back


def test_a_contact_buffer_overflow_raises_instead_of_dropping_contacts(g1):
    start = standing(g1, 0.78)                                          # feet on the floor
    engine = WarpEngine(g1.model, 2, (), WarpConfig(device="cpu", nconmax_per_world=1))
    engine.set_state([0, 1], np.tile(start.qpos, (2, 1)), np.tile(start.qvel, (2, 1)))
    with pytest.raises(FalldataError, match="overflow"):
        engine.step()


def test_a_world_scene_the_engine_cannot_hold_is_refused(g1):
    engine = WarpEngine(g1.model, 2, ("geom_pos",), CPU_DEVICE)
    other = copy.deepcopy(g1.model)
    other.hfield_data[:] += 0.5                                        # a heightfield of its own
    with pytest.raises(FalldataError, match="hfield_data"):
        engine.set_world_model([1], [other])
    with pytest.raises(FalldataError, match="shared by all worlds"):
        WarpEngine(g1.model, 2, ("geom_contype",), CPU_DEVICE)


@pytest.fixture(scope="module")
def falling_pool(g1):
    return stage_one_pool(g1, 8, 0, default_joint_pos(g1))


def test_the_warp_env_gives_the_cpu_envs_rewards_and_observations(g1, falling_pool):
    """Same init states, randomisation and actions: per-step rewards, peak contact forces and
    observations of WarpFallEnv follow FallEnv's (falling states, so contacts and impacts)."""
    config = EnvConfig(stage=2, num_envs=4, threads=1, seed=3)
    warp_env = WarpFallEnv(config, falling_pool, g1, CPU_DEVICE)
    cpu_env = FallEnv(config, falling_pool, g1)
    np.testing.assert_array_equal(warp_env.init_index, cpu_env.init_index)
    generator = torch.Generator().manual_seed(0)
    warp_rewards, cpu_rewards = [], []
    for _ in range(10):
        actions = torch.randn(4, warp_env.num_actions, generator=generator) * 0.3
        obs_w, rew_w, _, _ = warp_env.step(actions)
        obs_c, rew_c, _, _ = cpu_env.step(actions)
        warp_rewards.append(rew_w.numpy())
        cpu_rewards.append(rew_c.numpy())
        np.testing.assert_allclose(obs_w["critic"].numpy(), obs_c["critic"].numpy(), atol=2e-2)
    warp_rewards, cpu_rewards = np.array(warp_rewards), np.array(cpu_rewards)
    assert cpu_env.episode_peak_force.max() > 200.0                      # the falls hit the ground
    np.testing.assert_allclose(warp_env.episode_peak_force, cpu_env.episode_peak_force, rtol=0.05, atol=5.0)
    np.testing.assert_allclose(warp_rewards, cpu_rewards, rtol=0.05, atol=1e-2)


def test_one_ppo_iteration_on_the_warp_env_trains_and_exports(g1, falling_pool, tmp_path):
    from rsl_rl.runners import OnPolicyRunner

    from policy.export import export_actor

    config = EnvConfig(stage=2, num_envs=4, threads=1, episode_steps=6)
    env = WarpFallEnv(config, falling_pool, g1, CPU_DEVICE)
    runner = OnPolicyRunner(env, PPOConfig(num_mini_batches=1).train_cfg(config.episode_steps, run_name="warp"),
                            log_dir=str(tmp_path), device=env.device)
    before = [p.detach().clone() for p in runner.alg.get_policy().parameters()]
    runner.learn(1)
    after = list(runner.alg.get_policy().parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    onnx_path = export_actor(runner.alg.get_policy(), env, tmp_path / "policy.onnx")
    assert onnx_path.stat().st_size > 10_000


def test_train_policy_refuses_worker_processes_on_the_warp_backend(tmp_path):
    from policy.train import train_policy

    with pytest.raises(FalldataError, match="one process"):
        train_policy(tmp_path, stage=1, workers=2, env_config=EnvConfig(backend="warp"))


def test_generate_on_warp_gives_the_cpu_datasets_falls(tmp_path):
    """The same 12 episodes (seed 0, up to 3 factors) generated on both engines: a complete,
    valid dataset, the same outcome for at least 10 of them (float32 and other collision code
    make a borderline episode go either way) and, where both fell, the same impact time within
    20 ms for most; heightfield trips ran on the CPU simulator, so theirs are identical."""
    import json

    import polars as pl

    from falldata.generate import generate_dataset

    def episodes(path):
        files = sorted((path / "meta" / "episodes").rglob("*.parquet"))
        return pl.concat([pl.read_parquet(f) for f in files]).sort("episode_index")

    cpu_dir, warp_dir = tmp_path / "cpu", tmp_path / "warp"
    generate_dataset(cpu_dir, episodes=12, workers=1, progress=False)
    summary = generate_dataset(warp_dir, episodes=12, progress=False, backend="warp", warp_worlds=6)
    assert summary.episodes == 12 and summary.invalid == 0
    cpu, warp = episodes(cpu_dir), episodes(warp_dir)
    same = (cpu["outcome"] == warp["outcome"]).to_numpy()
    assert same.sum() >= 10
    both = (cpu["fell"] & warp["fell"]).to_numpy()
    assert both.sum() >= 3
    close = np.abs(cpu["impact_time_s"].to_numpy()[both] - warp["impact_time_s"].to_numpy()[both]) <= 0.02
    assert close.mean() >= 0.75
    for row_cpu, row_warp in zip(cpu.iter_rows(named=True), warp.iter_rows(named=True)):
        trips = [f for f in json.loads(row_cpu["factors_json"]) if f["name"] == "foot_trip"]
        if trips and trips[0]["params"]["kind"] == "heightfield":
            assert row_warp["length"] == row_cpu["length"] and row_warp["impact_time_s"] == row_cpu["impact_time_s"]
    meta = json.loads((warp_dir / "meta" / "falldata.json").read_text())
    assert meta["config"]["backend"] == "warp"
