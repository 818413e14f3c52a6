r"""Ecosystem proof: third-party LeRobot readers open a generated dataset as it is on disk.

* `test_lerobot_dataset_iterates_every_frame`: lerobot's own `LeRobotDataset` (lerobot 0.4.4,
  the last release for Python 3.11, reads v3.0 datasets). lerobot is not in the project's
  environment (its declared dependencies pull a CUDA torch and ~60 packages), so the check is
  `scripts/check_lerobot.sh`, run by `make check-lerobot`: it builds its own .venv-lerobot,
  generates a dataset with this checkout's falldata and reads it there. This test runs that
  script when FALLDATA_CHECK_LEROBOT=1 and skips otherwise.

* `test_rerun_lerobot_importer_opens_the_directory`: the LeRobot importer built into rerun-sdk
  0.41 (the one `rerun DATASET_DIR` uses), run headless through `log_file_from_path` into an
  .rrd that the SDK's `RrdReader` reads back. Runs in the project venv.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from falldata.dataset.writer import TASK
from falldata.generate import generate_dataset

EPISODES = 4
SHARD = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ecosystem") / "ds"
    generate_dataset(root, episodes=EPISODES, seed=11, workers=1, episodes_per_shard=SHARD, progress=False)
    return root


def _info(root: Path) -> dict:
    return json.loads((root / "meta/info.json").read_text())


def _frames(root: Path) -> pl.DataFrame:
    return pl.read_parquet(sorted((root / "data").rglob("*.parquet"))).sort("index")


def _episodes(root: Path) -> pl.DataFrame:
    return pl.read_parquet(sorted((root / "meta/episodes").rglob("*.parquet"))).sort("episode_index")


def test_layout_details_the_readers_rely_on(dataset):
    """The layout details LeRobot needs, checked without LeRobot."""
    info = _info(dataset)
    schema = pq.read_schema(dataset / "data/chunk-000/file-000.parquet")
    for name, feature in info["features"].items():
        # datasets.Value for shape [1], datasets.Sequence(length=n) for shape [n].
        if feature["shape"] == [1]:
            assert not hasattr(schema.field(name).type, "list_size"), name
        else:
            assert schema.field(name).type.list_size == int(np.prod(feature["shape"])), name
    # LeRobot looks a frame's task up as tasks.iloc[task_index].name: `task` is the pandas index.
    tasks = pq.read_table(dataset / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"] and tasks.column("task").to_pylist() == [TASK]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


@pytest.mark.skipif(os.environ.get("FALLDATA_CHECK_LEROBOT") != "1",
                    reason="lerobot needs its own venv: run `make check-lerobot` (or set FALLDATA_CHECK_LEROBOT=1)")
def test_lerobot_dataset_iterates_every_frame():
    """scripts/check_lerobot.sh (builds .venv-lerobot on first use, minutes) with this venv's falldata."""
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "FALLDATA": str(Path(sys.executable).parent / "falldata")}
    run = subprocess.run(["bash", str(root / "scripts/check_lerobot.sh")], cwd=root, env=env,
                         capture_output=True, text=True, timeout=3600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    assert any(line.startswith("PASS: lerobot ") for line in run.stdout.splitlines()), run.stdout[-4000:]


def test_rerun_lerobot_importer_opens_the_directory(dataset, tmp_path):
    rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed here")
    experimental = pytest.importorskip("rerun.experimental")
    if not hasattr(experimental, "LeRobotReader"):
        pytest.skip(f"rerun-sdk {rr.__version__} has no LeRobot importer")
    from rerun.chunk import RrdReader

    reader = experimental.LeRobotReader(dataset)
    assert reader.version == "v3" and reader.episodes() == list(range(EPISODES))

    rrd = tmp_path / "dataset.rrd"
    rec = rr.RecordingStream("falldata_ecosystem", recording_id="importer")
    rec.save(rrd)
    rec.log_file_from_path(dataset)          # what `rerun DATASET_DIR` does
    rec.flush(timeout_sec=60)
    rec.disconnect()

    info = _info(dataset)
    frames = _frames(dataset)
    lengths = dict(_episodes(dataset).select("episode_index", "length").iter_rows())
    features = {name for name in info["features"]
                if name not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    stores = {s.recording_id: s for s in RrdReader(rrd).recordings()}
    assert set(stores) == {"importer"} | {f"episode_{e}" for e in range(EPISODES)}

    for episode in range(EPISODES):
        chunks = RrdReader(rrd).stream(store=stores[f"episode_{episode}"]).to_chunks()
        temporal: dict[str, list] = {}
        static: dict[str, dict] = {}
        for chunk in chunks:
            batch = chunk.to_record_batch().to_pydict()
            if chunk.is_static:
                static.setdefault(chunk.entity_path, {}).update(batch)
            else:
                assert chunk.timeline_names == ["frame_index"]
                temporal.setdefault(chunk.entity_path, []).append(batch)
        # One entity per feature on the frame_index timeline, plus the task text. The importer
        # skips bool features ("dtype `Bool` ... not yet implemented" in rerun 0.41).
        loaded = {path.lstrip("/") for path in temporal} - {"task"}
        assert "task" in {path.lstrip("/") for path in temporal}
        assert loaded <= features and features - loaded <= {"factor_active"}, sorted(features ^ loaded)
        assert static["/__properties"]["RecordingInfo:name"] == [[f"Episode {episode}"]]
        assert static["/observation.state"]["SeriesLines:names"] == [info["features"]["observation.state"]["names"]]

        def column(path: str, component: str) -> tuple[list[int], list]:
            index, values = [], []
            for batch in temporal[path]:
                index += batch["frame_index"]
                values += batch[component]
            order = np.argsort(index, kind="stable")
            return [index[i] for i in order], [values[i] for i in order]

        for path in temporal:
            index, _ = column(path, "TextDocument:text" if path == "/task" else "Scalars:scalars")
            assert index == list(range(lengths[episode])), path       # every step, once
        _, texts = column("/task", "TextDocument:text")
        assert {t[0] for t in texts} == {TASK}
        _, state = column("/observation.state", "Scalars:scalars")
        ours = frames.filter(pl.col("episode_index") == episode).sort("frame_index")["observation.state"].to_list()
        assert np.array_equal(np.asarray(state), np.asarray(ours, np.float32).astype(np.float64))
        _, impulse = column("/peak.ground_impulse_ns", "Scalars:scalars")
        assert len(impulse[0]) == 1
