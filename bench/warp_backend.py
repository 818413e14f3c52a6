"""The MuJoCo Warp backend's protective env next to the CPU engine, on the same falling states.

    python bench/warp_backend.py [--cpu-envs 64] [--warp-envs 8 1024 8192] [--steps 40] [--device cuda:0]

From Stage I falling states (policy.init_sets.stage_one_pool on the Stage II G1 model), one
run prints for each engine:
  - the protective env (FallEnv / WarpFallEnv: resets, observations, rewards, the lot) in env
    steps/s (one 50 Hz control step of one env) and sim steps/s (x4 physics steps);
  - for Warp, the bare engine too (WarpEngine.step on the same worlds: physics, contact forces
    and the substep copies, nothing on the host), the limit the env is measured against;
and the ratio of each to the CPU env measured in this run. With --generate N, generation too:
N episode specs (seed 0, up to 3 factors, heightfield foot trips left out: those run on the CPU
simulator under --backend warp) on the CPU FallSimulator (16 envs, one process) and on
WarpFallSimulator, in env steps/s (control steps of the walking policy) and episodes/s. The first Warp step of each world
count (kernel compile or CUDA graph capture) is outside the timers. On a machine without CUDA,
Warp runs on its CPU device: a correctness path, not a fast one; GPU figures need a GPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.protect.controllers import default_joint_pos  # noqa: E402
from falldata.sim.warp_engine import WarpConfig, default_device, import_warp  # noqa: E402
from policy.config import EnvConfig  # noqa: E402
from policy.env import FallEnv  # noqa: E402
from policy.init_sets import stage_one_pool  # noqa: E402
from policy.scene import stage_robot  # noqa: E402
from policy.warp_env import WarpFallEnv  # noqa: E402


def time_env(env, steps: int, seed: int = 0) -> float:
    """Env steps/s of `steps` control steps of random actions (after one untimed step)."""
    generator = torch.Generator().manual_seed(seed)
    actions = [torch.randn(env.num_envs, env.num_actions, generator=generator) * 0.3 for _ in range(steps + 1)]
    env.step(actions[0].to(env.device))
    start = time.perf_counter()
    for a in actions[1:]:
        env.step(a.to(env.device))
    return steps * env.num_envs / (time.perf_counter() - start)


def time_engine(engine, steps: int) -> float:
    """Sim steps/s of bare WarpEngine.step (after one untimed step), synchronised at the end."""
    wp, _ = import_warp()
    engine.step()
    wp.synchronize_device(engine.device)
    start = time.perf_counter()
    for _ in range(steps):
        engine.step()
    wp.synchronize_device(engine.device)
    return steps * engine.nworld * engine.substeps / (time.perf_counter() - start)


def time_generation(episodes: int, worlds: int, device: str, cpu_env_rate: float) -> list:
    """Rows for generation of the same specs on the CPU FallSimulator and on WarpFallSimulator."""
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim.config import GenerateConfig
    from falldata.sim.episode import sample_episode
    from falldata.sim.factors.cooccurrence import load_table
    from falldata.sim.robot import build_robot
    from falldata.sim.simulator import FallSimulator
    from falldata.sim.warp_simulator import WarpFallSimulator, warp_specs_and_cpu_specs

    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    table = load_table(None)
    config = GenerateConfig(factor_table=table.to_json(), training_noise=dict(policy.contract.training_noise))
    specs, i = [], 0
    while len(specs) < episodes:
        specs += warp_specs_and_cpu_specs([sample_episode(config, table, policy.contract.command_ranges, i)])[0]
        i += 1
    rows = []
    for label, sim in (("CPU FallSimulator generation, 16 envs", FallSimulator(robot, policy, config, 16)),
                       (f"Warp WarpFallSimulator generation, {worlds} worlds",
                        WarpFallSimulator(robot, policy, config, worlds, warp=WarpConfig(device=device)))):
        sim.run(specs[:2])                                             # compile / warm up, untimed
        start = time.perf_counter()
        results = sim.run(specs)
        wall = time.perf_counter() - start
        steps = sum(r.length for r in results)
        rows.append((f"{label} ({episodes} episodes, {episodes / wall:.2f} episodes/s)", steps / wall, steps / wall * 4))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cpu-envs", type=int, default=64)
    parser.add_argument("--warp-envs", type=int, nargs="+", default=None,
                        help="world counts (default: 8 on Warp's CPU device, 1024 4096 8192 on a GPU)")
    parser.add_argument("--steps", type=int, default=40, help="timed control steps per measurement")
    parser.add_argument("--states", type=int, default=256, help="Stage I falling states in the pool")
    parser.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    parser.add_argument("--generate", type=int, default=0, help="also time generation of N episodes on both engines")
    parser.add_argument("--gen-worlds", type=int, default=None, help="Warp worlds for --generate (default: N)")
    args = parser.parse_args()

    wp, mjw = import_warp()
    device = args.device or default_device()
    name = wp.get_device(device).name if device != "cpu" else "Warp CPU device"
    robot = stage_robot(2)
    pool = stage_one_pool(robot, args.states, 0, default_joint_pos(robot))
    print(f"{len(pool)} falling states, Stage II G1; MuJoCo Warp {mjw.__version__} on {device} ({name})")

    rows = []
    for threads in (1, 2):
        env = FallEnv(EnvConfig(stage=2, num_envs=args.cpu_envs, threads=threads), pool, robot)
        rate = time_env(env, args.steps)
        env.close()
        rows.append((f"CPU FallEnv, {args.cpu_envs} envs, {threads} thread(s)", rate, rate * 4))
    cpu_rate = rows[0][1]
    counts = args.warp_envs or ([8] if device == "cpu" else [1024, 4096, 8192])
    for n in counts:
        env = WarpFallEnv(EnvConfig(stage=2, num_envs=n, threads=1), pool, robot, WarpConfig(device=device))
        rows.append((f"Warp WarpFallEnv, {n} worlds", time_env(env, args.steps), None))
        rows[-1] = (rows[-1][0], rows[-1][1], rows[-1][1] * 4)
        rows.append((f"Warp bare engine step, {n} worlds", None, time_engine(env.engine, args.steps)))
        del env
    if args.generate:
        rows += time_generation(args.generate, args.gen_worlds or args.generate, device, cpu_rate)
    print("\n| workload | env steps/s | sim steps/s | env steps vs CPU (1 thread) |")
    print("|---|---|---|---|")
    for label, env_rate, sim_rate in rows:
        ratio = f"{env_rate / cpu_rate:.2f}x" if env_rate is not None else "-"
        print(f"| {label} | {env_rate:,.0f} | {sim_rate:,.0f} | {ratio} |" if env_rate is not None
              else f"| {label} | - | {sim_rate:,.0f} | - |")
    if device == "cpu":
        print("\nWarp ran on its CPU device (no CUDA here): the GPU figures are not measured by this run.")


if __name__ == "__main__":
    main()
