"""ONNX export of the actor under the protective observation contract (falldata.contracts.protective).

Graph: obs [B, 475] -> the actor's empirical normaliser -> MLP -> mean action ->
clamp to the bounds that keep q_default + action_scale * a inside every joint's range
(what the env applies; OnnxController's own +-100 clip is then a no-op). The velocity
bound (target within v_max * 0.02 s of q) depends on the state, so it is not in the graph:
the env and OnnxController both apply falldata.protect.controllers.bound_targets. Metadata (JSON):
default_joint_pos, action_scale, kp, kd (the nominal gains the env trains with) and
`training` (provenance), read by OnnxController.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from falldata.contracts.protective import PROTECTIVE_OBS_DIM


class BoundedActor(nn.Module):
    def __init__(self, actor, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.normalizer = copy.deepcopy(actor.obs_normalizer).cpu().eval()
        self.mlp = copy.deepcopy(actor.mlp).cpu().eval()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(self.mlp(self.normalizer(obs)), self.high), self.low)


def load_actor_onnx(actor, path: Path) -> dict:
    """Copy an exported actor's weights (`export_actor`'s ONNX) into an rsl_rl MLPModel `actor`
    of the same architecture: the MLP exactly, the observation normaliser's mean and std (the
    graph holds std + eps: eps is taken off again, so the re-exported graph matches to float32
    rounding). The action-noise std is not in the ONNX and keeps `actor`'s initial value.
    Returns the ONNX's `training` metadata ({} if none)."""
    from onnx import numpy_helper

    from falldata.errors import FalldataError

    try:
        model = onnx.load(str(path))
    except Exception as err:      # onnx raises several types for a missing or corrupt file
        raise FalldataError(f"cannot read {path} as ONNX: {err}") from None
    weights = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    divisors = [node.input[1] for node in model.graph.node if node.op_type == "Div" and node.input[1] in weights]
    state = actor.state_dict()
    wanted = [k for k in state if k.startswith("mlp.")]
    layers = {k for k in weights if k.startswith("mlp.")}
    if "normalizer._mean" not in weights or len(divisors) != 1 or layers != set(wanted) or any(
            tuple(weights[k].shape) != tuple(state[k].shape) for k in wanted):
        raise FalldataError(f"{path} is not an actor exported by falldata train-policy with this architecture")
    with torch.no_grad():
        for k in wanted:
            state[k].copy_(torch.from_numpy(np.array(weights[k])))
        norm = actor.obs_normalizer
        std = torch.from_numpy(np.array(weights[divisors[0]])) - norm.eps
        norm._mean.copy_(torch.from_numpy(np.array(weights["normalizer._mean"])))
        norm._std.copy_(std)
        norm._var.copy_(std.square())
        # Samples the statistics stand for: the source run's env steps x 1 observation each, so
        # that the running statistics move as they would in that run continued.
        meta = {p.key: json.loads(p.value) for p in model.metadata_props if p.key == "training"}.get("training", {})
        norm.count.fill_(int(meta.get("env_steps") or 10**6))
    return meta


def export_actor(actor, env, path: Path, training: dict | None = None) -> Path:
    """Write the deterministic actor of an rsl_rl MLPModel to `path` (ONNX, opset 17)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = BoundedActor(actor, env.action_low, env.action_high).eval()
    torch.onnx.export(module, (torch.zeros(1, PROTECTIVE_OBS_DIM),), str(path), input_names=["obs"],
                      output_names=["actions"], dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}},
                      opset_version=17, dynamo=False)
    model = onnx.load(str(path))
    meta = {"default_joint_pos": env.default_q.tolist(), "action_scale": env.config.action_scale,
            "kp": env.kp.tolist(), "kd": env.kd.tolist(), "training": training or {}}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    return path
