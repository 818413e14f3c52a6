"""`falldata generate`: simulate episodes on an executor and store them as shards.

Shard k holds episodes [k*S, (k+1)*S) (S = episodes_per_shard, the last shard cut at
--episodes). Executors only simulate; this module writes the shards strictly in shard
order, so the global frame `index` is contiguous and a run stopped anywhere leaves a
prefix of complete shards. Re-running with the same config resumes after the last
complete shard; another config is refused.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow.fs as pafs
import pyarrow.parquet as pq

from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.dataset.layout import INFO_PATH, MANIFEST_PATH, STATS_PATH, TASKS_PATH, shard_files
from falldata.dataset.manifest import aggregate_stats, falldata_json, info_json, tasks_parquet, totals
from falldata.dataset.storage import Storage
from falldata.dataset.writer import write_shard
from falldata.errors import FalldataError
from falldata.sim.executors import InlineExecutor, ProcessExecutor, RayExecutor, WorkerSetup, shard_episode_ids
from falldata.sim.factors.cooccurrence import load_table, read_settings_file
from falldata.sim.columns import frame_features
from falldata.contracts.walking import NominalPolicy
from falldata.sim.robot import build_robot

EXECUTORS = ("process", "ray")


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

    @property
    def episodes_per_s(self) -> float:
        return self.new_episodes / self.elapsed_s if self.elapsed_s > 0 else 0.0


def existing_shards(storage: Storage, config_hash: str, episodes_per_shard: int) -> list[dict]:
    """The complete shard prefix of an existing dataset (after checking its config)."""
    if not storage.exists(MANIFEST_PATH):
        if not storage.is_empty_or_missing():
            raise FalldataError(f"{storage.display} exists and is not a falldata dataset; choose an empty or new directory")
        return []
    try:
        manifest = json.loads(storage.read_bytes(MANIFEST_PATH))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FalldataError(f"{storage.display}/{MANIFEST_PATH} is corrupted ({exc})") from None
    if manifest.get("config_hash") != config_hash:
        raise FalldataError(
            f"{storage.display} was written with another config (hash {manifest.get('config_hash')} != "
            f"{config_hash}); use a new directory or the same options"
        )
    storage.remove_temp_files()
    shards: list[dict] = []
    for entry in sorted(manifest.get("shards", []), key=lambda e: e["shard_index"]):
        files = shard_files(entry["shard_index"])
        if entry["shard_index"] != len(shards) or not all(storage.exists(f) for f in files.values()):
            break
        shards.append(entry)
    # A short last shard (an earlier, smaller --episodes) is regenerated in full.
    if shards and shards[-1]["episodes"] < episodes_per_shard:
        shards.pop()
    # Files beyond the manifest's prefix (a run killed between a shard's rename and the
    # manifest update) are dropped; they are regenerated identically.
    k = len(shards)
    while any(storage.exists(f) for f in shard_files(k).values()):
        for f in shard_files(k).values():
            storage.delete(f)
        k += 1
    return shards


class _Progress:
    """A rich progress bar with episodes/s, falls and ETA; silent when disabled."""

    def __init__(self, total: int, done: int, falls: int, enabled: bool, count_falls: bool):
        self.enabled, self.done, self.falls, self.count_falls = enabled, done, falls, count_falls
        if not enabled:
            return
        from rich.progress import (
            BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("[bold]generate " + ("falls" if count_falls else "episodes")), BarColumn(),
            MofNCompleteColumn(), TextColumn("{task.fields[rate]:.2f} ep/s"),
            TextColumn("falls {task.fields[falls]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        )
        self.start, self.new = time.monotonic(), 0
        self.task = self.bar.add_task("generate", total=total, completed=falls if count_falls else done,
                                      rate=0.0, falls=falls)
        self.bar.start()

    def episode(self, fell: bool) -> None:
        self.done += 1
        self.falls += int(fell)
        if self.enabled:
            self.new += 1
            rate = self.new / max(time.monotonic() - self.start, 1e-9)
            self.bar.update(self.task, completed=self.falls if self.count_falls else self.done,
                            rate=rate, falls=self.falls)

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()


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
) -> GenerateSummary:
    """Generate (or resume) a dataset until `episodes` episodes or `falls` falls exist.

    `out_dir` is a local path or a URI pyarrow understands (or a path inside `filesystem`).
    """
    target = _validate_options(episodes, falls, max_factors, workers, episodes_per_shard, episode_config, executor)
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
        factor_settings=settings,
    )
    features = frame_features(robot)
    storage = Storage(out_dir, filesystem)
    shards = existing_shards(storage, config.config_hash(), episodes_per_shard)
    storage.check_writable()

    def have() -> int:
        return totals(shards)["falls" if falls is not None else "episodes"]

    def write_meta() -> None:
        storage.write_json(INFO_PATH, info_json(features, shards))
        storage.write_json(MANIFEST_PATH, falldata_json(config, pol.contract, robot, shards, features))

    if not storage.exists(MANIFEST_PATH):
        storage.write_atomic(TASKS_PATH, tasks_parquet())
        write_meta()

    start_time = time.monotonic()
    before = totals(shards)
    bar = _Progress(target, before["episodes"], before["falls"], progress, count_falls=falls is not None)
    next_shard = len(shards)
    finished: dict[int, list] = {}

    def next_shards(capacity: int):
        """Up to `capacity` more (shard, episode limit) tasks, while more may be needed."""
        nonlocal next_shard
        for _ in range(max(capacity, 0)):
            if have() >= target or not len(shard_episode_ids(next_shard, episodes_per_shard, episodes)):
                return
            yield next_shard, episodes
            next_shard += 1

    def deliver(shard_index: int, results: list) -> None:
        finished[shard_index] = results
        while len(shards) in finished and have() < target:
            index = len(shards)
            first_index = shards[-1]["first_index"] + shards[-1]["frames"] if shards else 0
            try:
                entry = write_shard(storage, index, finished.pop(index), features, first_index,
                                    pol.contract.sha256, robot.model_sha256)
            except OSError as exc:
                raise FalldataError(f"cannot write shard {index} to {storage.display}: {exc.strerror or exc}") from None
            shards.append(entry)
            write_meta()

    setup = WorkerSetup(policy=policy, robot_xml=robot_xml, config=config, n_envs=min(episodes_per_shard, 16))
    if executor == "ray":
        runner = RayExecutor(setup, ray_address, bar.episode)
    elif workers == 1:
        runner = InlineExecutor(setup, bar.episode)
    else:
        runner = ProcessExecutor(setup, workers, bar.episode)
    try:
        runner.run(next_shards, deliver)
    finally:
        runner.close()
        bar.close()
        storage.remove_temp_files()
    storage.write_json(STATS_PATH, aggregate_stats(storage, shards))
    after = totals(shards)
    return GenerateSummary(
        out_dir=storage.display,
        episodes=after["episodes"],
        falls=after["falls"],
        invalid=after["invalid"],
        frames=after["frames"],
        new_episodes=after["episodes"] - before["episodes"],
        elapsed_s=time.monotonic() - start_time,
        impact_times_s=_impact_times(storage, shards),
    )


def _impact_times(storage: Storage, shards: list[dict]) -> list[float]:
    times: list[float] = []
    for entry in shards:
        table = pq.read_table(storage.path(entry["episodes_file"]), columns=["impact_time_s"], filesystem=storage.fs)
        times.extend(v for v in table.column("impact_time_s").to_pylist() if v is not None)
    return times
