"""Export a trained predictor as a streaming ONNX graph: one 50 Hz step per call.

The graph implements falldata.contracts.predictor (which also runs it for every caller):
  inputs   features    float32 [batch, 63]           raw features, order = config.json feature_names
           hidden      float32 [1, batch, H]         zeros at episode start
  outputs  fall_prob   float32 [batch]               P(falling) = softmax(logits)[1]
           hidden_out  float32 [1, batch, H]         feed back as `hidden` on the next step
Normalisation (training-split mean/std) is inside the graph. H = 64 for the GRU; for the
MLP the state is its frame buffer, the previous 4 normalised frames (H = 4 * 63 = 252).
"""

from __future__ import annotations

import io
import warnings

import torch
from torch import nn

from falldata.contracts.predictor import INPUTS, OUTPUTS
from predictor.data import Normalizer
from predictor.models import GRUPredictor, WindowMLP

OPSET = 17


class StreamingGraph(nn.Module):
    """One step of `model` on raw features, with the normaliser folded in."""

    def __init__(self, model: nn.Module, normalizer: Normalizer):
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.as_tensor(normalizer.mean, dtype=torch.float32))
        self.register_buffer("inv_std", torch.as_tensor(1.0 / normalizer.std, dtype=torch.float32))

    def forward(self, features: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (features - self.mean) * self.inv_std
        if isinstance(self.model, GRUPredictor):
            out, hidden_out = self.model.gru(x.unsqueeze(0), hidden)
            logits = self.model.head(out[0])
        elif isinstance(self.model, WindowMLP):
            window = torch.cat([hidden[0], x], dim=-1)              # oldest frame first
            logits = self.model.net(window)
            hidden_out = window[:, self.model.n_features:].unsqueeze(0)
        else:
            raise TypeError(f"cannot stream {type(self.model).__name__}")
        return torch.softmax(logits, dim=-1)[:, 1], hidden_out


def onnx_bytes(model: nn.Module, normalizer: Normalizer) -> bytes:
    stream = StreamingGraph(model, normalizer).eval()
    example = (torch.zeros(1, model.n_features), torch.zeros(1, 1, model.state_size))
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The legacy exporter warns about its deprecation and about GRU batch sizes; the
        # hidden state is an explicit input, which is exactly what the GRU warning asks for.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            stream, example, buffer, input_names=list(INPUTS), output_names=list(OUTPUTS),
            dynamic_axes={"features": {0: "batch"}, "hidden": {1: "batch"},
                          "fall_prob": {0: "batch"}, "hidden_out": {1: "batch"}},
            opset_version=OPSET, dynamo=False,
        )
    return buffer.getvalue()
