"""The streaming fall predictor, RUN_DIR/predictor.onnx, run one 50 Hz step per call as deployed.

Contract (written by predictor/export.py, run here for every caller: sample-init, the
closed loop, the viewer, the predictor tests):
  inputs   features    float32 [batch, F]     raw features, order = config.json feature_names
           hidden      float32 [1, batch, H]  zeros at episode start
  outputs  fall_prob   float32 [batch]        P(falling)
           hidden_out  float32 [1, batch, H]  fed back as `hidden` on the next step
RUN_DIR/config.json gives `feature_sources` (per feature: dataset column, element,
offset) and `state_size` H. Normalisation is inside the graph.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from falldata.contracts.onnx import onnx_session
from falldata.errors import FalldataError

INPUTS = ("features", "hidden")
OUTPUTS = ("fall_prob", "hidden_out")
CONFIG_FILE = "config.json"
ONNX_FILE = "predictor.onnx"
#: Where `falldata eval-predictor` stores the chosen threshold.
EVAL_METRICS_FILE = "eval/metrics.json"


def stream_onnx(session, features: np.ndarray, state_size: int) -> np.ndarray:
    """fall_prob [T] of one episode's features [T, F], streamed step by step from a zero state."""
    return stream_onnx_batch(session, [features], state_size)[0]


def stream_onnx_batch(session, episodes: Sequence[np.ndarray], state_size: int) -> list[np.ndarray]:
    """fall_prob [T_i] of each episode's features [T_i, F], all streamed in lockstep from zero
    states: one ONNX call per step for the episodes still running. ONNX Runtime computes each
    row as it would alone (tests/protect/test_closed_loop.py), so every episode gets the
    numbers of its own stream."""
    if not episodes:
        return []
    order = sorted(range(len(episodes)), key=lambda i: -len(episodes[i]))   # running ones: a prefix
    lengths = np.array([len(episodes[i]) for i in order])
    n, steps = len(order), int(lengths[0])
    n_features = np.asarray(episodes[order[0]]).shape[1] if steps else 0
    features = np.zeros((steps, n, n_features), dtype=np.float32)           # step-major: rows contiguous
    for row, i in enumerate(order):
        features[: lengths[row], row] = episodes[i]
    probs = np.zeros((steps, n), dtype=np.float32)
    hidden = np.zeros((1, n, state_size), dtype=np.float32)
    running = n
    for t in range(steps):
        while lengths[running - 1] <= t:
            running -= 1
        prob, hidden[:, :running] = session.run(list(OUTPUTS), {"features": features[t, :running],
                                                                "hidden": hidden[:, :running]})
        probs[t, :running] = prob
    out: list[np.ndarray] = [np.empty(0)] * n
    for row, i in enumerate(order):
        out[i] = probs[: lengths[row], row].copy()
    return out


class StreamingPredictor:
    """A predictor run directory, loaded and checked against the contract above."""

    def __init__(self, run_dir: Path | str):
        run_dir = Path(run_dir)
        config_path, onnx_path = run_dir / CONFIG_FILE, run_dir / ONNX_FILE
        if not config_path.is_file() or not onnx_path.is_file():
            raise FalldataError(f"{run_dir} is not a predictor run (needs {CONFIG_FILE} and {ONNX_FILE})")
        try:
            self.config = json.loads(config_path.read_text())
            self.sources = list(self.config["feature_sources"])
            names = list(self.config["feature_names"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
            raise FalldataError(f"{config_path} is not a predictor config ({type(exc).__name__}: {exc})") from None
        if [s.get("name") for s in self.sources] != names or not all("column" in s for s in self.sources):
            raise FalldataError(f"{config_path}: feature_sources do not match feature_names")
        self.session = onnx_session(onnx_path, f"predictor {onnx_path}")
        inputs = {i.name: i.shape for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        if set(inputs) != set(INPUTS) or not set(OUTPUTS) <= set(outputs):
            raise FalldataError(f"{onnx_path}: expected inputs {', '.join(INPUTS)} and outputs {', '.join(OUTPUTS)}")
        if inputs["features"][-1] != len(names):
            raise FalldataError(f"{onnx_path} takes {inputs['features'][-1]} features, its config lists {len(names)}")
        state = self.config.get("state_size") or inputs["hidden"][-1]
        if not isinstance(state, int):
            raise FalldataError(f"{config_path}: no state_size and the ONNX hidden size is symbolic")
        self.state_size = state
        self.run_dir = run_dir
        # features(): per column, the feature positions it fills, its elements and offsets.
        self._by_column: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for column in dict.fromkeys(s["column"] for s in self.sources):
            positions = [k for k, s in enumerate(self.sources) if s["column"] == column]
            self._by_column[column] = (
                np.array(positions), np.array([int(self.sources[k].get("element", 0)) for k in positions]),
                np.array([float(self.sources[k].get("offset", 0.0)) for k in positions]))

    @property
    def columns(self) -> list[str]:
        """The dataset columns the features are built from."""
        return sorted({s["column"] for s in self.sources})

    def features(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        """[T, F] float32 features from recorded columns {name: [T, ...]} (1-D columns: element 0)."""
        # One gather per column (not per feature): the same values, in each column's own dtype
        # (x + offset, then rounded to float32), as per-feature code would give.
        first = np.asarray(frames[self.sources[0]["column"]])
        out = np.empty((len(first), len(self.sources)), dtype=np.float32)
        for column, (positions, elements, offsets) in self._by_column.items():
            values = np.asarray(frames[column])
            picked = values[:, elements] if values.ndim == 2 else values[:, None]
            out[:, positions] = picked + offsets.astype(values.dtype)
        return out

    def initial_hidden(self, batch: int = 1) -> np.ndarray:
        """[1, batch, H] the recurrent state at episode start (zeros)."""
        return np.zeros((1, batch, self.state_size), dtype=np.float32)

    def step(self, features: np.ndarray, hidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One 50 Hz step of `batch` streams: features [batch, F] -> (fall_prob [batch], next hidden)."""
        prob, hidden = self.session.run(list(OUTPUTS), {"features": np.asarray(features, np.float32), "hidden": hidden})
        return prob, hidden

    def fall_prob(self, features: np.ndarray) -> np.ndarray:
        """fall_prob [T] of one episode [T, F], streamed step by step from a zero state."""
        return stream_onnx(self.session, features, self.state_size)

    def fall_probs(self, episodes: Sequence[np.ndarray]) -> list[np.ndarray]:
        """`fall_prob` of many episodes at once (streamed in lockstep: one ONNX call per step)."""
        return stream_onnx_batch(self.session, episodes, self.state_size)

    def default_threshold(self) -> float:
        """The threshold `falldata eval-predictor` chose, else 0.5."""
        metrics = self.run_dir / EVAL_METRICS_FILE
        return float(json.loads(metrics.read_text())["threshold"]) if metrics.exists() else 0.5
