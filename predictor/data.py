"""Episodes as predictor sequences: features and per-step labels, the split, the normaliser.

Sequences are stored flat (one [frames, 63] array plus offsets) rather than as a list of
arrays, so a paper-scale training set (65,536 x ~250 steps, ~4 GB) is one allocation and
batches are gathered by slicing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from falldata.dataset.reader import Dataset, table_to_numpy
from falldata.errors import FalldataError
from falldata.labels import EXCLUDED
from predictor.features import COLUMNS, FeatureSpec

#: A feature whose training-split std is below this is constant there: divide by 1, not ~0.
MIN_STD = 1e-6


@dataclass
class Sequences:
    episode_index: np.ndarray      # [n] int64
    offsets: np.ndarray            # [n + 1] int64 into features/labels
    features: np.ndarray           # [frames, n_features] float32, raw (un-normalised)
    labels: np.ndarray             # [frames] int8 (falldata.labels codes)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def __len__(self) -> int:
        return len(self.episode_index)

    def features_of(self, i: int) -> np.ndarray:
        return self.features[self.offsets[i]:self.offsets[i + 1]]

    def labels_of(self, i: int) -> np.ndarray:
        return self.labels[self.offsets[i]:self.offsets[i + 1]]


def load_sequences(dataset: Dataset, spec: FeatureSpec, labels: Mapping[int, np.ndarray]) -> Sequences:
    """Features of the episodes in `labels` (episode -> per-step labels), in episode order."""
    return load_groups(dataset, spec, [labels])[0]


def load_groups(dataset: Dataset, spec: FeatureSpec, groups: Sequence[Mapping[int, np.ndarray]]) -> list[Sequences]:
    """One Sequences per group of {episode: labels}, reading each shard once for all groups.

    Each sequence is cut after its last non-excluded step (post-impact steps are never
    needed: the models are causal, so dropping a suffix changes no earlier output); episodes
    without any counted step are left out. Outputs are allocated once and filled shard by
    shard, so peak memory is the result plus one shard.
    """
    out, where = [], {}
    for g, labels in enumerate(groups):
        episodes = sorted(e for e, lab in labels.items() if (lab != EXCLUDED).any())
        keep = np.asarray([int(np.flatnonzero(labels[e] != EXCLUDED)[-1]) + 1 for e in episodes], dtype=np.int64)
        offsets = np.r_[0, np.cumsum(keep)].astype(np.int64)
        out.append(Sequences(
            episode_index=np.asarray(episodes, dtype=np.int64), offsets=offsets,
            features=np.empty((offsets[-1], spec.size), dtype=np.float32),
            labels=np.concatenate([labels[e][:n] for e, n in zip(episodes, keep)]) if episodes else np.zeros(0, np.int8),
        ))
        for i, e in enumerate(episodes):
            if e in where:
                raise ValueError(f"episode {e} is in two groups")
            where[e] = (g, i, len(labels[e]))
    filled = set()
    for shard in dataset.shards:
        first, count = shard["first_episode"], shard["episodes"]
        if not any(e in where for e in range(first, first + count)):
            continue
        columns = table_to_numpy(dataset._read(shard["data_file"], ["episode_index", "frame_index", *COLUMNS]))
        episode_col = columns["episode_index"]
        starts = np.flatnonzero(np.r_[True, episode_col[1:] != episode_col[:-1]])
        ends = np.r_[starts[1:], len(episode_col)]
        for s, e in zip(starts, ends):
            episode = int(episode_col[s])
            if episode not in where:
                continue
            g, i, n_labels = where[episode]
            if e - s != n_labels or not np.array_equal(columns["frame_index"][s:e], np.arange(e - s)):
                raise FalldataError(f"dataset {dataset.root}: episode {episode} frames do not match its labels; relabel")
            seqs = out[g]
            lo, hi = seqs.offsets[i], seqs.offsets[i + 1]
            seqs.features[lo:hi] = spec.compute({name: columns[name][s:s + hi - lo] for name in COLUMNS})
            filled.add(episode)
    missing = sorted(set(where) - filled)
    if missing:
        raise FalldataError(f"dataset {dataset.root}: no frames for episode(s) {missing[:5]}")
    return out


def split_episodes(episodes: np.ndarray, seed: int, val_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) episode indices, sorted; a function of the episode set and seed only."""
    episodes = np.sort(np.asarray(episodes, dtype=np.int64))
    n_val = int(round(len(episodes) * val_fraction))
    if n_val == 0 or n_val == len(episodes):
        raise FalldataError(f"cannot split {len(episodes)} usable episode(s) {1 - val_fraction:.0%}/{val_fraction:.0%}: "
                            "a split would be empty; generate more episodes")
    perm = np.random.default_rng([seed, 0x5B1]).permutation(len(episodes))
    return np.sort(episodes[perm[n_val:]]), np.sort(episodes[perm[:n_val]])


@dataclass
class Normalizer:
    """x_norm = (x - mean) / std, per feature; fitted on the training split only."""

    mean: np.ndarray     # [n_features] float64
    std: np.ndarray      # [n_features] float64

    @classmethod
    def fit(cls, features: np.ndarray) -> "Normalizer":
        if len(features) == 0:
            raise FalldataError("no training steps to fit the feature normalisation on")
        # Two passes in float64 blocks: exact enough, and no 8 GB float64 copy at paper scale.
        block = 1 << 20
        total = sum(features[i:i + block].astype(np.float64).sum(axis=0) for i in range(0, len(features), block))
        mean = total / len(features)
        sq = sum(np.square(features[i:i + block].astype(np.float64) - mean).sum(axis=0)
                 for i in range(0, len(features), block))
        std = np.sqrt(sq / len(features))
        return cls(mean=mean, std=np.where(std < MIN_STD, 1.0, std))

    def apply(self, features: np.ndarray, inplace: bool = False) -> np.ndarray:
        """float32 normalised features; blockwise, so no full-size float64 temporary."""
        out = features if inplace else np.empty(features.shape, dtype=np.float32)
        block = 1 << 20
        for i in range(0, len(features), block):
            out[i:i + block] = (features[i:i + block] - self.mean) / self.std
        return out

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, payload: dict) -> "Normalizer":
        return cls(mean=np.asarray(payload["mean"], np.float64), std=np.asarray(payload["std"], np.float64))
