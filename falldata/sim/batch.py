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

from falldata.sim.shared_model import SharedModel

#: The state a batch simulation continues from: mj_step's whole input.
BATCH_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
#: Model fields a batch cannot hold per simulation (asset data, shared by all of them).
SHARED_ASSET_FIELDS = ("hfield_data",)


def state_subset_index(model: mujoco.MjModel, spec: int, subset: int) -> np.ndarray:
    """Positions, in a state vector of `spec`, of the components of `subset` (within `spec`), so
    that `state[..., index]` is mj_getState's `subset` vector: MuJoCo concatenates a state's
    components in the order of their mjtState bits."""
    spec, subset = int(spec), int(subset)
    if subset & ~spec:
        raise ValueError(f"state spec {subset} is not within {spec}")
    index, offset = [], 0
    for bit in range(int(mujoco.mjtState.mjNSTATE)):
        component = 1 << bit
        if not spec & component:
            continue
        size = mujoco.mj_stateSize(model, component)
        if subset & component:
            index.extend(range(offset, offset + size))
        offset += size
    return np.asarray(index, dtype=np.int64)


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


def steps_on_batch(shared: SharedModel, k: int) -> bool:
    """Whether simulation k of `shared` can step on a batch made from shared's model: its values
    of the asset fields (the heightfield) are the model's own."""
    return not shared.edited(k).intersection(SHARED_ASSET_FIELDS)


def rollout_recorded(batch: Batch, ids: np.ndarray, records: Mapping[str, np.ndarray], nstep: int,
                     control: np.ndarray | None = None) -> None:
    """Simulations `ids` advance `nstep` substeps, what `records` names ({MjData field: [nsim or
    more, nstep, ...]}) recorded after each into their rows `ids`; `control` ([.., nstep, nu],
    rows by simulation) gives each substep's ctrl, else the simulations' ctrl is held."""
    ids = np.asarray(ids)
    spec = int(mujoco.mjtState.mjSTATE_CTRL)
    every = len(ids) == batch.nsim and all(len(v) == batch.nsim for v in records.values()) \
        and np.array_equal(ids, np.arange(batch.nsim))
    if every:                                          # straight into the records
        batch.rollout(nstep, control=control, control_spec=spec, record=tuple(records), out=dict(records))
        return
    out = batch.rollout(nstep, control=None if control is None else control[ids], control_spec=spec,
                        record=tuple(records), ids=ids)
    for name, values in out.items():
        records[name][ids] = values


def step_serial_recorded(model: mujoco.MjModel, data: mujoco.MjData, records: Mapping[str, np.ndarray], k: int,
                         nstep: int) -> None:
    """`nstep` serial mj_steps of (`model`, `data`), recorded as rollout_recorded records row k."""
    for s in range(nstep):
        mujoco.mj_step(model, data)
        for name, values in records.items():
            values[k, s] = getattr(data, name)
