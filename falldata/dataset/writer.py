"""Turn simulated episodes into one shard: frame table, episode table, partial stats.

A shard's three files are each written atomically (temp + rename); the episode table is
written last and marks the shard complete.
"""

from __future__ import annotations

import hashlib
import json
from typing import Sequence

import numpy as np
import pyarrow as pa

from falldata import __version__
from falldata.dataset.layout import parquet_bytes, shard_files, shard_location
from falldata.dataset.storage import Storage
from falldata.sim.factors import FACTOR_NAMES
from falldata.sim.columns import INDEX_FEATURES, Feature
from falldata.sim.simulator import EpisodeResult

TASK = "walk under perturbations"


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


def write_shard(storage: Storage, shard_index: int, results, features, first_index, policy_sha256, robot_sha256) -> dict:
    """Write shard `shard_index`; returns its manifest entry."""
    files = shard_files(shard_index)
    data_bytes = parquet_bytes(frame_table(results, features, first_index))
    episodes_bytes = parquet_bytes(episode_table(results, shard_index, first_index, policy_sha256, robot_sha256))
    storage.write_atomic(files["data"], data_bytes)
    storage.write_atomic(files["stats"], json.dumps(partial_stats(results, features)).encode())
    storage.write_atomic(files["episodes"], episodes_bytes)       # last: marks the shard complete
    return {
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
        "data_sha256": hashlib.sha256(data_bytes).hexdigest(),
        "episodes_sha256": hashlib.sha256(episodes_bytes).hexdigest(),
        "data_bytes": len(data_bytes),
    }
