"""Write a dataset: simulated episodes into shards, the shards and manifests onto storage.

`encode_shard` turns one shard's episodes into the bytes of its three files (frame table,
episode table, partial stats); the writer stores each atomically (temp + rename), the
episode table last, which marks the shard complete. `DatasetWriter` owns a whole dataset while it is generated:
create or resume it, add shards in shard order, save the manifests, finalize.
"""

from __future__ import annotations

import hashlib
import json
import sys
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from falldata import __version__
from falldata.dataset.layout import (
    INFO_PATH, MANIFEST_PATH, STATS_PATH, TASK, TASKS_PATH, parquet_bytes, shard_files, shard_location,
)
from falldata.dataset.manifest import (
    aggregate_stats, falldata_json, info_json, physics_build_problem, shard_problem, tasks_parquet, totals,
)
from falldata.dataset.storage import Storage
from falldata.errors import FalldataError
from falldata.sim.factors import FACTOR_NAMES
from falldata.sim.columns import INDEX_FEATURES, Feature
from falldata.sim.simulator import EpisodeResult

__all__ = ["TASK", "DatasetWriter", "encode_shard"]


def _arrow_type(feature: Feature) -> pa.DataType:
    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[feature.dtype]
    # LeRobot (datasets.Value) reads a feature of shape [1] as a plain column, not a 1-list.
    return scalar if feature.shape in ((), (1,)) else pa.list_(scalar, int(np.prod(feature.shape)))


def frame_schema(features: dict[str, Feature]) -> pa.Schema:
    fields = [pa.field(name, _arrow_type(f)) for name, f in INDEX_FEATURES.items()]
    fields += [pa.field(name, _arrow_type(f), metadata={"unit": f.unit}) for name, f in features.items()]
    return pa.schema(fields)


def _column(values: np.ndarray, arrow_type: pa.DataType) -> pa.Array:
    if isinstance(arrow_type, pa.FixedSizeListType):
        flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=arrow_type.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, arrow_type.list_size)
    return pa.array(values.reshape(-1), type=arrow_type)


def frame_table(results: Sequence[EpisodeResult], features: dict[str, Feature], first_index: int) -> pa.Table:
    schema = frame_schema(features)
    lengths = [r.length for r in results]
    total = int(sum(lengths))
    columns = {
        "timestamp": np.concatenate([r.frames["timestamp"] for r in results]).astype(np.float32),
        "frame_index": np.concatenate([np.arange(n) for n in lengths]).astype(np.int64),
        "episode_index": np.repeat([r.spec.episode_index for r in results], lengths).astype(np.int64),
        "index": np.arange(first_index, first_index + total, dtype=np.int64),
        "task_index": np.zeros(total, dtype=np.int64),
    }
    for name in features:
        columns[name] = np.concatenate([r.frames[name] for r in results])
    arrays = [_column(columns[f.name], f.type) for f in schema]
    return pa.Table.from_arrays(arrays, schema=schema)


def episode_record(result: EpisodeResult) -> dict:
    """The per-episode row (JSON-able); `factors_json` holds every sampled and realised value."""
    spec = result.spec
    factors = result.factor_records()
    onsets = [f["onset_s"] for f in factors if f["onset_s"] is not None]
    return {
        "episode_index": spec.episode_index,
        "tasks": [TASK],
        "length": result.length,
        "seed": spec.seed,
        "factors": [d.name for d in spec.factors],
        **{f"factor.{name}": any(d.name == name for d in spec.factors) for name in FACTOR_NAMES},
        "factors_json": json.dumps(factors, separators=(",", ":")),
        "n_factors": len(spec.factors),
        "onset_s": min(onsets) if onsets else None,
        "warmup_s": spec.warmup_s,
        "initial_yaw_rad": spec.initial_yaw_rad,
        "command_vx_m_s": float(spec.commands[0][0]),
        "command_vy_m_s": float(spec.commands[0][1]),
        "command_yaw_rate_rad_s": float(spec.commands[0][2]),
        "commands_json": json.dumps({"period_s": spec.command_period_s if np.isfinite(spec.command_period_s) else None,
                                     "commands": np.asarray(spec.commands).tolist()}),
        "fell": result.fell,
        "outcome": result.outcome,
        "n_contact_events": sum(not e["became_fall"] for e in result.contact_events),
        "contact_events_json": json.dumps(result.contact_events, separators=(",", ":")),
        "impact_time_s": result.impact_time_s,
        "impact_sim_step": result.impact_sim_step,
        "impact_body": result.impact_body,
        "impact_geom": result.impact_geom,
        "duration_s": result.duration_s,
        "valid": result.valid,
        "invalid_reason": result.invalid_reason,
    }


EPISODE_SCHEMA = pa.schema(
    [
        ("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
        ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
        ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64()),
        ("seed", pa.int64()), ("factors", pa.list_(pa.string())),
        *[(f"factor.{name}", pa.bool_()) for name in FACTOR_NAMES],
        ("factors_json", pa.string()), ("n_factors", pa.int64()), ("onset_s", pa.float64()),
        ("warmup_s", pa.float64()), ("initial_yaw_rad", pa.float64()),
        ("command_vx_m_s", pa.float64()), ("command_vy_m_s", pa.float64()), ("command_yaw_rate_rad_s", pa.float64()),
        ("commands_json", pa.string()),
        ("fell", pa.bool_()), ("outcome", pa.string()), ("n_contact_events", pa.int64()),
        ("contact_events_json", pa.string()), ("impact_time_s", pa.float64()), ("impact_sim_step", pa.int64()),
        ("impact_body", pa.string()), ("impact_geom", pa.string()), ("duration_s", pa.float64()),
        ("valid", pa.bool_()), ("invalid_reason", pa.string()),
        ("policy_sha256", pa.string()), ("robot_sha256", pa.string()), ("falldata_version", pa.string()),
    ]
)


def episode_table(results, shard_index, first_index, policy_sha256, robot_sha256) -> pa.Table:
    loc = shard_location(shard_index)
    rows, start = [], first_index
    for result in results:
        row = episode_record(result)
        row.update({
            "data/chunk_index": loc["chunk_index"], "data/file_index": loc["file_index"],
            "dataset_from_index": start, "dataset_to_index": start + result.length,
            "meta/episodes/chunk_index": loc["chunk_index"], "meta/episodes/file_index": loc["file_index"],
            "policy_sha256": policy_sha256, "robot_sha256": robot_sha256, "falldata_version": __version__,
        })
        rows.append(row)
        start += result.length
    return pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA)


def partial_stats(results: Sequence[EpisodeResult], features: dict[str, Feature]) -> dict:
    """count / sum / sum of squares / min / max per element of every numeric feature."""
    parts = {}
    for name, feature in features.items():
        if feature.dtype == "bool":
            continue
        values = np.concatenate([r.frames[name] for r in results]).astype(np.float64)
        values = values.reshape(len(values), -1)
        parts[name] = {
            "count": int(values.shape[0]),
            "sum": values.sum(axis=0).tolist(),
            "sumsq": np.square(values).sum(axis=0).tolist(),
            "min": values.min(axis=0).tolist(),
            "max": values.max(axis=0).tolist(),
        }
    return parts


def encode_shard(shard_index: int, results, features, first_index, policy_sha256, robot_sha256) -> tuple[dict, dict]:
    """Shard `shard_index` in memory: ({"data"|"stats"|"episodes": file bytes}, its manifest entry)."""
    files = shard_files(shard_index)
    payloads = {
        "data": parquet_bytes(frame_table(results, features, first_index)),
        "stats": json.dumps(partial_stats(results, features)).encode(),
        "episodes": parquet_bytes(episode_table(results, shard_index, first_index, policy_sha256, robot_sha256)),
    }
    entry = {
        "shard_index": shard_index,
        "data_file": files["data"],
        "episodes_file": files["episodes"],
        "episodes": len(results),
        "frames": int(sum(r.length for r in results)),
        "falls": int(sum(r.fell for r in results)),
        "recovered_contact": int(sum(r.outcome == "recovered_contact" for r in results)),
        "invalid": int(sum(not r.valid for r in results)),
        "first_episode": results[0].spec.episode_index,
        "first_index": first_index,
        "data_sha256": hashlib.sha256(payloads["data"]).hexdigest(),
        "episodes_sha256": hashlib.sha256(payloads["episodes"]).hexdigest(),
        "data_bytes": len(payloads["data"]),
    }
    return payloads, entry


def _store_shard(storage: Storage, shard_index: int, payloads: dict) -> None:
    files = shard_files(shard_index)
    for key in ("data", "stats", "episodes"):           # episodes last: marks the shard complete
        storage.write_atomic(files[key], payloads[key])


def _to_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


#: Manifest fields a re-simulated shard must reproduce for the shards after it to stay valid.
_SHAPE_KEYS = ("shard_index", "first_episode", "episodes", "frames", "first_index")
#: The manifests (which list every shard) are saved after every new shard while the dataset has
#: fewer than this many, then after every len(shards) // MANIFEST_SAVE_FRACTION new shards, and
#: always at `close` and `finalize`: saving after every shard rewrote O(shards^2) bytes over a
#: run (2.7 MB per save at 5,120 shards, paper scale), while a run killed without `close` now
#: loses at most 1/64 of its shards from the manifest (their files are deleted and regenerated
#: identically on resume, see _resume).
MANIFEST_SAVE_FRACTION = 64


class DatasetWriter:
    """The one owner of a dataset directory while it is generated.

    create or resume (`open`) -> `add` shards as they are simulated -> `save` (after each of the
    first MANIFEST_SAVE_FRACTION shards, then less often) -> `finalize`. Shard k holds episodes
    [k*S, (k+1)*S); shards are written strictly in shard order, so the global frame `index` is
    contiguous and a run stopped anywhere leaves a prefix of complete shards.

    Resuming checks the config hash, then verifies every shard the manifest records (its data
    and episode files against their sha256, its partial statistics by reading them back). A
    damaged or missing shard is listed in `repairs` with the episodes it must hold; episodes
    are deterministic from (seed, episode index, config), so once re-simulated and `add`ed it
    is rewritten with the recorded bytes. `finalize` refuses to finish while a repair is
    outstanding, so a run never ends with success over a damaged dataset.
    """

    def __init__(self, storage: Storage, config, policy, robot, features: dict[str, Feature],
                 log: Callable[[str], None] | None = None, manifest_extra: dict | None = None):
        self.storage, self.config, self.policy, self.robot, self.features = storage, config, policy, robot, features
        self.manifest_extra = dict(manifest_extra or {})    # further top-level keys of meta/falldata.json
        self.log = log or _to_stderr
        self.shards: list[dict] = []            # manifest entries of the complete shard prefix
        self.repairs: dict[int, dict] = {}      # shard index -> recorded entry, to be re-simulated
        self.resimulated_episodes = 0
        self._pending: dict[int, list] = {}     # simulated shards waiting for their predecessors
        self._key, self._target = "episodes", None
        self._saved_shards = 0                  # len(shards) at the last save of the manifests

    # -- create / resume -----------------------------------------------------------------------
    def open(self, key: str = "episodes", target: int | None = None) -> None:
        """Create the dataset, or resume the one in storage, until totals()[key] reaches `target`.

        Refuses a non-empty folder that is not a falldata dataset and a dataset written with
        another config, before anything is written.
        """
        if key not in ("episodes", "falls"):
            raise ValueError(f"key must be 'episodes' or 'falls', got {key!r}")
        self._key, self._target = key, target
        storage = self.storage
        manifest = self._read_manifest()
        storage.check_writable()
        if manifest is None:
            storage.write_atomic(TASKS_PATH, tasks_parquet())
            self.save()
            return
        storage.remove_temp_files()
        changed = self._resume(manifest)
        self._check_tasks()
        if changed:
            self.save()
        else:
            self._check_info()
            self._saved_shards = len(self.shards)       # the manifest lists these

    def _read_manifest(self) -> dict | None:
        storage = self.storage
        if not storage.exists(MANIFEST_PATH):
            if not storage.is_empty_or_missing():
                raise FalldataError(f"{storage.display} exists and is not a falldata dataset; "
                                    "choose an empty or new directory")
            return None
        try:
            manifest = json.loads(storage.read_bytes(MANIFEST_PATH))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FalldataError(f"{storage.display}/{MANIFEST_PATH} is corrupted ({exc})") from None
        config_hash = self.config.config_hash()
        if manifest.get("config_hash") != config_hash:
            raise FalldataError(
                f"{storage.display} was written with another config (hash {manifest.get('config_hash')} != "
                f"{config_hash}); use a new directory or the same options"
            )
        problem = physics_build_problem(manifest)
        if problem is not None:
            raise FalldataError(f"{storage.display} cannot be resumed: {problem}")
        return manifest

    def _resume(self, manifest: dict) -> bool:
        """Take the manifest's shard prefix, schedule repairs, drop what lies beyond; True if the manifest changes."""
        storage = self.storage
        recorded = sorted(manifest.get("shards", []), key=lambda e: e["shard_index"])
        for entry in recorded:
            if entry["shard_index"] != len(self.shards):
                break
            self.shards.append(entry)
        changed = len(self.shards) != len(recorded)
        # A short last shard (an earlier, smaller --episodes) is regenerated in full when the
        # target needs episodes beyond it; otherwise it is kept.
        if (self.shards and self.shards[-1]["episodes"] < self.config.episodes_per_shard
                and self.wants_more()):
            self.shards.pop()
            changed = True
        stats_keys = {name for name, f in self.features.items() if f.dtype != "bool"}
        for entry in self.shards:
            problem = shard_problem(storage, entry, stats_keys)
            if problem is not None:
                relative, what = problem
                self.log(f"re-simulating shard {entry['shard_index']}: {relative} {what}")
                self.repairs[entry["shard_index"]] = entry
        # Files beyond the kept prefix (a run killed between a shard's rename and the manifest
        # update, or a dropped short shard) are deleted; they are regenerated identically.
        k = len(self.shards)
        while any(storage.exists(f) for f in shard_files(k).values()):
            for f in shard_files(k).values():
                storage.delete(f)
            k += 1
        return changed

    def _check_tasks(self) -> None:
        """meta/tasks.parquet is the same for every dataset: rewrite it when it is missing or unreadable."""
        if not self.storage.exists(TASKS_PATH):
            what = "missing"
        else:
            try:
                table = pq.read_table(self.storage.path(TASKS_PATH), filesystem=self.storage.fs)
                if table.column("task").to_pylist() == [TASK] and table.column("task_index").to_pylist() == [0]:
                    return
            except (pa.ArrowInvalid, KeyError, OSError):
                pass
            what = "unreadable"
        self.log(f"rewriting {TASKS_PATH}: {what}")
        self.storage.write_atomic(TASKS_PATH, tasks_parquet())

    def _check_info(self) -> None:
        """meta/info.json follows from the shards: rewrite it when it does not match them."""
        expected = info_json(self.features, self.shards, self.config.record)
        if not self.storage.exists(INFO_PATH):
            what = "missing"
        else:
            try:
                if json.loads(self.storage.read_bytes(INFO_PATH)) == expected:
                    return
                what = "does not match the shards"
            except (json.JSONDecodeError, UnicodeDecodeError):
                what = "unreadable"
        self.log(f"rewriting {INFO_PATH}: {what}")
        self.storage.write_json(INFO_PATH, expected)

    # -- what to simulate ----------------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        return totals(self.shards)

    def wants_more(self) -> bool:
        """Whether the target needs shards beyond the complete prefix."""
        return self._target is None or self.totals()[self._key] < self._target

    def repair_tasks(self) -> list[tuple[int, int]]:
        """(shard index, episode limit) of every shard still to be re-simulated."""
        return [(k, e["first_episode"] + e["episodes"]) for k, e in sorted(self.repairs.items())]

    @property
    def next_shard(self) -> int:
        """The first shard index not in the dataset yet."""
        return len(self.shards)

    # -- add / save / finalize -----------------------------------------------------------------
    def add(self, shard_index: int, results: list) -> None:
        """A simulated shard: repairs are rewritten at once, new shards once their predecessors are in.

        New shards arriving after the target is reached are dropped.
        """
        if shard_index in self.repairs:
            self._repair(shard_index, results)
            return
        if shard_index < len(self.shards):
            return                                              # already in the dataset
        self._pending[shard_index] = results
        while len(self.shards) in self._pending and self.wants_more():
            index = len(self.shards)
            first_index = self.shards[-1]["first_index"] + self.shards[-1]["frames"] if self.shards else 0
            payloads, entry = self._encode(index, self._pending.pop(index), first_index)
            self._store(index, payloads)
            self.shards.append(entry)
            if len(self.shards) - self._saved_shards >= max(1, len(self.shards) // MANIFEST_SAVE_FRACTION):
                self.save()

    def _repair(self, shard_index: int, results: list) -> None:
        recorded = self.repairs[shard_index]
        payloads, entry = self._encode(shard_index, results, recorded["first_index"])
        if any(entry[k] != recorded.get(k) for k in _SHAPE_KEYS):
            raise FalldataError(
                f"re-simulated shard {shard_index} does not match the manifest ({entry['frames']} frames, "
                f"{recorded.get('frames')} recorded): this setup does not reproduce {self.storage.display}; "
                "regenerate it in a new directory"
            )
        self._store(shard_index, payloads)
        del self.repairs[shard_index]
        self.resimulated_episodes += entry["episodes"]
        if entry != recorded:
            # Same episodes and frame ranges, other bytes (floating point differs on this machine):
            # the shard is sound and the manifest now records what is on disk.
            self.log(f"shard {shard_index}: re-simulated with other bytes than recorded; manifest updated")
            self.shards[shard_index] = entry
            self.save()

    def _encode(self, shard_index: int, results: list, first_index: int) -> tuple[dict, dict]:
        return encode_shard(shard_index, results, self.features, first_index,
                            self.policy.sha256, self.robot.model_sha256)

    def _store(self, shard_index: int, payloads: dict) -> None:
        try:
            _store_shard(self.storage, shard_index, payloads)
        except OSError as exc:
            raise FalldataError(f"cannot write shard {shard_index} to {self.storage.display}: "
                                f"{exc.strerror or exc}") from None

    def save(self) -> None:
        """meta/info.json and meta/falldata.json for the shards written so far."""
        self.storage.write_json(INFO_PATH, info_json(self.features, self.shards, self.config.record))
        manifest = falldata_json(self.config, self.policy, self.robot, self.shards, self.features)
        self.storage.write_json(MANIFEST_PATH, {**manifest, **self.manifest_extra})
        self._saved_shards = len(self.shards)

    def _save_unsaved(self) -> None:
        if self._saved_shards != len(self.shards):
            self.save()

    def finalize(self) -> None:
        """The manifests and meta/stats.json; refused while a damaged shard has not been re-simulated."""
        self._save_unsaved()
        if self.repairs:
            raise FalldataError(f"{self.storage.display}: damaged shards {sorted(self.repairs)} were not "
                                "re-simulated; the dataset is incomplete (run the same command again)")
        self.storage.write_json(STATS_PATH, aggregate_stats(self.storage, self.shards))

    def close(self) -> None:
        """Save the manifests for every shard stored and remove leftovers of interrupted writes
        (also after a failed run)."""
        try:
            self._save_unsaved()
        except (FalldataError, OSError) as exc:        # the failure being handled may be the storage's
            self.log(f"could not save the manifests at close ({exc}); a resumed run re-simulates "
                     f"shards {self._saved_shards}..{len(self.shards) - 1}")
        self.storage.remove_temp_files()
