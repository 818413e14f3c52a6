"""`falldata generate`: simulate episodes in worker processes and store them as shards.

Shard k holds episodes [k*S, (k+1)*S) (S = episodes_per_shard). Workers simulate whole
shards; the parent writes them strictly in shard order, so the global frame `index` is
contiguous and a run stopped anywhere leaves a prefix of complete shards. Re-running with
the same config resumes after the last complete shard; another config is refused.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from falldata import SCHEMA_VERSION, __version__
from falldata.config import EpisodeConfig, GenerateConfig
from falldata.dataset.layout import (
    CHUNK_SIZE, CODEBASE_VERSION, DATA_PATH, INFO_PATH, MANIFEST_PATH, STATS_PATH, TASKS_PATH,
    atomic_write_bytes, atomic_write_json, read_json, remove_temp_files, shard_paths,
)
from falldata.dataset.writer import TASK, write_shard
from falldata.episode import sample_episode
from falldata.errors import FalldataError
from falldata.factors import FACTOR_NAMES
from falldata.factors.cooccurrence import load_table, table_from_json
from falldata.features import INDEX_FEATURES, frame_features
from falldata.nominal import CONTROL_DT_S, NominalPolicy
from falldata.robot import SIM_DT_S, SUBSTEPS, build_robot
from falldata.simulator import FallSimulator

FPS = int(round(1.0 / CONTROL_DT_S))


@dataclass
class GenerateSummary:
    out_dir: Path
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


# -- worker side --------------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(policy: str, robot_xml, config: GenerateConfig, n_envs: int, progress) -> None:
    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract, robot_xml)
    _WORKER.update(
        policy=pol, robot=robot, config=config, table=table_from_json(config.factor_table),
        sim=FallSimulator(robot, pol, config, n_envs), progress=progress,
    )


def shard_episode_ids(shard_index: int, episodes_per_shard: int, episode_limit: int | None) -> range:
    """Episodes of shard k: [k*S, (k+1)*S), cut at the requested episode count."""
    first = shard_index * episodes_per_shard
    last = first + episodes_per_shard
    return range(first, last if episode_limit is None else min(last, episode_limit))


def _simulate_shard(shard_index: int, episode_limit: int | None):
    w = _WORKER
    config = w["config"]
    specs = [
        sample_episode(config, w["table"], w["policy"].contract.command_ranges, i)
        for i in shard_episode_ids(shard_index, config.episodes_per_shard, episode_limit)
    ]

    def report(result):
        if w["progress"] is not None:
            w["progress"].put(bool(result.fell))

    return shard_index, w["sim"].run(specs, on_episode=report)


# -- parent side --------------------------------------------------------------------------
def _check_writable(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".falldata-write-probe"
        probe.write_bytes(b"x" * 4096)
        probe.unlink()
    except OSError as exc:
        raise FalldataError(f"output directory {out_dir} is not writable: {exc.strerror or exc}") from None


def _existing_shards(out_dir: Path, config_hash: str, episodes_per_shard: int) -> list[dict]:
    manifest_path = out_dir / MANIFEST_PATH
    if not manifest_path.exists():
        if out_dir.exists() and any(out_dir.iterdir()):
            raise FalldataError(f"{out_dir} exists and is not a falldata dataset; choose an empty or new directory")
        return []
    manifest = read_json(manifest_path)
    if manifest.get("config_hash") != config_hash:
        raise FalldataError(
            f"{out_dir} was written with another config (hash {manifest.get('config_hash')} != {config_hash}); "
            "use a new directory or the same options"
        )
    remove_temp_files(out_dir)
    shards = []
    for entry in sorted(manifest.get("shards", []), key=lambda e: e["shard_index"]):
        if entry["shard_index"] != len(shards):
            break
        paths = shard_paths(out_dir, entry["shard_index"])
        if not (paths["data"].exists() and paths["episodes"].exists()):
            break
        shards.append(entry)
    # A short last shard (an earlier, smaller --episodes) is regenerated in full.
    if shards and shards[-1]["episodes"] < episodes_per_shard:
        shards.pop()
    # Files of shards beyond the manifest's prefix (a run killed between write and manifest
    # update) are dropped; they are regenerated identically.
    k = len(shards)
    while any(p.exists() for p in shard_paths(out_dir, k).values()):
        for p in shard_paths(out_dir, k).values():
            p.unlink(missing_ok=True)
        k += 1
    return shards


def _info_json(features, shards, config: GenerateConfig) -> dict:
    episodes = sum(s["episodes"] for s in shards)
    frames = sum(s["frames"] for s in shards)
    feats = {
        name: {"dtype": f.dtype, "shape": list(f.shape), "names": None} for name, f in INDEX_FEATURES.items()
    }
    for name, f in features.items():
        feats[name] = {"dtype": f.dtype, "shape": list(f.shape), "names": list(f.names) if f.names else None,
                       "unit": f.unit, "description": f.description}
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "unitree_g1_29dof",
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNK_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": FPS,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
    }


def _manifest(config, config_hash, policy, robot, shards, features) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "falldata_version": __version__,
        "config_hash": config_hash,
        "config": config.to_json(),
        "policy": {
            "name": config.policy, "sha256": policy.contract.sha256,
            "dof_names": list(policy.contract.dof_names), "kp": policy.contract.kp.tolist(),
            "kd": policy.contract.kd.tolist(), "default_joint_pos": policy.contract.default_joint_pos.tolist(),
            "action_scale": policy.contract.action_scale,
            "command_ranges": {k: list(v) for k, v in policy.contract.command_ranges.items()},
        },
        "robot": {
            "xml": str(robot.xml_path), "sha256": robot.model_sha256,
            "joint_names": list(robot.joint_names), "body_names": list(robot.body_names),
            "protected_parts": {p: [robot.geom_names[g] for g in ids] for p, ids in robot.protected_geom_ids.items()},
            "torque_limit_nm": robot.torque_limit.tolist(), "joint_range_rad": robot.joint_range.tolist(),
            "body_mass_kg": robot.body_mass.tolist(),
        },
        "sim": {"sim_dt_s": SIM_DT_S, "substeps": SUBSTEPS, "control_dt_s": CONTROL_DT_S, "fps": FPS},
        "factor_names": list(FACTOR_NAMES),
        "units": {name: f.unit for name, f in features.items()},
        "totals": {
            "episodes": sum(s["episodes"] for s in shards), "frames": sum(s["frames"] for s in shards),
            "falls": sum(s["falls"] for s in shards), "invalid": sum(s["invalid"] for s in shards),
        },
        "shards": shards,
    }


def aggregate_stats(out_dir: Path, shards: list[dict]) -> dict:
    import json

    totals: dict[str, dict] = {}
    for entry in shards:
        part = json.loads(shard_paths(out_dir, entry["shard_index"])["stats"].read_text())
        for name, s in part.items():
            t = totals.setdefault(name, {"count": 0, "sum": 0.0, "sumsq": 0.0, "min": np.inf, "max": -np.inf})
            t["count"] += s["count"]
            t["sum"] = t["sum"] + np.asarray(s["sum"])
            t["sumsq"] = t["sumsq"] + np.asarray(s["sumsq"])
            t["min"] = np.minimum(t["min"], s["min"])
            t["max"] = np.maximum(t["max"], s["max"])
    stats = {}
    for name, t in totals.items():
        mean = t["sum"] / max(t["count"], 1)
        std = np.sqrt(np.maximum(t["sumsq"] / max(t["count"], 1) - mean**2, 0.0))
        stats[name] = {"mean": mean.tolist(), "std": std.tolist(), "min": np.asarray(t["min"]).tolist(),
                       "max": np.asarray(t["max"]).tolist(), "count": [t["count"]]}
    return stats


def _write_tasks(out_dir: Path) -> None:
    import io

    import pyarrow as pa

    sink = io.BytesIO()
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": [TASK]}), sink)
    atomic_write_bytes(out_dir / TASKS_PATH, sink.getvalue())


class _Progress:
    """A rich progress bar with episodes/s, falls and ETA; silent when disabled."""

    def __init__(self, total: int | None, done: int, falls: int, enabled: bool, target_falls: int | None):
        self.enabled, self.falls, self.done = enabled, falls, done
        self.target_falls = target_falls
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("[bold]generate"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]:.2f} ep/s"), TextColumn("falls {task.fields[falls]}"),
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        )
        self.start = time.monotonic()
        self.new = 0
        unit_total = target_falls if target_falls is not None else total
        self.task = self.bar.add_task("generate", total=unit_total, completed=falls if target_falls else done,
                                      rate=0.0, falls=falls)
        self.bar.start()

    def episode(self, fell: bool) -> None:
        self.done += 1
        self.falls += int(fell)
        if not self.enabled:
            return
        self.new += 1
        rate = self.new / max(time.monotonic() - self.start, 1e-9)
        completed = self.falls if self.target_falls is not None else self.done
        self.bar.update(self.task, completed=completed, rate=rate, falls=self.falls)

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()


def generate_dataset(
    out_dir: Path,
    episodes: int | None = None,
    falls: int | None = None,
    max_factors: int = 3,
    seed: int = 0,
    workers: int | None = None,
    policy: str = "ppo",
    robot_xml: Path | None = None,
    factor_weights: Path | None = None,
    episodes_per_shard: int = 16,
    progress: bool = True,
    episode_config: EpisodeConfig = EpisodeConfig(),
) -> GenerateSummary:
    """Generate (or resume) a dataset until `episodes` episodes or `falls` falls exist."""
    if (episodes is None) == (falls is None):
        raise FalldataError("give exactly one of --episodes N or --falls N")
    target = episodes if episodes is not None else falls
    if target is None or target < 1:
        raise FalldataError("--episodes/--falls must be a positive count")
    if not 1 <= max_factors <= 3:
        raise FalldataError(f"--factors must be in 1..3, got {max_factors}")
    if episodes_per_shard < 1:
        raise FalldataError("--shard-size must be positive")
    if episode_config.post_impact_s < 0 or episode_config.recovery_window_s <= 0 or episode_config.command_resample_s < 0:
        raise FalldataError("--post-impact-s and --command-resample-s must be >= 0, --recovery-window-s > 0")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise FalldataError("--workers must be positive")
    out_dir = Path(out_dir)

    # Validate every input before anything is written.
    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract, robot_xml)
    table = load_table(factor_weights)
    config = GenerateConfig(
        seed=seed, max_factors=max_factors, policy=policy, policy_sha256=pol.contract.sha256,
        robot_sha256=robot.model_sha256, factor_table=table.to_json(), episodes_per_shard=episodes_per_shard,
        episode=episode_config,
    )
    config_hash = config.config_hash()
    features = frame_features(robot)

    shards = _existing_shards(out_dir, config_hash, episodes_per_shard)
    _check_writable(out_dir)
    fresh = not shards and not (out_dir / MANIFEST_PATH).exists()

    def have() -> int:
        return sum(s["falls"] if falls is not None else s["episodes"] for s in shards)

    def write_meta() -> None:
        atomic_write_json(out_dir / INFO_PATH, _info_json(features, shards, config))
        atomic_write_json(out_dir / MANIFEST_PATH, _manifest(config, config_hash, pol, robot, shards, features))

    if fresh:
        _write_tasks(out_dir)
        write_meta()
    start_time = time.monotonic()
    new_episodes = 0
    n_envs = min(episodes_per_shard, 16)
    done_eps = sum(s["episodes"] for s in shards)
    done_falls = sum(s["falls"] for s in shards)
    bar = _Progress(episodes, done_eps, done_falls, progress, falls)

    def commit(shard_index: int, results) -> None:
        nonlocal new_episodes
        first_index = shards[-1]["first_index"] + shards[-1]["frames"] if shards else 0
        try:
            entry = write_shard(out_dir, shard_index, results, features, first_index,
                                pol.contract.sha256, robot.model_sha256)
        except OSError as exc:
            raise FalldataError(f"cannot write shard {shard_index} to {out_dir}: {exc.strerror or exc}") from None
        shards.append(entry)
        new_episodes += len(results)
        write_meta()

    try:
        if workers == 1:
            _init_worker(policy, robot_xml, config, n_envs, None)
            next_shard = len(shards)
            while have() < target:
                _WORKER["progress"] = _CallbackQueue(bar)
                commit(next_shard, _simulate_shard(next_shard, episodes)[1])
                next_shard += 1
        else:
            _run_pool(workers, policy, robot_xml, config, n_envs, shards, have, target, commit, bar, episodes)
    finally:
        bar.close()
        remove_temp_files(out_dir)
    atomic_write_json(out_dir / STATS_PATH, aggregate_stats(out_dir, shards))
    impact_times = _impact_times(out_dir, shards)
    return GenerateSummary(
        out_dir=out_dir,
        episodes=sum(s["episodes"] for s in shards),
        falls=sum(s["falls"] for s in shards),
        invalid=sum(s["invalid"] for s in shards),
        frames=sum(s["frames"] for s in shards),
        new_episodes=new_episodes,
        elapsed_s=time.monotonic() - start_time,
        impact_times_s=impact_times,
    )


class _CallbackQueue:
    """In-process stand-in for the workers' progress queue."""

    def __init__(self, bar):
        self.bar = bar

    def put(self, fell: bool) -> None:
        self.bar.episode(fell)


def _run_pool(workers, policy, robot_xml, config, n_envs, shards, have, target, commit, bar, episode_limit) -> None:
    context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    progress_queue = context.Queue()
    next_shard = len(shards)
    finished: dict[int, list] = {}
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_init_worker,
        initargs=(policy, robot_xml, config, n_envs, progress_queue),
    ) as pool:
        in_flight = set()
        try:
            while True:
                # Keep two shards per worker in flight while more may be needed.
                while (have() < target and len(in_flight) < 2 * workers
                       and len(shard_episode_ids(next_shard, config.episodes_per_shard, episode_limit)) > 0):
                    in_flight.add(pool.submit(_simulate_shard, next_shard, episode_limit))
                    next_shard += 1
                if not in_flight:
                    break
                done, in_flight = wait(in_flight, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(progress_queue, bar)
                for future in done:
                    index, results = future.result()
                    finished[index] = results
                while len(shards) in finished and have() < target:
                    commit(len(shards), finished.pop(len(shards)))
                if have() >= target:
                    for future in in_flight:
                        future.cancel()
                    break
        finally:
            _drain(progress_queue, bar)
            for future in in_flight:
                future.cancel()


def _drain(progress_queue, bar) -> None:
    while True:
        try:
            bar.episode(progress_queue.get_nowait())
        except queue_module.Empty:
            return
        except (OSError, ValueError):
            return


def _impact_times(out_dir: Path, shards: list[dict]) -> list[float]:
    times: list[float] = []
    for entry in shards:
        table = pq.read_table(out_dir / entry["episodes_file"], columns=["impact_time_s"])
        times.extend(v for v in table.column("impact_time_s").to_pylist() if v is not None)
    return times

