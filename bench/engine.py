"""What MuJoCo's threaded batch stepping (`mujoco.batch`) offers the simulator: the limits.

    python bench/engine.py [--episodes N] [--envs E]

On the states a real generation run recorded (N episodes simulated by `FallSimulator`, each
control step's `physics_state`, with the PD target it applied), one run prints side by side:

(a) serial: the simulator's own stepping, a Python loop of `mujoco.mj_step` per env and
    substep (state restored with mj_setState, the recorded ctrl held over 4 substeps);
(b) `mujoco.batch.Batch(nsim=E)`, `step(nstep=4)` per control step, on nthread 1 and 2:
    the bare limit of batch stepping (all E envs' rows set from the recording first);
(c) the same batch stepped one substep per call with the bound `sensordata` and `cfrc_int`
    read after each, which the simulator needs for its per-substep peaks and contact check;
(d) the cost of mirroring a simulation back into an MjData for Python-side logic:
    `get_data` (the whole MjData, derived fields included) vs copying the state row alone.

Only the stepping is timed; state setting is outside the timers in (a)-(c). Every batch
result is checked against (a): qpos, sensordata and cfrc_int identical to the last bit.
Ratios are to (a) measured in this run; absolute rates move with the machine's load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.contracts.walking import NominalPolicy  # noqa: E402
from falldata.sim.columns import PHYSICS_STATE_SPEC  # noqa: E402
from falldata.sim.config import GenerateConfig  # noqa: E402
from falldata.sim.episode import sample_episode  # noqa: E402
from falldata.sim.factors.cooccurrence import load_table  # noqa: E402
from falldata.sim.robot import SUBSTEPS, build_robot  # noqa: E402
from falldata.sim.simulator import FallSimulator  # noqa: E402

INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


def recorded_steps(robot, policy, n_episodes: int, envs: int) -> np.ndarray:
    """[steps, 136] physics states of a real run (pristine-model episodes only: the batch
    here steps one shared model, so episodes whose factors edit the model are left out)."""
    config = GenerateConfig(seed=3)
    table = load_table()
    specs = [sample_episode(config, table, policy.contract.command_ranges, i) for i in range(n_episodes)]
    specs = [s for s in specs if not {d.name for d in s.factors} & {"foot_trip", "dynamics_mismatch", "foot_slip"}]
    results = FallSimulator(robot, policy, config, envs).run(specs)
    return np.concatenate([r.frames["physics_state"] for r in results if r.valid])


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=32, help="episodes simulated to record states (default 32)")
    parser.add_argument("--envs", type=int, default=16, help="simulations per batch (default 16)")
    args = parser.parse_args(argv)
    load = os.getloadavg()[0]
    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    model = robot.model
    rows = as_rows(model, recorded_steps(robot, policy, args.episodes, args.envs))
    n_steps = (len(rows) // args.envs) * args.envs * SUBSTEPS
    print(f"{len(rows):,} recorded control steps ({n_steps:,} sim steps stepped per measurement), "
          f"{args.envs} envs, load {load:.2f}")

    serial_s, reference = serial(model, rows, args.envs)
    print(f"(a) serial mj_step loop           {n_steps / serial_s:>9,.0f} sim steps/s   1.00x")
    engine = None
    for nthread in (1, 2):
        for per_substep in (False, True):
            seconds, final, engine = batched(model, rows, args.envs, nthread, per_substep)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
