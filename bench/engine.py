"""MuJoCo stepping limits and every falldata workload, side by side on the same recorded states.

    python bench/engine.py [--episodes N] [--envs E] [--trials T] [--predictor RUN]

On the states a real generation run recorded (N episodes simulated by `FallSimulator`, each
control step's `physics_state`), one run prints:

(a) serial: a Python loop of `mujoco.mj_step` per env and substep (state restored with
    mj_setState, the recorded ctrl held over 4 substeps): what every workload is built on;
(b) `mujoco.batch.Batch(nsim=E)`, `step(nstep=4)` per control step, on nthread 1 and 2:
    the bare limit of batch stepping (all E envs' rows set from the recording first);
(c) the same batch stepped one substep per call with the bound `sensordata` and `cfrc_int`
    read after each, which the simulator needs for its per-substep peaks and contact check;
(d) the cost of mirroring a simulation back into an MjData for Python-side logic:
    `get_data` (the whole MjData, derived fields included) vs copying the state row alone;
(e) the workloads, each in one process, as sim steps/s (x4 per control step) with the ratio
    to (b) at nthread 1 and its own unit: the generation pipeline (the run that recorded the
    states), and from T falling states (the falls' last 0.3 s before impact, as Stage II init
    states): eval-damage trials (rollout_protective_episodes under damping and the shipped
    protective policy), the protective-policy env (FallEnv, 64 envs: every env on serial mj_step, then on
    mujoco.batch with nthread 1 and 2; best of 3 runs of 120 steps) and, with --predictor, the whole
    `simulate --protect` verb under the shipped policy (twins, protected run, switch states,
    damage) with every protected episode re-simulated and with only the engaged ones, each
    next to the issue-13 figure it replaces;
(f) T envs stepped in turn on one shared model vs one model copy each: what per-env model
    copies (factor edits, domain randomisation) cost MuJoCo's step in the caches.

Only the stepping is timed in (a)-(c); state setting is outside the timers. Every batch
result is checked against (a): qpos, sensordata and cfrc_int identical to the last bit.
Ratios are to numbers measured in this run; absolute rates move with the machine's load.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.contracts.protective import (  # noqa: E402
    PROTECTIVE_ACTION_DIM, PROTECTIVE_EPISODE_STEPS, PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY,
)
from falldata.contracts.walking import CONTROL_DT_S, NominalPolicy  # noqa: E402
from falldata.protect.controllers import make_controller  # noqa: E402
from falldata.protect.eval_damage import TRIALS_PER_TASK  # noqa: E402
from falldata.protect.rollout import ProtectiveTrial, rollout_protective_episodes  # noqa: E402
from falldata.sim.columns import PHYSICS_STATE_SPEC  # noqa: E402
from falldata.sim.config import GenerateConfig  # noqa: E402
from falldata.sim.episode import sample_episode  # noqa: E402
from falldata.sim.factors.cooccurrence import load_table  # noqa: E402
from falldata.sim.pd import actuator_ids, apply_pd_command  # noqa: E402
from falldata.sim.restore import MODEL_EDITING_FACTORS, restore_step  # noqa: E402
from falldata.sim.robot import SUBSTEPS, build_robot  # noqa: E402
from falldata.sim.simulator import FallSimulator  # noqa: E402
from policy.config import EnvConfig  # noqa: E402
from policy.env import FallEnv  # noqa: E402
from policy.init_sets import InitPool  # noqa: E402
from policy.scene import stage_robot  # noqa: E402

INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


def pristine_specs(policy, n_episodes: int) -> list:
    """Episode specs of a default run whose factors leave the model alone (the batch here
    steps one shared model, so episodes whose factors edit the model are left out)."""
    config = GenerateConfig(seed=3)
    table = load_table()
    specs = [sample_episode(config, table, policy.contract.command_ranges, i) for i in range(n_episodes)]
    return [s for s in specs if not {d.name for d in s.factors} & set(MODEL_EDITING_FACTORS)]


#: Protective workloads start from the recorded falls' last steps before impact (as Stage II
#: init states do): the control steps from this long before impact up to it.
FALLING_WINDOW_S = 0.3


def recorded_steps(robot, policy, specs: list, envs: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Physics states of a real generation run ([steps, 136], all valid episodes' steps), the
    falls' states within FALLING_WINDOW_S before impact, and the run's seconds (the simulator
    is built outside the timer, as a worker builds it once)."""
    simulator = FallSimulator(robot, policy, GenerateConfig(seed=3), envs)
    began = time.perf_counter()
    results = simulator.run(specs)
    seconds = time.perf_counter() - began
    falling = []
    for r in results:
        if r.valid and r.fell:
            impact = int(r.impact_time_s / CONTROL_DT_S)
            falling.append(r.frames["physics_state"][max(0, impact - int(FALLING_WINDOW_S / CONTROL_DT_S)): impact])
    if not falling:
        raise SystemExit("no falls among the recorded episodes: give more --episodes")
    return np.concatenate([r.frames["physics_state"] for r in results if r.valid]), np.concatenate(falling), seconds


def as_rows(model, states: np.ndarray) -> np.ndarray:
    """The recorded states in the batch's row layout (mjSTATE_INTEGRATION)."""
    data = mujoco.MjData(model)
    rows = np.zeros((len(states), mujoco.mj_stateSize(model, INTEGRATION)))
    for k, state in enumerate(states):
        mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
        mujoco.mj_getState(model, data, rows[k], INTEGRATION)
    return rows


def serial(model, rows: np.ndarray, envs: int):
    """(seconds, final qpos/sensordata/cfrc_int per env) stepping rows in groups of `envs`."""
    datas = [mujoco.MjData(model) for _ in range(envs)]
    seconds = 0.0
    for start in range(0, len(rows) - envs + 1, envs):
        for d, row in zip(datas, rows[start: start + envs]):
            mujoco.mj_setState(model, d, row, INTEGRATION)
        began = time.perf_counter()
        for d in datas:
            for _ in range(SUBSTEPS):
                mujoco.mj_step(model, d)
        seconds += time.perf_counter() - began
    return seconds, [(d.qpos.copy(), d.sensordata.copy(), d.cfrc_int.copy()) for d in datas]


def batched(model, rows: np.ndarray, envs: int, nthread: int, per_substep: bool):
    engine = mujoco.batch.Batch(model, envs, nthread=nthread, persistent=True)
    qpos, sensordata, cfrc = engine.bind("qpos"), engine.bind("sensordata"), engine.bind("cfrc_int")
    sensor_buf = np.zeros((envs, SUBSTEPS, model.nsensordata))
    cfrc_buf = np.zeros((envs, SUBSTEPS, model.nbody, 6))
    seconds = 0.0
    for start in range(0, len(rows) - envs + 1, envs):
        engine.state[:] = rows[start: start + envs]
        began = time.perf_counter()
        if per_substep:
            for s in range(SUBSTEPS):
                engine.step(nstep=1)
                sensor_buf[:, s] = sensordata
                cfrc_buf[:, s] = cfrc
        else:
            engine.step(nstep=SUBSTEPS)
        seconds += time.perf_counter() - began
    return seconds, [(qpos[i].copy(), sensordata[i].copy(), cfrc[i].copy()) for i in range(envs)], engine


#: Issue 13's figures of the paths these workloads replaced (2-core machine, 2026-12-16).
BEFORE = {
    "eval-damage": "issue 13: ~8 trials/s on 2 cores",
    "protective env": "issue 13: ~1,290 env steps/s (README, training)",
    "closed loop": "issue 13: one env at a time, 200 episodes of simulate --protect in 63 s",
}
SHIPPED_POLICY = str(Path(__file__).resolve().parents[1] / "policy" / "pretrained" / "policy.onnx")


def _row(label: str, sim_steps_per_s: float, limit: float, unit: str, before: str) -> None:
    print(f"{label:<33} {sim_steps_per_s:>9,.0f} sim steps/s   {sim_steps_per_s / limit:.2f}x of (b)  "
          f"{unit}   [{before}]")


def held_pose_rate(robot, states: np.ndarray, n_sim_steps: int) -> float:
    """Sim steps/s of bare mj_step from each state with damping's command held (kp ~ 0, kd = 10,
    target = q at the start): the stepping a protective workload does, without its Python."""
    seconds = 0.0
    ids = actuator_ids(robot, robot.model)
    for state in states:
        model = copy.deepcopy(robot.model)
        data = restore_step(model, state)
        controller = make_controller("damping")
        controller.reset(model, data, robot)
        apply_pd_command(model, data, ids, controller.targets_and_gains(model, data, robot))
        began = time.perf_counter()
        for _ in range(n_sim_steps):
            mujoco.mj_step(model, data)
        seconds += time.perf_counter() - began
    return len(states) * n_sim_steps / seconds


def round_robin_rate(robot, states: np.ndarray, shared: bool, n_control_steps: int = 40) -> float:
    """Sim steps/s of mj_step over len(states) envs in turn, 4 substeps each per control step
    (as the protective env and lockstep trials step), on one shared model or on one model
    copy per env (what per-env factor edits and domain randomisation need today)."""
    models = [robot.model] * len(states) if shared else [copy.deepcopy(robot.model) for _ in states]
    datas = [restore_step(m, s) for m, s in zip(models, states)]
    began = time.perf_counter()
    for _ in range(n_control_steps):
        for m, d in zip(models, datas):
            for _ in range(SUBSTEPS):
                mujoco.mj_step(m, d)
    return len(states) * n_control_steps * SUBSTEPS / (time.perf_counter() - began)


def eval_damage_rate(robot, picks: np.ndarray) -> tuple[float, float]:
    """(trials/s, sim steps/s) of rollout_protective_episodes from the `picks` states, under
    damping and the shipped policy, TRIALS_PER_TASK at a time on one base model and one reused
    batch, as an eval-damage worker runs them (models, data and the batch made outside the timer)."""
    from mujoco.batch import Batch

    n_trials = len(picks)
    base = copy.deepcopy(robot.model)
    batch = Batch(base, TRIALS_PER_TASK, nthread=1, persistent=True)
    seconds, trials, sim_steps = 0.0, 0, 0
    for name in ("damping", SHIPPED_POLICY):
        controllers = [make_controller(name) for _ in range(TRIALS_PER_TASK)]
        for start in range(0, n_trials, TRIALS_PER_TASK):
            group = [ProtectiveTrial(base, restore_step(base, state), controller)
                     for state, controller in zip(picks[start: start + TRIALS_PER_TASK], controllers)]
            began = time.perf_counter()
            metrics = rollout_protective_episodes(robot, group, batch=batch)
            seconds += time.perf_counter() - began
            trials += len(metrics)
            sim_steps += sum(m.n_sim_steps for m in metrics)
    return trials / seconds, sim_steps / seconds


def env_rate(states: np.ndarray, threads: int, serial: bool = False, n_steps: int = 120, repeats: int = 3) -> float:
    """Env steps/s of the protective-policy env (stage 2, 64 envs) from the given states, the best
    of `repeats` runs of `n_steps` (3 episodes of 40 steps, resets included); `serial`: every env
    on MuJoCo's serial mj_step (the engine a terrain-trip env uses) instead of mujoco.batch."""
    robot = stage_robot(2)
    n = len(states)
    pool = InitPool(states, np.zeros((n, PROTECTIVE_HISTORY, PROTECTIVE_FRAME_DIM)), ["[]"] * n,
                    np.zeros(n), np.full(n, -1))
    env = FallEnv(EnvConfig(stage=2, num_envs=64, threads=threads), pool, robot)
    generator = torch.Generator().manual_seed(0)
    actions = [torch.randn(64, PROTECTIVE_ACTION_DIM, generator=generator) * 0.5 for _ in range(n_steps)]
    best = np.inf
    for _ in range(repeats):
        env.reset()
        env.on_batch[:] = not serial
        began = time.perf_counter()
        for action in actions:
            env.step(action)
            if serial:
                env.on_batch[:] = False             # a reset puts the env back on the batch
        best = min(best, time.perf_counter() - began)
    env.close()
    return n_steps * 64 / best


def closed_loop_rates(predictor_run: str, episodes: int, workers: int) -> dict[bool, tuple[float, dict[str, float]]]:
    """The whole `simulate --protect` verb under the shipped policy on `episodes` episodes, with
    the protected run re-simulating every episode (`reuse_twins=False`, the path before) and only
    the engaged ones (the default): {reuse_twins: (episodes/s, seconds per phase)}."""
    import tempfile

    from falldata.protect.closed_loop import simulate_protect

    rates = {}
    for reuse in (False, True):
        marks: list[tuple[str, float]] = []
        with tempfile.TemporaryDirectory() as tmp:
            began = time.perf_counter()
            simulate_protect(Path(tmp) / "run", predictor_run, SHIPPED_POLICY, episodes=episodes, seed=3,
                             workers=workers, reuse_twins=reuse,
                             log=lambda line: marks.append((line.split("] ")[-1], time.perf_counter())))
            seconds = time.perf_counter() - began
        ends = [t for _, t in marks[1:]] + [began + seconds]
        rates[reuse] = (episodes / seconds, {name: end - t for (name, t), end in zip(marks, ends)
                                             if name.startswith(("unprotected", "protected", "switch", "damage"))})
    return rates


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=32, help="episodes simulated to record states (default 32)")
    parser.add_argument("--envs", type=int, default=16, help="simulations per batch (default 16)")
    parser.add_argument("--trials", type=int, default=64, help="eval-damage trials per controller (default 64)")
    parser.add_argument("--predictor", type=str, default=None,
                        help="predictor run directory for the closed loop (e.g. demo_out/predictor); omitted: skipped")
    parser.add_argument("--closed-loop-episodes", type=int, default=200,
                        help="episodes of the closed-loop runs (default 200, the issue's figure)")
    parser.add_argument("--closed-loop-workers", type=int, default=2, help="their worker processes (default 2)")
    args = parser.parse_args(argv)
    load = os.getloadavg()[0]
    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    model = robot.model
    specs = pristine_specs(policy, args.episodes)
    states, falling, generate_s = recorded_steps(robot, policy, specs, args.envs)
    rows = as_rows(model, states)
    n_steps = (len(rows) // args.envs) * args.envs * SUBSTEPS
    print(f"{len(rows):,} recorded control steps ({n_steps:,} sim steps stepped per measurement), "
          f"{args.envs} envs, load {load:.2f}")

    serial_s, reference = serial(model, rows, args.envs)
    print(f"(a) serial mj_step loop           {n_steps / serial_s:>9,.0f} sim steps/s   1.00x")
    engine = None
    limits = {}
    for nthread in (1, 2):
        for per_substep in (False, True):
            seconds, final, engine = batched(model, rows, args.envs, nthread, per_substep)
            if not per_substep:
                limits[nthread] = n_steps / seconds
            same = all(all(np.array_equal(x, y) for x, y in zip(a, b)) for a, b in zip(final, reference))
            label = "(c) batch, 4 x step(1) + reads" if per_substep else "(b) batch, step(nstep=4)"
            print(f"{label:<33} {n_steps / seconds:>9,.0f} sim steps/s   {serial_s / seconds:.2f}x  "
                  f"nthread {nthread}, bit-identical to (a): {same}")

    data = mujoco.MjData(model)
    repeats = 2000
    began = time.perf_counter()
    for i in range(repeats):
        engine.get_data(i % args.envs, data)
    get_data_us = (time.perf_counter() - began) / repeats * 1e6
    began = time.perf_counter()
    for i in range(repeats):
        mujoco.mj_setState(model, data, engine.state[i % args.envs], INTEGRATION)
    state_us = (time.perf_counter() - began) / repeats * 1e6
    step_us = serial_s / (n_steps / SUBSTEPS) * 1e6
    print(f"(d) mirror one sim into an MjData: get_data {get_data_us:.0f} us, state row only {state_us:.1f} us "
          f"(one control step of 4 substeps costs {step_us:.0f} us serially)")

    limit = limits[1]
    print(f"(e) workloads, one process each; (b) at nthread 1 = {limit:,.0f} sim steps/s")
    _row("    generation pipeline", len(states) * SUBSTEPS / generate_s, limit,
         f"{len(specs) / generate_s:.1f} episodes/s", "pipeline/bare ratio, target 0.85")
    # Protective workloads start from falling states: contact-rich steps cost MuJoCo more
    # than the mostly walking steps of (b), so they also get their own bare limit.
    picks = falling[np.linspace(0, len(falling) - 1, args.trials).astype(int)]
    held = held_pose_rate(robot, picks, PROTECTIVE_EPISODE_STEPS * SUBSTEPS)
    print(f"    bare mj_step of {args.trials} falling states, damping held, {PROTECTIVE_EPISODE_STEPS} steps each: "
          f"{held:,.0f} sim steps/s = {held / limit:.2f}x of (b)")
    trials_per_s, trial_steps_per_s = eval_damage_rate(build_robot(policy.contract, touch_sensors=True), picks)
    _row("    eval-damage", trial_steps_per_s, limit, f"{trials_per_s:.1f} trials/s, "
         f"{trial_steps_per_s / held:.2f}x of bare held", BEFORE["eval-damage"])
    serial_env = env_rate(picks, 1, serial=True)
    _row("    protective env, serial mj_step", serial_env * SUBSTEPS, limit,
         f"{serial_env:,.0f} env steps/s, {serial_env * SUBSTEPS / held:.2f}x of bare held", BEFORE["protective env"])
    for threads in (1, 2):
        env_steps_per_s = env_rate(picks, threads)
        _row(f"    protective env, batch {threads} thread{'s' if threads > 1 else ''}", env_steps_per_s * SUBSTEPS,
             limit, f"{env_steps_per_s:,.0f} env steps/s = {env_steps_per_s / 1290:.2f}x the issue's 1,290, "
             f"{env_steps_per_s / serial_env:.2f}x serial", "target >= 3x")
    shared, own = round_robin_rate(robot, picks, True), round_robin_rate(robot, picks, False)
    print(f"(f) {args.trials} envs in turn, held ctrl: one shared model {shared:,.0f} sim steps/s, one model copy "
          f"per env {own:,.0f} ({own / shared:.2f}x; the copies' memory is {robot.model.nbuffer / 1e6:.0f} MB each)")
    if args.predictor:
        rates = closed_loop_rates(args.predictor, args.closed_loop_episodes, args.closed_loop_workers)
        issue = 200 / 63
        for reuse, label in ((False, "every episode re-simulated"), (True, "engaged episodes only (default)")):
            episodes_per_s, phases = rates[reuse]
            phase_text = ", ".join(f"{name.split(':')[0]} {sec:.1f} s" for name, sec in phases.items())
            print(f"    closed loop, whole verb, {label}: {episodes_per_s:.2f} episodes/s = {episodes_per_s / issue:.2f}x "
                  f"the issue's {issue:.2f}/s ({args.closed_loop_episodes} episodes, {args.closed_loop_workers} "
                  f"worker(s); {phase_text})")
        print(f"    closed loop, engaged only vs every episode: {rates[True][0] / rates[False][0]:.2f}x")
    else:
        print("    closed loop: skipped (give --predictor RUN, e.g. demo_out/predictor after `make demo`)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
