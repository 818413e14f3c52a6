"""Throughput of fall generation, side by side with bare MuJoCo, in one run on one model.

    python bench/generate.py [--episodes N] [--envs E] [--seed S] [--rounds R] [--skip-generate]

(a) the lockstep simulator alone (`FallSimulator`, 1 process), run task by task as a
    one-worker `falldata generate` runs it (LOCKSTEP_ENVS envs, one `run()` per task of up to
    MAX_SHARDS_PER_TASK shards, falldata.sim.executors.TaskGroups), next to (a0) 16 envs and
    one `run()` per shard (how generate ran before tasks grouped shards), and (a') as one
    `run()` over all N specs (slots refilled as episodes end);
(b) a bare `mujoco.mj_step` loop on the same instrumented model (`build_robot`), from
    comparable states: the physics states (a) recorded, each restored with mj_setState and
    stepped SUBSTEPS times, on one model carrying each episode's trip geometry and dynamics
    mismatch from their onset (only the mj_step calls are timed);
    and the ratio (a) / (b);
(b') the limit issue 13 names: bare `mujoco.batch` stepping of the same recorded states with
    the same thread count (one thread, as one generate worker runs), `--envs` simulations each
    with its own MjData (as the pipeline's envs have) and its episode's edited fields expanded
    per simulation (except the trip terrain's heightfield, asset data that mujoco.batch cannot
    expand); only the `step(nstep=SUBSTEPS)` calls are timed. The ratio (a) / (b') is
    the one the target (>= 0.85) is on;
(c) the whole `generate` pipeline (simulation, Parquet shards, metadata) with 1 and 2 workers,
    each run in a fresh process: episodes/s and sim steps/s of an N-episode run, the steady
    rate (from the N/2- and N-episode runs, so that start-up cancels) and the scaling factor;
(d) the extrapolated wall time of a paper-scale run (81,920 trajectories) on 2 cores, at the
    steady 2-worker rate;
(e) bytes per recorded step on disk (the Parquet files of the N-episode 1-worker dataset / its
    frames), in the full profile as generated and in the lean one (`--record lean`: the same
    shards re-encoded without the columns it leaves out).

Steps/s are given per wall second and per CPU second of this process (the CPU figure is
what one core does, and is less disturbed by other load on the machine). The default run
(N = 128) takes about 2 minutes on 2 idle cores.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.sim.config import GenerateConfig  # noqa: E402
from falldata.sim.episode import sample_episode  # noqa: E402
from falldata.sim.factors.cooccurrence import load_table  # noqa: E402
from falldata.sim.restore import apply_model_edits, model_edits  # noqa: E402
from falldata.sim.columns import PHYSICS_STATE_SPEC, RECORD_PROFILES  # noqa: E402
from falldata.contracts.walking import CONTROL_DT_S, NominalPolicy  # noqa: E402
from falldata.sim.robot import SUBSTEPS, build_robot  # noqa: E402
from falldata.sim.restore import MUTABLE_MODEL_FIELDS  # noqa: E402
from falldata.sim.simulator import FallSimulator  # noqa: E402
from falldata.sim.executors import TaskGroups  # noqa: E402
from falldata.generate import LOCKSTEP_ENVS  # noqa: E402

PAPER_TRAJECTORIES = 81_920
TARGET_RATIO = 0.85


class Clock:
    """Wall and CPU seconds of this process since construction."""

    def __init__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def stop(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def task_sizes(n_specs: int, per_shard: int) -> list[int]:
    """Specs per run() of a one-worker generate: its tasks' shards (TaskGroups) times the shard size."""
    n_shards = -(-n_specs // per_shard)
    groups, shards = TaskGroups(n_shards, 1), iter(range(n_shards))
    sizes = []
    while tasks := groups.take(lambda capacity: ((k, None) for k in itertools.islice(shards, capacity))):
        sizes.append(len(tasks) * per_shard)
    return sizes


def simulate(robot, policy, config, specs, n_envs: int, sizes: list[int] | None):
    """(results, wall s, CPU s): `specs` on one FallSimulator, `sizes[i]` specs in the i-th run() (None: one run)."""
    sim = FallSimulator(robot, policy, config, n_envs)
    chunks, start = [], 0
    for size in sizes or [len(specs)]:
        chunks.append(specs[start:start + size])
        start += size
    results = []
    clock = Clock()
    for chunk in chunks:
        results += sim.run(chunk)
    wall, cpu = clock.stop()
    return results, wall, cpu


def bare_replay(robot, results) -> tuple[int, float, float]:
    """(sim steps, wall s, CPU s) of mj_step alone, replaying the recorded states of `results`."""
    model = copy.deepcopy(robot.model)
    data = mujoco.MjData(model)
    pristine = {name: getattr(robot.model, name).copy() for name in MUTABLE_MODEL_FIELDS}
    step = mujoco.mj_step
    n, wall, cpu = 0, 0.0, 0.0
    for res in results:
        factors_json = json.dumps(res.factor_records())
        in_force = None                 # names of the model edits in force at the previous step
        for k, state in enumerate(res.frames["physics_state"]):
            time_s = k * CONTROL_DT_S
            edits = [f["name"] for f in model_edits(factors_json, time_s)]
            if edits != in_force:       # the episode's model edits, as falldata.sim.restore rebuilds them
                for name, value in pristine.items():
                    getattr(model, name)[:] = value
                apply_model_edits(robot, model, factors_json, time_s)
                in_force = edits
            mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(SUBSTEPS):
                step(model, data)
            wall += time.perf_counter() - w0
            cpu += time.process_time() - c0
            n += SUBSTEPS
    return n, wall, cpu


def batch_replay(robot, results, nsim: int) -> tuple[int, float, float]:
    """(sim steps, wall s, CPU s) of `mujoco.batch` stepping alone (1 thread, `nsim` simulations,
    one MjData each), replaying the recorded states of `results`: episode e runs on simulation
    e % nsim, and every round steps each simulation's next recorded state for SUBSTEPS substeps."""
    from mujoco.batch import Batch

    model = robot.model
    batch = Batch(model, nsim, nthread=1, persistent=True)
    # hfield_data is asset data, which mujoco.batch shares and cannot expand: terrain-trip
    # episodes step here on the flat field (their recorded states are set every step all the same).
    fields = {name: batch.expand(name) for name in MUTABLE_MODEL_FIELDS if name != "hfield_data"}
    state_fields = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl")
    bound = {name: batch.bind(name) for name in state_fields}
    scratch_model, scratch = copy.deepcopy(model), mujoco.MjData(model)
    pristine = {name: getattr(model, name).copy() for name in MUTABLE_MODEL_FIELDS}
    lanes = [results[i::nsim] for i in range(nsim)]
    cursor = [[0, 0, None] for _ in range(nsim)]     # per simulation: episode, step, edits in force
    n, wall, cpu = 0, 0.0, 0.0
    while True:
        ids = []
        for sim, lane in enumerate(lanes):
            c = cursor[sim]
            while c[0] < len(lane) and c[1] >= lane[c[0]].length:
                c[0], c[1], c[2] = c[0] + 1, 0, None
            if c[0] >= len(lane):
                continue
            res, k = lane[c[0]], c[1]
            factors_json = json.dumps(res.factor_records())
            edits = [f["name"] for f in model_edits(factors_json, k * CONTROL_DT_S)]
            if edits != c[2]:
                for name, value in pristine.items():
                    getattr(scratch_model, name)[:] = value
                apply_model_edits(robot, scratch_model, factors_json, k * CONTROL_DT_S)
                for name, values in fields.items():
                    values[sim] = getattr(scratch_model, name)
                c[2] = edits
            mujoco.mj_setState(model, scratch, res.frames["physics_state"][k], PHYSICS_STATE_SPEC)
            for name, values in bound.items():
                values[sim] = getattr(scratch, name)
            c[1] += 1
            ids.append(sim)
        if not ids:
            return n, wall, cpu
        w0, c0 = time.perf_counter(), time.process_time()
        batch.step(ids, nstep=SUBSTEPS)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        n += SUBSTEPS * len(ids)


def run_generate(out_dir: Path, episodes: int, workers: int, seed: int, executor: str = "process"):
    """The whole pipeline, `falldata.generate.generate_dataset`, in a fresh Python process (so
    that no run inherits another's warm state); None if it is missing."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(out_dir), str(episodes), str(workers),
           str(seed), executor]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode == 3:
        return None
    if done.returncode != 0:
        raise RuntimeError(f"generate ({episodes} episodes, {workers} workers) failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _child(out_dir: str, episodes: int, workers: int, seed: int, executor: str) -> int:
    try:
        from falldata.generate import generate_dataset
    except ImportError:
        return 3
    wanted = {"episodes": episodes, "workers": workers, "seed": seed, "progress": False, "executor": executor}
    accepted = inspect.signature(generate_dataset).parameters
    clock = Clock()
    summary = generate_dataset(Path(out_dir), **{k: v for k, v in wanted.items() if k in accepted})
    wall, _ = clock.stop()
    print(json.dumps({"call_s": wall, "elapsed_s": getattr(summary, "elapsed_s", wall),
                      "frames": getattr(summary, "frames", None), "episodes": getattr(summary, "new_episodes", episodes)}))
    return 0


def parquet_bytes(root: Path) -> tuple[int, int]:
    """(bytes of the frame Parquet files under data/, bytes of the whole dataset directory)."""
    data = sum(p.stat().st_size for p in (root / "data").rglob("*.parquet")) if (root / "data").exists() else 0
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return data, total


def lean_bytes(root: Path) -> int:
    """Bytes the frame Parquet files under data/ take re-encoded in the lean profile."""
    import pyarrow.parquet as pq

    from falldata.dataset.layout import parquet_bytes as encode

    return sum(len(encode(pq.read_table(p).drop_columns(list(RECORD_PROFILES["lean"]))))
               for p in (root / "data").rglob("*.parquet"))


def fmt_rate(x: float) -> str:
    return f"{x:,.0f}"


def print_table(rows: list[tuple[str, str, str]], title: str) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        width = max(len(r[0]) for r in rows)
        print(title)
        for a, b, c in rows:
            print(f"  {a:<{width}}  {b:>22}  {c}")
        return
    table = Table(title=title, show_lines=False)
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("notes")
    for row in rows:
        table.add_row(*row)
    Console(width=140).print(table)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_child"]:
        out_dir, episodes, workers, seed, executor = argv[1:6]
        return _child(out_dir, int(episodes), int(workers), int(seed), executor)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=128, help="episodes per measurement (default 128)")
    parser.add_argument("--envs", type=int, default=LOCKSTEP_ENVS,
                        help=f"lockstep envs of the simulator (default {LOCKSTEP_ENVS}, generate's)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of (a), (a0) and (b') (default 3)")
    parser.add_argument("--skip-generate", action="store_true", help="skip (c)-(e), the dataset runs")
    parser.add_argument("--executor", choices=("process", "ray"), default="process",
                        help="ray: also time generate on a local Ray runtime next to the local workers")
    args = parser.parse_args(argv)
    n = args.episodes
    load_start = os.getloadavg()[0]

    print(f"building the model and policy; {n} episodes, {args.envs} envs ...", flush=True)
    policy = NominalPolicy()
    robot = build_robot(policy.contract)
    table = load_table()
    config = GenerateConfig(seed=args.seed)
    specs = [sample_episode(config, table, policy.contract.command_ranges, i) for i in range(n)]
    rows: list[tuple[str, str, str]] = []

    # (a) the simulator alone, as generate runs it (one run() per task), per shard as before,
    # and (b') bare mujoco.batch stepping of the states (a) recorded: measured in `--rounds`
    # alternating rounds (this machine's speed drifts by tens of percent within a minute), each
    # figure the best round's, and the target ratio also per round (its measurements adjacent).
    shard = config.episodes_per_shard
    n_envs = args.envs
    per_task, per_shard = task_sizes(n, shard), [shard] * -(-n // shard)
    before_envs = 16                                   # (a0): generate before tasks grouped shards
    best: dict[str, tuple[float, float]] = {}          # measure -> (wall, cpu) of its best round
    round_ratios = []                                   # CPU (a)/(b') per round
    results = None
    for _ in range(args.rounds):
        cpu_of = {}
        for name, sizes, envs in (("task", per_task, n_envs), ("shard", per_shard, before_envs)):
            results, wall, cpu = simulate(robot, policy, config, specs, envs, sizes)
            cpu_of[name] = cpu
            if name not in best or cpu < best[name][1]:
                best[name] = (wall, cpu)
        bb_steps, bb_wall, bb_cpu = batch_replay(robot, results, n_envs)
        if "batch" not in best or bb_cpu < best["batch"][1]:
            best["batch"] = (bb_wall, bb_cpu)
        steps = sum(r.length for r in results) * SUBSTEPS
        round_ratios.append((steps / cpu_of["task"]) / (bb_steps / bb_cpu))
        print(f"round {len(round_ratios)}: (a)/(b') CPU {round_ratios[-1]:.2f}", flush=True)
    steps = sum(r.length for r in results) * SUBSTEPS
    wall, cpu = best["task"]
    a_wall, a_cpu = steps / wall, steps / cpu
    falls = sum(r.fell for r in results)
    rows.append(("(a) FallSimulator, run() per task", f"{fmt_rate(a_wall)} steps/s",
                 f"CPU {fmt_rate(a_cpu)}/s; {n} eps ({falls} falls), {steps:,} sim steps, {wall:.1f} s, "
                 f"{n / wall:.2f} eps/s, {n_envs} envs, run() sizes {per_task}; best of {args.rounds}"))
    rows.append(("(a0) FallSimulator, run() per shard", f"{fmt_rate(steps / best['shard'][0])} steps/s",
                 f"CPU {fmt_rate(steps / best['shard'][1])}/s; {before_envs} envs, {shard} eps per run() "
                 "(generate before tasks grouped shards); "
                 f"(a) / (a0) CPU {best['shard'][1] / cpu:.2f}x"))
    _, wall2, cpu2 = simulate(robot, policy, config, specs, args.envs, None)
    rows.append(("(a') FallSimulator, one run(), refilled", f"{fmt_rate(steps / wall2)} steps/s",
                 f"CPU {fmt_rate(steps / cpu2)}/s; {args.envs} envs"))
    print("(a) done", flush=True)

    # (b) bare mj_step on the recorded states.
    b_steps, b_wall, b_cpu = bare_replay(robot, results)
    bw, bc = b_steps / b_wall, b_steps / b_cpu
    rows.append(("(b) bare mj_step, recorded states", f"{fmt_rate(bw)} steps/s",
                 f"CPU {fmt_rate(bc)}/s; one model + data, each episode's trip geometry / dynamics"))
    rows.append(("(a)/(b) ratio", f"{a_wall / bw:.2f}", f"CPU {a_cpu / bc:.2f}; (a') CPU {(steps / cpu2) / bc:.2f}"))
    print("(b) done", flush=True)
    bb_wall, bb_cpu = best["batch"]
    bbw, bbc = bb_steps / bb_wall, bb_steps / bb_cpu
    rows.append(("(b') bare mujoco.batch, recorded states", f"{fmt_rate(bbw)} steps/s",
                 f"CPU {fmt_rate(bbc)}/s; 1 thread, {n_envs} simulations with their own MjData and edited fields; "
                 f"{bbw / bw:.2f}x (b); best of {args.rounds}"))
    ratio_wall, ratio_cpu = a_wall / bbw, a_cpu / bbc
    median = sorted(round_ratios)[len(round_ratios) // 2]
    verdict = "meets" if min(ratio_cpu, median) >= TARGET_RATIO else "below"
    rows.append(("(a)/(b') ratio", f"{ratio_wall:.2f}",
                 f"CPU {ratio_cpu:.2f} (best rounds); per round {', '.join(f'{r:.2f}' for r in round_ratios)}, "
                 f"median {median:.2f}; target >= {TARGET_RATIO} ({verdict})"))
    print("(b') done", flush=True)
    del results

    # (c)-(e) the whole pipeline, each run in a fresh process: N/2 and N episodes with 1 and 2
    # workers; the difference of the two runs is the steady rate (start-up cancels out).
    if not args.skip_generate:
        half = max(n // 2, 1)
        with tempfile.TemporaryDirectory(prefix="falldata-bench-") as tmp:
            runs: dict = {}
            for workers in (1, 2):
                for count in (half, n):
                    runs[workers, count] = run_generate(Path(tmp) / f"w{workers}-{count}", count, workers, args.seed)
                    if runs[workers, count] is None:
                        break
                    print(f"(c) {count} episodes, {workers} worker(s) done", flush=True)
            if any(r is None for r in runs.values()):
                # TODO: time falldata.generate.generate_dataset here once it exists.
                rows.append(("(c) generate", "n/a", "falldata.generate.generate_dataset not importable"))
            else:
                whole, marginal = {}, {}
                for workers in (1, 2):
                    small, full = runs[workers, half], runs[workers, n]
                    whole[workers] = full["episodes"] / full["call_s"]
                    marginal[workers] = (full["episodes"] - small["episodes"]) / max(full["call_s"] - small["call_s"], 1e-9)
                # The steady rate needs runs of a few shards per worker, and no worker outruns the
                # simulator alone (a): otherwise it is noise, and the whole runs are compared.
                use_steady = half >= 2 * shard and all(
                    0 < marginal[w] <= 1.15 * w * n / wall for w in (1, 2))
                steady = marginal if use_steady else whole
                for workers in (1, 2):
                    full = runs[workers, n]
                    note = (f"steady {marginal[workers]:.2f} eps/s "
                            f"(~{max(full['call_s'] - full['episodes'] / marginal[workers], 0.0):.1f} s start-up)"
                            if use_steady else "start-up included")
                    rows.append((f"(c) generate, {workers} worker{'s' if workers > 1 else ''}", f"{whole[workers]:.2f} eps/s",
                                 f"{fmt_rate((full['frames'] or 0) * SUBSTEPS / full['call_s'])} sim steps/s; "
                                 f"{full['episodes']} eps in {full['call_s']:.1f} s; {note}"))
                scaling = steady[2] / steady[1]
                rows.append(("(c) scaling 2 vs 1 worker", f"{scaling:.2f}x",
                             ("steady rates" if use_steady else f"{n}-episode runs, start-up included "
                              "(steady rate not measurable: use more episodes or an idle machine)")
                             + f"; whole runs {whole[2] / whole[1]:.2f}x; ideal 2.00x on 2 cores"))
                hours = PAPER_TRAJECTORIES / steady[2] / 3600
                rows.append((f"(d) {PAPER_TRAJECTORIES:,} trajectories, 2 cores", f"{hours:.1f} h",
                             f"{PAPER_TRAJECTORIES:,} eps / {steady[2]:.2f} eps/s (c, 2 workers, "
                             f"{'steady' if use_steady else 'start-up included'})"))
                if args.executor == "ray":
                    ray_run = run_generate(Path(tmp) / f"ray-{n}", n, 2, args.seed, executor="ray")
                    rows.append(("(c) generate, Ray (local, all CPUs)", f"{n / ray_run['call_s']:.2f} eps/s",
                                 f"{n} eps in {ray_run['call_s']:.1f} s incl. Ray start-up "
                                 f"({n / ray_run['elapsed_s']:.2f} eps/s after set-up); local 2 workers: "
                                 f"{whole[2]:.2f} eps/s"))
                data_bytes, total_bytes = parquet_bytes(Path(tmp) / f"w1-{n}")
                frames = runs[1, n]["frames"] or 0
                if frames:
                    rows.append(("(e) bytes per recorded step", f"{data_bytes / frames:,.0f} B",
                                 f"data/*.parquet; {total_bytes / frames:,.0f} B with metadata; {frames:,} frames"))
                    lean = lean_bytes(Path(tmp) / f"w1-{n}")
                    rows.append(("(e) bytes per recorded step, lean", f"{lean / frames:,.0f} B",
                                 f"the same shards without {', '.join(RECORD_PROFILES['lean'])} "
                                 f"({data_bytes / lean:.1f}x smaller; paper scale ~{lean / frames * 230 * PAPER_TRAJECTORIES / 1e9:.0f} GB "
                                 "at 230 steps per episode)"))

    load_end = os.getloadavg()[0]
    rows.append(("machine load (1 min avg)", f"{load_start:.1f} / {load_end:.1f}",
                 "at start / end; above ~0.5 other processes shared the cores: treat rates as lower bounds"))
    print_table(rows, f"falldata generation throughput ({robot.model.nbody} bodies, nsensordata "
                      f"{robot.model.nsensordata}, dt {robot.model.opt.timestep * 1e3:.0f} ms x {SUBSTEPS})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
