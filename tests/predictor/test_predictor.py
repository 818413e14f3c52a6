"""Fall predictor: features, split, normalisation, training, streaming ONNX, FAR/LT, bad input.

One small real dataset (generated once for the module) and one short GRU and MLP run on it;
everything else is asserted against values computed here independently.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest
import torch

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.labels import AMBIGUOUS, EXCLUDED, FALLING, SAFE, label_dataset, open_labels
from predictor.ablate import ROWS, T1_2T3, ablate_predictor
from predictor.batching import IGNORE, chunks, targets
from predictor.data import Normalizer, Sequences, load_sequences, split_episodes
from predictor.evaluate import DEFAULT_SAFE_UNTIL, eval_predictor, predict
from falldata.contracts.predictor import stream_onnx
from predictor.features import feature_spec
from predictor.metrics import EpisodePrediction, bootstrap_intervals, calibrated_threshold, compute_metrics
from predictor.train import load_run, train_predictor

FPS = 50.0
TRAIN_EPOCHS = 12
TRAIN_BATCH = 8


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("predictor") / "ds"
    generate_dataset(root, episodes=40, workers=2, progress=False, seed=3)
    label_dataset(root)
    return root


@pytest.fixture(scope="module")
def gru_run(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "gru"
    train_predictor(dataset_dir, out, arch="gru", epochs=TRAIN_EPOCHS, batch_size=TRAIN_BATCH, seed=0)
    return out


@pytest.fixture(scope="module")
def mlp_run(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "mlp"
    train_predictor(dataset_dir, out, arch="mlp", epochs=3, batch_size=TRAIN_BATCH, seed=0)
    return out


def manual_features(dataset, episode: int) -> np.ndarray:
    """s_t straight from the columns, written out independently of predictor.features."""
    f = dataset.episode_frames(episode, ["observation.pelvis_roll_pitch", "observation.base_ang_vel",
                                         "observation.state", "observation.joint_vel"])
    default = np.asarray(dataset.manifest["policy"]["default_joint_pos"])
    return np.concatenate([f["observation.pelvis_roll_pitch"], f["observation.base_ang_vel"],
                           f["observation.state"] - default, f["observation.joint_vel"]], axis=1)


def steps_until_impact(dataset, episode: int) -> int:
    row = dataset.episode_row(episode)
    if not row["fell"]:
        return row["length"]
    return int(np.sum(np.arange(row["length"]) / FPS <= row["impact_time_s"] + 1e-9))


def test_feature_vector_and_sources(dataset_dir):
    dataset = open_dataset(dataset_dir)
    spec = feature_spec(dataset.manifest)
    assert spec.size == 63 == len(spec.names) == len(spec.sources)
    labels = open_labels(dataset).of_episode()
    seqs = load_sequences(dataset, spec, {3: labels[3]})
    n = steps_until_impact(dataset, 3)
    np.testing.assert_allclose(seqs.features_of(0), manual_features(dataset, 3)[:n], atol=1e-6)
    # The sources in config.json rebuild the same vector from raw columns.
    raw = dataset.episode_frames(3, list({s["column"] for s in spec.sources}))
    rebuilt = np.stack([raw[s["column"]][:, s["element"]] + s["offset"] for s in spec.sources], axis=1)
    np.testing.assert_allclose(rebuilt[:n], seqs.features_of(0), atol=1e-6)


@pytest.mark.unit
def test_split_is_by_episode_deterministic_and_80_20():
    episodes = np.arange(100, 150)
    train, val = split_episodes(episodes, seed=7)
    again_train, again_val = split_episodes(episodes[::-1], seed=7)
    np.testing.assert_array_equal(train, again_train)
    np.testing.assert_array_equal(val, again_val)
    assert len(val) == 10 and len(train) == 40
    assert set(train).isdisjoint(val) and set(train) | set(val) == set(episodes)
    assert not np.array_equal(split_episodes(episodes, seed=8)[1], val)
    with pytest.raises(FalldataError, match="empty"):
        split_episodes(np.array([4]), seed=0)


@pytest.mark.unit
def test_targets_masking_and_no_mask():
    labels = np.array([SAFE, SAFE, AMBIGUOUS, AMBIGUOUS, FALLING, EXCLUDED], dtype=np.int8)
    np.testing.assert_array_equal(targets(labels, True), [0, 0, IGNORE, IGNORE, 1, IGNORE])
    np.testing.assert_array_equal(targets(labels, False), [0, 0, 1, 1, 1, IGNORE])


@pytest.mark.unit
def test_chunks_cover_every_step_once_with_bounded_padding():
    rng = np.random.default_rng(0)
    lengths = rng.integers(5, 40, size=23)
    offsets = np.r_[0, np.cumsum(lengths)]
    seqs = Sequences(np.arange(23), offsets, rng.standard_normal((offsets[-1], 3)).astype(np.float32),
                     np.zeros(offsets[-1], np.int8))
    y = np.arange(offsets[-1])
    pieces = chunks(seqs, np.arange(23), y, chunk_steps=100)
    seen = []
    for piece in pieces:
        assert piece.x.shape[0] * piece.x.shape[1] <= 100 or piece.x.shape[1] == 1
        for j, (p, n) in enumerate(zip(piece.positions, piece.lengths)):
            np.testing.assert_array_equal(piece.x[:n, j].numpy(), seqs.features_of(p))
            np.testing.assert_array_equal(piece.y[:n, j].numpy(), y[offsets[p]:offsets[p + 1]])
            assert (piece.y[n:, j] == IGNORE).all()
            seen.append(int(p))
    assert sorted(seen) == list(range(23))


def test_normalisation_uses_the_training_split_only(dataset_dir, gru_run):
    config = json.loads((gru_run / "config.json").read_text())
    dataset = open_dataset(dataset_dir)
    train_eps, val_eps = config["split"]["train_episodes"], config["split"]["val_episodes"]
    valid = [e for e, v in zip(dataset.episodes()["episode_index"], dataset.episodes()["valid"]) if v]
    # The split is over all recorded episode indices; each side keeps its valid episodes.
    expected_train, expected_val = split_episodes(np.arange(len(dataset.episodes())), seed=0)
    assert train_eps == [e for e in expected_train.tolist() if e in valid]
    assert val_eps == [e for e in expected_val.tolist() if e in valid]

    def steps(episodes):
        return np.concatenate([manual_features(dataset, e)[:steps_until_impact(dataset, e)] for e in episodes])

    train_steps = steps(train_eps)
    mean, std = np.asarray(config["normalization"]["mean"]), np.asarray(config["normalization"]["std"])
    np.testing.assert_allclose(mean, train_steps.mean(axis=0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(std, np.where(train_steps.std(axis=0) < 1e-6, 1.0, train_steps.std(axis=0)),
                               rtol=1e-4, atol=1e-6)
    everything = np.concatenate([train_steps, steps(val_eps)])
    assert np.abs(everything.mean(axis=0) - mean).max() > 1e-3      # validation steps would shift it


def _auc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties half."""
    allscores = np.concatenate([scores_pos, scores_neg])
    ranks = np.argsort(np.argsort(allscores, kind="stable"), kind="stable").astype(np.float64) + 1
    # average ranks of ties
    for value in np.unique(allscores):
        tie = allscores == value
        ranks[tie] = ranks[tie].mean()
    return (ranks[:len(scores_pos)].sum() - len(scores_pos) * (len(scores_pos) + 1) / 2) / (len(scores_pos) * len(scores_neg))


def test_trained_gru_separates_falling_from_safe_steps(dataset_dir, gru_run):
    config, model, normalizer = load_run(gru_run)
    dataset = open_dataset(dataset_dir)
    labels = open_labels(dataset).of_episode()
    seqs = load_sequences(dataset, feature_spec(dataset.manifest),
                          {e: labels[e] for e in config["split"]["train_episodes"]})
    probs = np.concatenate(predict(model, normalizer, seqs))
    falling, safe = probs[seqs.labels == FALLING], probs[seqs.labels == SAFE]
    assert len(falling) > 20 and len(safe) > 1000
    assert falling.mean() > safe.mean() + 0.2
    assert _auc(falling, safe) > 0.9
    metrics = json.loads((gru_run / "train_metrics.json").read_text())
    assert metrics["history"]["train_loss"][-1] < metrics["history"]["train_loss"][0]
    # Masked loss: only safe and falling steps of the training split count.
    assert metrics["counted_train_steps"] == int(((seqs.labels == SAFE) | (seqs.labels == FALLING)).sum())
    for name in ("model.pt", "predictor.onnx", "training_curve.png", "config.json"):
        assert (gru_run / name).stat().st_size > 0


@pytest.mark.parametrize("run", ["gru_run", "mlp_run"])
def test_streamed_onnx_matches_batched_pytorch(run, request, dataset_dir):
    run_dir = request.getfixturevalue(run)
    config, model, normalizer = load_run(run_dir)
    dataset = open_dataset(dataset_dir)
    episodes = dataset.episodes()
    falls = [e for e in config["split"]["val_episodes"] if episodes["fell"][e]] or config["split"]["val_episodes"]
    episode = falls[0]
    raw = dataset.episode_frames(episode, None)
    seqs = load_sequences(dataset, feature_spec(dataset.manifest), {episode: np.zeros(len(raw["frame_index"]), np.int8)})
    batched = predict(model, normalizer, seqs)[0]

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(run_dir / "predictor.onnx"), options)
    inputs = {i.name: i.shape for i in session.get_inputs()}
    outputs = {o.name: o.shape for o in session.get_outputs()}
    assert inputs == {"features": ["batch", 63], "hidden": [1, "batch", config["state_size"]]}
    assert list(outputs) == ["fall_prob", "hidden_out"] and outputs["fall_prob"] == ["batch"]
    assert config["state_size"] == (64 if run == "gru_run" else 4 * 63)
    # Raw features, in config.json's order, built from its sources: normalisation is in the graph.
    features = np.stack([raw[s["column"]][:, s["element"]] + s["offset"] for s in config["feature_sources"]], axis=1)
    streamed = stream_onnx(session, features.astype(np.float32), config["state_size"])
    assert len(streamed) == len(raw["frame_index"]) == len(batched) > 100
    np.testing.assert_allclose(streamed, batched, atol=1e-5, rtol=0)


def _prediction(probs, impact, safe_until_fraction=2 / 3, factors=()):
    probs = np.asarray(probs, dtype=np.float64)
    t = np.arange(len(probs)) / FPS
    if impact is None:
        stable, counted = np.ones(len(probs), bool), np.ones(len(probs), bool)
    else:
        stable, counted = t <= safe_until_fraction * impact + 1e-9, t <= impact + 1e-9
    return EpisodePrediction(0, probs, stable, counted, impact, t, tuple(factors))


@pytest.mark.unit
def test_far_and_lead_time_on_constructed_predictions():
    recovered = np.zeros(100)
    recovered[[10, 11, 50]] = 0.9                           # 3 false alarms in 100 stable steps
    fall_a = np.zeros(160)                                  # T = 3.0 s: stable frames 0..100, impact frame 150
    fall_a[130:] = 0.8                                      # first alarm at 2.6 s -> LT 0.4 s
    fall_b = np.zeros(160)
    fall_b[148:] = 0.7                                      # first alarm 2.96 s -> LT 0.04 s (< 0.1 s)
    fall_c = np.zeros(160)
    fall_c[151:] = 0.99                                     # only after impact: missed
    fall_d = np.zeros(160)
    fall_d[[20, 140]] = 0.6                                 # false alarm at 0.4 s (stable) -> LT 2.6 s, early
    preds = [_prediction(recovered, None), _prediction(fall_a, 3.0), _prediction(fall_b, 3.0),
             _prediction(fall_c, 3.0), _prediction(fall_d, 3.0)]
    m = compute_metrics(preds, threshold=0.5)
    assert m["n_safe_steps"] == 100 + 4 * 101
    assert m["n_false_alarms"] == 4
    assert m["far"] == pytest.approx(4 / 504)
    assert m["n_falls"] == 4 and m["n_detected"] == 3
    assert m["lead_time_mean_s"] == pytest.approx((0.4 + 0.04 + 2.6) / 3)
    assert m["detected_before_0_1s_share"] == pytest.approx(2 / 4)
    assert m["missed_share"] == pytest.approx(1 / 4)
    assert m["early_alarm_share"] == pytest.approx(1 / 4)
    high = compute_metrics(preds, threshold=0.75)           # fall_b and fall_d drop out
    assert high["n_false_alarms"] == 3 and high["lead_time_mean_s"] == pytest.approx(0.4)
    assert high["missed_share"] == pytest.approx(3 / 4)


@pytest.mark.unit
def test_calibrated_threshold_meets_the_target_far_on_its_own_predictions():
    rng = np.random.default_rng(0)
    preds = [_prediction(rng.uniform(0, 1, 160), 3.0 if i % 2 else None) for i in range(20)]
    n_stable = sum(int(p.stable.sum()) for p in preds)
    for target in (0.0, 0.001, 0.01, 0.2):
        threshold = calibrated_threshold(preds, target)
        far = compute_metrics(preds, threshold)["far"]
        assert far <= target + 1e-12
        # ... and it is the lowest such threshold: one representable step below lets in one more alarm.
        below = compute_metrics(preds, float(np.nextafter(threshold, 0.0)))["far"]
        assert below > target and below - far == pytest.approx(1 / n_stable)


@pytest.mark.unit
def test_bootstrap_intervals_bracket_the_point_estimates_and_shrink_with_more_episodes():
    rng = np.random.default_rng(1)

    def episodes(n):
        out = []
        for i in range(n):
            probs = (rng.uniform(0, 1, 160) > 0.97).astype(float) * 0.9     # ~3% alarms anywhere
            if i % 3 == 0:
                probs[135 + i % 10:] = 0.95                                  # falls: alarm 0.1-0.3 s before T
            out.append(_prediction(probs, 3.0 if i % 3 == 0 else None))
        return out

    small, large = episodes(60), episodes(960)
    widths = {}
    for name, preds in (("small", small), ("large", large)):
        point = compute_metrics(preds, 0.5)
        ci = bootstrap_intervals(preds, 0.5, resamples=400)
        for key in ("far", "lead_time_mean_s", "detected_before_0_1s_share", "missed_share"):
            low, high = ci[key]
            assert low <= point[key] <= high, (name, key)
        widths[name] = ci["far"][1] - ci["far"][0]
    assert widths["large"] < 0.5 * widths["small"]           # ~1/sqrt(16) as wide
    assert bootstrap_intervals(small, 0.5, resamples=50, seed=3) == bootstrap_intervals(small, 0.5, resamples=50, seed=3)


@pytest.mark.unit
def test_cosine_schedule_and_hidden_size():
    from predictor.export import onnx_bytes
    from predictor.models import build_model
    from predictor.train import TrainConfig, fit

    rng = np.random.default_rng(0)

    def synthetic(n):          # random features, 100 steps each: 60 safe, 20 ambiguous, 20 falling
        labels = np.tile(np.repeat(np.array([SAFE, AMBIGUOUS, FALLING], np.int8), [60, 20, 20]), n)
        return Sequences(np.arange(n), np.arange(n + 1) * 100, rng.standard_normal((100 * n, 63), np.float32), labels)

    train, val = synthetic(64), synthetic(16)
    lrs = {}
    for schedule in ("constant", "cosine"):
        model = build_model("gru", 63, hidden_size=16)
        cfg = TrainConfig(epochs=2, batch_size=16, lr_schedule=schedule, hidden_size=16)
        lrs[schedule] = fit(model, train, targets(train.labels, True), val, targets(val.labels, True), cfg)["step_lr"]
    assert len(lrs["constant"]) == len(lrs["cosine"]) == 8
    assert set(lrs["constant"]) == {1e-3}
    assert lrs["cosine"][0] == 1e-3 and lrs["cosine"] == sorted(lrs["cosine"], reverse=True)
    assert lrs["cosine"][-1] < 0.05 * 1e-3
    assert model.state_size == 16
    session = ort.InferenceSession(onnx_bytes(model.eval(), Normalizer(np.zeros(63), np.ones(63))))
    assert session.get_inputs()[1].shape[-1] == 16


@pytest.mark.unit
def test_feature_noise_is_robot_like_uniform_and_training_only():
    from predictor.features import FeatureSpec
    from predictor.models import build_model
    from predictor.train import TrainConfig, add_feature_noise, fit

    spec = FeatureSpec(tuple(f"j{i}" for i in range(29)), tuple(0.0 for _ in range(29)))
    hw = spec.noise_half_width(2.0)
    assert hw.shape == (63,)
    assert list(hw[:5]) == pytest.approx([0.04, 0.04, 0.2, 0.2, 0.2])       # roll/pitch, angular velocity
    assert hw[5:34] == pytest.approx([0.02] * 29) and hw[34:] == pytest.approx([0.2] * 29)  # q, dq
    x = torch.zeros((400, 8, 63))
    add_feature_noise(x, hw, np.random.default_rng(1))
    spread = x.reshape(-1, 63).numpy()
    assert (np.abs(spread) <= hw + 1e-7).all()
    assert np.std(spread, axis=0) == pytest.approx(hw / np.sqrt(3), rel=0.05)   # uniform, not Gaussian

    rng = np.random.default_rng(0)
    labels = np.tile(np.repeat(np.array([SAFE, AMBIGUOUS, FALLING], np.int8), [60, 20, 20]), 32)
    train = Sequences(np.arange(32), np.arange(33) * 100, rng.standard_normal((3200, 63), np.float32), labels)
    features_before = train.features.copy()
    cfg = TrainConfig(epochs=1, batch_size=16, hidden_size=8)
    losses = {}
    for name, noise in (("clean", None), ("noisy", np.full(63, 0.5, np.float32)), ("noisy again", np.full(63, 0.5, np.float32))):
        torch.manual_seed(0)
        model = build_model("gru", 63, hidden_size=8)
        history = fit(model, train, targets(labels, True), train, targets(labels, True), cfg, noise_half_width=noise)
        losses[name] = (history["step_loss"], history["val_loss"])
    assert losses["noisy"] == losses["noisy again"]                       # deterministic from the seed
    assert losses["noisy"][0] != losses["clean"][0]                      # the training batches saw noise
    np.testing.assert_array_equal(train.features, features_before)       # the stored features did not


def test_eval_writes_metrics_with_independent_counts(dataset_dir, gru_run):
    metrics = eval_predictor(gru_run, dataset_dir)
    written = json.loads((gru_run / "eval" / "metrics.json").read_text())
    for key in ("far", "lead_time_mean_s", "detected_before_0_1s_share", "missed_share", "threshold",
                "n_safe_steps", "n_falls", "per_factor", "threshold_sweep", "lead_time_distribution"):
        assert key in written
    assert written["far"] == metrics["far"]
    dataset = open_dataset(dataset_dir)
    config = json.loads((gru_run / "config.json").read_text())
    n_safe, n_safe_plain, n_falls = 0, 0, 0
    for e in config["split"]["val_episodes"]:
        row = dataset.episode_row(e)
        t = np.arange(row["length"]) / FPS
        if row["fell"]:
            n_falls += 1
            T, onset = row["impact_time_s"], row["onset_s"] or 0.0
            n_safe += int((t <= min(max(2 * T / 3, onset), T) + 1e-9).sum())    # default: never before the onset
            n_safe_plain += int((t <= 2 * T / 3 + 1e-9).sum())
        else:
            n_safe += row["length"]
            n_safe_plain += row["length"]
    assert written["n_safe_steps"] == n_safe and written["n_falls"] == n_falls
    assert written["safe_until"] == DEFAULT_SAFE_UNTIL == "max(2T/3, onset)"
    # The plain 2T/3 (from the episode start, may precede the onset), asked for explicitly.
    plain = eval_predictor(gru_run, dataset_dir, safe_until="2T/3", out_dir=gru_run / "eval_plain")
    assert plain["n_safe_steps"] == n_safe_plain <= n_safe and plain["safe_until"] == "2T/3"
    assert 0.0 <= written["far"] <= 1.0
    csv_rows = (gru_run / "eval" / "threshold_sweep.csv").read_text().strip().splitlines()
    assert csv_rows[0].startswith("threshold,far,lead_time_mean_s") and len(csv_rows) == len(written["threshold_sweep"]) + 1
    assert (gru_run / "eval" / "threshold_sweep.png").stat().st_size > 0
    fars = [r["far"] for r in written["threshold_sweep"]]
    assert fars == sorted(fars, reverse=True)               # FAR falls as the threshold rises


def test_eval_with_a_target_far_calibrates_the_threshold_on_the_training_split(dataset_dir, gru_run, tmp_path):
    metrics = eval_predictor(gru_run, dataset_dir, target_far=0.002, out_dir=tmp_path / "calibrated")
    calibration = metrics["threshold_calibration"]
    assert calibration["split"] == "train" and calibration["train_far"] <= 0.002
    assert metrics["threshold"] == calibration["threshold"] and metrics["split"] == "val"
    on_train = eval_predictor(gru_run, dataset_dir, split="train", threshold=calibration["threshold"],
                              out_dir=tmp_path / "train")
    assert on_train["far"] == calibration["train_far"]
    assert (tmp_path / "calibrated" / "metrics.json").is_file()


def test_ablation_reproduces_the_table_rows(dataset_dir, tmp_path):
    table = ablate_predictor(dataset_dir, tmp_path / "ablation", epochs=1, batch_size=16)
    assert (tmp_path / "ablation" / "ablation.md").read_text() == table
    body = [line for line in table.splitlines() if line.startswith("| Baseline") or line.startswith("| Fall")]
    assert len(body) == len(ROWS) == 7
    summary = json.loads((tmp_path / "ablation" / "ablation.json").read_text())
    for row, line in zip(summary["rows"], body):
        metrics = json.loads((tmp_path / "ablation" / row["key"] / "eval" / "metrics.json").read_text())
        assert metrics["far"] == row["far"] and f"{100 * row['far']:.2f}%" in line
        assert metrics["safe_until"] == DEFAULT_SAFE_UNTIL     # one FAR definition for every row
    # Unmasked rows train ambiguous steps as falling; label sets with t1 = t2 have none anyway.
    unmasked = json.loads((tmp_path / "ablation" / "unmasked_gru_2T3" / "config.json").read_text())
    assert unmasked["mask_ambiguous"] is False and unmasked["labels"]["t1"] == unmasked["labels"]["t2"] == T1_2T3
    assert T1_2T3 == "max(2T/3, onset)"                          # the 2T/3 rows use the onset-aware rule
    assert {r.label_set for r in ROWS} >= {"ablate_max_0.666667T_onset_T-0.1", "ablate_T-0.2_T-0.2"}
    assert "| Fall Predictor (GRU) (t1 = 2T/3, t2 = T-0.1) |" in table


def test_no_mask_trains_ambiguous_steps_as_falling(dataset_dir, tmp_path):
    train_predictor(dataset_dir, tmp_path / "nomask", mask=False, epochs=1, batch_size=64)
    metrics = json.loads((tmp_path / "nomask" / "train_metrics.json").read_text())
    dataset = open_dataset(dataset_dir)
    config = json.loads((tmp_path / "nomask" / "config.json").read_text())
    labels = open_labels(dataset).of_episode()
    train_labels = np.concatenate([labels[e] for e in config["split"]["train_episodes"]])
    assert metrics["counted_train_steps"] == int((train_labels != EXCLUDED).sum())
    assert config["ambiguous_steps"] == "trained as falling"


def test_bad_input_is_one_clear_error(dataset_dir, gru_run, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(dataset_dir, bare, ignore=shutil.ignore_patterns("labels"))
    with pytest.raises(FalldataError, match="no labels"):
        train_predictor(bare, tmp_path / "r1")
    with pytest.raises(FalldataError, match="'other' not found"):
        train_predictor(dataset_dir, tmp_path / "r1", labels="other")
    with pytest.raises(FalldataError, match="--arch"):
        train_predictor(dataset_dir, tmp_path / "r1", arch="lstm")
    with pytest.raises(FalldataError, match="not a predictor run"):
        eval_predictor(tmp_path, dataset_dir)

    other = tmp_path / "other_features"
    shutil.copytree(gru_run, other)
    config = json.loads((other / "config.json").read_text())
    config["feature_names"] = config["feature_names"][:-1]
    config["n_features"] = 62
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(FalldataError, match="another feature set"):
        eval_predictor(other, dataset_dir)

    corrupted = tmp_path / "corrupted"
    shutil.copytree(dataset_dir, corrupted)
    shard = sorted((corrupted / "data").rglob("*.parquet"))[0]
    payload = bytearray(shard.read_bytes())
    payload[len(payload) // 3: len(payload) // 3 + 4096] = b"\xff" * 4096
    payload[-8:-4] = b"\xff\xff\xff\x7f"                          # and the footer length
    shard.write_bytes(bytes(payload))
    with pytest.raises(FalldataError, match="corrupted shard"):
        train_predictor(corrupted, tmp_path / "r2", epochs=1)
    with pytest.raises(FalldataError, match="another dataset"):
        eval_predictor(gru_run, _relabelled_other_dataset(tmp_path, dataset_dir))


def _relabelled_other_dataset(tmp_path, dataset_dir):
    other = tmp_path / "renamed"
    shutil.copytree(dataset_dir, other)
    manifest_path = other / "meta" / "falldata.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["config_hash"] = "0000000000000000"
    manifest_path.write_text(json.dumps(manifest))
    return other


@pytest.mark.unit
def test_thread_governor_follows_the_faster_thread_count():
    from predictor.threads import ThreadGovernor

    used = []
    with ThreadGovernor(2, start=2, probe_every=8) as governor:
        for chunk in range(120):
            threads = governor.current
            used.append(threads)
            contended = chunk >= 40             # another job takes the second core from chunk 40 on
            governor.record({2: 20.0 if contended else 2.0, 1: 3.5 if contended else 3.0}[threads], 1)
            if chunk == 3:
                governor.warm()                 # first batch done: scores count from now on
    assert used[:6] == [2, 2, 2, 2, 2, 1]       # warm-up unscored, then 1 thread timed once
    quiet, busy = "".join(map(str, used[6:40])), "".join(map(str, used[41:]))
    assert quiet.count("1") <= 2                # probes only, and they get rarer as they lose
    assert used[41] == 1 and busy.count("2") <= 2
    with ThreadGovernor(1) as fixed:
        fixed.warm()
        fixed.record(100.0, 1)
        assert fixed.current == 1
