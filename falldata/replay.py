"""Rebuild the exact simulation of a recorded step: the episode's model edits plus its state.

`physics_state` holds MuJoCo's state, but two factors also edit the *model* at their onset
(foot trip adds geometry, dynamics mismatch rescales the PD gains and moves the torso CoM).
`episode_model` re-applies those edits from the episode's recorded `factors_json`, so that
`restore_step` continues a recorded step bit-exactly.
"""

from __future__ import annotations

import copy
import json

import mujoco
import numpy as np

from falldata.errors import FalldataError
from falldata.factors.dynamics_mismatch import apply_dynamics_mismatch
from falldata.factors.foot_trip import apply_trip_geometry
from falldata.features import PHYSICS_STATE_SPEC
from falldata.robot import RobotModel


MODEL_EDITING_FACTORS = ("foot_trip", "dynamics_mismatch")


def model_edits(factors_json: str, time_s: float) -> list[dict]:
    """The recorded factors that had edited the model by `time_s` (onset <= time_s)."""
    return [
        f for f in json.loads(factors_json)
        if f["name"] in MODEL_EDITING_FACTORS and f.get("onset_s") is not None and f["onset_s"] <= time_s + 1e-9
    ]


def episode_model(robot: RobotModel, factors_json: str, time_s: float) -> mujoco.MjModel:
    """The robot's model with the edits of every factor whose onset was <= time_s.

    The robot's own model when nothing was edited (no copy), else a copy.
    """
    edits = model_edits(factors_json, time_s)
    if not edits:
        return robot.model
    model = copy.deepcopy(robot.model)
    for factor in edits:
        if factor["name"] == "foot_trip" and factor.get("realized"):
            apply_trip_geometry(robot, model, factor["realized"]["geometry"])
        elif factor["name"] == "dynamics_mismatch":
            apply_dynamics_mismatch(robot, model, factor["params"])
    return model


def restore_step(model: mujoco.MjModel, physics_state: np.ndarray) -> mujoco.MjData:
    """New MjData in the recorded state (derived quantities computed by mj_forward)."""
    state = np.asarray(physics_state, dtype=np.float64)
    expected = mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC)
    if state.shape != (expected,) or not np.isfinite(state).all():
        raise FalldataError(f"a recorded state does not restore on this model: {state.shape[0] if state.ndim else 0} "
                            f"values (finite: {bool(np.isfinite(state).all())}), the model needs {expected}")
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    mujoco.mj_forward(model, data)
    return data
