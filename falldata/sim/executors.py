"""Where shards are simulated: in this process, in local worker processes, or on Ray.

Every executor runs the same function, `simulate_shards(setup, tasks)`, on a group of
(shard_index, episodes) tasks, and hands back (shard_index, results) per task. `episodes` is
the run's episode count (the shard's episodes are cut at it; None: no limit), or a tuple of
episode indices to run, `shard_index` then being the task's key (the closed loop re-simulates
only the episodes whose protection engages, a batch of them per task). Workers only simulate;
the caller writes the shards, so a retried task can never write a shard twice.

A group's episodes run in one `FallSimulator.run`, so the simulator's slots refill across
shard boundaries instead of draining at the end of every shard (the per-step work is shared
by the running envs: fewer of them pay more each). An episode's frames do not depend on the
episodes that share its batch (tests/sim/test_simulator.py), so grouping changes no data.
"""

from __future__ import annotations

import multiprocessing as mp
import queue as queue_module
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from falldata.sim.config import GenerateConfig
from falldata.sim.episode import sample_episode
from falldata.errors import FalldataError
from falldata.sim.factors.cooccurrence import table_from_json


@dataclass(frozen=True)
class WorkerSetup:
    """What a worker needs to build its simulator (picklable)."""

    policy: str
    robot_xml: Path | None
    config: GenerateConfig
    n_envs: int
    #: None, or a picklable spec whose `build(robot, policy)` returns the simulator's ActionHook
    #: (built in the worker: ONNX sessions do not pickle), e.g. falldata.protect.closed_loop.Protection.
    action_hook: Any = None
    #: Worlds of the Warp simulator (config.backend "warp"); n_envs is then the CPU simulator's,
    #: which runs the heightfield foot trips MuJoCo Warp cannot hold.
    warp_worlds: int = 0


_CACHE: dict = {}


def _simulator(setup: WorkerSetup):
    """The worker's simulator, built once per process and setup."""
    if _CACHE.get("setup") != setup:
        import mujoco

        from falldata.contracts.walking import NominalPolicy
        from falldata.sim.robot import build_robot
        from falldata.sim.simulator import FallSimulator

        # Divergence is detected from MjData.warning and recorded as the episode's
        # invalid_reason; MuJoCo's default handler would also print it and append to
        # MUJOCO_LOG.TXT in the working directory.
        mujoco.set_mju_user_warning(lambda message: None)
        policy = NominalPolicy(setup.policy)
        robot = build_robot(policy.contract, setup.robot_xml)
        hook = setup.action_hook.build(robot, policy) if setup.action_hook is not None else None
        _CACHE.update(setup=setup, policy=policy, table=table_from_json(setup.config.factor_table),
                      sim=FallSimulator(robot, policy, setup.config, setup.n_envs, hook=hook))
        if setup.config.backend == "warp":
            from falldata.sim.warp_simulator import WarpFallSimulator

            _CACHE["warp_sim"] = WarpFallSimulator(robot, policy, setup.config, setup.warp_worlds)
    return _CACHE


def shard_episode_ids(shard_index: int, episodes_per_shard: int,
                      episode_limit: int | None | tuple[int, ...]) -> range | tuple[int, ...]:
    """Episodes of shard k: [k*S, (k+1)*S), cut at the requested episode count; or, for a
    tuple, those episode indices (a task of chosen episodes, `shard_index` its key)."""
    if isinstance(episode_limit, tuple):
        return episode_limit
    first = shard_index * episodes_per_shard
    last = first + episodes_per_shard
    return range(first, last if episode_limit is None else min(last, episode_limit))


def simulate_shards(setup: WorkerSetup, tasks, on_episode=None) -> list[tuple[int, list]]:
    """(shard_index, results) of each (shard_index, episode limit) task, all of the tasks'
    episodes run on the worker's simulator at once (its slots refilled as episodes end)."""
    cache = _simulator(setup)
    config = setup.config
    ids = [shard_episode_ids(shard_index, config.episodes_per_shard, limit) for shard_index, limit in tasks]
    specs = [sample_episode(config, cache["table"], cache["policy"].contract.command_ranges, i)
             for task_ids in ids for i in task_ids]
    results = iter(cache["sim"].run(specs, on_episode=on_episode))
    return [(shard_index, [next(results) for _ in task_ids]) for (shard_index, _), task_ids in zip(tasks, ids)]


def simulate_shard(setup: WorkerSetup, shard_index: int, episode_limit: int | None | tuple[int, ...],
                   on_episode=None):
    """(shard_index, results) of one task (simulate_shards of one)."""
    return simulate_shards(setup, [(shard_index, episode_limit)], on_episode)[0]


#: At most this many shards per task of a local executor (a worker holds a task's results in memory).
MAX_SHARDS_PER_TASK = 4


class TaskGroups:
    """How many shards go into the next task: up to MAX_SHARDS_PER_TASK; with several workers,
    only while each of them still gets two more tasks of that size (so the last tasks are short
    and the workers finish together); one at a time when the run's shard count is not known
    (`total` None: a --falls run, whose target is checked after each shard)."""

    def __init__(self, total: int | None, workers: int):
        self.remaining, self.workers = total, workers

    def size(self) -> int:
        if self.remaining is None:
            return 1
        share = self.remaining if self.workers == 1 else self.remaining // (2 * self.workers)
        return max(1, min(MAX_SHARDS_PER_TASK, share))

    def take(self, next_shards) -> list:
        """The next task's (shard, limit) pairs from `next_shards(capacity)` (empty: none left)."""
        tasks = list(next_shards(self.size()))
        if self.remaining is not None:
            self.remaining = max(self.remaining - len(tasks), 0)
        return tasks


# -- local processes -----------------------------------------------------------------------
_PROGRESS_QUEUE = None


def _init_process(progress_queue) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue


def _simulate_in_process(setup, tasks):
    return simulate_shards(setup, tasks, on_episode=lambda result: _PROGRESS_QUEUE.put(bool(result.fell)))


class InlineExecutor:
    """Runs tasks one after another in this process (workers=1)."""

    def __init__(self, setup: WorkerSetup, on_episode: Callable[[bool], None], total_shards: int | None = None):
        self.setup, self.on_episode = setup, on_episode
        self.groups = TaskGroups(total_shards, 1)

    def run(self, next_shards, deliver) -> None:
        while tasks := self.groups.take(next_shards):
            for shard_index, results in simulate_shards(self.setup, tasks, lambda r: self.on_episode(bool(r.fell))):
                deliver(shard_index, results)

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A pool of worker processes, two tasks in flight per worker."""

    def __init__(self, setup: WorkerSetup, workers: int, on_episode: Callable[[bool], None],
                 total_shards: int | None = None):
        context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.setup, self.workers, self.on_episode = setup, workers, on_episode
        self.groups = TaskGroups(total_shards, workers)
        self.progress = context.Queue()
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                        initializer=_init_process, initargs=(self.progress,))

    def _drain(self) -> None:
        while True:
            try:
                self.on_episode(self.progress.get_nowait())
            except (queue_module.Empty, OSError, ValueError):
                return

    def run(self, next_shards, deliver) -> None:
        in_flight: set[Future] = set()
        while True:
            while len(in_flight) < 2 * self.workers and (tasks := self.groups.take(next_shards)):
                in_flight.add(self.pool.submit(_simulate_in_process, self.setup, tasks))
            if not in_flight:
                return
            done, in_flight = wait(in_flight, timeout=0.2, return_when=FIRST_COMPLETED)
            self._drain()
            for future in done:
                for shard_index, results in future.result():
                    deliver(shard_index, results)

    def close(self) -> None:
        self._drain()
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """Each shard is a Ray task; results come back through the object store."""

    @staticmethod
    def import_ray():
        try:
            import ray
        except ImportError:
            raise FalldataError("--executor ray needs Ray: pip install 'falldata[ray]'") from None
        return ray

    def __init__(self, setup: WorkerSetup, address: str | None, on_episode: Callable[[bool], None]):
        ray = self.import_ray()
        self.ray, self.setup, self.on_episode = ray, setup, on_episode
        self.started_here = not ray.is_initialized()
        if self.started_here:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        self.remote = ray.remote(num_cpus=1, max_retries=3)(simulate_shard)
        self.slots = max(int(ray.cluster_resources().get("CPU", 1)), 1)

    def run(self, next_shards, deliver) -> None:
        in_flight: dict = {}
        while True:
            for shard_index, limit in next_shards(2 * self.slots - len(in_flight)):
                in_flight[self.remote.remote(self.setup, shard_index, limit)] = shard_index
            if not in_flight:
                return
            done, _ = self.ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            for ref in done:
                del in_flight[ref]
                shard_index, results = self.ray.get(ref)
                for result in results:
                    self.on_episode(bool(result.fell))
                deliver(shard_index, results)

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()


class WarpExecutor:
    """Many shards at a time in this process: their episodes on the Warp simulator's worlds
    (four episodes per world queued, so that worlds refill as episodes end), the heightfield
    foot trips among them on the CPU simulator; then each shard is delivered whole."""

    def __init__(self, setup: WorkerSetup, on_episode: Callable[[bool], None]):
        self.setup, self.on_episode = setup, on_episode

    def run(self, next_shards, deliver) -> None:
        from falldata.sim.warp_simulator import warp_specs_and_cpu_specs

        cache = _simulator(self.setup)
        config = self.setup.config
        capacity = max(1, -(-4 * self.setup.warp_worlds // config.episodes_per_shard))

        def report(result) -> None:
            self.on_episode(bool(result.fell))

        while tasks := list(next_shards(capacity)):
            specs = {shard: [sample_episode(config, cache["table"], cache["policy"].contract.command_ranges, i)
                             for i in shard_episode_ids(shard, config.episodes_per_shard, limit)]
                     for shard, limit in tasks}
            on_warp, on_cpu = warp_specs_and_cpu_specs([s for shard in specs.values() for s in shard])
            results = {r.spec.episode_index: r for r in cache["warp_sim"].run(on_warp, on_episode=report)}
            results.update({r.spec.episode_index: r for r in cache["sim"].run(on_cpu, on_episode=report)})
            for shard, shard_specs in specs.items():
                deliver(shard, [results[s.episode_index] for s in shard_specs])

    def close(self) -> None:
        pass


def run_shards(setup: WorkerSetup, next_shards, deliver, on_episode: Callable[[bool], None], workers: int,
               executor: str = "process", ray_address: str | None = None, total_shards: int | None = None) -> None:
    """Simulate the (shard, episode limit) tasks `next_shards(capacity)` hands out and `deliver`
    each (shard_index, results): on Ray (one shard per task), in this process (workers=1) or in
    `workers` processes (several shards per task when `total_shards`, the count `next_shards`
    will hand out, is known: TaskGroups); on MuJoCo Warp (config.backend "warp") in this
    process, many shards at once."""
    if setup.config.backend == "warp":
        runner = WarpExecutor(setup, on_episode)
    elif executor == "ray":
        runner = RayExecutor(setup, ray_address, on_episode)
    elif workers == 1:
        runner = InlineExecutor(setup, on_episode, total_shards)
    else:
        runner = ProcessExecutor(setup, workers, on_episode, total_shards)
    try:
        runner.run(next_shards, deliver)
    finally:
        runner.close()
