"""Rebuild the exact simulation of a recorded step: the episode's model edits plus its state.

`physics_state` holds MuJoCo's state, but three factors also edit the *model* at their onset
(foot trip adds geometry, dynamics mismatch rescales the PD gains and moves the torso CoM,
foot slip lowers the stance foot's friction for its window).
`episode_model` re-applies those edits from the episode's recorded `factors_json`, so that
`restore_step` continues a recorded step bit-exactly.

A protective controller sets its own PD gains, which would drop the mismatch's gain
scaling (the CoM offset stays in the model): `mismatch_gain_scale` gives the scales that
the controller's gains are multiplied by instead (falldata.sim.pd.GainScale).
"""

from __future__ import annotations

import copy
import json

import mujoco
import numpy as np

from falldata.sim.pd import GainScale
from falldata.errors import FalldataError
from falldata.sim.factors.dynamics_mismatch import apply_dynamics_mismatch
from falldata.sim.factors.foot_slip import apply_slip_friction
from falldata.sim.factors.foot_trip import apply_trip_geometry
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.sim.robot import RobotModel


MODEL_EDITING_FACTORS = ("foot_trip", "dynamics_mismatch", "foot_slip")
#: Model fields that factors (and the PD of a protective controller) may change; the simulator
#: restores them from the pristine model before each episode, `reset_model` likewise.
MUTABLE_MODEL_FIELDS = (
    "actuator_gainprm", "actuator_biasprm", "body_ipos", "geom_pos", "geom_size", "geom_quat",
    "geom_aabb", "geom_rbound", "geom_contype", "geom_conaffinity", "hfield_data", "geom_friction",
)


def _edits_model_at(factor: dict, time_s: float) -> bool:
    """Whether a recorded factor's model edit is in force at `time_s` (the simulator applies an
    onset, and undoes a timed factor's edit at its end, before the step's state is recorded)."""
    if factor["name"] not in MODEL_EDITING_FACTORS or factor.get("onset_s") is None:
        return False
    if factor["onset_s"] > time_s + 1e-9:
        return False
    if factor["name"] == "foot_slip":
        return time_s < factor["onset_s"] + factor["params"]["window_s"] - 1e-9
    return True


def model_edits(factors_json: str, time_s: float) -> list[dict]:
    """The recorded factors whose model edits are in force at `time_s`."""
    return [f for f in json.loads(factors_json) if _edits_model_at(f, time_s)]


def episode_model(robot: RobotModel, factors_json: str, time_s: float) -> mujoco.MjModel:
    """The robot's model with the edits of every factor whose onset was <= time_s.

    The robot's own model when nothing was edited (no copy), else a copy.
    """
    if not model_edits(factors_json, time_s):
        return robot.model
    model = copy.deepcopy(robot.model)
    apply_model_edits(robot, model, factors_json, time_s)
    return model


def reset_model(robot: RobotModel, model: mujoco.MjModel) -> None:
    """Set `model` (a copy of robot.model) back to pristine: MUTABLE_MODEL_FIELDS from robot.model."""
    for name in MUTABLE_MODEL_FIELDS:
        getattr(model, name)[...] = getattr(robot.model, name)


def apply_model_edits(robot: RobotModel, model: mujoco.MjModel, factors_json: str, time_s: float) -> None:
    """Apply, in place, the edits in force at `time_s` to `model` (whose edited fields are pristine)."""
    for factor in model_edits(factors_json, time_s):
        if factor["name"] == "foot_trip" and factor.get("realized"):
            apply_trip_geometry(robot, model, factor["realized"]["geometry"])
        elif factor["name"] == "dynamics_mismatch":
            apply_dynamics_mismatch(robot, model, factor["params"])
        elif factor["name"] == "foot_slip" and factor.get("realized"):
            apply_slip_friction(robot, model, factor["realized"])


def mismatch_gain_scale(factors_json: str, time_s: float) -> GainScale:
    """The dynamics mismatch's (stiffness, damping) scales in effect at `time_s` (onset <= time_s);
    (1, 1) without the factor or before its onset."""
    edits = model_edits(factors_json, time_s)
    return GainScale.of_mismatches(f["params"] for f in edits if f["name"] == "dynamics_mismatch")


def restore_step(model: mujoco.MjModel, physics_state: np.ndarray, data: mujoco.MjData | None = None) -> mujoco.MjData:
    """MjData in the recorded state (derived quantities computed by mj_forward): `data` reset
    and reused when given (the same numbers as a new one), else a new MjData."""
    state = np.asarray(physics_state, dtype=np.float64)
    expected = mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC)
    if state.shape != (expected,) or not np.isfinite(state).all():
        raise FalldataError(f"a recorded state does not restore on this model: {state.shape[0] if state.ndim else 0} "
                            f"values (finite: {bool(np.isfinite(state).all())}), the model needs {expected}")
    if data is None:
        data = mujoco.MjData(model)
    else:
        mujoco.mj_resetData(model, data)
    mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
    mujoco.mj_forward(model, data)
    return data
