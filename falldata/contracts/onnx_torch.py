"""An ONNX policy graph evaluated with torch on any device (the Warp backend's walking policy).

The walking policies falldata ships (holosoma's PPO and FastSAC G1 actors) are small
feed-forward graphs: Gemm layers, ELU / SiLU (Sigmoid, Mul) activations, a layer norm written
out as ReduceMean / Sub / Pow / Sqrt / Div, an observation normaliser, Slice / Concat. `TorchGraph`
runs such a graph node by node with torch ops, so that a batch of observations already on a
GPU never leaves it. (onnx2torch would convert it too, but needs torchvision, which does not
install beside this project's CPU build of torch.) A graph with any other op is refused with
the op's name, never run partly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from falldata.errors import FalldataError


def _attributes(node) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _gemm(a, b, c=None, alpha=1.0, beta=1.0, transA=0, transB=0):
    a = a.transpose(-1, -2) if transA else a
    b = b.transpose(-1, -2) if transB else b
    out = alpha * (a @ b)
    return out + beta * c if c is not None else out


def _slice(x, starts, ends, axes=None, steps=None):
    axes = range(len(starts)) if axes is None else axes
    steps = [1] * len(starts) if steps is None else steps
    index = [slice(None)] * x.dim()
    for start, end, axis, step in zip(starts.tolist(), ends.tolist(), list(axes), list(steps)):
        index[int(axis)] = slice(int(start), min(int(end), x.shape[int(axis)]), int(step))
    return x[tuple(index)]


def _reduce_mean(x, axes=None, keepdims=1):
    return x.mean(dim=tuple(axes) if axes is not None else None, keepdim=bool(keepdims))


#: op -> fn(inputs..., **attributes)
OPS = {
    "Gemm": _gemm,
    "MatMul": lambda a, b: a @ b,
    "Add": torch.add, "Sub": torch.sub, "Mul": torch.mul, "Div": torch.div, "Pow": torch.pow,
    "Sqrt": torch.sqrt, "Tanh": torch.tanh, "Sigmoid": torch.sigmoid, "Relu": torch.relu,
    "Elu": lambda x, alpha=1.0: torch.nn.functional.elu(x, alpha=alpha),
    "ReduceMean": _reduce_mean,
    "Concat": lambda *xs, axis: torch.cat(xs, dim=axis),
    "Slice": lambda x, starts, ends, axes=None, steps=None: _slice(x, starts, ends, axes, steps),
    "Identity": lambda x: x,
}


class TorchGraph:
    """`graph(x)`: the ONNX model at `path` on torch tensors on `device` (one input, one output)."""

    def __init__(self, path: Path, device: str | torch.device = "cpu"):
        model = onnx.load(str(path))
        graph = model.graph
        unsupported = sorted({n.op_type for n in graph.node if n.op_type not in OPS and n.op_type != "Constant"})
        if unsupported:
            raise FalldataError(f"{path}: ops {unsupported} have no torch evaluation here (run it with onnxruntime)")
        if len(graph.input) != 1 or len(graph.output) != 1:
            raise FalldataError(f"{path}: expected one input and one output")
        self.device = torch.device(device)
        self.input, self.output = graph.input[0].name, graph.output[0].name
        self.constants = {init.name: self._tensor(numpy_helper.to_array(init)) for init in graph.initializer}
        self.nodes = []
        for node in graph.node:
            attributes = _attributes(node)
            if node.op_type == "Constant":
                self.constants[node.output[0]] = self._tensor(numpy_helper.to_array(attributes["value"]))
            else:
                self.nodes.append((OPS[node.op_type], list(node.input), node.output[0], attributes))

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        dtype = torch.float32 if array.dtype.kind == "f" else torch.int64
        return torch.as_tensor(np.array(array), dtype=dtype, device=self.device)

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        values = dict(self.constants)
        values[self.input] = x
        for fn, inputs, output, attributes in self.nodes:
            values[output] = fn(*(values[name] for name in inputs if name), **attributes)
        return values[self.output]


class TorchWalkingPolicy:
    """A NominalPolicy's actor evaluated by TorchGraph on `device`: the same `contract` and
    `act(observations [batch, 100] float32) -> actions [batch, 29]` (numpy in and out), or
    `act_tensor` on tensors already on the device."""

    def __init__(self, policy, device: str | torch.device = "cpu"):
        self.contract = policy.contract
        self.graph = TorchGraph(policy.contract.path, device)

    def act_tensor(self, observations: torch.Tensor) -> torch.Tensor:
        return self.graph(observations)

    def act(self, observations: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.graph.device)
        return self.graph(x).cpu().numpy()
