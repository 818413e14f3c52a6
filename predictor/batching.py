"""Batches of whole sequences, bucketed by length so little compute goes to padding.

An optimizer step sees a random batch of `batch_size` sequences (4096 in the paper). The
batch is sorted by length and cut into chunks of at most `chunk_steps` padded steps; each
chunk is padded only to its own longest sequence and run forward/backward separately,
with the gradients accumulated. The update equals one full-batch update (the loss is the
batch's summed NLL over its total unmasked steps), but padding drops to a few percent and
the working set stays small enough for the CPU caches (a 4096 x 250 step batch in one
piece is ~1.5x slower on 2 cores, mostly page faults on its ~1 GB of activations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from falldata.labels import AMBIGUOUS, FALLING, SAFE
from predictor.data import Sequences

IGNORE = -100       # torch's cross_entropy ignore_index
DEFAULT_CHUNK_STEPS = 1 << 18


def targets(labels: np.ndarray, mask_ambiguous: bool) -> np.ndarray:
    """Class per step: safe 0, falling 1; ambiguous ignored (masked) or falling (unmasked)."""
    out = np.full(labels.shape, IGNORE, dtype=np.int64)
    out[labels == SAFE] = 0
    out[labels == FALLING] = 1
    if not mask_ambiguous:
        out[labels == AMBIGUOUS] = 1
    return out


@dataclass
class Chunk:
    x: torch.Tensor          # [T, b, F] normalised features, zero-padded
    y: torch.Tensor          # [T, b] targets, IGNORE on padding
    lengths: np.ndarray      # [b]
    positions: np.ndarray    # [b] positions in the Sequences


def batches(n: int, batch_size: int, rng: np.random.Generator | None) -> list[np.ndarray]:
    """Positions 0..n-1 in batches (shuffled when rng is given; the last batch may be short)."""
    order = rng.permutation(n) if rng is not None else np.arange(n)
    return [order[i:i + batch_size] for i in range(0, n, batch_size)]


def chunks(seqs: Sequences, positions: np.ndarray, targets_flat: np.ndarray,
           chunk_steps: int = DEFAULT_CHUNK_STEPS) -> list[Chunk]:
    """Cut one batch into length-sorted, padded chunks of <= chunk_steps padded steps."""
    lengths = seqs.lengths[positions]
    order = np.argsort(-lengths, kind="stable")
    positions, lengths = positions[order], lengths[order]
    out, start = [], 0
    while start < len(positions):
        longest = int(lengths[start])
        size = max(1, min(len(positions) - start, chunk_steps // max(longest, 1)))
        part, part_len = positions[start:start + size], lengths[start:start + size]
        x = np.zeros((longest, size, seqs.features.shape[1]), dtype=np.float32)
        y = np.full((longest, size), IGNORE, dtype=np.int64)
        for j, (p, n) in enumerate(zip(part, part_len)):
            o = seqs.offsets[p]
            x[:n, j] = seqs.features[o:o + n]
            y[:n, j] = targets_flat[o:o + n]
        out.append(Chunk(torch.from_numpy(x), torch.from_numpy(y), part_len, part))
        start += size
    return out
