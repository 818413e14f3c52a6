"""The dataset on disk: layout, schemas, determinism, resume, kill-safety, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import polars as pl
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

from falldata.sim.config import EpisodeConfig

from falldata.dataset.reader import open_dataset
from falldata.dataset.validate import validate_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.resimulate import Resimulator

EPISODES = 4
SHARD = 2


def _frames(root: Path) -> pl.DataFrame:
    return pl.read_parquet(sorted((root / "data").rglob("*.parquet"))).sort("index")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """4 episodes, seed 3, one worker, shards of 2."""
    root = tmp_path_factory.mktemp("gen") / "ref"
    generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    return root


def test_layout_is_lerobot_v3_and_schema_valid(reference):
    validate_dataset(reference)
    info = json.loads((reference / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert info["total_episodes"] == EPISODES
    assert (reference / "data/chunk-000/file-000.parquet").exists()
    assert (reference / "data/chunk-000/file-001.parquet").exists()
    assert (reference / "meta/episodes/chunk-000/file-001.parquet").exists()
    # Plain pyarrow reads the frames without falldata.
    table = pads.dataset(reference / "data", format="parquet").to_table()
    assert table.num_rows == info["total_frames"]
    assert table.schema.field("physics_state").type.value_type == "double"
    # The global index is contiguous and episodes are consecutive row ranges.
    frames = _frames(reference)
    assert frames["index"].to_list() == list(range(info["total_frames"]))
    episodes = open_dataset(reference).episodes()
    for row in episodes.iter_rows(named=True):
        rows = frames.filter(pl.col("episode_index") == row["episode_index"])
        assert rows["index"].min() == row["dataset_from_index"]
        assert rows["index"].max() == row["dataset_to_index"] - 1
        assert rows.height == row["length"]
        assert rows["frame_index"].to_list() == list(range(row["length"]))
    stats = json.loads((reference / "meta/stats.json").read_text())
    q = np.stack(frames["observation.state"].to_numpy())
    np.testing.assert_allclose(stats["observation.state"]["mean"], q.mean(axis=0), rtol=1e-5, atol=1e-6)


def test_episode_metadata_records_factors_and_impact(reference):
    episodes = open_dataset(reference).episodes()
    for row in episodes.iter_rows(named=True):
        factors = json.loads(row["factors_json"])
        assert [f["name"] for f in factors] == row["factors"]
        assert 1 <= len(factors) <= 3
        for f in factors:
            assert f["params"] and f["planned_onset_s"] >= row["warmup_s"]
        if row["fell"]:
            assert row["impact_time_s"] > 0 and row["impact_body"] not in ("left_ankle_roll_link", "right_ankle_roll_link")
            assert abs(row["impact_time_s"] - row["impact_sim_step"] * 0.005) < 1e-9
            # The episode stops post_impact_s (1 s, the confirmation window) after impact (to the 20 ms step).
            assert row["duration_s"] == pytest.approx(row["impact_time_s"] + EpisodeConfig().post_impact_s, abs=0.021)
            assert row["outcome"] == "fall" and json.loads(row["contact_events_json"])[-1]["became_fall"]
        else:
            assert row["outcome"] in ("recovered", "recovered_contact", "invalid")
        assert row["policy_sha256"] and row["robot_sha256"]


def test_same_seed_same_data_regardless_of_workers_and_resume(reference, tmp_path):
    other = tmp_path / "two_workers"
    generate_dataset(other, episodes=EPISODES, seed=3, workers=2, episodes_per_shard=SHARD, progress=False)
    assert _frames(other).equals(_frames(reference))
    # Resume: 2 episodes first, then extend to 4 -> identical to the one-shot run, no duplicates.
    resumed = tmp_path / "resumed"
    generate_dataset(resumed, episodes=2, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    summary = generate_dataset(resumed, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    assert summary.new_episodes == 2
    assert _frames(resumed).equals(_frames(reference))
    # Asking again for what exists generates nothing.
    assert generate_dataset(resumed, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD,
                            progress=False).new_episodes == 0


def test_a_dataset_from_another_mujoco_is_neither_resumed_nor_resimulated(reference, tmp_path):
    manifest = json.loads((reference / "meta/falldata.json").read_text())
    assert manifest["sim"]["mujoco_version"] == mujoco.__version__
    other = tmp_path / "other_build"
    shutil.copytree(reference, other)
    manifest["sim"]["mujoco_version"] = "0.0.1"
    (other / "meta/falldata.json").write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="simulated on MuJoCo 0.0.1"):
        generate_dataset(other, episodes=EPISODES + 2, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    with pytest.raises(FalldataError, match="cannot be re-simulated: .*MuJoCo 0.0.1"):
        Resimulator(open_dataset(other))


def test_other_seed_differs_and_other_config_is_refused(reference, tmp_path):
    with pytest.raises(FalldataError, match="another config"):
        generate_dataset(reference, episodes=EPISODES, seed=4, workers=1, episodes_per_shard=SHARD, progress=False)
    with pytest.raises(FalldataError, match="another config"):
        generate_dataset(reference, episodes=EPISODES, seed=3, max_factors=1, workers=1,
                         episodes_per_shard=SHARD, progress=False)
    other = tmp_path / "seed4"
    generate_dataset(other, episodes=1, seed=4, workers=1, episodes_per_shard=1, progress=False)
    ref0 = open_dataset(reference).episode_frames(0, ["observation.state"])["observation.state"]
    new0 = open_dataset(other).episode_frames(0, ["observation.state"])["observation.state"]
    assert ref0.shape != new0.shape or not np.array_equal(ref0, new0)


def test_falls_target_stops_at_the_smallest_prefix(tmp_path):
    root = tmp_path / "falls"
    summary = generate_dataset(root, falls=2, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    assert summary.falls >= 2
    shards = open_dataset(root).shards
    falls_before_last = sum(s["falls"] for s in shards[:-1])
    assert falls_before_last < 2   # the last shard was needed


def _wait_for_shards(root: Path, count: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if len(json.loads((root / "meta/falldata.json").read_text())["shards"]) >= count:
                return
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"no {count} shards after {timeout_s} s")


def test_sigkill_leaves_readable_dataset_that_resumes(reference, tmp_path):
    root = tmp_path / "killed"
    command = [sys.executable, "-m", "cli.main", "generate", str(root), "--episodes", "40", "--seed", "3",
               "--workers", "1", "--shard-size", str(SHARD), "--no-progress"]
    process = subprocess.Popen(command, cwd=Path(__file__).parents[1], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for_shards(root, 1, timeout_s=90)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    # Readable and valid as it stands.
    validate_dataset(root)
    written = open_dataset(root).episodes()
    assert written.height >= SHARD and written.height < 40
    # Resume to the reference's size: identical data, no duplicates, no temp files.
    generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    frames = _frames(root).filter(pl.col("episode_index") < EPISODES)
    assert frames.equals(_frames(reference))
    assert not list(root.rglob("*.tmp"))
    ids = open_dataset(root).episodes()["episode_index"].to_list()
    assert ids == sorted(set(ids))


def test_physics_state_is_float64_and_restores(reference):
    import mujoco

    from falldata.sim.columns import PHYSICS_STATE_SPEC
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim.robot import build_robot

    robot = build_robot(NominalPolicy().contract)
    frames = open_dataset(reference).episode_frames(0, ["physics_state", "privileged.root_pos", "observation.state"])
    data = mujoco.MjData(robot.model)
    k = len(frames["physics_state"]) // 2
    mujoco.mj_setState(robot.model, data, frames["physics_state"][k], PHYSICS_STATE_SPEC)
    np.testing.assert_array_equal(data.qpos[0:3].astype(np.float32), frames["privileged.root_pos"][k])
    np.testing.assert_array_equal(data.qpos[robot.qpos_adr].astype(np.float32), frames["observation.state"][k])


def test_corrupted_shard_is_reported(reference, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(reference, broken)
    data_file = broken / "data/chunk-000/file-000.parquet"
    data_file.write_bytes(data_file.read_bytes()[: 1000])
    with pytest.raises(FalldataError, match="checksum"):
        validate_dataset(broken)
    with pytest.raises(FalldataError, match="corrupted shard"):
        open_dataset(broken).episode_frames(0)


def test_parquet_metadata_carries_units(reference):
    schema = pq.read_schema(reference / "data/chunk-000/file-000.parquet")
    assert schema.field("peak.contact_force_n").metadata[b"unit"] == b"N"
    assert schema.field("observation.joint_vel").metadata[b"unit"] == b"rad/s"


def _same_files(root: Path, other: Path) -> None:
    """Every file of `root` exists in `other` with the same bytes, and nothing else does."""
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    for relative in files:
        assert (root / relative).read_bytes() == (other / relative).read_bytes(), relative


def _damaged_copy(reference: Path, tmp_path: Path, relative: str, truncate_to: int | None) -> Path:
    import shutil

    root = tmp_path / "damaged"
    shutil.copytree(reference, root)
    if truncate_to is None:
        (root / relative).unlink()
    else:
        os.truncate(root / relative, truncate_to)
    return root


def test_resume_resimulates_a_truncated_data_shard(reference, tmp_path, capsys):
    root = _damaged_copy(reference, tmp_path, "data/chunk-000/file-001.parquet", 1000)
    with pytest.raises(FalldataError, match="checksum mismatch"):
        validate_dataset(root)
    summary = generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    # One line on stderr names the shard and what was wrong with it.
    reported = [line for line in capsys.readouterr().err.splitlines() if line.startswith("re-simulating")]
    assert reported == ["re-simulating shard 1: data/chunk-000/file-001.parquet checksum mismatch"]
    assert (summary.new_episodes, summary.resimulated_episodes, summary.episodes) == (0, SHARD, EPISODES)
    validate_dataset(root)
    _same_files(reference, root)          # the re-simulated shard has the original bytes


def test_resume_resimulates_a_deleted_episodes_shard_only(reference, tmp_path):
    root = _damaged_copy(reference, tmp_path, "meta/episodes/chunk-000/file-000.parquet", None)
    lines: list[str] = []
    summary = generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD,
                               progress=False, log=lines.append)
    assert lines == ["re-simulating shard 0: meta/episodes/chunk-000/file-000.parquet missing"]
    # Only shard 0 was simulated again; shard 1 was verified and kept.
    assert (summary.new_episodes, summary.resimulated_episodes) == (0, SHARD)
    validate_dataset(root)
    _same_files(reference, root)


def test_resume_repairs_statistics_and_metadata_files(reference, tmp_path):
    root = _damaged_copy(reference, tmp_path, "meta/stats_parts/chunk-000/file-001.json", None)
    (root / "meta/info.json").unlink()
    (root / "meta/tasks.parquet").write_bytes(b"not parquet")
    (root / "meta/stats.json").write_text("{")
    lines: list[str] = []
    generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD,
                     progress=False, log=lines.append)
    assert lines == ["re-simulating shard 1: meta/stats_parts/chunk-000/file-001.json missing",
                     "rewriting meta/tasks.parquet: unreadable", "rewriting meta/info.json: missing"]
    _same_files(reference, root)


def test_resume_refuses_a_shard_that_does_not_reproduce(reference, tmp_path):
    root = _damaged_copy(reference, tmp_path, "data/chunk-000/file-001.parquet", 1000)
    manifest_path = root / "meta/falldata.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][1]["frames"] += 1          # as if this setup simulated other episodes
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="does not match the manifest"):
        generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD,
                         progress=False, log=lambda line: None)
    assert (root / "data/chunk-000/file-001.parquet").stat().st_size == 1000     # left as found
    with pytest.raises(FalldataError, match="checksum mismatch"):
        validate_dataset(root)


def test_rerun_keeps_a_complete_short_last_shard(reference, tmp_path):
    # 3 episodes in shards of 2: shard 1 is short. Asking for 3 again simulates nothing.
    root = tmp_path / "short"
    generate_dataset(root, episodes=3, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    again = generate_dataset(root, episodes=3, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    assert (again.new_episodes, again.resimulated_episodes, again.episodes) == (0, 0, 3)
    # Growing past it regenerates the short shard in full: the same data as a one-shot run.
    generate_dataset(root, episodes=EPISODES, seed=3, workers=1, episodes_per_shard=SHARD, progress=False)
    assert _frames(root).equals(_frames(reference))
    validate_dataset(root)


@pytest.mark.unit
def test_progress_bar_counts_one_thing_and_rates_another():
    from falldata.progress import Progress, counter

    bar = Progress("generate falls", 3, True, completed=1, unit="ep", fields={"falls": 1})
    try:
        bar.advance(0, items=1, falls=1)           # an episode that did not fall
        bar.advance(1, items=1, falls=2)           # one that fell
        task = bar.bar.tasks[0]
        assert (task.completed, task.total, task.fields["falls"], bar.items) == (2, 3, 2, 2)
        assert task.fields["rate"] > 0
    finally:
        bar.close()
    silent = Progress("x", 5, False)
    silent.advance(2)
    assert silent.items == 2
    with counter("eval", 4, True) as advance:
        advance(3)
    with counter("eval", 4, False) as advance:
        advance(3)


def test_manifest_saves_are_spaced_out_and_a_killed_run_still_resumes(tmp_path, monkeypatch):
    """The manifests are not rewritten after every shard once a dataset has many
    (writer.MANIFEST_SAVE_FRACTION, here 2 for 6 shards): fewer saves than shards, every shard
    listed at the end, and a run killed with stored shards missing from the manifest (no close)
    resumes to the uninterrupted run's data."""
    from falldata.dataset import writer as W
    from falldata.dataset.layout import MANIFEST_PATH, shard_files
    from falldata.dataset.storage import Storage

    monkeypatch.setattr(W, "MANIFEST_SAVE_FRACTION", 2)
    saves = []
    write_json = Storage.write_json

    def counting(self, relative, payload):
        if relative == MANIFEST_PATH:
            saves.append(len(payload["shards"]))
        return write_json(self, relative, payload)

    monkeypatch.setattr(Storage, "write_json", counting)
    whole = tmp_path / "whole"
    generate_dataset(whole, episodes=12, seed=4, workers=1, episodes_per_shard=SHARD, progress=False)
    assert saves == [0, 1, 2, 3, 5, 6]                 # open, then shards 1-3, 5, and 6 at the end
    assert len(open_dataset(whole).shards) == 6

    # Killed after its 4th shard was stored: the manifest lists 3 (the 4th is on disk, unlisted).
    killed, add = tmp_path / "killed", W.DatasetWriter.add

    def add_then_die(self, shard_index, results):
        add(self, shard_index, results)
        if len(self.shards) == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(W.DatasetWriter, "add", add_then_die)
    monkeypatch.setattr(W.DatasetWriter, "_save_unsaved", lambda self: None)   # as under SIGKILL
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(killed, episodes=12, seed=4, workers=1, episodes_per_shard=SHARD, progress=False)
    assert len(json.loads((killed / MANIFEST_PATH).read_text())["shards"]) == 3
    assert (killed / shard_files(3)["data"]).exists()
    monkeypatch.undo()
    generate_dataset(killed, episodes=12, seed=4, workers=1, episodes_per_shard=SHARD, progress=False)
    assert _frames(killed).equals(_frames(whole))
    assert open_dataset(killed).episodes().equals(open_dataset(whole).episodes())
