"""`falldata train-predictor`: fit the fall predictor on a labelled dataset (paper Sec. III-C).

Loss: NLL (cross-entropy over 2 classes) per step, averaged over the batch's counted steps.
  * masked (default): ambiguous steps (t1 < t <= t2) get no gradient, as in the paper.
  * --no-mask: ambiguous steps are trained as falling. The paper's unmasked rows set
    t1 = t2, i.e. a single boundary after which everything is falling; with a label set
    whose t1 < t2, --no-mask is therefore the unmasked model with boundary t1 (the
    ambiguous segment joins the falling one). With t1 = t2 the flag changes nothing.
  * excluded steps (post-impact, invalid episodes) never count.
Adam (lr 1e-3, L2 weight decay 1e-4), 5 epochs of batches of 4096 sequences; the split is
80/20 over all recorded episode indices, deterministic from the seed, each side keeping its valid
episodes (81,920 episodes: the paper's 65,536 / 16,384 before invalid ones drop out); features are
normalised with mean/std of the training split's steps only.

RUN_DIR gets: model.pt (state dict + config), config.json (the deployment contract, see
predictor/README.md), train_metrics.json, training_curve.png, predictor.onnx.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from falldata.dataset.layout import atomic_write_bytes, atomic_write_json
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.labels import dataset_fps, open_labels
from predictor.batching import DEFAULT_CHUNK_STEPS, IGNORE, batches, chunks, targets
from predictor.data import Normalizer, Sequences, load_groups, split_episodes
from falldata.contracts.predictor import INPUTS, OUTPUTS
from predictor.export import onnx_bytes
from predictor.features import feature_spec
from predictor.memory import keep_freed_memory
from predictor.models import ARCHS, HIDDEN_SIZE, build_model
from predictor.threads import ThreadGovernor, default_threads, wanted_threads

RUN_FORMAT = "falldata-predictor-run"
RUN_VERSION = 1
CHECKPOINT = "model.pt"
CONFIG = "config.json"
METRICS = "train_metrics.json"
CURVE = "training_curve.png"
ONNX = "predictor.onnx"
#: Written by predictor.evaluate into RUN_DIR/eval/; a retrained run drops the stale ones.
EVAL_DIR = "eval"
EVAL_FILES = ("metrics.json", "threshold_sweep.csv", "threshold_sweep.png")
Log = Callable[[str], None] | None
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class TrainConfig:
    labels: str = "default"            # label set name under DATASET/labels/
    arch: str = "gru"                  # gru | mlp
    mask: bool = True                  # mask ambiguous steps out of the loss
    epochs: int = 5
    seed: int = 0
    batch_size: int = 4096             # sequences per optimizer step
    lr: float = 1e-3
    lr_schedule: str = "constant"      # constant | cosine (to 0 over all optimizer steps)
    hidden_size: int = HIDDEN_SIZE     # GRU units (the paper's 64)
    feature_noise: float = 0.0         # training-time uniform feature noise, x ROBOT_NOISE_HALF_WIDTH (0 = off)
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    chunk_steps: int = DEFAULT_CHUNK_STEPS   # padded steps per forward/backward piece (speed only)
    threads: int | None = None         # fixed torch threads; None = predictor.threads decides per batch


@dataclass
class TrainSummary:
    run_dir: Path
    arch: str
    train_episodes: int
    val_episodes: int
    train_loss: float
    val_loss: float
    elapsed_s: float
    sequences_per_s: float
    history: dict = field(default_factory=dict)


def _loss_sum(model, chunk) -> tuple[torch.Tensor, int, int]:
    """(summed NLL, counted steps, correct predictions) of one chunk."""
    logits = model(chunk.x)
    flat_y = chunk.y.reshape(-1)
    loss = F.cross_entropy(logits.reshape(-1, 2), flat_y, ignore_index=IGNORE, reduction="sum")
    counted = flat_y != IGNORE
    correct = int((logits.detach().reshape(-1, 2).argmax(-1)[counted] == flat_y[counted]).sum())
    return loss, int(counted.sum()), correct


def evaluate_loss(model, seqs: Sequences, y_flat: np.ndarray, batch_size: int, chunk_steps: int) -> tuple[float, float]:
    """(mean NLL, accuracy) over the counted steps of `seqs`."""
    total, count, correct = 0.0, 0, 0
    model.eval()
    with torch.no_grad():
        for batch in batches(len(seqs), batch_size, None):
            for chunk in chunks(seqs, batch, y_flat, chunk_steps):
                loss, n, c = _loss_sum(model, chunk)
                total, count, correct = total + float(loss), count + n, correct + c
    model.train()
    return (total / count, correct / count) if count else (float("nan"), float("nan"))


def add_feature_noise(x: torch.Tensor, half_width: np.ndarray, rng: np.random.Generator) -> None:
    """x [T, b, F] += U(-half_width, +half_width) per step and feature, in place (normalised units)."""
    noise = rng.random(x.shape, dtype=np.float32)          # float32 draws: no full-size float64 temporary
    noise *= 2.0
    noise -= 1.0
    noise *= half_width.astype(np.float32)
    x.add_(torch.from_numpy(noise))


def fit(model, train: Sequences, y_train: np.ndarray, val: Sequences, y_val: np.ndarray, cfg: TrainConfig,
        log: Log = None, governor: ThreadGovernor | None = None, noise_half_width: np.ndarray | None = None) -> dict:
    """Train `model` in place on normalised sequences; returns the loss history.

    noise_half_width: [F] uniform noise half-widths in normalised units, added to every
    training chunk (never to the validation loss), or None for no noise.
    """
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 0xBA7C])
    steps = cfg.epochs * len(batches(len(train), cfg.batch_size, None))
    schedule = (torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps)
                if cfg.lr_schedule == "cosine" else None)
    history = {"step_epoch": [], "step_loss": [], "step_lr": [], "step_threads": [], "step_s": [],
               "epoch": [], "train_loss": [], "val_loss": [], "val_accuracy": []}
    governor = governor or ThreadGovernor(torch.get_num_threads(), adaptive=False)
    model.train()
    with keep_freed_memory():
        for epoch in range(cfg.epochs):
            _epoch(model, optimizer, schedule, train, y_train, val, y_val, cfg, rng, epoch, history, log, governor,
                   noise_half_width)
    return history


def _epoch(model, optimizer, schedule, train, y_train, val, y_val, cfg, rng, epoch, history, log, governor,
           noise_half_width=None) -> None:
    """One pass over the training set in random batches, then the validation loss."""
    epoch_batches = batches(len(train), cfg.batch_size, rng)
    epoch_total, epoch_count = 0.0, 0
    for b, batch in enumerate(epoch_batches):
        batch_started = time.perf_counter()
        pieces = chunks(train, batch, y_train, cfg.chunk_steps)
        counted = int(sum(int((p.y != IGNORE).sum()) for p in pieces))
        if counted == 0:
            continue
        optimizer.zero_grad(set_to_none=True)
        batch_loss = 0.0
        threads_used = []
        for piece in pieces:
            piece_started = time.perf_counter()
            if noise_half_width is not None:
                add_feature_noise(piece.x, noise_half_width, rng)
            threads_used.append(torch.get_num_threads())
            loss, _, _ = _loss_sum(model, piece)
            (loss / counted).backward()       # accumulates the full-batch mean gradient
            batch_loss += float(loss.detach())
            governor.record(time.perf_counter() - piece_started, piece.x.shape[0] * piece.x.shape[1])
        history["step_lr"].append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        if schedule is not None:
            schedule.step()
        governor.warm()
        history["step_threads"].append(threads_used)
        history["step_s"].append(time.perf_counter() - batch_started)
        history["step_epoch"].append(epoch + (b + 1) / len(epoch_batches))
        history["step_loss"].append(batch_loss / counted)
        epoch_total, epoch_count = epoch_total + batch_loss, epoch_count + counted
    val_loss, val_acc = evaluate_loss(model, val, y_val, cfg.batch_size, cfg.chunk_steps)
    history["epoch"].append(epoch + 1)
    history["train_loss"].append(epoch_total / max(epoch_count, 1))
    history["val_loss"].append(val_loss)
    history["val_accuracy"].append(val_acc)
    if log:
        log(f"epoch {epoch + 1}/{cfg.epochs}: train loss {history['train_loss'][-1]:.4f}, "
            f"val loss {val_loss:.4f}, val accuracy {val_acc:.4f}")


def _plot_curve(history: dict, title: str) -> bytes:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(history["step_epoch"], history["step_loss"], lw=1, alpha=0.6, label="train (per batch)")
    ax.plot(history["epoch"], history["train_loss"], "o-", label="train (epoch)")
    ax.plot(history["epoch"], history["val_loss"], "s-", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL per counted step")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    return buffer.getvalue()


def train_predictor(dataset_dir: Path, out: Path, labels: str = "default", arch: str = "gru", mask: bool = True,
                    epochs: int = 5, seed: int = 0, batch_size: int = 4096, threads: int | None = None,
                    lr: float = 1e-3, lr_schedule: str = "constant", hidden_size: int = HIDDEN_SIZE,
                    feature_noise: float = 0.0, log: Log = None) -> TrainSummary:
    """Train a fall predictor on DATASET's label set `labels`; write the run to `out`."""
    cfg = TrainConfig(labels=labels, arch=arch, mask=mask, epochs=epochs, seed=seed, batch_size=batch_size,
                      threads=threads, lr=lr, lr_schedule=lr_schedule, hidden_size=hidden_size,
                      feature_noise=feature_noise)
    return train_with_config(Path(dataset_dir), Path(out), cfg, log)


def train_with_config(dataset_dir: Path, out: Path, cfg: TrainConfig, log: Log = None) -> TrainSummary:
    if cfg.arch not in ARCHS:
        raise FalldataError(f"unknown --arch {cfg.arch!r}: choose one of {', '.join(ARCHS)}")
    if cfg.epochs < 1 or cfg.batch_size < 1 or cfg.hidden_size < 1 or not cfg.lr > 0:
        raise FalldataError("--epochs, the batch size, --hidden-size and --lr must be positive")
    if not 0.0 <= cfg.feature_noise <= 100.0:
        raise FalldataError(f"--feature-noise must be in [0, 100], got {cfg.feature_noise}")
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise FalldataError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}, got {cfg.lr_schedule!r}")
    started = time.perf_counter()
    dataset = open_dataset(dataset_dir)
    label_set = open_labels(dataset, cfg.labels)
    spec = feature_spec(dataset.manifest)
    usable = {e: lab for e, lab in label_set.of_episode().items() if (lab >= 0).any()}
    # The split is over every recorded episode index (81,920 -> the paper's 65,536 / 16,384),
    # then each side keeps its usable episodes: which episodes diverged cannot move the split.
    recorded = dataset.episodes()["episode_index"].to_numpy().astype(np.int64)
    train_eps, val_eps = (side[np.isin(side, np.fromiter(usable, dtype=np.int64))]
                          for side in split_episodes(recorded, cfg.seed, cfg.val_fraction))
    if len(train_eps) == 0 or len(val_eps) == 0:
        raise FalldataError(f"the {len(usable)} usable episode(s) of {dataset.root} leave a split empty; "
                            "generate more episodes")
    train, val = load_groups(dataset, spec, [{int(e): usable[int(e)] for e in train_eps},
                                             {int(e): usable[int(e)] for e in val_eps}])
    normalizer = Normalizer.fit(train.features)             # training split only
    normalizer.apply(train.features, inplace=True)
    normalizer.apply(val.features, inplace=True)
    y_train, y_val = targets(train.labels, cfg.mask), targets(val.labels, cfg.mask)
    for target, what in ((0, "safe"), (1, "falling")):
        if not (y_train == target).any():
            raise FalldataError(f"the training split of {dataset.root} has no {what} steps under label set "
                                f"{cfg.labels!r}; generate more episodes")

    threads = cfg.threads or default_threads(cfg.batch_size)
    governor = (ThreadGovernor(cfg.threads, adaptive=False) if cfg.threads else
                ThreadGovernor(wanted_threads(cfg.batch_size), start=threads))
    with governor:
        torch.manual_seed(cfg.seed)
        model = build_model(cfg.arch, spec.size, cfg.hidden_size)
        fit_started = time.perf_counter()
        # Noise is drawn in raw units (what a sensor adds), then expressed in normalised units.
        noise = (spec.noise_half_width(cfg.feature_noise) / normalizer.std.astype(np.float32)
                 if cfg.feature_noise > 0 else None)
        history = fit(model, train, y_train, val, y_val, cfg, log, governor, noise)
        fit_s = time.perf_counter() - fit_started
        model.eval()
        onnx = onnx_bytes(model, normalizer)

    config = run_config(dataset, label_set, spec, normalizer, model, cfg, train_eps, val_eps)
    metrics = {
        "train_loss": history["train_loss"][-1], "val_loss": history["val_loss"][-1],
        "val_accuracy": history["val_accuracy"][-1], "history": history,
        "train_sequences": len(train), "val_sequences": len(val),
        "train_steps": int(len(train.labels)), "counted_train_steps": int((y_train != IGNORE).sum()),
        "fit_s": fit_s, "sequences_per_s": len(train) * cfg.epochs / fit_s if fit_s > 0 else None,
        "threads": threads,
    }
    checkpoint = io.BytesIO()
    torch.save({"format": RUN_FORMAT, "config": config, "state_dict": model.state_dict()}, checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    for name in EVAL_FILES:
        (out / EVAL_DIR / name).unlink(missing_ok=True)
    atomic_write_bytes(out / CHECKPOINT, checkpoint.getvalue())
    atomic_write_bytes(out / ONNX, onnx)
    atomic_write_json(out / METRICS, metrics)
    atomic_write_bytes(out / CURVE, _plot_curve(history, f"{cfg.arch}, labels {cfg.labels}, "
                                                        f"{'masked' if cfg.mask else 'unmasked'}"))
    atomic_write_json(out / CONFIG, config)     # last: marks the run complete
    return TrainSummary(run_dir=out, arch=cfg.arch, train_episodes=len(train), val_episodes=len(val),
                        train_loss=metrics["train_loss"], val_loss=metrics["val_loss"],
                        elapsed_s=time.perf_counter() - started, sequences_per_s=metrics["sequences_per_s"] or 0.0,
                        history=history)


def run_config(dataset, label_set, spec, normalizer, model, cfg: TrainConfig, train_eps, val_eps) -> dict:
    """config.json: everything needed to rebuild, evaluate or deploy the predictor."""
    names = spec.names
    return {
        "format": RUN_FORMAT, "version": RUN_VERSION,
        "arch": cfg.arch,
        "hidden_size": getattr(model, "hidden_size", None),
        "window": getattr(model, "window", None),
        "state_size": model.state_size,
        "n_features": spec.size,
        "feature_names": names,
        "feature_sources": spec.sources,
        "normalization": {"mean": normalizer.mean.tolist(), "std": normalizer.std.tolist(),
                          "note": "x_norm = (x - mean) / std, training split only; applied inside predictor.onnx"},
        "fps": dataset_fps(dataset),
        "labels": {"name": label_set.name, "t1": label_set.manifest["t1"], "t2": label_set.manifest["t2"],
                   "post_impact": label_set.manifest.get("post_impact")},
        "mask_ambiguous": cfg.mask,
        "ambiguous_steps": "ignored" if cfg.mask else "trained as falling",
        "train": {k: v for k, v in asdict(cfg).items() if k not in ("labels", "arch", "mask")},
        "dataset": {"path": str(dataset.root.resolve()), "config_hash": dataset.manifest.get("config_hash"),
                    "episodes": int(sum(s["episodes"] for s in dataset.shards))},
        "split": {"seed": cfg.seed, "val_fraction": cfg.val_fraction,
                  "train_episodes": [int(e) for e in train_eps], "val_episodes": [int(e) for e in val_eps]},
        "onnx": {
            "file": ONNX, "inputs": {INPUTS[0]: ["batch", spec.size], INPUTS[1]: [1, "batch", model.state_size]},
            "outputs": {OUTPUTS[0]: ["batch"], OUTPUTS[1]: [1, "batch", model.state_size]},
            "initial_hidden": "zeros at episode start", "step_s": 1.0 / dataset_fps(dataset),
        },
    }


def read_run_config(run_dir: Path) -> dict:
    """config.json of a finished run directory (refusing anything else)."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG).is_file():
        raise FalldataError(f"{run_dir} is not a predictor run (no {CONFIG}); train one with `falldata train-predictor`")
    try:
        config = json.loads((run_dir / CONFIG).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FalldataError(f"{run_dir / CONFIG} is corrupted ({exc})") from None
    if not isinstance(config, dict) or config.get("format") != RUN_FORMAT or config.get("arch") not in ARCHS:
        raise FalldataError(f"{run_dir / CONFIG} is not a falldata predictor config")
    return config


def load_model(run_dir: Path, config: dict) -> tuple[torch.nn.Module, Normalizer]:
    """(model in eval mode, normaliser) of the run whose config.json is `config`."""
    run_dir = Path(run_dir)
    try:
        payload = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=True)
        model = build_model(config["arch"], int(config["n_features"]), config.get("hidden_size"))
        model.load_state_dict(payload["state_dict"])
        normalizer = Normalizer.from_json(config["normalization"])
    except FileNotFoundError:
        raise FalldataError(f"{run_dir}: missing {CHECKPOINT}") from None
    except (RuntimeError, KeyError, EOFError, ValueError, TypeError) as exc:
        raise FalldataError(f"{run_dir / CHECKPOINT} does not load ({str(exc).splitlines()[0]})") from None
    model.eval()
    return model, normalizer


def load_run(run_dir: Path) -> tuple[dict, torch.nn.Module, Normalizer]:
    """(config, model in eval mode, normaliser) of a finished run directory."""
    config = read_run_config(run_dir)
    return (config, *load_model(run_dir, config))


def check_features(config: dict, spec, where: str) -> None:
    """Refuse a run whose feature vector differs from the one `spec` builds from a dataset."""
    if config.get("feature_names") != spec.names:
        raise FalldataError(f"run was trained on another feature set ({config.get('n_features')} features) "
                            f"than {where} provides ({spec.size})")
    theirs = [s.get("offset") for s in config.get("feature_sources", [])]
    ours = [s["offset"] for s in spec.sources]
    if len(theirs) != len(ours) or not np.allclose(theirs, ours, atol=1e-6):
        raise FalldataError(f"run was trained with another default joint pose (q - q_default) than {where}")
