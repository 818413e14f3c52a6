"""Where things live in a falldata dataset directory (a LeRobotDataset v3 layout).

    DATASET/
      meta/info.json                          LeRobot v3 manifest: fps, features, totals
      meta/falldata.json                      falldata manifest: schema version, generator config,
                                              robot/policy ids, units, shards with checksums
      meta/stats.json                         per-feature mean/std/min/max/count
      meta/tasks.parquet                      LeRobot task table (one task)
      meta/episodes/chunk-XXX/file-XXX.parquet  one row per episode (falls, factors, impact)
      meta/stats_parts/chunk-XXX/file-XXX.json  per-shard partial statistics
      data/chunk-XXX/file-XXX.parquet         one row per 50 Hz step
      mcap/episode_XXXXXX.mcap                optional MCAP exports
      labels/NAME/...                         label sets (falldata label)

Shard k is file k % CHUNK_SIZE of chunk k // CHUNK_SIZE, in data/, meta/episodes/ and
meta/stats_parts/ alike.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from falldata.errors import FalldataError

CHUNK_SIZE = 1000
CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATS_PART_PATH = "meta/stats_parts/chunk-{chunk_index:03d}/file-{file_index:03d}.json"
INFO_PATH = "meta/info.json"
MANIFEST_PATH = "meta/falldata.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
TEMP_SUFFIX = ".tmp"
#: The one LeRobot task of every falldata dataset (meta/tasks.parquet, the episodes' `tasks`).
TASK = "walk under perturbations"


def shard_location(shard_index: int) -> dict[str, int]:
    return {"chunk_index": shard_index // CHUNK_SIZE, "file_index": shard_index % CHUNK_SIZE}


def shard_files(shard_index: int) -> dict[str, str]:
    """Paths of shard k's files, relative to the dataset root."""
    loc = shard_location(shard_index)
    return {
        "data": DATA_PATH.format(**loc),
        "episodes": EPISODES_PATH.format(**loc),
        "stats": STATS_PART_PATH.format(**loc),
    }


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write to a temporary name in the same folder, fsync, then rename over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=TEMP_SUFFIX)
    try:
        os.fchmod(fd, _FILE_MODE)     # mkstemp creates 0600; give the usual permissions
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


#: How falldata encodes every Parquet file it writes (shards, labels, damage trials).
PARQUET_OPTIONS = {"compression": "zstd", "compression_level": 3}


def _dictionary_columns(table: pa.Table) -> list[str]:
    """Columns worth dictionary-encoding: all but floating-point ones (and lists of them).

    Simulated floats almost never repeat; a dictionary page per float column only to fall
    back to plain encoding made a shard's frame table ~1.5x larger (972 vs 627 bytes/step on
    the lean columns of the demo dataset).
    """
    def floating(t: pa.DataType) -> bool:
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
            t = t.value_type
        return pa.types.is_floating(t)

    return [f.name for f in table.schema if not floating(f.type)]


def parquet_bytes(table: pa.Table) -> bytes:
    """`table` as a Parquet file in memory, for atomic_write_bytes / Storage."""
    sink = io.BytesIO()
    pq.write_table(table, sink, use_dictionary=_dictionary_columns(table), **PARQUET_OPTIONS)
    return sink.getvalue()


def atomic_write_json(path: Path, payload: dict) -> None:
    atomic_write_bytes(path, (json.dumps(payload, indent=2, sort_keys=False) + "\n").encode())


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FalldataError(f"{path} not found: not a falldata dataset?") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FalldataError(f"{path} is corrupted ({exc})") from None


def remove_temp_files(root: Path) -> int:
    """Delete leftovers of an interrupted write; returns how many were removed."""
    count = 0
    for tmp in root.rglob(f"*{TEMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)
        count += 1
    return count
