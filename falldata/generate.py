"""`falldata generate`: simulate episodes on an executor and store them as shards.

Shard k holds episodes [k*S, (k+1)*S) (S = episodes_per_shard, the last shard cut at
--episodes). Executors only simulate; `falldata.dataset.writer.DatasetWriter` owns the
dataset: it writes the shards strictly in shard order, so the global frame `index` is
contiguous and a run stopped anywhere leaves a prefix of complete shards. Re-running with
the same config resumes after the last complete shard and re-simulates any recorded shard
whose files are damaged or missing; another config is refused.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pyarrow.fs as pafs
import pyarrow.parquet as pq

from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.dataset.storage import Storage
from falldata.dataset.writer import DatasetWriter
from falldata.errors import FalldataError
from falldata.progress import Progress
from falldata.sim.executors import MAX_SHARDS_PER_TASK, RayExecutor, WorkerSetup, run_shards, shard_episode_ids
from falldata.sim.factors.cooccurrence import load_table, read_settings_file
from falldata.sim.columns import check_record_profile, recorded_features
from falldata.contracts.walking import NominalPolicy
from falldata.sim.robot import build_robot

EXECUTORS = ("process", "ray")
BACKENDS = ("cpu", "warp")
#: Default Warp worlds: on a CUDA device (each world takes ~2.6 MB of host memory: its MjData
#: mirror 1.4 MB, its frame buffers 1.2 MB), and on Warp's CPU device.
WARP_WORLDS_GPU = 1024
WARP_WORLDS_CPU = 16
#: Lockstep envs of a worker's simulator: its per-step work (observation, peaks, the policy's ONNX
#: call, the batch rollout's dispatch) is shared by the running envs, so more envs pay less each
#: (MuJoCo's share of the simulator's time: 0.69 with 16 envs, 0.73 with 32, 0.76 with 64;
#: README, "Engine, fifth pass"). 32 keeps a task's 64 episodes refilling slots once.
LOCKSTEP_ENVS = 32


@dataclass
class GenerateSummary:
    out_dir: str
    episodes: int
    falls: int
    invalid: int
    frames: int
    new_episodes: int
    elapsed_s: float
    impact_times_s: list[float]
    resimulated_episodes: int = 0      # episodes of damaged or missing shards simulated again

    @property
    def episodes_per_s(self) -> float:
        simulated = self.new_episodes + self.resimulated_episodes
        return simulated / self.elapsed_s if self.elapsed_s > 0 else 0.0


def load_factor_settings(source: Path | dict | None) -> dict:
    """Factor settings overrides from a TOML/JSON file (or a dict), checked against each factor's config."""
    from falldata.sim.factors import factor_settings

    if source is None:
        return {}
    raw = source if isinstance(source, dict) else read_settings_file(Path(source), "factor settings")
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise FalldataError("factor settings must be a table per factor, e.g. [sensor_noise] scale_range = [20, 50]")
    for name, overrides in raw.items():
        factor_settings(name, overrides)          # raises on unknown factors or fields
    return {name: dict(overrides) for name, overrides in sorted(raw.items())}


def _validate_options(episodes, falls, max_factors, workers, episodes_per_shard, episode_config, executor) -> int:
    if (episodes is None) == (falls is None):
        raise FalldataError("give exactly one of --episodes N or --falls N")
    target = episodes if episodes is not None else falls
    if target < 1:
        raise FalldataError("--episodes/--falls must be a positive count")
    if not 1 <= max_factors <= 3:
        raise FalldataError(f"--factors must be in 1..3, got {max_factors}")
    if episodes_per_shard < 1:
        raise FalldataError("--shard-size must be positive")
    if workers is not None and workers < 1:
        raise FalldataError("--workers must be positive")
    if executor not in EXECUTORS:
        raise FalldataError(f"--executor must be one of {EXECUTORS}, got {executor!r}")
    if episode_config.post_impact_s < 0 or episode_config.recovery_window_s <= 0 or episode_config.command_resample_s < 0:
        raise FalldataError("--post-impact-s and --command-resample-s must be >= 0, --recovery-window-s > 0")
    return target


def generate_dataset(
    out_dir: str | Path,
    episodes: int | None = None,
    falls: int | None = None,
    max_factors: int = 3,
    seed: int = 0,
    workers: int | None = None,
    policy: str = "ppo",
    robot_xml: Path | None = None,
    factor_weights: Path | None = None,
    factor_settings: Path | dict | None = None,
    episodes_per_shard: int = 16,
    progress: bool = True,
    episode_config: EpisodeConfig = EpisodeConfig(),
    executor: str = "process",
    ray_address: str | None = None,
    filesystem: pafs.FileSystem | None = None,
    record: str = "full",
    log: Callable[[str], None] | None = None,
    backend: str = "cpu",
    warp_worlds: int | None = None,
) -> GenerateSummary:
    """Generate (or resume) a dataset until `episodes` episodes or `falls` falls exist.

    `out_dir` is a local path or a URI pyarrow understands (or a path inside `filesystem`).
    Resuming re-simulates damaged or missing shards, one line each through `log` (default: stderr).
    `record` is the recording profile (falldata.sim.columns.RECORD_PROFILES): `lean` leaves out
    the columns falldata.resimulate recomputes exactly.
    """
    target = _validate_options(episodes, falls, max_factors, workers, episodes_per_shard, episode_config, executor)
    check_record_profile(record)
    if backend not in BACKENDS:
        raise FalldataError(f"--backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "warp":
        from falldata.sim.warp_engine import default_device

        if executor == "ray" or (workers is not None and workers > 1):
            raise FalldataError("--backend warp runs in one process (the device steps every world): "
                                "no --executor ray or --workers > 1")
        if warp_worlds is None:
            warp_worlds = WARP_WORLDS_GPU if default_device() != "cpu" else WARP_WORLDS_CPU
        if warp_worlds < 1:
            raise FalldataError("--warp-worlds must be positive")
    workers = workers or os.cpu_count() or 1
    if executor == "ray":
        RayExecutor.import_ray()

    # Validate every input before anything is written.
    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract, robot_xml)
    table = load_table(factor_weights)
    if pol.contract.training_noise is None and table.to_json().get("factor_weights", {}).get("sensor_noise", 0) > 0:
        raise FalldataError(f"policy {pol.contract.path} does not say which observation noise it was trained with "
                            "(ONNX metadata observation_noise); the sensor-noise factor needs it, or give "
                            "--factor-weights with sensor_noise = 0")
    settings = load_factor_settings(factor_settings)
    config = GenerateConfig(
        seed=seed, max_factors=max_factors, policy=policy, policy_sha256=pol.contract.sha256,
        robot_sha256=robot.model_sha256, factor_table=table.to_json(), episodes_per_shard=episodes_per_shard,
        episode=episode_config, training_noise=dict(pol.contract.training_noise or {}),
        factor_settings=settings, record=record, backend=backend,
    )
    features = recorded_features(robot, record)
    key = "falls" if falls is not None else "episodes"
    writer = DatasetWriter(Storage(out_dir, filesystem), config, pol.contract, robot, features, log=log)
    writer.open(key, target)

    start_time = time.monotonic()
    before = writer.totals()
    repairs = writer.repair_tasks()
    intact = [e for e in writer.shards if e["shard_index"] not in writer.repairs]
    falls_seen = sum(e["falls"] for e in intact)
    bar = Progress("generate " + key, max(target, before[key]), progress, completed=sum(e[key] for e in intact),
                   unit="ep", fields={"falls": falls_seen})

    def on_episode(fell: bool) -> None:
        nonlocal falls_seen
        falls_seen += int(fell)
        bar.advance(int(fell) if key == "falls" else 1, items=1, falls=falls_seen)

    next_shard = writer.next_shard

    def next_shards(capacity: int):
        """Up to `capacity` more (shard, episode limit) tasks: repairs first, then new shards while needed."""
        nonlocal next_shard
        for _ in range(max(capacity, 0)):
            if repairs:
                yield repairs.pop(0)
                continue
            if not writer.wants_more() or not len(shard_episode_ids(next_shard, episodes_per_shard, episodes)):
                return
            yield next_shard, episodes
            next_shard += 1

    # The tasks next_shards will hand out, where known (an --episodes run): executors then put
    # several shards in one task (falldata.sim.executors.TaskGroups).
    total_shards = None if episodes is None else len(repairs) + max(-(-episodes // episodes_per_shard) - next_shard, 0)
    setup = WorkerSetup(policy=policy, robot_xml=robot_xml, config=config,
                        n_envs=min(episodes_per_shard * MAX_SHARDS_PER_TASK, LOCKSTEP_ENVS), warp_worlds=warp_worlds or 0)
    try:
        run_shards(setup, next_shards, writer.add, on_episode, workers, executor, ray_address, total_shards)
    finally:
        bar.close()
        writer.close()
    writer.finalize()
    after = writer.totals()
    return GenerateSummary(
        out_dir=writer.storage.display,
        episodes=after["episodes"],
        falls=after["falls"],
        invalid=after["invalid"],
        frames=after["frames"],
        new_episodes=after["episodes"] - before["episodes"],
        elapsed_s=time.monotonic() - start_time,
        impact_times_s=_impact_times(writer.storage, writer.shards),
        resimulated_episodes=writer.resimulated_episodes,
    )


def _impact_times(storage: Storage, shards: list[dict]) -> list[float]:
    times: list[float] = []
    for entry in shards:
        table = pq.read_table(storage.path(entry["episodes_file"]), columns=["impact_time_s"], filesystem=storage.fs)
        times.extend(v for v in table.column("impact_time_s").to_pylist() if v is not None)
    return times
