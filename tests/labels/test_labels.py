"""Label segmentation: boundary parsing, the frames each segment starts at, label sets on disk."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.labels import (
    AMBIGUOUS, DEFAULT_T1, DEFAULT_T2, EXCLUDED, FALLING, SAFE, check_order, episode_boundaries, frame_labels,
    label_dataset, open_labels, parse_boundary,
)

FPS = 50.0


def segments(labels: np.ndarray) -> dict[int, list[int]]:
    """label -> [first frame, last frame]."""
    return {int(c): [int(np.flatnonzero(labels == c)[0]), int(np.flatnonzero(labels == c)[-1])]
            for c in np.unique(labels)}


@pytest.mark.parametrize("expr, fraction, offset", [
    ("2T/3", 2 / 3, None), ("0.5T", 0.5, None), ("T/2", 0.5, None), (" T ", 1.0, None), ("2*T/3", 2 / 3, None),
    ("T-0.1", None, 0.1), ("T - 0.2 s", None, 0.2), ("T-200ms", None, 0.2), ("T-0", None, 0.0),
])
def test_parse_boundary_accepts_the_papers_terms(expr, fraction, offset):
    b = parse_boundary(expr)
    assert (b.fraction is None) == (fraction is None)
    if fraction is not None:
        assert b.fraction == pytest.approx(fraction)
        assert b.time_s(3.0) == pytest.approx(3.0 * fraction)
    else:
        assert b.offset_s == pytest.approx(offset)
        assert b.time_s(3.0) == pytest.approx(3.0 - offset)


@pytest.mark.parametrize("expr, fraction, offset", [
    ("max(2T/3, onset)", 2 / 3, None), (" max ( T - 200ms , onset ) ", None, 0.2), ("max(0.5T,onset)", 0.5, None),
])
def test_parse_boundary_accepts_the_onset_max(expr, fraction, offset):
    b = parse_boundary(expr)
    assert b.after_onset and (b.fraction is None) == (fraction is None)
    plain = 3.0 * fraction if fraction is not None else 3.0 - offset
    assert b.time_s(3.0, onset_s=2.95) == pytest.approx(2.95)          # onset later: the onset
    assert b.time_s(3.0, onset_s=0.5) == pytest.approx(plain)          # onset earlier: the expression
    assert b.time_s(3.0, onset_s=None) == pytest.approx(plain)         # no factor: the expression
    assert not parse_boundary("2T/3").after_onset and parse_boundary("2T/3").time_s(3.0, 2.95) == pytest.approx(2.0)
    assert parse_boundary(DEFAULT_T1).canonical == "max(0.666667T,onset)"
    assert parse_boundary(DEFAULT_T1).slug == "max_0.666667T_onset"


@pytest.mark.parametrize("expr", ["", "T+0.1", "1.5T", "T/0", "-T", "2T/3x", "T-", "0T", "T-0.1-0.1", "t1", "2/3",
                                  "max(2T/3)", "max(onset, 2T/3)", "min(2T/3, onset)", "max(2T/3, onset",
                                  "max(max(2T/3, onset), onset)", "max(1.5T, onset)", "max(, onset)"])
def test_parse_boundary_rejects_anything_else(expr):
    with pytest.raises(FalldataError):
        parse_boundary(expr)


@pytest.mark.unit
def test_boundary_order_is_checked_when_it_cannot_depend_on_T():
    with pytest.raises(FalldataError, match="after"):
        check_order(parse_boundary("T-0.1"), parse_boundary("T-0.2"))
    with pytest.raises(FalldataError, match="after"):
        check_order(parse_boundary("0.9T"), parse_boundary("0.5T"))
    check_order(parse_boundary("2T/3"), parse_boundary("T-0.1"))     # mixed: resolved per episode


@pytest.mark.unit
def test_default_segments_start_at_the_right_frames():
    # T = 3.0 s: t1 = 2.0 s (frame 100), t2 = 2.9 s (frame 145), impact frame 150.
    labels = frame_labels(180, FPS, "fall", 3.0, parse_boundary("2T/3"), parse_boundary("T-0.1"))
    assert labels.dtype == np.int8
    assert segments(labels) == {SAFE: [0, 100], AMBIGUOUS: [101, 145], FALLING: [146, 150], EXCLUDED: [151, 179]}


@pytest.mark.unit
def test_decimal_boundaries_land_on_the_frame_they_name():
    # T - 0.1 = 3.74 s exactly on frame 187 (float: 3.84 - 0.1 = 3.7399999999999998): still ambiguous.
    labels = frame_labels(220, FPS, "fall", 3.84, parse_boundary("0.5T"), parse_boundary("T-0.1"))
    assert segments(labels) == {SAFE: [0, 96], AMBIGUOUS: [97, 187], FALLING: [188, 192], EXCLUDED: [193, 219]}
    # Impact between frames (sim-step resolution): the last counted step is the one before it.
    labels = frame_labels(220, FPS, "fall", 3.835, parse_boundary("T-0.4"), parse_boundary("T-0.2"))
    assert segments(labels) == {SAFE: [0, 171], AMBIGUOUS: [172, 181], FALLING: [182, 191], EXCLUDED: [192, 219]}


@pytest.mark.unit
def test_single_boundary_and_short_falls():
    labels = frame_labels(100, FPS, "fall", 1.0, parse_boundary("2T/3"), parse_boundary("2T/3"))
    assert segments(labels) == {SAFE: [0, 33], FALLING: [34, 50], EXCLUDED: [51, 99]}
    # T = 0.2 s: 2T/3 = 0.133 s > T - 0.1 = 0.1 s, so t1 is clipped to t2 (no inverted segment).
    labels = frame_labels(30, FPS, "fall", 0.2, parse_boundary("2T/3"), parse_boundary("T-0.1"))
    assert segments(labels) == {SAFE: [0, 5], FALLING: [6, 10], EXCLUDED: [11, 29]}


@pytest.mark.unit
def test_default_t1_is_never_before_the_onset():
    b1, b2 = parse_boundary(DEFAULT_T1), parse_boundary(DEFAULT_T2)
    # T = 3.0 s, onset 2.5 s > 2T/3 = 2.0 s: safe until the onset (frame 125), not frame 100.
    labels = frame_labels(180, FPS, "fall", 3.0, b1, b2, onset_s=2.5)
    assert segments(labels) == {SAFE: [0, 125], AMBIGUOUS: [126, 145], FALLING: [146, 150], EXCLUDED: [151, 179]}
    # An earlier onset (or none) leaves 2T/3.
    for onset in (1.2, None):
        labels = frame_labels(180, FPS, "fall", 3.0, b1, b2, onset_s=onset)
        assert segments(labels) == {SAFE: [0, 100], AMBIGUOUS: [101, 145], FALLING: [146, 150], EXCLUDED: [151, 179]}
    # The plain expression ignores the onset: 2T/3 from the episode start, before the 2.5 s onset.
    labels = frame_labels(180, FPS, "fall", 3.0, parse_boundary("2T/3"), b2, onset_s=2.5)
    assert segments(labels)[SAFE] == [0, 100]
    # Unmasked t1 = t2 = max(2T/3, onset): walking before the onset is never "falling".
    labels = frame_labels(180, FPS, "fall", 3.0, b1, b1, onset_s=2.5)
    assert segments(labels) == {SAFE: [0, 125], FALLING: [126, 150], EXCLUDED: [151, 179]}


@pytest.mark.unit
def test_onset_after_t2_clips_t1_to_t2_and_keeps_the_falling_window():
    b1, b2 = parse_boundary(DEFAULT_T1), parse_boundary(DEFAULT_T2)
    for onset in (2.95, 3.4):                  # after T - 0.1 s, and after the impact itself
        assert episode_boundaries(3.0, b1, b2, onset) == (pytest.approx(2.9), pytest.approx(2.9))
        labels = frame_labels(180, FPS, "fall", 3.0, b1, b2, onset_s=onset)
        assert segments(labels) == {SAFE: [0, 145], FALLING: [146, 150], EXCLUDED: [151, 179]}
    # An onset-aware t2 is clipped to the impact: never past T.
    assert episode_boundaries(3.0, b1, parse_boundary("max(T-0.1, onset)"), 3.4) == (3.0, 3.0)
    rng = np.random.default_rng(0)
    for T, onset in zip(rng.uniform(0.05, 6.0, 200), rng.uniform(0.0, 7.0, 200)):
        t1_s, t2_s = episode_boundaries(T, b1, b2, onset)
        assert t1_s <= t2_s <= T and t1_s >= min(onset, t2_s) - 1e-12


@pytest.mark.unit
def test_recovered_are_safe_and_invalid_are_excluded():
    b1, b2 = parse_boundary("2T/3"), parse_boundary("T-0.1")
    assert (frame_labels(300, FPS, "recovered", None, b1, b2) == SAFE).all()
    assert (frame_labels(300, FPS, "invalid", None, b1, b2) == EXCLUDED).all()


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("labels") / "ds"
    generate_dataset(root, episodes=8, workers=2, progress=False, episodes_per_shard=4)
    return root


def _digests(folder) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_label_dataset_writes_a_consistent_label_set(dataset_dir):
    raw_before = _digests(dataset_dir / "data") | _digests(dataset_dir / "meta")
    summary = label_dataset(dataset_dir, t1="2T/3")          # the plain rule, from the episode start
    assert summary.path == dataset_dir / "labels" / "default"
    assert _digests(dataset_dir / "data") | _digests(dataset_dir / "meta") == raw_before   # raw shards untouched

    dataset = open_dataset(dataset_dir)
    episodes = dataset.episodes()
    assert episodes["fell"].any(), "fixture dataset should contain a fall"
    label_set = open_labels(dataset, "default")
    per_episode = label_set.of_episode()
    assert sorted(per_episode) == episodes["episode_index"].to_list()
    for row in episodes.iter_rows(named=True):
        labels = per_episode[row["episode_index"]]
        assert len(labels) == row["length"]
        if not row["fell"]:
            assert (labels == SAFE).all()
            continue
        t = np.arange(row["length"]) / FPS
        T = row["impact_time_s"]
        expected = np.where(t <= 2 * T / 3 + 1e-9, SAFE,
                            np.where(t <= T - 0.1 + 1e-9, AMBIGUOUS, np.where(t <= T + 1e-9, FALLING, EXCLUDED)))
        np.testing.assert_array_equal(labels, expected)
        assert labels[-1] == EXCLUDED          # the generator records 0.5 s after impact

    manifest = json.loads((summary.path / "manifest.json").read_text())
    assert manifest["t1"] == "2T/3" and manifest["t2"] == "T-0.1" and manifest["post_impact"] == "excluded"
    assert manifest["dataset"]["config_hash"] == dataset.manifest["config_hash"]
    counts = {name: int((label_set.label == code).sum())
              for code, name in ((SAFE, "safe"), (AMBIGUOUS, "ambiguous"), (FALLING, "falling"), (EXCLUDED, "excluded"))}
    assert manifest["counts"]["steps"] == counts == summary.counts
    assert manifest["counts"]["episodes"]["fall"] == int(episodes["fell"].sum())
    bounds = pq.read_table(summary.path / "episodes.parquet").to_pylist()
    fall = next(b for b in bounds if b["status"] == "fall")
    assert fall["t1_s"] == pytest.approx(2 * fall["impact_time_s"] / 3)
    assert fall["t2_s"] == pytest.approx(fall["impact_time_s"] - 0.1)


def test_default_label_set_is_onset_aware(dataset_dir):
    summary = label_dataset(dataset_dir, name="onset")
    dataset = open_dataset(dataset_dir)
    per_episode = open_labels(dataset, "onset").of_episode()
    bounds = {b["episode_index"]: b for b in pq.read_table(summary.path / "episodes.parquet").to_pylist()}
    falls = 0
    for row in dataset.episodes().iter_rows(named=True):
        if not row["fell"]:
            continue
        falls += 1
        T, onset = row["impact_time_s"], row["onset_s"]
        t1 = min(max(2 * T / 3, onset if onset is not None else 0.0), T - 0.1)
        t = np.arange(row["length"]) / FPS
        expected = np.where(t <= t1 + 1e-9, SAFE,
                            np.where(t <= T - 0.1 + 1e-9, AMBIGUOUS, np.where(t <= T + 1e-9, FALLING, EXCLUDED)))
        np.testing.assert_array_equal(per_episode[row["episode_index"]], expected)
        b = bounds[row["episode_index"]]
        assert b["onset_s"] == onset and b["t1_s"] == pytest.approx(t1) and b["t1_s"] <= b["t2_s"]
        if onset is not None:
            assert (per_episode[row["episode_index"]][t <= onset + 1e-9] == SAFE).all()   # walking is safe
    assert falls
    manifest = json.loads((summary.path / "manifest.json").read_text())
    assert manifest["t1"] == "max(2T/3, onset)" and manifest["t1_canonical"] == "max(0.666667T,onset)"
    assert "onset_s" in manifest["onset"]


def test_relabelling_is_idempotent_and_parameters_matter(dataset_dir):
    label_dataset(dataset_dir, name="idem")
    first = _digests(dataset_dir / "labels" / "idem")
    label_dataset(dataset_dir, name="idem")
    assert _digests(dataset_dir / "labels" / "idem") == first
    label_dataset(dataset_dir, t1="0.5T", t2="T-0.4", name="idem")
    changed = _digests(dataset_dir / "labels" / "idem")
    assert changed["labels.parquet"] != first["labels.parquet"]
    assert json.loads((dataset_dir / "labels" / "idem" / "manifest.json").read_text())["t2"] == "T-0.4"


def test_label_errors_are_one_line(dataset_dir, tmp_path):
    with pytest.raises(FalldataError, match="bad boundary"):
        label_dataset(dataset_dir, t1="two thirds")
    with pytest.raises(FalldataError, match="label set name"):
        label_dataset(dataset_dir, name="../escape")
    with pytest.raises(FalldataError, match="not found"):
        label_dataset(tmp_path / "nothing")
    dataset = open_dataset(dataset_dir)
    label_dataset(dataset_dir)
    with pytest.raises(FalldataError, match="'nope' not found.*available: .*default"):
        open_labels(dataset, "nope")
    manifest_path = dataset_dir / "labels" / "default" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["dataset"]["frames"] += 1
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="stale"):
        open_labels(dataset, "default")
    label_dataset(dataset_dir)                 # relabelling repairs it
    open_labels(dataset, "default")
