"""Fall-predictor speed: training throughput and streaming ONNX inference latency.

    .venv/bin/python bench/predictor.py [--sequences 8192] [--epochs 1] [--threads N] [--run RUN_DIR ...]

Training: SYNTHETIC random sequences (features ~ N(0, 1), lengths uniform in 150..350
steps, mean 250 like the paper's trajectories; each labelled safe / ambiguous / falling
with 2T/3, T-0.1 s boundaries: synthetic sequences have no factor onset, where the
default t1 = max(2T/3, onset) is 2T/3), run through the real training loop
(predictor.train.fit: batches of 4096, length-bucketed chunks, Adam). The figure is
sequences/s, extrapolated to the paper-scale run (65,536 training sequences x 5 epochs).
`--run RUN_DIR` (a real `train-predictor` run, e.g. at paper scale) prints its measured
training time and sequences/s next to the synthetic extrapolation of this same process.
Latency: one 50 Hz step of predictor.onnx (batch 1, explicit hidden state) with
onnxruntime on one thread, median and p99 over many steps.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.contracts.onnx import onnx_session  # noqa: E402
from falldata.contracts.predictor import OUTPUTS  # noqa: E402
from falldata.labels import AMBIGUOUS, FALLING, SAFE  # noqa: E402
from predictor.batching import targets  # noqa: E402
from predictor.data import Normalizer, Sequences  # noqa: E402
from predictor.export import onnx_bytes  # noqa: E402
from predictor.models import build_model  # noqa: E402
from predictor.threads import ThreadGovernor, default_threads, wanted_threads  # noqa: E402
from predictor.train import TrainConfig, fit  # noqa: E402

N_FEATURES = 63
PAPER_SEQUENCES = 65_536
PAPER_EPOCHS = 5
FPS = 50.0


def synthetic_sequences(n: int, rng: np.random.Generator) -> Sequences:
    lengths = rng.integers(150, 351, size=n)
    offsets = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    labels = np.empty(offsets[-1], dtype=np.int8)
    for i, length in enumerate(lengths):
        t = np.arange(length) / FPS
        impact = (length - 1) / FPS
        lab = np.full(length, FALLING, np.int8)
        lab[t <= impact - 0.1] = AMBIGUOUS
        lab[t <= 2 * impact / 3] = SAFE
        labels[offsets[i]:offsets[i + 1]] = lab
    features = rng.standard_normal((offsets[-1], N_FEATURES), dtype=np.float32)
    return Sequences(np.arange(n, dtype=np.int64), offsets, features, labels)


def bench_training(arch: str, n: int, epochs: int, threads: int | None) -> float:
    rng = np.random.default_rng(0)
    # Validation runs after every epoch, 1 validation sequence per 4 training ones (paper 65,536/16,384).
    train, val = synthetic_sequences(n, rng), synthetic_sequences(max(1, n // 4), rng)
    cfg = TrainConfig(arch=arch, epochs=epochs, threads=threads)
    torch.manual_seed(0)
    model = build_model(arch, N_FEATURES)
    governor = (ThreadGovernor(threads, adaptive=False) if threads else
                ThreadGovernor(wanted_threads(cfg.batch_size), start=default_threads(cfg.batch_size)))
    with governor:
        started = time.perf_counter()
        history = fit(model, train, targets(train.labels, True), val, targets(val.labels, True), cfg, None, governor)
        elapsed = time.perf_counter() - started
    rate = n * epochs / elapsed
    paper_s = PAPER_SEQUENCES * PAPER_EPOCHS / rate
    batch_s = ", ".join(f"{x:.1f}" for x in history["step_s"])
    print(f"  {arch} batch times (s): {batch_s}")
    print(f"train {arch}: {n} synthetic sequences (+{len(val)} validation) x {epochs} epoch(s), "
          f"mean length {train.lengths.mean():.0f} steps, "
          f"threads per batch {history['step_threads']}: {elapsed:.1f} s, {rate:.0f} sequences/s "
          f"-> paper-scale run (65,536 x 5 epochs) ~ {paper_s:.0f} s ({paper_s / 60:.1f} min)")
    return rate


def report_run(run_dir: Path, synthetic_rate: float | None) -> None:
    """A real training run's measured fit time next to the synthetic extrapolation to its size."""
    metrics = json.loads((run_dir / "train_metrics.json").read_text())
    train = json.loads((run_dir / "config.json").read_text())["train"]
    sequences, epochs = metrics["train_sequences"], train["epochs"]
    line = (f"run {run_dir}: {sequences:,} training sequences x {epochs} epochs (batch {train['batch_size']}): "
            f"measured fit {metrics['fit_s']:.0f} s ({metrics['fit_s'] / 60:.1f} min), "
            f"{metrics['sequences_per_s']:.0f} sequences/s")
    if synthetic_rate:
        predicted = sequences * epochs / synthetic_rate
        line += (f"; synthetic extrapolation {predicted:.0f} s ({predicted / 60:.1f} min, batch 4096): "
                 f"measured / extrapolated {metrics['fit_s'] / predicted:.2f}")
    print(line)


def bench_loading(dataset_dir: Path) -> None:
    """Real-data part of a run: reading shards and building features (train_predictor minus fit)."""
    from falldata.dataset.reader import open_dataset
    from falldata.labels import label_dataset, open_labels
    from predictor.data import load_sequences
    from predictor.features import feature_spec

    label_dataset(dataset_dir, name="bench")
    started = time.perf_counter()
    dataset = open_dataset(dataset_dir)
    labels = open_labels(dataset, "bench").of_episode()
    seqs = load_sequences(dataset, feature_spec(dataset.manifest), labels)
    elapsed = time.perf_counter() - started
    per_episode = elapsed / max(len(seqs), 1)
    print(f"load: {len(seqs)} real episodes ({len(seqs.labels)} steps) in {elapsed:.2f} s "
          f"-> 81,920 episodes ~ {per_episode * 81_920:.0f} s")


def bench_latency(arch: str, steps: int) -> float:
    torch.manual_seed(0)
    model = build_model(arch, N_FEATURES).eval()
    normalizer = Normalizer(np.zeros(N_FEATURES), np.ones(N_FEATURES))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "predictor.onnx"
        path.write_bytes(onnx_bytes(model, normalizer))
        session = onnx_session(path, "benchmark predictor")
    features = np.random.default_rng(0).standard_normal((steps, 1, N_FEATURES), dtype=np.float32)
    hidden = np.zeros((1, 1, model.state_size), dtype=np.float32)
    times = np.empty(steps)
    for _ in range(200):                     # warm-up
        session.run(list(OUTPUTS), {"features": features[0], "hidden": hidden})
    for t in range(steps):
        started = time.perf_counter()
        _, hidden = session.run(list(OUTPUTS), {"features": features[t], "hidden": hidden})
        times[t] = time.perf_counter() - started
    median, p99 = np.median(times) * 1e6, np.percentile(times, 99) * 1e6
    print(f"stream {arch}: onnxruntime, 1 thread, batch 1: median {median:.1f} us/step, p99 {p99:.1f} us/step "
          f"(target <= 50 us; budget at 50 Hz is 20,000 us)")
    return median


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=8192, help="synthetic training sequences")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: as training does)")
    parser.add_argument("--steps", type=int, default=5000, help="streamed steps for the latency figure")
    parser.add_argument("--arch", choices=["gru", "mlp", "both"], default="both")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="also time loading this real dataset (writes label set 'bench' into it)")
    parser.add_argument("--run", type=Path, action="append", default=[],
                        help="a real training run to report next to the extrapolation (repeatable)")
    args = parser.parse_args()
    if args.dataset is not None:
        bench_loading(args.dataset)
    archs = ["gru", "mlp"] if args.arch == "both" else [args.arch]
    rates = {arch: bench_training(arch, args.sequences, args.epochs, args.threads) for arch in archs}
    for run_dir in args.run:
        arch = json.loads((run_dir / "config.json").read_text())["arch"]
        report_run(run_dir, rates.get(arch))
    for arch in archs:
        bench_latency(arch, args.steps)


if __name__ == "__main__":
    main()
