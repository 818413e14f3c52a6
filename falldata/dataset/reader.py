"""Read a falldata dataset: manifests, the episode table, and frames of one or all episodes.

Plain pyarrow/polars do the work; nothing here is needed to read the files, it only adds
validation and one-line errors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from falldata.dataset.layout import INFO_PATH, MANIFEST_PATH
from falldata.dataset.storage import Storage
from falldata.errors import FalldataError
from falldata.sim.columns import RECORD_PROFILES


@dataclass
class Dataset:
    root: Path | str
    info: dict
    manifest: dict
    storage: Storage

    @property
    def shards(self) -> list[dict]:
        return self.manifest["shards"]

    @property
    def recording_profile(self) -> str:
        """Which frame columns the dataset stores (falldata.sim.columns.RECORD_PROFILES)."""
        return self.info.get("recording_profile", "full")

    @property
    def stored_columns(self) -> set[str]:
        return set(self.info.get("features", {}))

    def _check_stored(self, columns: Sequence[str] | None) -> None:
        absent = [c for c in columns or () if c not in self.stored_columns]
        if absent:
            dropped = RECORD_PROFILES.get(self.recording_profile, ())
            why = (f"the {self.recording_profile} recording profile leaves {', '.join(absent)} out "
                   "(falldata.resimulate recomputes such columns exactly; or generate with --record full)"
                   if all(c in dropped for c in absent) else f"no column {', '.join(absent)}")
            raise FalldataError(f"dataset {self.root}: {why}")

    def _read(self, relative: str, columns: Sequence[str] | None = None, filters=None) -> pa.Table:
        try:
            return pq.read_table(self.storage.path(relative), columns=list(columns) if columns else None,
                                 filters=filters, filesystem=self.storage.fs)
        except FileNotFoundError:
            raise FalldataError(f"dataset {self.root}: missing shard file {relative}") from None
        except (pa.ArrowInvalid, OSError) as exc:
            raise FalldataError(f"dataset {self.root}: corrupted shard {relative} ({str(exc).splitlines()[0]})") from None

    def episodes(self) -> pl.DataFrame:
        """One row per episode, in episode order."""
        if not self.shards:
            raise FalldataError(f"dataset {self.root} has no episodes yet")
        tables = [self._read(s["episodes_file"]) for s in self.shards]
        return pl.from_arrow(pa.concat_tables(tables)).sort("episode_index")

    def episode_row(self, episode_index: int) -> dict:
        rows = self.episodes().filter(pl.col("episode_index") == episode_index)
        if rows.height == 0:
            raise FalldataError(f"dataset {self.root} has no episode {episode_index}")
        return rows.row(0, named=True)

    def _shard_of(self, episode_index: int) -> dict:
        for shard in self.shards:
            if shard["first_episode"] <= episode_index < shard["first_episode"] + shard["episodes"]:
                return shard
        raise FalldataError(f"dataset {self.root} has no episode {episode_index}")

    def episode_frames(self, episode_index: int, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Columns of one episode as numpy arrays [length, *shape] (list columns stacked)."""
        self._check_stored(columns)
        shard = self._shard_of(episode_index)
        table = self._read(shard["data_file"], columns, filters=[("episode_index", "=", episode_index)])
        return table_to_numpy(table)

    def shard_frames(self, episode_index: int, columns: Sequence[str]) -> dict[int, dict[str, np.ndarray]]:
        """`columns` of every episode in the shard that holds `episode_index`, read in one pass:
        {episode index: {column: [length, *shape]}} (episode_frames for a whole shard)."""
        columns = [c for c in dict.fromkeys(columns) if c != "episode_index"]
        self._check_stored(columns)
        data = table_to_numpy(self._read(self._shard_of(episode_index)["data_file"], ["episode_index", *columns]))
        episode = data.pop("episode_index")
        starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
        ends = np.r_[starts[1:], len(episode)]
        return {int(episode[a]): {c: values[a:b] for c, values in data.items()} for a, b in zip(starts, ends)}

    def frames(self, columns: Sequence[str] | None = None) -> pl.LazyFrame:
        """All frames, lazily (polars scan over the data shards)."""
        self._check_stored(columns)
        files = [self.storage.path(s["data_file"]) for s in self.shards]
        if not files:
            raise FalldataError(f"dataset {self.root} has no episodes yet")
        if self.storage.local:
            frame = pl.scan_parquet(files)
        else:
            frame = pl.from_arrow(pads.dataset(files, filesystem=self.storage.fs, format="parquet").to_table()).lazy()
        return frame.select(list(columns)) if columns else frame


def table_to_numpy(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if isinstance(column.type, pa.FixedSizeListType):
            values = column.flatten().to_numpy(zero_copy_only=False)
            out[name] = values.reshape(len(column), column.type.list_size)
        else:
            out[name] = column.to_numpy(zero_copy_only=False)
    return out


def _read_json(storage: Storage, relative: str) -> dict:
    if not storage.exists(relative):
        raise FalldataError(f"{storage.display}/{relative} not found: not a falldata dataset?")
    try:
        return json.loads(storage.read_bytes(relative))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FalldataError(f"{storage.display}/{relative} is corrupted ({exc})") from None


def open_dataset(root: str | Path, filesystem=None) -> Dataset:
    """Open a dataset: a local folder, a URI pyarrow understands, or a path in `filesystem`."""
    storage = Storage(root, filesystem)
    if storage.local and not Path(storage.root).is_dir():
        raise FalldataError(f"dataset not found: {root}")
    info = _read_json(storage, INFO_PATH)
    manifest = _read_json(storage, MANIFEST_PATH)
    if "schema_version" not in manifest or "shards" not in manifest:
        raise FalldataError(f"{storage.display}/{MANIFEST_PATH} is not a falldata manifest")
    return Dataset(root=Path(root) if storage.local else str(root), info=info, manifest=manifest, storage=storage)
