"""The lean recording profile: fewer bytes, the same episodes, the dropped columns re-simulated exactly.

`trained_small` is a full recording (12 episodes, seed 5); the lean twin here is generated
with the same seed on another worker count and shard size, so that equality also covers
the batch and shard independence that re-simulation relies on.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from falldata.dataset.reader import open_dataset
from falldata.dataset.validate import validate_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.resimulate import Resimulator, _check_reproduced, episodes_frames
from falldata.sim.columns import RECORD_PROFILES, check_record_profile, frame_features, recorded_features
from falldata.sim.config import GenerateConfig

DROPPED = RECORD_PROFILES["lean"]


@pytest.fixture(scope="module")
def lean_and_full(trained_small, tmp_path_factory):
    full_dir, run_dir = trained_small
    lean_dir = tmp_path_factory.mktemp("lean") / "ds"
    generate_dataset(lean_dir, episodes=12, seed=5, workers=1, episodes_per_shard=12, progress=False, record="lean")
    return open_dataset(lean_dir), open_dataset(full_dir), run_dir


@pytest.mark.unit
def test_profiles_name_their_columns(robot):
    full, lean = recorded_features(robot, "full"), recorded_features(robot, "lean")
    assert full == frame_features(robot)
    assert set(full) - set(lean) == set(DROPPED) == {"physics_state", "observation.policy_input", "pd_target"}
    with pytest.raises(FalldataError, match="--record must be one of full, lean"):
        check_record_profile("tiny")
    assert GenerateConfig().config_hash() != GenerateConfig(record="lean").config_hash()


@pytest.mark.unit
def test_the_backend_enters_the_config_hash_only_when_it_is_not_the_cpu():
    """A Warp dataset never resumes a CPU one (or the reverse); CPU datasets written before
    the backend existed keep their hash (the payload without the field)."""
    import hashlib
    import json

    from falldata import __version__

    config = GenerateConfig()
    assert config.config_hash() != GenerateConfig(backend="warp").config_hash()
    payload = config.to_json()
    for key in ("policy", "record", "backend"):
        payload.pop(key)
    payload.update(falldata_version=__version__, factor_configs=config.factor_configs())
    assert config.config_hash() == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def test_lean_stores_the_same_episodes_in_under_700_bytes_per_step(lean_and_full):
    lean, full, _ = lean_and_full
    assert lean.recording_profile == "lean" and full.recording_profile == "full"
    assert set(full.stored_columns) - set(lean.stored_columns) == set(DROPPED)
    validate_dataset(Path(lean.root))
    columns = sorted(lean.stored_columns - {"index"})       # global index: shard-size independent anyway
    assert lean.frames(columns).collect().equals(full.frames(columns).collect())
    steps = lean.frames(["index"]).collect().height
    size = {d.recording_profile: sum(f.stat().st_size for f in Path(d.root).glob("data/**/*.parquet"))
            for d in (lean, full)}
    assert size["lean"] / steps <= 700, size["lean"] / steps
    assert size["full"] / size["lean"] > 2.5
    with pytest.raises(FalldataError, match="lean recording profile leaves physics_state out"):
        lean.episode_frames(0, ["frame_index", "physics_state"])


def test_resimulated_columns_equal_the_full_recording_bit_for_bit(lean_and_full):
    lean, full, _ = lean_and_full
    episodes = list(range(12))
    again = episodes_frames(lean, episodes, [*DROPPED, "observation.state"])
    factors = set()
    for i, frames in zip(episodes, again):
        recorded = full.episode_frames(i, list(DROPPED))
        for name in DROPPED:
            assert frames[name].dtype == recorded[name].dtype
            assert np.array_equal(frames[name], recorded[name]), (i, name)
        factors |= {f["name"] for f in json.loads(full.episode_row(i)["factors_json"])}
    assert len(factors) >= 4          # the episodes exercise several factors, not walking alone


def test_resimulation_refuses_what_it_cannot_reproduce(lean_and_full):
    lean, _, _ = lean_and_full
    resim = Resimulator(lean)
    result = resim.run([3])[0]
    stored = lean.episode_frames(3, ["observation.state", "peak.contact_force_n"])
    _check_reproduced(lean, 3, stored, result)             # the recording itself passes
    stored["peak.contact_force_n"] = stored["peak.contact_force_n"].copy()
    stored["peak.contact_force_n"][5, 0] += 1e-3
    with pytest.raises(FalldataError, match="does not reproduce its peak.contact_force_n"):
        _check_reproduced(lean, 3, stored, result)
    # Another config (here a seed edited into the manifest) no longer hashes to the recorded one.
    edited = replace(lean, manifest={**lean.manifest, "config": {**lean.manifest["config"], "seed": 6}})
    with pytest.raises(FalldataError, match="cannot re-simulate its episodes exactly"):
        Resimulator(edited)


def test_stage_two_from_lean_equals_stage_two_from_full(lean_and_full, tmp_path):
    from falldata.protect.init_states import sample_init

    lean, full, run_dir = lean_and_full
    counts = {}
    for dataset in (lean, full):
        out = tmp_path / dataset.recording_profile
        counts[dataset.recording_profile] = sample_init(Path(dataset.root), out, run_dir, threshold=0.3)["counts"]
    assert counts["lean"] == counts["full"] and counts["lean"]["kept"] > 0
    a = pq.read_table(tmp_path / "lean" / "states/file-000.parquet")
    b = pq.read_table(tmp_path / "full" / "states/file-000.parquet")
    assert a.equals(b)


def test_lean_dataset_cannot_resume_as_full(lean_and_full):
    lean, _, _ = lean_and_full
    with pytest.raises(FalldataError, match="another config"):
        generate_dataset(lean.root, episodes=13, seed=5, workers=1, episodes_per_shard=12, progress=False)


def test_viewer_and_mcap_replay_a_lean_episode_like_the_full_one(lean_and_full, tmp_path):
    from mcap.reader import make_reader

    from falldata.mcap.export import export_episode_mcap
    from falldata.view.episode import _load_dataset

    lean, full, _ = lean_and_full
    a, b = _load_dataset(Path(lean.root), 2), _load_dataset(Path(full.root), 2)
    assert np.array_equal(a.physics_state, b.physics_state)
    messages = {}
    for dataset in (lean, full):
        path = tmp_path / f"{dataset.recording_profile}.mcap"
        export_episode_mcap(Path(dataset.root), 2, path)
        with open(path, "rb") as handle:
            messages[dataset.recording_profile] = [(c.topic, m.log_time, m.data) for _, c, m
                                                   in make_reader(handle).iter_messages() if c.topic != "/episode"]
    assert messages["lean"] == messages["full"] and len(messages["lean"]) > 100
