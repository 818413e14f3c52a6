"""Probe: the generation pipeline with its substeps on `mujoco.batch.Batch.rollout`, next to today's serial loop.

    python bench/batch_rollout.py [--episodes N] [--envs E] [--repeats R]

Issue 13 asks for one engine on `mujoco.batch` under every workload. Two facts measured here
decide whether it pays for generation:
(a) `Batch.rollout(nstep=4, control=[n, 4, nu], record=("sensordata", "cfrc_int"))` gives in one
    call what the pipeline reads after each substep (per-substep controls carry the action
    latency), bit-identical to serial `mj_step`; the contact list is not recordable, so the
    first non-foot contact's geom (and MuJoCo's bad-qacc warning) would need the step redone
    serially, and factor onsets a `get_data` mirror (not done here);
(b) `set_models` runs each simulation on its own model, which would carry the foot trip's
    per-episode heightfield (`expand` refuses `hfield_data`), but one model per simulation costs
    MuJoCo's step its cache: (c) below compares one shared model with `expand`ed fields.

It prints, side by side in one run on the same specs (no heightfield trips, so that one shared
model with expanded fields can carry every episode): `FallSimulator` as shipped and the same
simulator with `step_physics` on `Batch.rollout` (this probe's `_RolloutSimulator`: exact but for
the contact geom and warnings above, so outcome counts may differ by an episode), and bare
rollout on one shared model vs one model per simulation. It is a measurement, not an engine.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.contracts.walking import NominalPolicy  # noqa: E402
from falldata.sim.config import GenerateConfig  # noqa: E402
from falldata.sim.episode import sample_episode  # noqa: E402
from falldata.sim.factors.cooccurrence import load_table  # noqa: E402
from falldata.sim.restore import MUTABLE_MODEL_FIELDS  # noqa: E402
from falldata.sim.robot import SUBSTEPS, build_robot  # noqa: E402
from falldata.sim.simulator import FallSimulator, reset_pose  # noqa: E402

INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
#: The per-simulation fields a shared batch model can expand (not the heightfield's asset data).
EXPANDED = [f for f in MUTABLE_MODEL_FIELDS if f != "hfield_data"]


class _RolloutSimulator(FallSimulator):
    """FallSimulator whose substeps run in one `Batch.rollout` call per control step."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        n, model = len(self.envs), self.robot.model
        self.engine = mujoco.batch.Batch(model, n, nthread=1, persistent=True)
        self.expanded = {f: self.engine.expand(f) for f in EXPANDED}
        self.ctrl = np.zeros((n, SUBSTEPS, model.nu))
        self.out = {"sensordata": self.batch.sensor, "cfrc_int": self.batch.cfrc}

    def step_physics(self, envs, targets) -> None:
        batch, rows = self.batch, self.engine.state
        slots = np.array([env.slot for env in envs])
        for env, target in zip(envs, targets):
            s = env.slot
            if env._fields_stale or env._model_exposed or env._edited_fields:
                for f in EXPANDED:                  # the env's edited fields, as SharedModel loads them
                    self.expanded[f][s] = getattr(env.own_model, f)
                env._fields_stale = False
                env._edited_fields.clear()
            mujoco.mj_getState(env.own_model, env.data, rows[s], INTEGRATION)
            env.substep_controls(target, self.ctrl[s])
        if len(envs) == len(self.envs):
            self.engine.rollout(SUBSTEPS, control=self.ctrl, record=("sensordata", "cfrc_int"), out=self.out)
        else:
            out = self.engine.rollout(SUBSTEPS, control=self.ctrl[slots], record=("sensordata", "cfrc_int"), ids=slots)
            batch.sensor[slots], batch.cfrc[slots] = out["sensordata"], out["cfrc_int"]
        for env in envs:
            s = env.slot
            mujoco.mj_setState(env.own_model, env.data, rows[s], INTEGRATION)
            env.data.sensordata[:] = batch.sensor[s, -1]
            if env._watch_contact:
                hits = np.flatnonzero(batch.sensor[s][:, env.nonfoot_found_adr].any(axis=1))
                if hits.size:                       # the contact's geom would need a serial redo
                    env.sim_step += int(hits[0])
                    env._open_contact(batch.sensor[s, hits[0]])
                    env.sim_step -= int(hits[0])
            env.sim_step += SUBSTEPS
            batch.qpos[s], batch.qvel[s], batch.ctrl[s] = env.data.qpos, env.data.qvel, env.data.ctrl


def bare_rollout(robot, policy, n: int, steps: int, shared: bool) -> float:
    """Sim steps/s of rollout from standing, on one shared model or one model copy per simulation."""
    model = robot.model
    engine = mujoco.batch.Batch(model, n, nthread=1, persistent=True)
    if not shared:
        engine.set_models([copy.deepcopy(model) for _ in range(n)])
    data = mujoco.MjData(model)
    reset_pose(robot, model, data, policy.contract.default_joint_pos, 0.8, 0.0)
    row = np.zeros(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, row, INTEGRATION)
    engine.state[:] = row
    control = np.broadcast_to(data.ctrl, (n, SUBSTEPS, model.nu)).copy()
    began = time.perf_counter()
    for _ in range(steps):
        engine.rollout(SUBSTEPS, control=control, record=("sensordata", "cfrc_int"))
    return n * steps * SUBSTEPS / (time.perf_counter() - began)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=64, help="episodes without a heightfield trip (default 64)")
    parser.add_argument("--envs", type=int, default=16, help="lockstep envs (default 16)")
    parser.add_argument("--repeats", type=int, default=2, help="alternations of the two simulators (default 2)")
    args = parser.parse_args(argv)
    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    config = GenerateConfig(seed=0)
    table = load_table()
    specs, i = [], 0
    while len(specs) < args.episodes:
        spec = sample_episode(config, table, policy.contract.command_ranges, i)
        i += 1
        if not any(d.name == "foot_trip" for d in spec.factors):
            specs.append(spec)
    simulators = {"serial (shipped)": FallSimulator(robot, policy, config, args.envs),
                  "Batch.rollout": _RolloutSimulator(robot, policy, config, args.envs)}
    rates: dict[str, list[float]] = {name: [] for name in simulators}
    for _ in range(args.repeats):
        for name, simulator in simulators.items():
            simulator.run(specs[: args.envs])                      # warm-up
            began = time.perf_counter()
            results = simulator.run(specs)
            seconds = time.perf_counter() - began
            rates[name].append(sum(r.length for r in results) * SUBSTEPS / seconds)
            print(f"{name:<18} {rates[name][-1]:>9,.0f} sim steps/s  ({sum(r.fell for r in results)} falls, "
                  f"{sum(r.length for r in results)} control steps)")
    serial, rollout = (max(rates[name]) for name in simulators)
    print(f"pipeline on Batch.rollout vs shipped: {rollout / serial:.2f}x (best of {args.repeats} each)")
    shared = bare_rollout(robot, policy, args.envs, 150, shared=True)
    own = bare_rollout(robot, policy, args.envs, 150, shared=False)
    print(f"bare rollout from standing: one shared model {shared:,.0f} sim steps/s, a model per simulation "
          f"(set_models) {own:,.0f} ({own / shared:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
