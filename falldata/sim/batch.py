"""What falldata's workloads share to run on MuJoCo's threaded batch (`mujoco.batch.Batch`).

A persistent batch keeps one MjData per simulation and can give each simulation its own
values of most model fields (`expand`), but not of asset data: the heightfield of a foot trip is
shared by all its simulations, so a simulation whose heightfield differs from the batch's
steps on serial mj_step instead (policy.env.FallEnv, falldata.protect.rollout).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import mujoco
import numpy as np
from mujoco.batch import Batch

#: The state a batch simulation continues from: mj_step's whole input.
BATCH_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
#: Model fields a batch cannot hold per simulation (asset data, shared by all of them).
SHARED_ASSET_FIELDS = ("hfield_data",)


def batch_fields(fields: Sequence[str]) -> tuple[str, ...]:
    """The fields of `fields` that a batch simulation can hold values of its own of."""
    return tuple(f for f in fields if f not in SHARED_ASSET_FIELDS)


def load_simulation(batch: Batch, k: int, expanded: Mapping[str, np.ndarray], fields: Mapping[str, np.ndarray],
                    model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Simulation k continues from `data`'s state with `fields`' values of the `expanded` fields:
    its MjData reset first (fresh warnings, as mj_resetData), `model` giving the state's sizes."""
    for name, values in expanded.items():
        values[k] = fields[name]
    batch.reset([k], stage=mujoco.mjtStage.mjSTAGE_NONE)
    mujoco.mj_getState(model, data, batch.state[k], BATCH_STATE)
