"""The simulator loop: the nominal policy walking the G1 under failure factors.

`FallSimulator.run` steps a batch of envs in lockstep so that one ONNX call per 50 Hz
control step serves all of them. Per control step and env:
  1. factors whose onset has come are applied (velocity kicks, geometry, dynamics);
  2. proprioception is read, corrupted by active factors, and turned into the policy input;
  3. the batched policy acts; the PD target enters a latency queue (system delay);
  4. 4 physics substeps of 5 ms, all envs' in one `mujoco.batch` rollout (BatchPhysics); after
     each, the sensors (contact, torque) and cfrc_int are kept so that the step records
     per-substep peaks, and impact is checked at sim-step resolution;
  5. the step's frame is written into the env's buffers.

Speed. MuJoCo's step is the one per-env cost that cannot be shared: MuJoCo's batch runs
all envs' substeps in one call, and the rest runs once per control step over all running envs (`_observe_batch`, `_act_and_step_batch`,
`_record_peaks_batch`): the envs' frame buffers, substep sensor/cfrc buffers, commands,
factor flags and last actions are rows of arrays owned by the batch (`_Batch`), so a
column is written for all envs by one indexed assignment, and per-substep peaks are
vectorised over envs and substeps. The per-env methods (`SimEnv.observe`,
`SimEnv.act_and_step`) run the same batch code on a batch of one, so both paths perform the
same floating-point operations in the same order (the batched reductions reproduce
np.linalg.norm's summation order; frames are bit-identical to a per-env loop).
The envs keep no model copy of their own (80 MB each): an env's values of MUTABLE_MODEL_FIELDS
(its episode's factor edits) live in the batch's shared model (falldata.sim.shared_model),
which holds them while the env steps, or while its factors edit them; the same numbers as a
copy per env, with one model's memory in the CPU caches.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import mujoco
import numpy as np

from falldata.contracts.attitude import roll_pitch_gravity
from falldata.sim.config import GenerateConfig
from falldata.sim.episode import EpisodeSpec, episode_rngs, max_episode_steps
from falldata.sim.factors import FACTOR_NAMES, EnvContext, FailureFactor, Proprioception, make_factor
from falldata.sim.falls import FallConfirmer, pelvis_tilts_rad
from falldata.sim.columns import PHYSICS_STATE_SPEC, Feature, step_buffers
from falldata.contracts.walking import ACTION_CLIP, CONTROL_DT_S, OBS_DIM, GaitPhase, NominalPolicy, build_observation
from falldata.sim.batch import BATCH_STATE, batch_fields, rollout_recorded, state_subset_index, steps_on_batch
from falldata.sim.restore import MUTABLE_MODEL_FIELDS
from falldata.sim.robot import SIM_DT_S, SUBSTEPS, RobotModel
from falldata.sim.shared_model import SharedModel


_BADQACC = mujoco.mjtWarning.mjWARN_BADQACC


@dataclass
class EpisodeResult:
    spec: EpisodeSpec
    frames: dict[str, np.ndarray]          # feature name -> [length, *shape]
    length: int
    fell: bool
    impact_time_s: float | None            # from episode start, sim-step resolution
    impact_sim_step: int | None
    impact_body: str | None
    impact_geom: str | None
    valid: bool
    invalid_reason: str | None
    factor_onsets_s: dict[str, float | None]
    realized: dict[str, Any] = field(default_factory=dict)
    #: Every non-foot contact with the world (falls.ContactEvent.to_json), the fall's own last.
    contact_events: list[dict] = field(default_factory=list)

    @property
    def outcome(self) -> str:
        """"fall", "recovered_contact" (non-foot contacts, no fall), "recovered" or "invalid"."""
        if not self.valid:
            return "invalid"
        if self.fell:
            return "fall"
        return "recovered_contact" if self.contact_events else "recovered"

    @property
    def duration_s(self) -> float:
        return self.length * CONTROL_DT_S

    def factor_records(self) -> list[dict]:
        """Per factor of the spec: its sampled params, planned and actual onset, realised values
        (the dataset's `factors_json`; falldata.sim.restore rebuilds the model edits from it)."""
        return [
            {
                "name": d.name,
                "params": d.params,
                "planned_onset_s": d.onset_s,
                "onset_s": self.factor_onsets_s.get(d.name),
                "realized": self.realized.get(d.name),
            }
            for d in self.spec.factors
        ]


def reset_pose(robot: RobotModel, model: mujoco.MjModel, data: mujoco.MjData, default_joint_pos, height_m, yaw_rad):
    """Default standing pose at `height_m`, heading `yaw_rad`, at rest."""
    mujoco.mj_resetData(model, data)
    data.qpos[0:3] = (0.0, 0.0, height_m)
    data.qpos[3:7] = (np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2))
    data.qpos[robot.qpos_adr] = default_joint_pos
    data.ctrl[:] = default_joint_pos
    mujoco.mj_forward(model, data)


def _overrides(factor: FailureFactor, hook: str) -> bool:
    """Whether `factor` replaces the base class's no-op `hook`."""
    return getattr(type(factor), hook) is not getattr(FailureFactor, hook)


def _index(adr) -> slice | np.ndarray:
    """A slice for evenly spaced increasing addresses (a view instead of a gather), else the array."""
    adr = np.asarray(adr, dtype=np.int64)
    if adr.ndim != 1 or len(adr) == 0:
        return adr
    step = int(adr[1] - adr[0]) if len(adr) > 1 else 1
    if step > 0 and np.all(np.diff(adr) == step):
        return slice(int(adr[0]), int(adr[-1]) + 1, step)
    return adr


def _norm3(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """|(x, y, z)| elementwise, bit for bit what np.linalg.norm(..., axis=-1) gives for a last axis of 3."""
    out = x * x
    out += y * y
    out += z * z
    return np.sqrt(out, out=out)


def _nonfoot_rows(robot: RobotModel) -> np.ndarray:
    """Rows of robot.body_ids (and its contact sensor tables) of the bodies that are not feet."""
    foot = set(robot.foot_body_ids.tolist())
    return np.array([i for i, b in enumerate(robot.body_ids) if b not in foot])


class _Batch:
    """Storage shared by lockstep envs: one row per slot, so per-step work runs once for all."""

    def __init__(self, robot: RobotModel, features: dict[str, Feature], max_steps: int, n_slots: int,
                 shared: bool = True):
        model = robot.model
        self.robot = robot
        self.buffers = {name: np.zeros((n_slots, max_steps, *f.shape), dtype=f.dtype) for name, f in features.items()}
        self.sensor = np.zeros((n_slots, SUBSTEPS, model.nsensordata))
        self.cfrc = np.zeros((n_slots, SUBSTEPS, model.nbody, 6))
        self.qpos = np.zeros((n_slots, model.nq))
        self.qvel = np.zeros((n_slots, model.nv))
        self.command = np.zeros((n_slots, 3))                      # idle slots stand still
        self.factor_active = np.zeros((n_slots, len(FACTOR_NAMES)), dtype=bool)
        self.last_action = np.zeros((n_slots, robot.n_joints), dtype=np.float32)
        self.default_joint_pos = np.zeros((n_slots, robot.n_joints))
        self.ctrl = np.zeros((n_slots, model.nu))
        # Index maps into the state and the [slot, substep, sensordata] buffer (slices where
        # the addresses are evenly spaced, so that the batch reads views, not gathers).
        self.qpos_adr = _index(robot.qpos_adr)
        self.dof_adr = _index(robot.dof_adr)
        # The torque sensors, then the limit-torque ones: one slice, as they are adjacent, so
        # that the peaks of both come from one pass.
        self.n_torque = len(robot.actuator_torque_adr)
        self.torque_limit_adr = _index(np.concatenate([robot.actuator_torque_adr, robot.limit_torque_adr]))
        self.protected_part = [int(p) for p in robot.protected_contact_part]
        self.n_parts = len(robot.protected_names)
        self.body_ids = _index(robot.body_ids)
        # Bodies' and protected geoms' contact forces: one strided view per component when
        # the sensors are laid out regularly (they are: found, fx, fy, fz per sensor).
        self.n_bodies = len(robot.body_ids)
        self.contact_force_adr = [
            _index(np.concatenate([robot.body_contact_adr[:, c], robot.protected_contact_adr[:, c]])) for c in (1, 2, 3)
        ]
        # The one model every slot steps on, holding the slot's own MUTABLE_MODEL_FIELDS
        # (its episode's factor edits) while it steps: one model in the CPU caches.
        self.shared = SharedModel(model, n_slots, MUTABLE_MODEL_FIELDS) if n_slots > 1 and shared else None


class SimEnv:
    """One batch slot: its data, its model fields (in the batch's shared model), and the episode
    it is running.

    Created alone (no `batch`), an env owns a batch of one slot.
    """

    def __init__(self, robot: RobotModel, config: GenerateConfig, features, max_steps: int,
                 batch: _Batch | None = None, slot: int = 0, model: mujoco.MjModel | None = None):
        """`model`: the MjModel this env edits and forwards on (the Warp simulator passes one host
        model shared by all its envs, see falldata.sim.warp_simulator). By default an env of a
        batch with a shared model keeps no model of its own: its edited fields live in the
        batch's SharedModel (`_shared`), whose model it loads them into to edit or step (no 80 MB
        copy per env); an env alone gets a copy."""
        if batch is None:
            batch, slot = _Batch(robot, features, max_steps, 1), 0
        self.robot = robot
        self.config = config
        self.batch, self.slot = batch, slot
        self._shared = batch.shared if model is None else None
        if self._shared is not None:
            self._model = self._shared.model
        else:
            self._model = copy.deepcopy(robot.model) if model is None else model
        self._model_exposed = False                # `model` was handed out: reload its fields every step
        self._fields_stale = True                  # the shared model's values for this slot lag `_model`
        self._model_replaced = False               # `model` was set from outside: step on it directly
        self._edited_fields: set[str] = set()      # fields edited through `edit_model` since the last step
        self._data = mujoco.MjData(self._model)
        # Where the env's current state lives. After a step on MuJoCo's batch (BatchPhysics) it
        # is in the batch simulation: `_resident` (the next batch step continues from it without
        # loading MjData's state) and `_mirror` (the BatchPhysics that copies it into MjData when
        # `data` is read: the same copy it used to make after every step, made only when needed).
        self._resident = False
        self._mirror: "BatchPhysics | None" = None
        self.pristine = {name: getattr(robot.model, name).copy() for name in MUTABLE_MODEL_FIELDS}
        self.buffers = {name: buf[slot] for name, buf in batch.buffers.items()}
        self.max_steps = max_steps
        self.sensor_buf = batch.sensor[slot]            # [SUBSTEPS, nsensordata]
        self.cfrc_buf = batch.cfrc[slot]                # [SUBSTEPS, nbody, 6]
        self.nonfoot_rows = _nonfoot_rows(robot)
        self.nonfoot_found_adr = robot.body_contact_adr[self.nonfoot_rows, 0]
        self.nonfoot_force_adr = robot.body_contact_adr[self.nonfoot_rows, 1:4]   # [n, 3]
        # Live views of MjData (its arrays never move) and of this slot's substep rows.
        d = self._data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._sensordata, self._cfrc_int = d.sensordata, d.cfrc_int
        self._substep_rows = tuple((self.sensor_buf[s], self.cfrc_buf[s]) for s in range(SUBSTEPS))
        self._controls = np.zeros((SUBSTEPS, robot.model.nu))       # a step's per-substep ctrl
        self._writes = np.zeros(SUBSTEPS, dtype=bool)               # where the latency queue writes it
        self._badqacc = d.warning[_BADQACC]
        self.command = batch.command[slot]
        self.last_action = batch.last_action[slot]
        self.spec: EpisodeSpec | None = None
        self.done = False
        self._next_event_s = math.inf              # see _reschedule

    @property
    def data(self) -> mujoco.MjData:
        """This env's MjData, holding its current state (and the last substep's sensordata)."""
        if self._mirror is not None:
            self._mirror.mirror(self)
        return self._data

    def _state_changed(self) -> None:
        """MjData's state was written (a reset, a factor, a serial step): it is the current one."""
        self._resident = False

    @property
    def model(self) -> mujoco.MjModel:
        """This env's own model copy (factors edit it). Once read from outside, the env always
        steps on it, so that edits made through it take effect; an env whose fields lived in the
        batch's shared model gets its copy now. (Factors reach it as `ctx.model`;
        what they change in `on_onset` is seen by comparing MUTABLE_MODEL_FIELDS with the pristine
        values, so factors must change nothing else: those fields are all that `start` restores.)"""
        if self._shared is not None:
            self._model = copy.deepcopy(self._shared.use(self.slot))
            self._shared = None
            self._model_replaced = True                 # steps on the copy from now on
            if getattr(self, "ctx", None) is not None:
                self.ctx.model = self._model
        self._model_exposed = True
        return self._model

    @property
    def own_model(self) -> mujoco.MjModel:
        """This env's model, to read without exposing it (an edit must go through edit_model):
        with its fields in the shared model, that model holding them now."""
        return self._shared.use(self.slot) if self._shared is not None else self._model

    def edit_model(self, names: Sequence[str]):
        """This env's model, for an edit of `names` (of MUTABLE_MODEL_FIELDS) made now, before the
        next step, which then reloads just those into the shared model (an edit through `model`
        makes every later step reload every field, as the reference may be kept and edited later).
        With its fields in the shared model: writable views of its values of `names`, as model
        attributes (falldata.sim.shared_model.SharedModel.view)."""
        if self._shared is not None:
            return self._shared.view(self.slot, names)
        self._edited_fields.update(names)
        return self._model

    @model.setter
    def model(self, value: mujoco.MjModel) -> None:
        # A replaced model may differ beyond MUTABLE_MODEL_FIELDS: this env steps on it itself.
        self._model = value
        self._model_exposed = self._model_replaced = True

    def _stepping_model(self) -> mujoco.MjModel:
        """The model MuJoCo steps this env on: the batch's shared one with this env's fields."""
        if self._shared is not None:
            return self._shared.use(self.slot)
        shared = self.batch.shared
        if shared is None or self._model_replaced:
            return self._model
        if self._fields_stale or self._model_exposed:
            shared.load_from(self.slot, self._model)
            self._fields_stale = False
            self._edited_fields.clear()
        elif self._edited_fields:
            shared.load_from(self.slot, self._model, tuple(self._edited_fields))
            self._edited_fields.clear()
        return shared.use(self.slot)

    # -- episode lifecycle -------------------------------------------------------------
    def start(self, spec: EpisodeSpec, default_joint_pos: np.ndarray) -> None:
        if self._shared is not None:
            self._shared.load_values(self.slot, self.pristine)
            model = self._shared.use(self.slot)
        else:
            model = self._model
            for name, value in self.pristine.items():
                getattr(model, name)[:] = value
        # Factors change only MUTABLE_MODEL_FIELDS (restored above): the batch's shared model
        # holding this copy's values of them steps exactly as the copy would.
        self._fields_stale = True
        self.spec = spec
        _, self.rng = episode_rngs(spec.seed, spec.episode_index)
        self._mirror = None                            # the last episode's state is dropped
        self._state_changed()
        reset_pose(self.robot, model, self._data, default_joint_pos,
                   self.config.episode.initial_height_m, spec.initial_yaw_rad)
        self.default_joint_pos = default_joint_pos
        self.batch.default_joint_pos[self.slot] = default_joint_pos
        self.command[:] = spec.command_at(0.0)
        self._command_varies = bool(np.isfinite(spec.command_period_s))
        self.ctx = EnvContext(self.robot, model, self._data, self.rng, self.command)
        self.factors = [(make_factor(d.name, self.config), d) for d in spec.factors]
        self.onset_done = {d.name: None for d in spec.factors}
        self._awaiting = list(self.factors)            # onset not yet applied, in spec order
        self._corrupting: list = []                    # active factors that corrupt proprioception
        self._delaying: list = []                      # active factors with an action latency
        self._ending: list = []                        # (end time s, factor, draw) of timed factors
        self.batch.factor_active[self.slot] = False    # only this episode's factors set flags
        self.realized: dict[str, Any] = {}
        self.step = 0
        self.sim_step = 0
        self.last_action[:] = 0.0
        self.pending: deque[tuple[int, np.ndarray]] = deque()
        self.impact_sim_step = None                    # T of a confirmed fall
        self.impact_body = self.impact_geom = None
        self.falls = FallConfirmer(self.config.fall)
        self._watch_contact = True                     # no window open and no fall confirmed
        self.invalid_reason = None
        self.badqacc_start = self._badqacc.number
        ep = self.config.episode
        onsets = [draw.onset_s for _, draw in self.factors] or [spec.warmup_s]
        self._recovered_at_s = max(onsets) + ep.slip_wait_s * any(
            d.name == "foot_slip" for d in spec.factors) + ep.recovery_window_s
        # The step at which a quiet episode (below) ends: the first whose time reaches
        # _recovered_at_s (the same comparison as _check_end's), or the last step.
        quiet_end = max(int(self._recovered_at_s / CONTROL_DT_S) - 2, 0)
        while quiet_end * CONTROL_DT_S < self._recovered_at_s:
            quiet_end += 1
        self._quiet_end_step = min(quiet_end, self.max_steps)
        self._quiet = self._is_quiet()
        self.done = False
        self._reschedule()

    @property
    def time_s(self) -> float:
        return self.step * CONTROL_DT_S

    def active_factors(self):
        return [(f, d) for f, d in self.factors if self.onset_done[d.name] is not None]

    def _reschedule(self) -> None:
        """`_next_event_s`: the earliest time at which apply_onsets has work (see event_due), inf
        if none; recomputed whenever the factors' schedule or the contact watch changes, so that
        the per-step test is one comparison."""
        ends = [end_s for end_s, _, _ in self._ending]
        onsets = [draw.onset_s for _, draw in self._awaiting] if self._watch_contact else []
        self._next_event_s = min(ends + onsets, default=math.inf)

    # -- per control step ----------------------------------------------------------------
    def apply_onsets(self) -> None:
        """Apply the factors whose onset has come, and end the timed ones whose window is over.

        Onsets wait while a contact's confirmation window is open and never come after a
        fall (they would perturb a robot on the ground); ends always happen on time.
        """
        if not self.event_due(self.time_s):
            return                                      # nothing to apply: no model or state touched
        if self._mirror is not None:
            # The factors read and write ctx.data, derived fields too (a slip's Jacobian): the
            # simulation's whole MjData, as serial mj_step leaves it. (BatchPhysics copies it
            # when the event is foreseen a step ahead; this is the case it is not: a contact
            # window that closed at the end of the last step lets a waiting onset through.)
            self._mirror.mirror(self, whole=True)
        if self._shared is not None:
            # The factors edit the shared model holding this env's fields; what they changed is
            # kept as this env's values.
            model = self._shared.use(self.slot)
            self._apply_onsets()
            if self._fields_stale:
                self._shared.load_from(self.slot, model)
                self._fields_stale = False
            return
        self._apply_onsets()

    def _apply_onsets(self) -> None:
        try:
            self._apply_due()
        finally:
            self._reschedule()

    def _apply_due(self) -> None:
        t, changed = self.time_s, False
        for end_s, factor, draw in list(self._ending):
            if t >= end_s - 1e-9:
                factor.on_end(self.ctx, draw.params)
                self._ending.remove((end_s, factor, draw))
                changed = self._fields_stale = True          # e.g. the slip's friction is restored
        if not self._watch_contact:
            if changed:
                self._state_changed()
                mujoco.mj_forward(self._model, self._data)
            return
        for factor, draw in list(self._awaiting):
            if t < draw.onset_s:
                continue
            waited_too_long = t >= draw.onset_s + self.config.episode.slip_wait_s
            if factor.ready(self.ctx, draw.params) or waited_too_long:
                realized = factor.on_onset(self.ctx, draw.params)
                if realized:
                    self.realized[draw.name] = realized
                self.onset_done[draw.name] = t
                self._awaiting.remove((factor, draw))
                self.batch.factor_active[self.slot, factor.index] = True
                if _overrides(factor, "corrupt_proprioception"):
                    self._corrupting.append((factor, draw))
                if _overrides(factor, "action_latency_s"):
                    self._delaying.append((factor, draw))
                duration_s = factor.duration_s(draw.params)
                if duration_s is not None:
                    self._ending.append((t + duration_s, factor, draw))
                changed = True
        if changed:
            self._fields_stale = True                   # a factor may have edited the model
            # A kick or new geometry changes the state: recompute derived quantities and sensors.
            self._state_changed()
            mujoco.mj_forward(self._model, self._data)

    def observe(self, phase: np.ndarray, out: np.ndarray) -> None:
        """Record the true state of this step and write the policy input into `out`."""
        _observe_batch([self], np.array([self.slot]), np.asarray(phase)[None], np.asarray(out)[None])

    def act_and_step(self, action: np.ndarray, action_scale: float) -> None:
        """Queue the PD target, run the 4 substeps, record peaks, check impact and validity."""
        action = np.asarray(action)
        _act_and_step_batch([self], np.array([self.slot]), action[None].astype(np.float32), action_scale,
                            None if action.dtype == np.float32 else {0: action})

    def _enqueue(self, target: np.ndarray) -> None:
        """Queue `target` behind the active latency (the sim step it acts from); with no latency
        and nothing queued, it goes straight into ctrl."""
        if self._delaying or self.pending:
            latency = max((f.action_latency_s(dr.params) for f, dr in self._delaying), default=0.0)
            self.pending.append((self.sim_step + int(round(latency / SIM_DT_S)), target))
        else:
            self._ctrl[:] = target

    def _pop_due(self, sim_step: int) -> None:
        """ctrl for sim step `sim_step`: the latest queued target due by then."""
        pending, ctrl = self.pending, self._ctrl
        while pending and pending[0][0] <= sim_step:
            ctrl[:] = pending.popleft()[1]

    def substep_controls(self, target: np.ndarray, out: np.ndarray, writes: np.ndarray | None = None) -> None:
        """Queue `target` behind the active latency and write the ctrl of each of this control
        step's SUBSTEPS sim steps into `out` [SUBSTEPS, nu], as `_queue_and_step` applies them
        (for engines that take all substeps' controls at once); `writes` [SUBSTEPS] (optional)
        says before which substeps _queue_and_step writes ctrl (a reset in between keeps zeros)."""
        direct = not (self._delaying or self.pending)
        self._enqueue(target)
        for s in range(SUBSTEPS):
            wrote = direct and s == 0
            if self.pending:
                queued = len(self.pending)
                self._pop_due(self.sim_step + s)
                wrote = wrote or len(self.pending) < queued
            out[s] = self._ctrl
            if writes is not None:
                writes[s] = wrote

    def _queue_and_step(self, target: np.ndarray) -> None:
        """Queue `target` behind the active latency, then run the substeps, keeping sensors."""
        self.data                                      # current state and ctrl in MjData
        self.substep_controls(target, self._controls, self._writes)
        self._run_substeps(self._controls, self._writes)

    def replay_substeps(self, state: np.ndarray, controls: np.ndarray, writes: np.ndarray) -> None:
        """This control step's substeps on serial mj_step from `state` (BATCH_STATE, taken before
        it) with `controls` and `writes` (substep_controls'): what _queue_and_step does, for a
        step the batch engine cannot finish alone (a first contact's geom, a warning)."""
        self._mirror = None                            # the batch's end state is replaced
        mujoco.mj_setState(self._model, self._data, state, BATCH_STATE)
        self._run_substeps(controls, writes)

    def _run_substeps(self, controls: np.ndarray, writes: np.ndarray) -> None:
        """The control step's SUBSTEPS mj_steps with `controls` [SUBSTEPS, nu], ctrl written
        before substep 0 and where `writes` says the latency queue writes it (so that a reset by
        MuJoCo in between keeps its zeros, as it would), keeping each one's sensors and cfrc_int
        and opening a contact window at the first non-foot contact."""
        d, m = self.data, self._stepping_model()
        self._state_changed()
        self._quiet = False                            # MjData's bad-qacc count may rise: checked
        sensordata, cfrc_int, found = self._sensordata, self._cfrc_int, self.nonfoot_found_adr
        step, count_nonzero = mujoco.mj_step, np.count_nonzero
        sim_step, watch = self.sim_step, self._watch_contact
        for s, (sensor_row, cfrc_row) in enumerate(self._substep_rows):
            if s == 0 or writes[s]:
                d.ctrl[:] = controls[s]
            step(m, d)
            sensor_row[:] = sensordata
            cfrc_row[:] = cfrc_int
            if watch and count_nonzero(sensordata[found]):
                self.sim_step = sim_step
                self._open_contact()
                watch = False
            sim_step += 1
        self.sim_step = sim_step

    def event_due(self, time_s: float) -> bool:
        """Whether apply_onsets at `time_s` has work (and reads this env's data): a timed factor
        ends, or an onset is due (or waits for its factor to be ready) while no contact window
        is open. Conservative by 1e-9 s, _apply_onsets' tolerance on ends."""
        return time_s + 1e-9 >= self._next_event_s

    def event_due_next_step(self) -> bool:
        """Whether the next control step's apply_onsets will read this env's data."""
        return self.event_due((self.step + 1) * CONTROL_DT_S)

    def _open_contact(self, sensordata: np.ndarray | None = None, contact_pairs=None) -> None:
        """Open a confirmation window for the first non-foot body (and geom) touching the world now
        (`sensordata` and the contacts' (geom1, geom2) pairs of this sim step: MjData's by default)."""
        robot, d = self.robot, self.data
        sensordata = d.sensordata if sensordata is None else sensordata
        rows = self.nonfoot_rows[sensordata[self.nonfoot_found_adr] > 0]
        forces = np.linalg.norm(sensordata[robot.body_contact_adr[rows, 1:4]], axis=1)
        row = int(rows[int(np.argmax(forces))])
        geom = self._ground_geom_of(int(robot.body_ids[row]), contact_pairs)
        self.falls.open(self.sim_step, SIM_DT_S, robot.body_names[row], geom)
        self._watch_contact = False
        self._quiet = False
        self._reschedule()

    def _ground_geom_of(self, body_id: int, contact_pairs=None) -> str | None:
        """Name of the first geom of `body_id` in contact with a world geom now (None if none)."""
        d, bodyid = self.data, self._model.geom_bodyid
        if contact_pairs is None:
            contact_pairs = zip(d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon])
        for g1, g2 in contact_pairs:
            for mine, other in ((int(g1), int(g2)), (int(g2), int(g1))):
                if bodyid[mine] == body_id and bodyid[other] == 0:
                    return self.robot.geom_names[mine] or f"geom_{mine}"
        return None

    def _update_fall(self, measures: tuple[float, float, bool, float] | None = None) -> None:
        """Feed the open confirmation window with this control step's end state: `measures`
        (pelvis height m, tilt rad, non-foot contact at the last substep, largest non-foot
        contact force N over the substeps) as _window_measures gives them, by default this env's."""
        if measures is None:
            measures = _window_measures(self.batch, [self.slot], self.nonfoot_found_adr, self.nonfoot_force_adr)[0]
        height_m, tilt_rad, in_contact, force_n = measures
        verdict = self.falls.update(self.time_s, height_m, tilt_rad, in_contact, force_n)
        if verdict == "fall":
            fall = self.falls.fall
            self.impact_sim_step, self.impact_body, self.impact_geom = fall.sim_step, fall.body, fall.geom
        elif verdict == "recovered":
            self._watch_contact = True
            self._reschedule()

    def _is_quiet(self) -> bool:
        """Whether _finish_step has nothing to do but count the step and test its end: a constant
        command, no confirmation window open, no fall confirmed, a valid episode. (`_quiet` holds
        this; a serial mj_step, or a window opening, clears it until the next full check, which
        then reads MjData's bad-qacc count: only serial steps raise it, since the batch's
        warnings send a step to serial replay.)"""
        return not (self._command_varies or self.falls.is_open or self.impact_sim_step is not None
                    or self.invalid_reason is not None)

    def _finish_step(self, finite: bool, measures: tuple[float, float, bool, float] | None = None) -> None:
        """Advance to the next control step: command, end of episode (`finite`: qpos/qvel are;
        `measures`: the open window's, see _update_fall)."""
        if finite and self._quiet:
            # _check_end's outcome here: the time reaches _recovered_at_s, or the last step.
            self.step += 1
            self.done = self.step >= self._quiet_end_step
            return
        self.step += 1
        if self._command_varies:
            self.command[:] = self.spec.command_at(self.time_s)
        if self.falls.is_open and finite:
            self._update_fall(measures)
        self._check_end(finite)
        self._quiet = self._is_quiet()

    def _check_end(self, finite: bool | None = None) -> None:
        if finite is None:
            d = self.data
            finite = bool(np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all())
        if not finite:
            self.invalid_reason = "non-finite state"
        elif self._badqacc.number > self.badqacc_start:
            self.invalid_reason = "MuJoCo bad qacc warning (simulation diverged)"
        time_s = self.step * CONTROL_DT_S
        if self.invalid_reason is not None:
            done = True
        elif self.impact_sim_step is not None:
            done = time_s >= self.impact_sim_step * SIM_DT_S + self.config.episode.post_impact_s - 1e-9
        else:
            done = time_s >= self._recovered_at_s and not self.falls.is_open
        self.done = done or self.step >= self.max_steps

    def result(self) -> EpisodeResult:
        n = self.step
        self.falls.close_unresolved()
        fell = self.impact_sim_step is not None and self.invalid_reason is None
        return EpisodeResult(
            spec=self.spec,
            frames={name: buf[:n].copy() for name, buf in self.buffers.items()},
            length=n,
            fell=fell,
            impact_time_s=self.impact_sim_step * SIM_DT_S if self.impact_sim_step is not None else None,
            impact_sim_step=self.impact_sim_step,
            impact_body=self.impact_body,
            impact_geom=self.impact_geom,
            valid=self.invalid_reason is None,
            invalid_reason=self.invalid_reason,
            factor_onsets_s=dict(self.onset_done),
            realized=self.realized,
            contact_events=[event.to_json() for event in self.falls.events],
        )


# -- batched per-step work: envs of one _Batch; `sel` indexes their slots, in envs order ----------
def _observe_batch(envs: Sequence[SimEnv], sel, phase: np.ndarray, out: np.ndarray) -> None:
    """Record the true state of this step for `envs` and write their policy inputs into `out`.

    `phase` [n, 2] and `out` [n, OBS_DIM] are in the order of `envs`.
    """
    batch = envs[0].batch
    B = batch.buffers
    steps = np.array([env.step for env in envs])
    rows = (sel, steps) if isinstance(sel, np.ndarray) else (np.arange(len(envs)), steps)
    state = B["physics_state"]
    Q, V = batch.qpos, batch.qvel
    in_batch, in_batch_steps, physics = [], [], None        # envs whose state is in a batch simulation
    for env, k in zip(envs, steps.tolist()):
        slot = env.slot
        if env._mirror is not None:
            # Its state rows (qpos, qvel) already hold the batch simulation's state.
            in_batch.append(slot)
            in_batch_steps.append(k)
            physics = env._mirror
            continue
        Q[slot] = env._qpos
        V[slot] = env._qvel
        mujoco.mj_getState(env._model, env._data, state[slot, k], PHYSICS_STATE_SPEC)
    if in_batch:
        state[in_batch, in_batch_steps] = physics.physics_state(in_batch)
    qpos, qvel = Q[sel], V[sel]
    quat = qpos[:, 3:7]
    roll_pitch_, gravity = roll_pitch_gravity(quat)
    joint_pos = qpos[:, batch.qpos_adr]
    joint_vel = qvel[:, batch.dof_adr]
    base_ang_vel = qvel[:, 3:6]
    command = batch.command[sel]
    B["timestamp"][rows] = steps * CONTROL_DT_S
    B["observation.state"][rows] = joint_pos
    B["observation.joint_vel"][rows] = joint_vel
    B["observation.pelvis_roll_pitch"][rows] = roll_pitch_
    B["observation.base_ang_vel"][rows] = base_ang_vel
    B["observation.projected_gravity"][rows] = gravity
    B["privileged.root_pos"][rows] = qpos[:, 0:3]
    B["privileged.root_quat"][rows] = quat
    B["privileged.root_lin_vel"][rows] = qvel[:, 0:3]
    B["command"][rows] = command
    B["factor_active"][rows] = batch.factor_active[sel]
    # What the policy sees: the true state, corrupted by active factors, each kind of factor for
    # all its envs in one call (FailureFactor.corrupt_batch). (With two corrupting kinds, an env
    # would get them in the order of the kinds' first appearance here, not its own onset order:
    # only sensor_noise corrupts today.)
    corrupting: dict[type, list] = {}
    for row, env in enumerate(envs):
        for factor, draw in env._corrupting:
            corrupting.setdefault(type(factor), []).append((row, factor, env.ctx, draw.params))
    if corrupting:          # copies: with every slot running these are views of the batch's Q / V
        base_ang_vel, joint_pos, joint_vel = base_ang_vel.copy(), joint_pos.copy(), joint_vel.copy()
    for kind, members in corrupting.items():
        at, factors, ctxs, params = (list(column) for column in zip(*members))     # `at`: rows of envs
        seen = Proprioception(base_ang_vel=base_ang_vel[at], projected_gravity=gravity[at],
                              joint_pos=joint_pos[at], joint_vel=joint_vel[at])
        kind.corrupt_batch(factors, ctxs, params, seen)
        base_ang_vel[at], gravity[at] = seen.base_ang_vel, seen.projected_gravity
        joint_pos[at], joint_vel[at] = seen.joint_pos, seen.joint_vel
    build_observation(out, batch.last_action[sel], base_ang_vel, command, phase,
                      joint_pos - batch.default_joint_pos[sel], joint_vel, gravity)
    B["observation.policy_input"][rows] = out


def step_physics_serial(envs: Sequence[SimEnv], targets: np.ndarray) -> None:
    """Each env's control step on MuJoCo's CPU step, one env after another: its PD target
    [J] queued behind its latency, its substeps run with sensors and cfrc_int kept in the
    batch's substep rows, and its qpos / qvel / ctrl copied into the batch's rows."""
    batch = envs[0].batch
    Q, V, C = batch.qpos, batch.qvel, batch.ctrl
    for env, target in zip(envs, targets):
        env._queue_and_step(target)
        slot = env.slot
        Q[slot] = env._qpos
        V[slot] = env._qvel
        C[slot] = env._ctrl


def _act_and_step_batch(envs: Sequence[SimEnv], sel, actions: np.ndarray, action_scale: float,
                        replaced: dict[int, np.ndarray] | None = None, step_physics=step_physics_serial) -> None:
    """Queue each env's PD target, run its substeps; then record peaks and check the episodes' ends.

    `replaced` ({row: action}, see ActionHook.override) overrides rows of `actions`;
    `step_physics(envs, targets)` runs the substeps (step_physics_serial, or another engine's).
    """
    batch = envs[0].batch
    B = batch.buffers
    steps = np.array([env.step for env in envs])
    rows = (sel, steps) if isinstance(sel, np.ndarray) else (np.arange(len(envs)), steps)
    actions = np.minimum(np.maximum(actions, -ACTION_CLIP), ACTION_CLIP)       # np.clip's values
    default = batch.default_joint_pos[sel]
    targets = default + action_scale * actions
    for row, action in (replaced or {}).items():
        action = np.clip(action, -ACTION_CLIP, ACTION_CLIP)
        actions[row] = action
        targets[row] = default[row] + action_scale * action
    batch.last_action[sel] = actions
    B["action"][rows] = actions
    step_physics(envs, targets)
    Q, V, C = batch.qpos, batch.qvel, batch.ctrl
    B["pd_target"][rows] = C[sel]
    _record_peaks_batch(batch, sel, rows)
    qpos, qvel = Q[sel], V[sel]
    if np.isfinite(qpos).all() and np.isfinite(qvel).all():
        finite = [True] * len(envs)
    else:
        finite = (np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1)).tolist()
    # The open confirmation windows' measures, for all such envs at once.
    windows = [row for row, env in enumerate(envs) if not env._quiet and finite[row] and env.falls.is_open]
    measures = dict(zip(windows, _window_measures(
        batch, [envs[row].slot for row in windows], envs[0].nonfoot_found_adr, envs[0].nonfoot_force_adr))) \
        if windows else {}
    for row, (env, ok) in enumerate(zip(envs, finite)):
        env._finish_step(ok, measures.get(row))


def _window_measures(batch: _Batch, slots: list[int], found_adr: np.ndarray, force_adr: np.ndarray) -> list[tuple]:
    """Per slot of `slots`, what a confirmation window reads at the end of a control step: (pelvis
    height m, pelvis tilt rad (falls.pelvis_tilts_rad), any non-foot contact at the last substep,
    the largest non-foot contact force over the substeps N), as Python values. `found_adr` [n] and
    `force_adr` [n, 3]: the non-foot bodies' contact sensors (found, force)."""
    qpos = batch.qpos[slots]                                           # [m, nq]
    sensor = batch.sensor[slots]                                       # [m, SUBSTEPS, nsensordata]
    in_contact = (np.take(sensor[:, -1], found_adr, axis=1) != 0).any(axis=1)
    force = np.take(sensor, force_adr, axis=2)                         # [m, SUBSTEPS, n, 3]
    force_n = np.sqrt((force ** 2).sum(axis=3)).max(axis=(1, 2))
    tilt_rad = pelvis_tilts_rad(qpos[:, 3:7])
    return list(zip(qpos[:, 2].tolist(), tilt_rad.tolist(), in_contact.tolist(), force_n.tolist()))


def _record_peaks_batch(batch: _Batch, sel, rows) -> None:
    """Per-substep peaks of this step, from the [slot, substep, ...] sensor and cfrc buffers."""
    B = batch.buffers
    s = batch.sensor[sel]                                               # [n, sub, nsensordata]
    peak = np.abs(s[:, :, batch.torque_limit_adr]).max(axis=1)         # [n, torque + limit sensors]
    B["peak.joint_torque_nm"][rows] = peak[:, :batch.n_torque]
    B["peak.joint_limit_torque_nm"][rows] = peak[:, batch.n_torque:]
    components = [s[:, :, adr] for adr in batch.contact_force_adr]     # 3 x [n, sub, body + protected geom]
    force = _norm3(*components)
    force_peak = force.max(axis=1)
    B["peak.contact_force_n"][rows] = force_peak[:, :batch.n_bodies]
    cfrc = batch.cfrc[sel][:, :, batch.body_ids]                        # [n, sub, body, 6]
    B["peak.joint_reaction_force_n"][rows] = _norm3(cfrc[..., 3], cfrc[..., 4], cfrc[..., 5]).max(axis=1)
    protected = force_peak[:, batch.n_bodies:]                          # [n, geom]
    if batch.protected_part == list(range(batch.n_parts)):
        per_part = np.maximum(protected, 0.0)
    else:
        per_part = np.zeros((protected.shape[0], batch.n_parts))
        for geom, part in enumerate(batch.protected_part):
            np.maximum(per_part[:, part], protected[:, geom], out=per_part[:, part])
    B["peak.protected_contact_force_n"][rows] = per_part
    # J_step (falldata.damage.metrics): |vector sum of the ground forces on all bodies| * dt, the largest
    # of the step's substeps. The contact sensors' net forces are world-frame vectors
    # (reduce = netforce), so the bodies' forces add up to the total ground reaction.
    total = _norm3(*(c[:, :, :batch.n_bodies].sum(axis=2) for c in components))   # [n, sub]
    B["peak.ground_impulse_ns"][rows] = (total.max(axis=1) * SIM_DT_S)[:, None]


class BatchPhysics:
    """The substeps of a FallSimulator's envs on MuJoCo's batch (`mujoco.batch.Batch`), one
    `rollout` per control step for all of them, with the numbers of serial mj_step.

    Each env is a persistent simulation holding its SharedModel values of the batch's fields
    (synced when they change), continuing from the env's MjData state; after the call the
    env's MjData mirrors its simulation (state and last sensordata; the whole MjData, derived
    fields too, when a factor event will read it next step). An env whose heightfield is its
    own (a foot trip's patch) steps on serial mj_step, and so does, again from the step's start,
    an env whose step opened a contact window (the contact's geom is read from MjData's contact
    list, which a batch does not record) or raised MuJoCo's bad-qacc warning (the batch stops a
    simulation there, where mj_step resets it and steps on).
    """

    def __init__(self, robot: RobotModel, batch: _Batch, n_envs: int):
        from mujoco.batch import Batch

        self.batch, self.shared = batch, batch.shared
        self.engine = Batch(robot.model, n_envs, nthread=1, persistent=True)
        self.expanded = {f: self.engine.expand(f) for f in batch_fields(MUTABLE_MODEL_FIELDS)}
        self.ctrl = np.zeros((n_envs, SUBSTEPS, robot.model.nu))
        self.writes = np.zeros((n_envs, SUBSTEPS), dtype=bool)
        # Simulations the batch stopped (a warning): reset before they step again.
        self.stopped: set[int] = set()
        self.synced: list[int | None] = [None] * n_envs        # SharedModel version each simulation holds
        self.batchable = [True] * n_envs                        # steps_on_batch at that version
        self.records = {"sensordata": batch.sensor, "cfrc_int": batch.cfrc}     # [slot, substep, ...]
        self.direct_writes = np.arange(SUBSTEPS) == 0           # ctrl written before substep 0 only
        self.nonfoot_found_adr = robot.body_contact_adr[_nonfoot_rows(robot), 0]    # as SimEnv's
        # Live views of the simulations' qpos / qvel / ctrl inside their state rows (`bind`).
        self.state_qpos, self.state_qvel, self.state_ctrl = (self.engine.bind(f) for f in ("qpos", "qvel", "ctrl"))
        # The recorded physics state (PHYSICS_STATE_SPEC) within a simulation's BATCH_STATE row
        # (a slice where its components are adjacent: they lead the integration state).
        self.physics_index = _index(state_subset_index(robot.model, BATCH_STATE, PHYSICS_STATE_SPEC))

    def physics_state(self, slots) -> np.ndarray:
        """[len(slots), PHYSICS_STATE_SPEC size]: the simulations' states, as mj_getState
        of their mirrored MjData gives them."""
        index = self.physics_index
        return self.engine.state[slots, index] if isinstance(index, slice) else self.engine.state[slots][:, index]

    def mirror(self, env: "SimEnv", whole: bool = False) -> None:
        """Copy `env`'s simulation state, and its last substep's sensordata, into its MjData;
        `whole`: the simulation's whole MjData, derived fields too (get_data)."""
        k, data = env.slot, env._data
        if whole:
            self.engine.get_data(k, data)
        else:
            mujoco.mj_setState(env._model, data, self.engine.state[k], BATCH_STATE)
            data.sensordata[:] = self.batch.sensor[k, -1]
        env._mirror = None

    def step(self, envs: Sequence["SimEnv"], targets: np.ndarray) -> None:
        shared, engine, ctrl = self.shared, self.engine, self.ctrl
        on, direct, direct_rows, serial = [], [], [], []
        for row, env in enumerate(envs):
            k = env.slot
            if env._shared is None:
                serial.append(row)
                continue
            version = shared.version(k)
            if self.synced[k] != version:                       # the env's fields changed
                self.batchable[k] = steps_on_batch(shared, k)
                if self.batchable[k]:
                    for name, values in self.expanded.items():
                        values[k] = shared.values[name][k]
                self.synced[k] = version
            if not self.batchable[k]:
                serial.append(row)
                continue
            if env._delaying or env.pending:
                if env._mirror is not None:
                    env._ctrl[:] = self.state_ctrl[k]           # the ctrl it holds (MjData's lags)
                env.substep_controls(targets[row], ctrl[k], self.writes[k])
            else:
                # No latency: the target is every substep's ctrl, written before substep 0
                # (substep_controls' result, for all such envs at once below; env.data's ctrl
                # is the rollout's last control once the state is mirrored back).
                direct.append(k)
                direct_rows.append(row)
            if not env._resident:                               # its state is MjData's: load it
                if k in self.stopped:
                    engine.reset([k], stage=mujoco.mjtStage.mjSTAGE_NONE)
                    self.stopped.discard(k)
                mujoco.mj_getState(env._model, env._data, engine.state[k], BATCH_STATE)
            on.append(env)
        if direct:
            ctrl[direct] = targets[direct_rows][:, None, :]
            self.writes[direct] = self.direct_writes
        if serial:
            step_physics_serial([envs[row] for row in serial], targets[serial])
        if not on:
            return
        slots = np.array([env.slot for env in on])
        before = engine.state[slots]                            # (an indexed read: a copy)
        # Per simulation, its warnings' total count: counts only rise while it steps.
        warnings_before = engine.warning[:, :, 1].sum(axis=1)
        rollout_recorded(engine, slots, self.records, SUBSTEPS, control=ctrl)
        warned = (engine.warning[:, :, 1].sum(axis=1) != warnings_before)[slots].tolist()
        touched = np.take(self.batch.sensor, self.nonfoot_found_adr, axis=2).any(axis=(1, 2))[slots].tolist()
        mirrored = []                                           # rows whose MjData is the batch's state
        for row, env in enumerate(on):
            k = env.slot
            if warned[row]:
                self.stopped.add(k)
            if warned[row] or (env._watch_contact and touched[row]):
                env.replay_substeps(before[row], ctrl[k], self.writes[k])
                self.batch.qpos[k], self.batch.qvel[k], self.batch.ctrl[k] = env._qpos, env._qvel, env._ctrl
                continue
            env.sim_step += SUBSTEPS
            env._resident = True
            if env.event_due_next_step():
                self.mirror(env, whole=True)                    # derived fields too, for the factors
            else:
                env._mirror = self                              # MjData is copied when read
            mirrored.append(row)
        if mirrored:
            # The mirrored envs' qpos / qvel / ctrl, straight from the batch's state rows.
            ks = slots[mirrored] if len(mirrored) < len(slots) else slots
            self.batch.qpos[ks] = self.state_qpos[ks]
            self.batch.qvel[ks] = self.state_qvel[ks]
            self.batch.ctrl[ks] = self.state_ctrl[ks]


class ActionHook(Protocol):
    """Takes over envs' actions from the nominal policy, e.g. a protective controller after a
    fall is predicted (falldata.protect.closed_loop). Per control step of the running envs,
    the simulator applies onsets, records the step's observation (`env.buffers[column][env.step]`),
    runs the policy, calls `override`, then steps the physics with the (possibly replaced) actions."""

    def start(self, env: SimEnv) -> None:
        """An episode begins in `env` (its spec is `env.spec`)."""

    def override(self, envs: Sequence[SimEnv], actions: np.ndarray) -> dict[int, np.ndarray]:
        """Replacement actions for the envs it controls: {row in envs: action [29]} in raw policy
        units (PD target = default + action_scale * action, clipped to +-ACTION_CLIP), given the
        policy's `actions` [len(envs), 29]. A replacement's PD target is computed in its own
        precision (float64 from a controller), not the policy's float32. The hook may also edit an
        env's PD gains through `env.edit_model(PD_GAIN_FIELDS)` (restored at the next episode start;
        `env.model` works too, but gives the env a model copy of its own to step on)."""

    def finish(self, env: SimEnv, result: EpisodeResult) -> None:
        """`env`'s episode ended with `result` (add per-step frames to `result.frames` here)."""


class FallSimulator:
    """Runs episode specs on `n_envs` lockstep envs sharing one batched policy.

    `hook` (optional) may replace some envs' actions after the policy has acted (ActionHook).
    """

    def __init__(self, robot: RobotModel, policy: NominalPolicy, config: GenerateConfig, n_envs: int = 16,
                 hook: ActionHook | None = None):
        self.robot, self.policy, self.config, self.hook = robot, policy, config, hook
        features = step_buffers(robot)
        self.max_steps = max_episode_steps(config, CONTROL_DT_S)
        self.batch = _Batch(robot, features, self.max_steps, n_envs, shared=self.shares_model)
        self.envs = [self.make_env(features, slot) for slot in range(n_envs)]
        self._physics = BatchPhysics(robot, self.batch, n_envs) if self.batch.shared is not None else None
        self.phase = GaitPhase(n_envs)
        self.obs = np.zeros((n_envs, OBS_DIM), dtype=np.float32)
        self.default_joint_pos = policy.contract.default_joint_pos

    #: Whether the envs step on the batch's SharedModel (MuJoCo's CPU step); the Warp engine holds
    #: the envs' fields on the device instead.
    shares_model = True

    def make_env(self, features, slot: int) -> SimEnv:
        return SimEnv(self.robot, self.config, features, self.max_steps, self.batch, slot)

    def step_physics(self, envs: Sequence[SimEnv], targets: np.ndarray) -> None:
        """The running envs' substeps: on MuJoCo's batch (BatchPhysics) when the envs share one
        model, else serially (falldata.sim.warp_simulator replaces this)."""
        if self._physics is None:
            step_physics_serial(envs, targets)
        else:
            self._physics.step(envs, targets)

    def run(self, specs: Sequence[EpisodeSpec], on_episode=None) -> list[EpisodeResult]:
        queue = deque(specs)
        results: dict[int, EpisodeResult] = {}
        running: dict[int, SimEnv] = {}
        action_scale = self.policy.contract.action_scale

        def refill(slot: int) -> None:
            if queue:
                env = self.envs[slot]
                env.start(queue.popleft(), self.default_joint_pos)
                self.phase.reset([slot])
                running[slot] = env
                if self.hook is not None:
                    self.hook.start(env)

        for slot in range(len(self.envs)):
            refill(slot)
        slots: list[int] = []
        all_slots = list(range(len(self.envs)))
        while running:
            if len(slots) != len(running) or any(s not in running for s in slots):
                slots = sorted(running)
                envs = [running[s] for s in slots]
                # All slots running: index the batch arrays with a slice (views, no gathers).
                sel = slice(None) if slots == all_slots else np.array(slots)
                obs = self.obs if slots == all_slots else np.zeros((len(slots), OBS_DIM), dtype=np.float32)
            for env in envs:
                if env.event_due(env.step * CONTROL_DT_S):
                    env.apply_onsets()
            _observe_batch(envs, sel, self.phase.phase[sel], obs)
            if obs is not self.obs:
                self.obs[sel] = obs
            actions = self.policy.act(obs)
            replaced = self.hook.override(envs, actions) if self.hook is not None else None
            _act_and_step_batch(envs, sel, actions, action_scale, replaced, self.step_physics)
            self.phase.advance(self.batch.command)
            for env in envs:
                if env.done:
                    result = env.result()
                    if self.hook is not None:
                        self.hook.finish(env, result)
                    results[result.spec.episode_index] = result
                    del running[env.slot]
                    if on_episode is not None:
                        on_episode(result)
                    refill(env.slot)
        return [results[s.episode_index] for s in specs]
