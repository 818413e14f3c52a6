"""`falldata simulate --protect`: the predictor switches control, identically to offline."""

from __future__ import annotations

import json

import numpy as np
import pytest

from falldata.protect.closed_loop import simulate_protect
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError

THRESHOLD = 0.3


@pytest.fixture(scope="module")
def closed_loop(trained_small, tmp_path_factory):
    out = tmp_path_factory.mktemp("closed") / "run"
    summary = simulate_protect(out, trained_small[1], "damping", episodes=8, seed=5, threshold=THRESHOLD,
                               workers=2, log=lambda *_: None)
    return out, summary


def test_switch_happens_where_the_offline_predictor_alarms(closed_loop):
    out, summary = closed_loop
    assert summary["switch_step_matches_offline_predictor"] == summary["valid"]
    assert json.loads((out / "protect_summary.json").read_text())["engaged"] == summary["engaged"]
    assert summary["false_activations"] <= summary["twin_recovered"]
    assert summary["falls_protected_before_impact"] + summary["false_activations"] <= summary["engaged"] <= summary["valid"]
    assert summary["falls_protected_before_impact"] + summary["falls_missed"] == summary["twin_falls"]


def test_protected_episodes_are_identical_until_the_switch_then_differ(closed_loop):
    out, _ = closed_loop
    protected, twin = open_dataset(out / "protected"), open_dataset(out / "unprotected")
    checked = 0
    for row in protected.episodes().iter_rows(named=True):
        i = row["episode_index"]
        frames = protected.episode_frames(i, ["physics_state", "protect.active", "protect.fall_prob"])
        twin_state = twin.episode_frames(i, ["physics_state"])["physics_state"]
        active = frames["protect.active"]
        if not active.any():
            np.testing.assert_array_equal(frames["physics_state"], twin_state)
            assert np.all(frames["protect.fall_prob"] < THRESHOLD)
            continue
        k = int(np.argmax(active))
        assert frames["protect.fall_prob"][k] >= THRESHOLD and np.all(frames["protect.fall_prob"][:k] < THRESHOLD)
        assert np.all(active[k:])                                  # protection stays on once engaged
        np.testing.assert_array_equal(frames["physics_state"][: k + 1], twin_state[: k + 1])
        n = min(len(twin_state), len(frames["physics_state"]))
        assert not np.array_equal(frames["physics_state"][k + 2: n], twin_state[k + 2: n])
        checked += 1
    assert checked >= 1


def test_damage_compares_protection_with_nominal(closed_loop):
    _, summary = closed_loop
    if summary["falls_protected_before_impact"] == 0:
        pytest.skip("no fall was caught before impact in this small run")
    assert set(summary["damage"]) == {"nominal", "damping"}
    for row in summary["damage"].values():
        assert row["n_trials"] == summary["falls_protected_before_impact"]
        assert row["max_contact_force_n"]["mean"] > 0


def test_bad_input(trained_small, tmp_path):
    with pytest.raises(FalldataError, match="unknown controller"):
        simulate_protect(tmp_path / "x", trained_small[1], "bogus", episodes=1)
    with pytest.raises(FalldataError, match="unprotected twin"):
        simulate_protect(tmp_path / "x", trained_small[1], "nominal", episodes=1)
    with pytest.raises(FalldataError, match="threshold"):
        simulate_protect(tmp_path / "x", trained_small[1], "damping", episodes=1, threshold=1.5)
    assert not (tmp_path / "x").exists()


def test_batched_predictor_rows_equal_single_streams(trained_small):
    """The closed loop runs the predictor once per step for all envs: each row must be the
    number its env would get alone, or the switch would depend on which envs run beside it."""
    from falldata.contracts.predictor import StreamingPredictor

    predictor = StreamingPredictor(trained_small[1])
    rng = np.random.default_rng(0)
    n, n_features = 7, len(predictor.sources)
    features = rng.normal(size=(n, n_features)).astype(np.float32)
    hidden = rng.normal(size=(1, n, predictor.state_size)).astype(np.float32)
    probs, hidden_out = predictor.step(features, hidden)
    for i in range(n):
        prob, alone = predictor.step(features[i: i + 1], hidden[:, i: i + 1])
        assert prob[0] == probs[i] and np.array_equal(alone[0, 0], hidden_out[0, i])


def test_twins_stand_in_for_episodes_that_never_engage(closed_loop, trained_small, tmp_path):
    """Only engaged episodes are simulated again; the others are taken from their twins. The
    protected dataset must be what simulating every episode again writes, to the bit."""
    import pyarrow.parquet as pq

    from falldata.contracts.predictor import StreamingPredictor
    from falldata.protect.closed_loop import stream_fall_probs

    out, _ = closed_loop
    # A threshold between the episodes' peak fall_prob, so that some engage and some do not.
    peaks = sorted({float(p.max()) for p in stream_fall_probs(open_dataset(out / "unprotected"),
                                                               StreamingPredictor(trained_small[1])).values()})
    assert len(peaks) >= 2
    middle = len(peaks) // 2
    threshold = (peaks[middle - 1] + peaks[middle]) / 2
    runs = {}
    for reuse in (True, False):
        runs[reuse] = simulate_protect(tmp_path / str(reuse), trained_small[1], "damping", episodes=8, seed=5,
                                       threshold=threshold, workers=2 if reuse else 1, log=lambda *_: None,
                                       reuse_twins=reuse)
    summary = runs[True]
    assert 0 < summary["engaged"] < summary["valid"]
    assert {k: v for k, v in runs[False].items() if k != "elapsed_s"} == {k: v for k, v in summary.items() if k != "elapsed_s"}
    for kind in ("data", "meta/episodes"):
        mine = sorted((tmp_path / "True" / "protected" / kind).rglob("*.parquet"))
        theirs = sorted((tmp_path / "False" / "protected" / kind).rglob("*.parquet"))
        assert mine and [p.name for p in mine] == [p.name for p in theirs]
        for a, b in zip(mine, theirs):
            assert pq.read_table(a).equals(pq.read_table(b)), a


def test_features_gather_equals_per_feature_columns(trained_small):
    """StreamingPredictor.features gathers per column; each feature must be its column's
    element plus offset, rounded to float32, as the predictor was trained on."""
    from falldata.contracts.predictor import StreamingPredictor

    predictor = StreamingPredictor(trained_small[1])
    rng = np.random.default_rng(1)
    frames = {}
    for source in predictor.sources:
        width = max(frames.get(source["column"], np.zeros((0, 0))).shape[1:] or (0,))
        frames[source["column"]] = np.zeros((5, max(width, int(source.get("element", 0)) + 1)), np.float32)
    frames = {c: rng.normal(size=v.shape).astype(np.float32) for c, v in frames.items()}
    expected = np.stack([frames[s["column"]][:, int(s.get("element", 0))] + np.float32(s.get("offset", 0.0))
                         for s in predictor.sources], axis=1)
    np.testing.assert_array_equal(predictor.features(frames), expected)
