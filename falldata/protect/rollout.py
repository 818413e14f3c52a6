"""The protective episode: switch to a controller at a state, run it, measure the damage.

40 control steps at 50 Hz (PROTECTIVE_EPISODE_STEPS), each a PD command held for 4 MuJoCo
substeps of 5 ms; the damage accumulator (falldata.damage.metrics) sees every substep.
`rollout_protective_episodes` runs many trials in lockstep: each its own data, all stepped
by mj_step on one shared model holding the trial's own edited fields while it steps
(falldata.sim.shared_model), the damage of all of them measured by one batched pass per
substep and the controllers of one policy served by one batched call per control step
(falldata.protect.controllers.step_commands): the per-step work beyond MuJoCo's step is
shared. `rollout_protective_episode` is a batch of one. Used by eval-damage, the closed
loop's switch states and policy/ evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import mujoco
import numpy as np

from falldata.contracts.protective import PROTECTIVE_EPISODE_STEPS
from falldata.damage.metrics import DamageAccumulator, DamageLayout, DamageMetrics, capture_step
from falldata.errors import FalldataError
from falldata.protect.controllers import ProtectiveController, step_commands
from falldata.sim.pd import NO_GAIN_SCALE, GainScale, actuator_ids, apply_pd_command
from falldata.sim.restore import MUTABLE_MODEL_FIELDS
from falldata.sim.robot import SUBSTEPS, RobotModel
from falldata.sim.shared_model import SharedModel

_BADQACC = mujoco.mjtWarning.mjWARN_BADQACC


@dataclass
class ProtectiveTrial:
    """One trial: its model (the state's factor edits; the PD gains the controller sets go to
    the rollout's stepping model, see rollout_protective_episodes), its data at the switch state,
    the controller, and the state's dynamics mismatch (falldata.sim.restore.mismatch_gain_scale),
    which multiplies every command's gains."""

    model: mujoco.MjModel
    data: mujoco.MjData
    controller: ProtectiveController
    gain_scale: GainScale = NO_GAIN_SCALE
    #: The trial's own values of TRIAL_MODEL_FIELDS when `model` does not hold them (trials
    #: that share one model object); None: read from `model`.
    fields: dict[str, np.ndarray] | None = None


def _finite(data: mujoco.MjData) -> bool:
    return bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all())


#: Model fields a trial may hold its own values of: the factors' edits and the PD gains.
TRIAL_MODEL_FIELDS = MUTABLE_MODEL_FIELDS
_PD_FIELDS = ("actuator_gainprm", "actuator_biasprm")


def _same_structure(a: mujoco.MjModel, b: mujoco.MjModel) -> bool:
    """Whether two models can share one stepping model: same sizes and options (a cheap check
    of what trials' model copies must share; their edits are in TRIAL_MODEL_FIELDS)."""
    sizes = ("nq", "nv", "nu", "nbody", "ngeom", "nsensordata", "nmesh", "nhfielddata")
    options = ("timestep", "gravity", "integrator", "cone", "solver", "iterations", "tolerance",
               "disableflags", "enableflags", "impratio")
    return (all(getattr(a, n) == getattr(b, n) for n in sizes)
            and all(np.array_equal(getattr(a.opt, n), getattr(b.opt, n)) for n in options))


def rollout_protective_episodes(
    robot: RobotModel,
    trials: Sequence[ProtectiveTrial],
    n_steps: int = PROTECTIVE_EPISODE_STEPS,
    accumulator: DamageAccumulator | None = None,
) -> list[DamageMetrics]:
    """Switch each trial to its controller at its current state, run n_steps x 4 substeps in
    lockstep, return each trial's damage (in the order of `trials`).

    All trials step on one model (falldata.sim.shared_model.SharedModel: the first trial's,
    edited during the rollout and restored after it) holding each trial's own values of
    TRIAL_MODEL_FIELDS while it steps, so the trials' models must differ in those fields
    only; a trial's own model is read, not edited. Each trial runs its 4 substeps in a row;
    their damage is captured after every substep and measured for all trials at once.
    A trial whose simulation diverges (MuJoCo's bad-qacc warning, or a non-finite state,
    which also stops its stepping) comes back with `diverged` set; eval-damage leaves it out
    of the tables and counts it. The trials do not interact: each one's numbers are those it
    gets alone. `accumulator` (reset here) defaults to the robot's layout (all bodies, 29
    joints, head and hands protected) for len(trials) trials. The states are used as they
    are, without mj_forward, so that a state restored with mj_setState continues bit-exactly.
    """
    if n_steps < 1:
        raise FalldataError(f"a protective episode needs at least one control step, got {n_steps}")
    if not trials:
        return []
    base = trials[0].model
    if not all(t.model is base or _same_structure(t.model, base) for t in trials):
        raise FalldataError("protective trials in one rollout need models of one structure (sizes and options)")
    datas = [t.data for t in trials]
    acc = accumulator if accumulator is not None else DamageAccumulator(
        DamageLayout.from_robot(robot), base, len(trials))
    if acc.n_trials != len(trials):
        raise FalldataError(f"the damage accumulator holds {acc.n_trials} trials, {len(trials)} were given")
    acc.reset()
    ids = actuator_ids(robot, base)
    saved = {f: getattr(base, f).copy() for f in TRIAL_MODEL_FIELDS}
    shared = SharedModel(base, len(trials), TRIAL_MODEL_FIELDS, copy=False)
    for k, t in enumerate(trials):
        if t.fields is None:
            shared.load_from(k, t.model)
        else:
            shared.load_values(k, t.fields)
    warnings_before = [d.warning[_BADQACC].number for d in datas]
    running = list(range(len(trials)))
    try:
        for t in trials:
            t.controller.reset(t.model, t.data, robot)
        for _ in range(n_steps):
            commands = step_commands([trials[k].controller for k in running], [trials[k].model for k in running],
                                     [datas[k] for k in running], robot)
            for k, command in zip(running, commands):
                apply_pd_command(shared.view(k, _PD_FIELDS), datas[k], ids, trials[k].gain_scale.apply(command))
            captured: list[list] = [[] for _ in range(SUBSTEPS)]
            for k in running:
                model, data = shared.use(k), datas[k]
                for substep in captured:
                    mujoco.mj_step(model, data)
                    substep.append(capture_step(model, data, acc.layout))
            for substep in captured:
                acc.update_captured(base, substep, np.asarray(running))
            running = [k for k in running if _finite(datas[k])]      # diverged: flagged below
            if not running:
                break
    finally:
        for f, value in saved.items():
            getattr(base, f)[...] = value
    results = []
    for k, d in enumerate(datas):
        metrics = acc.metrics(k)
        if d.warning[_BADQACC].number > warnings_before[k] or not _finite(d):
            metrics = replace(metrics, diverged=True)
        results.append(metrics)
    return results


def rollout_protective_episode(
    robot: RobotModel,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    controller: ProtectiveController,
    n_steps: int = PROTECTIVE_EPISODE_STEPS,
    accumulator: DamageAccumulator | None = None,
    gain_scale: GainScale = NO_GAIN_SCALE,
) -> DamageMetrics:
    """One trial of `rollout_protective_episodes`: `controller` from the current state of
    (`model`, `data`), the env's own model copy. `accumulator` must be made for `model`."""
    if accumulator is not None and accumulator.model is not model:
        raise FalldataError("the damage accumulator was made for another model than the one being stepped")
    return rollout_protective_episodes(robot, [ProtectiveTrial(model, data, controller, gain_scale)], n_steps,
                                       accumulator)[0]
