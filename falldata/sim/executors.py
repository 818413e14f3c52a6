"""Where shards are simulated: in this process, in local worker processes, or on Ray.

Every executor runs the same function, `simulate_shard(setup, shard_index, episodes)`,
and hands back (shard_index, results). `episodes` is the run's episode count (the shard's
episodes are cut at it; None: no limit), or a tuple of episode indices to run, `shard_index`
then being the task's key (the closed loop re-simulates only the episodes whose protection
engages, a batch of them per task). Workers only simulate; the caller writes the
shards, so a retried task can never write a shard twice.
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


def simulate_shard(setup: WorkerSetup, shard_index: int, episode_limit: int | None | tuple[int, ...],
                   on_episode=None):
    cache = _simulator(setup)
    config = setup.config
    specs = [
        sample_episode(config, cache["table"], cache["policy"].contract.command_ranges, i)
        for i in shard_episode_ids(shard_index, config.episodes_per_shard, episode_limit)
    ]
    return shard_index, cache["sim"].run(specs, on_episode=on_episode)


# -- local processes -----------------------------------------------------------------------
_PROGRESS_QUEUE = None


def _init_process(progress_queue) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue


def _simulate_in_process(setup, shard_index, episode_limit):
    return simulate_shard(setup, shard_index, episode_limit,
                          on_episode=lambda result: _PROGRESS_QUEUE.put(bool(result.fell)))


class InlineExecutor:
    """Runs shards one after another in this process (workers=1)."""

    def __init__(self, setup: WorkerSetup, on_episode: Callable[[bool], None]):
        self.setup, self.on_episode = setup, on_episode

    def run(self, next_shards, deliver) -> None:
        while tasks := list(next_shards(1)):
            for shard_index, limit in tasks:
                deliver(*simulate_shard(self.setup, shard_index, limit, lambda r: self.on_episode(bool(r.fell))))

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A pool of worker processes, two shards in flight per worker."""

    def __init__(self, setup: WorkerSetup, workers: int, on_episode: Callable[[bool], None]):
        context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.setup, self.workers, self.on_episode = setup, workers, on_episode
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
            for shard_index, limit in next_shards(2 * self.workers - len(in_flight)):
                in_flight.add(self.pool.submit(_simulate_in_process, self.setup, shard_index, limit))
            if not in_flight:
                return
            done, in_flight = wait(in_flight, timeout=0.2, return_when=FIRST_COMPLETED)
            self._drain()
            for future in done:
                deliver(*future.result())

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
               executor: str = "process", ray_address: str | None = None) -> None:
    """Simulate the (shard, episode limit) tasks `next_shards(capacity)` hands out and `deliver`
    each (shard_index, results): on Ray, in this process (workers=1) or in `workers` processes;
    on MuJoCo Warp (config.backend "warp") in this process, many shards at once."""
    if setup.config.backend == "warp":
        runner = WarpExecutor(setup, on_episode)
    elif executor == "ray":
        runner = RayExecutor(setup, ray_address, on_episode)
    elif workers == 1:
        runner = InlineExecutor(setup, on_episode)
    else:
        runner = ProcessExecutor(setup, workers, on_episode)
    try:
        runner.run(next_shards, deliver)
    finally:
        runner.close()
