"""What the viewer's prediction panel shows: the label band and the predictor's P(falling).

`episode_labels` takes the dataset's label set, or computes the default band from the
episode's impact and onset times; `predict_fall_probability` streams a predictor run over
the episode through falldata.contracts.predictor.StreamingPredictor (the one runner of the
predictor ONNX contract), its input columns from the episode or, for an MCAP that lacks
them, from its dataset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from falldata.contracts.predictor import StreamingPredictor
from falldata.errors import FalldataError
from falldata.view.episode import EpisodeData, episode_columns


def episode_labels(episode: EpisodeData, name: str = "default") -> tuple[np.ndarray, str]:
    """Per-step labels (0 safe, 1 ambiguous, 2 falling, -1 excluded) and where they came from.

    The dataset's label set `name` when there is one; for `default` without a label set,
    the default band (safe t <= max(2T/3, onset), ambiguous <= T - 0.1 s, falling to the
    impact T) is computed from the episode's impact and onset times, as `falldata label` would.
    """
    from falldata.labels import (DEFAULT_T1, DEFAULT_T2, available_label_sets, episode_status, frame_labels,
                                 open_labels, parse_boundary)

    dataset = episode.dataset
    if dataset is not None and (name != "default" or name in available_label_sets(dataset.root)):
        labels = open_labels(dataset, name).of_episode().get(episode.episode_index)
        if labels is None or len(labels) != episode.steps:
            raise FalldataError(f"label set {name!r} has no labels for episode {episode.episode_index}; relabel")
        return np.asarray(labels)[np.asarray(episode.frame_index)], f"label set {name!r}"
    if name != "default":
        raise FalldataError(f"label set {name!r} needs the episode's dataset, which is not available "
                            f"(the episode was exported from {episode.dataset_hint or 'an unknown dataset'})")
    row = episode.row
    status = episode_status(bool(row.get("valid", True)), bool(row.get("fell")))
    impact = row.get("impact_time_s") if status == "fall" else None
    if status == "fall" and impact is None:
        raise FalldataError(f"episode {episode.episode_index} fell but has no impact time")
    length = int(episode.frame_index.max()) + 1
    labels = frame_labels(length, episode.fps, status, impact, parse_boundary(DEFAULT_T1), parse_boundary(DEFAULT_T2),
                          onset_s=row.get("onset_s"))
    return labels[episode.frame_index], f"default band (t1 {DEFAULT_T1}, t2 {DEFAULT_T2}) computed, no label set"


def predict_fall_probability(run_dir: Path, episode: EpisodeData) -> np.ndarray:
    """Stream RUN_DIR/predictor.onnx over the episode, one step at a time from a zero state: P(falling) [T]."""
    predictor = StreamingPredictor(run_dir)
    features = predictor.features(episode_columns(episode, predictor.columns, "the predictor"))
    return predictor.fall_prob(features)
