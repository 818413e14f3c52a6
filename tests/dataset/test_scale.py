"""Scaling out: Ray executor and non-local filesystems give the same dataset as a local run."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset

EPISODES, SHARD, SEED = 4, 2, 11


def _frames(dataset) -> pl.DataFrame:
    return dataset.frames().collect().sort("index")


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scale") / "local"
    generate_dataset(root, episodes=EPISODES, seed=SEED, workers=1, episodes_per_shard=SHARD, progress=False)
    return root


def test_ray_dataset_identical_to_local(local_reference, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is the optional extra falldata[ray]")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        root = tmp_path / "ray"
        summary = generate_dataset(root, episodes=EPISODES, seed=SEED, episodes_per_shard=SHARD,
                                   executor="ray", progress=False)
        assert summary.episodes == EPISODES
        # Resume on Ray as well: nothing new, nothing duplicated.
        again = generate_dataset(root, episodes=EPISODES, seed=SEED, episodes_per_shard=SHARD,
                                 executor="ray", progress=False)
        assert again.new_episodes == 0
    finally:
        ray.shutdown()
    assert _frames(open_dataset(root)).equals(_frames(open_dataset(local_reference)))
    ours = open_dataset(root).episodes().drop("falldata_version")
    assert ours.equals(open_dataset(local_reference).episodes().drop("falldata_version"))


def test_fsspec_filesystem_dataset_identical_to_local(local_reference):
    fsspec = pytest.importorskip("fsspec")
    from pyarrow.fs import FSSpecHandler, PyFileSystem

    memory = fsspec.filesystem("memory")
    filesystem = PyFileSystem(FSSpecHandler(memory))
    generate_dataset("/bucket/ds", episodes=2, seed=SEED, workers=1, episodes_per_shard=SHARD,
                     progress=False, filesystem=filesystem)
    # Resume through the same filesystem to the full size.
    summary = generate_dataset("/bucket/ds", episodes=EPISODES, seed=SEED, workers=1, episodes_per_shard=SHARD,
                               progress=False, filesystem=filesystem)
    assert summary.new_episodes == 2
    assert not [p for p in memory.find("/bucket") if p.endswith(".tmp")]
    remote = open_dataset("/bucket/ds", filesystem=filesystem)
    assert _frames(remote).equals(_frames(open_dataset(local_reference)))


@pytest.mark.unit
def test_ray_missing_gives_clear_message(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(FalldataError, match=r"falldata\[ray\]"):
        generate_dataset(tmp_path / "x", episodes=1, executor="ray", progress=False)
    assert not (tmp_path / "x").exists()     # refused before anything was written
