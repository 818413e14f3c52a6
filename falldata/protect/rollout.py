"""The protective episode: switch to a controller at a state, run it, measure the damage.

40 control steps at 50 Hz (PROTECTIVE_EPISODE_STEPS), each a PD command held for 4 MuJoCo
substeps of 5 ms; the damage accumulator (falldata.damage.metrics) sees every substep.
`rollout_protective_episodes` runs many trials in lockstep as the simulations of one
`mujoco.batch.Batch`: one `Batch.rollout` per control step records what the damage metrics
read after each substep (falldata.damage.metrics.measure_recorded: the robot's touch sensors,
constraint forces, cfrc_int and qpos, not the contact list), the damage of all trials is
measured in one batched pass per substep, and the controllers of one policy are served by one
batched call per control step (falldata.protect.controllers.step_commands). A trial with a
heightfield of its own steps on serial mj_step (the batch's simulations share heightfields).
`rollout_protective_episode` is a batch of one. Used by eval-damage, the closed loop's switch
states and policy/ evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import mujoco
import numpy as np
from mujoco.batch import Batch

from falldata.contracts.protective import PROTECTIVE_EPISODE_STEPS
from falldata.damage.metrics import DamageAccumulator, DamageLayout, DamageMetrics, SensorLayout, measure_recorded
from falldata.errors import FalldataError
from falldata.protect.controllers import ProtectiveController, step_commands
from falldata.sim.pd import NO_GAIN_SCALE, GainScale, actuator_ids, apply_pd_command
from falldata.sim.batch import (
    BATCH_STATE, batch_fields, load_simulation, rollout_recorded, step_serial_recorded, steps_on_batch,
)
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
#: The ones a batch simulation holds per trial (not the heightfield: asset data the batch shares).
BATCH_FIELDS = batch_fields(TRIAL_MODEL_FIELDS)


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
    nthread: int = 1,
    batch: Batch | None = None,
) -> list[DamageMetrics]:
    """Switch each trial to its controller at its current state, run n_steps x 4 substeps in
    lockstep, return each trial's damage (in the order of `trials`).

    The trials are simulations of one `mujoco.batch.Batch` (`nthread` threads) on the first
    trial's model, each holding its own values of BATCH_FIELDS; a control step is one
    `Batch.rollout` of the 4 substeps, which records what the damage metrics read after each
    (falldata.damage.metrics.measure_recorded: the robot's touch sensors, not the contact list,
    so `robot` needs build_robot(touch_sensors=True)). A trial whose heightfield differs from
    the first trial's (the batch shares heightfields) steps on serial mj_step instead, on one
    model holding its TRIAL_MODEL_FIELDS (falldata.sim.shared_model), with the same numbers.
    The trials' models must differ in TRIAL_MODEL_FIELDS only; a trial's own model is read,
    not edited. The controllers read their trial's data, which follows the simulation (qpos,
    qvel after every control step, the whole state at the end).
    A trial whose simulation diverges (MuJoCo's bad-qacc warning, or a non-finite state,
    which also stops its stepping) comes back with `diverged` set; eval-damage leaves it out
    of the tables and counts it. The trials do not interact: each one's numbers are those it
    gets alone. `accumulator` (reset here) defaults to the robot's layout (all bodies, 29
    joints, head and hands protected) for len(trials) trials. The states are used as they
    are, without mj_forward, so that a state restored with mj_setState continues bit-exactly.
    `batch`: a persistent Batch of at least len(trials) simulations made from the first trial's
    model as it is now, to reuse across calls (making one copies the model, ~60 ms); default a new one.
    """
    if n_steps < 1:
        raise FalldataError(f"a protective episode needs at least one control step, got {n_steps}")
    if not trials:
        return []
    base = trials[0].model
    if not all(t.model is base or _same_structure(t.model, base) for t in trials):
        raise FalldataError("protective trials in one rollout need models of one structure (sizes and options)")
    n = len(trials)
    datas = [t.data for t in trials]
    acc = accumulator if accumulator is not None else DamageAccumulator(DamageLayout.from_robot(robot), base, n)
    if acc.n_trials != n:
        raise FalldataError(f"the damage accumulator holds {acc.n_trials} trials, {n} were given")
    sensors = SensorLayout.from_robot(robot, acc.layout)
    acc.reset()
    ids = actuator_ids(robot, base)
    # The batch copies `base` now, before the serial engine's shared model edits it.
    if batch is None:
        batch = Batch(base, n, nthread=max(1, nthread), persistent=True)
    elif batch.nsim < n:
        raise FalldataError(f"the batch holds {batch.nsim} simulations, {n} trials were given")
    expanded = {f: batch.expand(f) for f in BATCH_FIELDS}
    batch_ctrl, batch_qpos, batch_qvel = batch.bind("ctrl"), batch.bind("qpos"), batch.bind("qvel")
    saved = {f: getattr(base, f).copy() for f in TRIAL_MODEL_FIELDS}
    shared = SharedModel(base, n, TRIAL_MODEL_FIELDS, copy=False)
    for k, t in enumerate(trials):
        if t.fields is None:
            shared.load_from(k, t.model)
        else:
            shared.load_values(k, t.fields)
    on_batch = np.array([steps_on_batch(shared, k) for k in range(n)])
    warnings_before = [d.warning[_BADQACC].number for d in datas]
    records = {name: np.zeros((n, SUBSTEPS, *shape)) for name, shape in (
        ("sensordata", (base.nsensordata,)), ("qfrc_constraint", (base.nv,)), ("cfrc_int", (base.nbody, 6)),
        ("qpos", (base.nq,)))}
    running = list(range(n))
    try:
        for t in trials:
            t.controller.reset(t.model, t.data, robot)
        for k in np.flatnonzero(on_batch):                 # fresh data (warnings at 0) from the trial's state
            load_simulation(batch, int(k), expanded, {f: shared.values[f][k] for f in BATCH_FIELDS}, base, datas[k])
        for _ in range(n_steps):
            commands = step_commands([trials[k].controller for k in running], [trials[k].model for k in running],
                                     [datas[k] for k in running], robot)
            for k, command in zip(running, commands):
                apply_pd_command(shared.view(k, _PD_FIELDS), datas[k], ids, trials[k].gain_scale.apply(command))
            batched = [k for k in running if on_batch[k]]
            if batched:
                for k in batched:
                    for f in _PD_FIELDS:
                        expanded[f][k] = shared.values[f][k]
                    batch_ctrl[k] = datas[k].ctrl
                rollout_recorded(batch, np.array(batched), records, SUBSTEPS)
                for k in batched:                       # what the controllers read next
                    datas[k].qpos[:], datas[k].qvel[:] = batch_qpos[k], batch_qvel[k]
            for k in running:
                if not on_batch[k]:
                    step_serial_recorded(shared.use(k), datas[k], records, k, SUBSTEPS)
            # `base` holds the last running trial's fields and applied gains, as after serial
            # stepping: a controller that reads its model sees them (trials sharing `base`).
            shared.use(running[-1])
            rows = np.asarray(running)
            for s in range(SUBSTEPS):
                acc.update_step(measure_recorded(sensors, *(records[name][rows, s] for name in records)), rows)
            running = [k for k in running if _finite(datas[k])]      # diverged: flagged below
            if not running:
                break
    finally:
        for f, value in saved.items():
            getattr(base, f)[...] = value
    results = []
    for k, d in enumerate(datas):
        metrics = acc.metrics(k)
        if on_batch[k]:
            warned = batch.get_data(k).warning[_BADQACC].number > 0     # the batch's data started afresh
            mujoco.mj_setState(base, d, batch.state[k], BATCH_STATE)     # the trial's data ends where it did
        else:
            warned = d.warning[_BADQACC].number > warnings_before[k]
        if warned or not _finite(d):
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
