"""`falldata eval-predictor RUN_DIR DATASET`: FAR and lead time of a trained predictor.

Metric definitions: predictor.metrics. Stable steps of a fall are t <= `safe_until`, by
default max(2T/3, onset): the label rule's t1 (falldata.labels), never before the
episode's first factor onset, so the unperturbed walking before it always counts as
stable; a plain "2T/3" (from the episode start) gives the old definition.
By default the run's own validation episodes are
evaluated (the dataset must be the one it was trained on); split="all" evaluates every
valid episode of any dataset with the same feature set (e.g. a held-out one).

Writes RUN_DIR/eval/ (or `out_dir`): metrics.json, threshold_sweep.csv, threshold_sweep.png.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import torch

from falldata.dataset.layout import atomic_write_bytes, atomic_write_json
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.labels import (
    DEFAULT_T1, EXCLUDED, SAFE, Boundary, dataset_fps, episode_status, frame_labels, parse_boundary,
)
from predictor.batching import batches, chunks
from predictor.data import Normalizer, Sequences, load_sequences
from predictor.features import feature_spec
from predictor.metrics import (
    DEFAULT_THRESHOLDS, EpisodePrediction, bootstrap_intervals, calibrated_threshold, compute_metrics, lead_time_distribution, per_fall, threshold_sweep,
)
from predictor.threads import default_threads
from predictor.train import EVAL_DIR, check_features, load_model, read_run_config

SPLITS = ("val", "train", "all")
DEFAULT_SAFE_UNTIL = DEFAULT_T1        # "max(2T/3, onset)", the label default's t1


def predict(model: torch.nn.Module, normalizer: Normalizer, seqs: Sequences, batch_size: int = 1024) -> list[np.ndarray]:
    """Per-sequence fall probabilities [L] (whole-sequence, batched PyTorch)."""
    normed = Sequences(seqs.episode_index, seqs.offsets, normalizer.apply(seqs.features), seqs.labels)
    dummy = np.zeros(len(seqs.labels), dtype=np.int64)
    out: list[np.ndarray | None] = [None] * len(seqs)
    previous = torch.get_num_threads()
    torch.set_num_threads(default_threads(batch_size))
    try:
        with torch.no_grad():
            for batch in batches(len(seqs), batch_size, None):
                for chunk in chunks(normed, batch, dummy):
                    probs = torch.softmax(model(chunk.x), dim=-1)[..., 1].numpy()
                    for j, (p, n) in enumerate(zip(chunk.positions, chunk.lengths)):
                        out[p] = probs[:n, j].copy()
    finally:
        torch.set_num_threads(previous)
    return out


def _select_episodes(config: dict, dataset, episodes, split: str) -> list[int]:
    if split not in SPLITS:
        raise FalldataError(f"unknown split {split!r}: choose one of {', '.join(SPLITS)}")
    valid = {int(e) for e, v in zip(episodes["episode_index"], episodes["valid"]) if v}
    if split == "all":
        chosen = sorted(valid)
    else:
        trained_on = config.get("dataset", {}).get("config_hash")
        if trained_on != dataset.manifest.get("config_hash"):
            raise FalldataError(f"run was trained on another dataset (config_hash {trained_on} != "
                                f"{dataset.manifest.get('config_hash')}); use split 'all' to evaluate on this one")
        chosen = [int(e) for e in config["split"][f"{split}_episodes"]]
        unknown = [e for e in chosen if e not in valid]
        if unknown:
            raise FalldataError(f"dataset {dataset.root} lacks (valid) {split} episode(s) {unknown[:5]} of the run")
    if not chosen:
        raise FalldataError(f"the {split} split of {dataset.root} has no valid episodes to evaluate")
    return chosen


def episode_predictions(run_dir: Path, dataset_dir: Path, split: str = "val",
                        safe_until: str = DEFAULT_SAFE_UNTIL) -> tuple[dict, list[EpisodePrediction]]:
    """(run config, predictions of the chosen episodes), labelled with the evaluation segmentation."""
    config = read_run_config(run_dir)
    dataset = open_dataset(Path(dataset_dir))
    check_features(config, feature_spec(dataset.manifest), f"dataset {dataset.root}")
    model, normalizer = load_model(run_dir, config)
    fps = dataset_fps(dataset)
    safe_boundary, impact = parse_boundary(safe_until), Boundary(fraction=1.0)
    episodes = dataset.episodes()
    chosen = set(_select_episodes(config, dataset, episodes, split))
    rows = {int(r["episode_index"]): r for r in episodes.iter_rows(named=True) if int(r["episode_index"]) in chosen}
    eval_labels = {
        e: frame_labels(int(r["length"]), fps, episode_status(bool(r["valid"]), bool(r["fell"])),
                        r["impact_time_s"] if r["fell"] else None, safe_boundary, impact,
                        onset_s=r.get("onset_s"))
        for e, r in rows.items()
    }
    seqs = load_sequences(dataset, feature_spec(dataset.manifest), eval_labels)
    probs = predict(model, normalizer, seqs)
    preds = []
    for i, episode in enumerate(seqs.episode_index):
        r, lab = rows[int(episode)], seqs.labels_of(i)
        preds.append(EpisodePrediction(
            episode_index=int(episode), fall_prob=probs[i], stable=lab == SAFE, counted=lab != EXCLUDED,
            impact_time_s=float(r["impact_time_s"]) if r["fell"] else None,
            times_s=np.arange(len(lab), dtype=np.float64) / fps, factors=tuple(r["factors"] or ()),
        ))
    return config, preds


def _sweep_png(rows: list[dict], title: str) -> bytes:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = [(r["far"] * 100, r["lead_time_mean_s"], r["threshold"]) for r in rows
              if r["far"] is not None and r["lead_time_mean_s"] is not None]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if points:
        far, lt, thr = zip(*points)
        ax.plot(far, lt, "o-")
        for x, y, t in points:
            ax.annotate(f"{t:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xscale("symlog", linthresh=0.01)        # FAR is often exactly 0 at high thresholds
    ax.set_xlabel("false alarm rate (%)")
    ax.set_ylabel("mean lead time (s)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    return buffer.getvalue()


def _sweep_csv(rows: list[dict]) -> bytes:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    return buffer.getvalue().encode()


def eval_predictor(run_dir: Path, dataset_dir: Path, split: str = "val", threshold: float = 0.5,
                   safe_until: str = DEFAULT_SAFE_UNTIL, out_dir: Path | None = None,
                   target_far: float | None = None) -> dict:
    """Evaluate the run at `run_dir` on `dataset_dir`; returns (and writes) the metrics dict.

    `target_far` (a fraction, e.g. 0.0004 for the paper's 0.04%): instead of `threshold`, use the
    lowest threshold whose FAR on the run's *training* split is <= target_far.
    """
    if not 0.0 < threshold <= 1.0:
        raise FalldataError(f"--threshold must be in (0, 1], got {threshold}")
    if target_far is not None and not 0.0 <= target_far < 1.0:
        raise FalldataError(f"--target-far must be in [0, 100) percent, got {100 * target_far:g}")
    run_dir = Path(run_dir)
    calibration = None
    if target_far is not None:
        _, train_preds = episode_predictions(run_dir, Path(dataset_dir), "train", safe_until)
        threshold = calibrated_threshold(train_preds, target_far)
        calibration = {"split": "train", "target_far": target_far, "threshold": threshold,
                       "train_far": compute_metrics(train_preds, threshold)["far"]}
        del train_preds
    config, preds = episode_predictions(run_dir, Path(dataset_dir), split, safe_until)
    metrics = compute_metrics(preds, threshold)
    metrics["ci95"] = bootstrap_intervals(preds, threshold)
    falls = per_fall(preds, threshold)
    factors = sorted({f for p in preds for f in p.factors})
    per_factor = {}
    for name in factors:
        m = compute_metrics([p for p in preds if name in p.factors], threshold)
        per_factor[name] = {k: m[k] for k in ("n_episodes", "n_falls", "n_safe_steps", "far", "lead_time_mean_s",
                                              "detected_before_0_1s_share", "missed_share")}
    sweep = threshold_sweep(preds, sorted(set(DEFAULT_THRESHOLDS) | {float(threshold)}))
    result = {
        **metrics,
        "split": split,
        "dataset": str(Path(dataset_dir).resolve()),
        "run_dir": str(run_dir.resolve()),
        "arch": config["arch"],
        "labels": config["labels"],
        "mask_ambiguous": config["mask_ambiguous"],
        "safe_until": safe_until,
        "threshold_calibration": calibration,
        "definitions": {
            "stable_steps": f"recovered episodes: all steps; falls: t <= {safe_until} (t = frame_index / fps, "
                            f"onset = the episode's first factor onset, s from episode start)",
            "alarm": "fall_prob >= threshold at a step t <= T (post-impact steps ignored)",
            "far": "alarms on stable steps / stable steps",
            "lead_time": "T - first alarm time, per detected fall; mean over detected falls",
            "detected_before_0_1s_share": "falls with lead time >= 0.1 s / all falls",
            "missed_share": "falls without any alarm at t <= T / all falls",
            "early_alarm_share": "falls whose first alarm is on a stable step / all falls",
            "ci95": "95% percentile bootstrap intervals, 1000 resamples of the evaluated episodes",
        },
        "lead_time_distribution": lead_time_distribution([f["lead_time_s"] for f in falls]),
        "per_factor": per_factor,
        "threshold_sweep": sweep,
        "falls": falls,
    }
    out = Path(out_dir) if out_dir is not None else run_dir / EVAL_DIR
    atomic_write_bytes(out / "threshold_sweep.csv", _sweep_csv(sweep))
    atomic_write_bytes(out / "threshold_sweep.png", _sweep_png(sweep, f"{config['arch']} ({split} split): FAR vs LT"))
    atomic_write_json(out / "metrics.json", result)
    return result
