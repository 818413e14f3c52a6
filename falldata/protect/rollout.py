"""The protective episode: switch to a controller at a state, run it, measure the damage.

40 control steps at 50 Hz (PROTECTIVE_EPISODE_STEPS), each a PD command held for 4 MuJoCo
substeps of 5 ms; the damage accumulator (falldata.damage.metrics) sees every substep.
Used by eval-damage, the closed loop's switch states and policy/ evaluation.
"""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np

from falldata.contracts.protective import PROTECTIVE_EPISODE_STEPS
from falldata.damage.metrics import DamageAccumulator, DamageLayout, DamageMetrics
from falldata.errors import FalldataError
from falldata.protect.controllers import ProtectiveController
from falldata.sim.pd import NO_GAIN_SCALE, GainScale, actuator_ids, apply_pd_command
from falldata.sim.robot import SUBSTEPS, RobotModel


def rollout_protective_episode(
    robot: RobotModel,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    controller: ProtectiveController,
    n_steps: int = PROTECTIVE_EPISODE_STEPS,
    accumulator: DamageAccumulator | None = None,
    gain_scale: GainScale = NO_GAIN_SCALE,
) -> DamageMetrics:
    """Switch to `controller` at the current state, run n_steps x 4 substeps, return the damage.

    A trial whose simulation diverges (MuJoCo's bad-qacc warning, or a non-finite state,
    which also ends it) comes back with `diverged` set; eval-damage leaves it out of the
    tables and counts it.

    `model` is the env's own copy: its PD gains are edited during the episode and restored
    after it. Every command's gains are multiplied by `gain_scale`, the state's dynamics
    mismatch (falldata.sim.restore.mismatch_gain_scale), which the controller's gains would
    otherwise overwrite. `accumulator` (reset here: one trial per episode) defaults to the robot's
    layout (all bodies, 29 joints, head and hands protected). The state is used as it is,
    without mj_forward, so that a state restored with mj_setState continues bit-exactly.
    """
    if n_steps < 1:
        raise FalldataError(f"a protective episode needs at least one control step, got {n_steps}")
    acc = accumulator if accumulator is not None else DamageAccumulator(DamageLayout.from_robot(robot), model)
    if acc.model is not model:
        raise FalldataError("the damage accumulator was made for another model than the one being stepped")
    acc.reset()
    ids = actuator_ids(robot, model)
    saved = model.actuator_gainprm[ids].copy(), model.actuator_biasprm[ids].copy()
    badqacc = data.warning[mujoco.mjtWarning.mjWARN_BADQACC]
    warnings_before = badqacc.number
    try:
        controller.reset(model, data, robot)
        for step in range(n_steps):
            apply_pd_command(model, data, ids, gain_scale.apply(controller.targets_and_gains(model, data, robot)))
            for _ in range(SUBSTEPS):
                mujoco.mj_step(model, data)
                acc.update(data)
            if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
                break                                   # diverged: flagged below, stepping stops
    finally:
        model.actuator_gainprm[ids], model.actuator_biasprm[ids] = saved
    metrics = acc.metrics()
    finite = bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all())
    if badqacc.number > warnings_before or not finite:
        metrics = replace(metrics, diverged=True)
    return metrics
