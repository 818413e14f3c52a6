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
