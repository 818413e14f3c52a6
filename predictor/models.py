"""The two predictor architectures of the paper's ablation, on normalised features.

Both map a time-major sequence x [T, B, F] to logits [T, B, 2] (class 1 = falling) causally,
so training runs whole sequences at once and deployment runs one step at a time
(predictor.export) with identical outputs.

  gru  single-layer GRU, 64 hidden units, linear head (the paper's predictor)
  mlp  5-frame sliding-window MLP (the paper's baseline): window -> 128 -> 128 -> 2, ReLU.
       The window before the episode start is padded with zeros in normalised space
       (= the training mean), which is exactly what a zero streaming state gives.
"""

from __future__ import annotations

import torch
from torch import nn

from falldata.errors import FalldataError

ARCHS = ("gru", "mlp")
HIDDEN_SIZE = 64
WINDOW = 5
MLP_WIDTH = 128


class GRUPredictor(nn.Module):
    arch = "gru"

    def __init__(self, n_features: int, hidden_size: int = HIDDEN_SIZE):
        super().__init__()
        self.n_features, self.hidden_size = n_features, hidden_size
        self.gru = nn.GRU(n_features, hidden_size)
        self.head = nn.Linear(hidden_size, 2)

    @property
    def state_size(self) -> int:
        return self.hidden_size

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None) -> torch.Tensor:
        out, _ = self.gru(x, hidden)
        return self.head(out)


class WindowMLP(nn.Module):
    arch = "mlp"

    def __init__(self, n_features: int, window: int = WINDOW, width: int = MLP_WIDTH):
        super().__init__()
        self.n_features, self.window = n_features, window
        self.net = nn.Sequential(
            nn.Linear(window * n_features, width), nn.ReLU(),
            nn.Linear(width, width), nn.ReLU(),
            nn.Linear(width, 2),
        )

    @property
    def state_size(self) -> int:
        """The streaming state is the previous window - 1 normalised frames, oldest first."""
        return (self.window - 1) * self.n_features

    def windows(self, x: torch.Tensor) -> torch.Tensor:
        """[T, B, F] -> [T, B, window * F], frame t - window + 1 first."""
        padded = torch.cat([x.new_zeros(self.window - 1, *x.shape[1:]), x], dim=0)
        return torch.cat([padded[k:k + x.shape[0]] for k in range(self.window)], dim=-1)

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(self.windows(x))


def build_model(arch: str, n_features: int, hidden_size: int | None = None) -> nn.Module:
    """`hidden_size`: the GRU's units (default HIDDEN_SIZE, the paper's); the MLP has none."""
    if arch == "gru":
        return GRUPredictor(n_features, hidden_size or HIDDEN_SIZE)
    if arch == "mlp":
        return WindowMLP(n_features)
    raise FalldataError(f"unknown --arch {arch!r}: choose one of {', '.join(ARCHS)}")
