"""FallEnv: N MuJoCo protective episodes stepped in lockstep, as an rsl_rl VecEnv.

Each env has its own values of the model fields that domain randomisation, the init state's
factor edits and the PD gains change (no 80 MB model copy per env). A control step is 50 Hz: the
action (29) becomes joint position targets target = q_default + action_scale * a with a
bounded so that every target lies inside the joint's position range (the same bound is
inside the exported ONNX graph, see policy/export.py), and the target then bounded by the
joint velocity limits too, to [q - v_max * 0.02 s, q + v_max * 0.02 s] within the range
(falldata.protect.controllers.bound_targets: state-dependent, so outside the graph; OnnxController
applies the same bound when deployed). Then 4 sim steps of 5 ms with the robot's torque PD
(200 Hz): the nominal gains, except damping mode's kd = 10 on the legs and waist
(EnvConfig.leg_waist_kd_nms_per_rad; the exported ONNX carries the gains), times the
domain randomisation's scales and, for a state of an episode with dynamics mismatch, that
mismatch's stiffness/damping scales (as falldata.protect.rollout.rollout_protective_episode does).
Episodes are the paper's fixed 40 control steps from an init state; the episode end is
terminal (the fall is over: no bootstrap).

Engine: the envs are the persistent simulations of one `mujoco.batch.Batch` (each env's
edited fields expanded per simulation); a control step is one `Batch.rollout` of the 4
substeps on `threads` C++ threads, with the GIL released, recording sensordata,
qfrc_constraint and cfrc_int after each substep. That is all the impact terms need: the part
forces come from the robot's touch sensors (policy.vulnerability.PartTouch), the contact
list's numbers without the contact list. An env whose state has a terrain trip (a per-env
heightfield, asset data that the batch's simulations share) steps on serial mj_step at the
same time, on a model holding its fields (falldata.sim.shared_model), with the same numbers.
Everything else (targets, the reward terms of every substep, regulation terms, observations)
runs once per step over all envs as arrays.
"""

from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Sequence
from dataclasses import asdict

import mujoco
import numpy as np
from mujoco.batch import Batch
import torch
from tensordict import TensorDict

from falldata.contracts.protective import PROTECTIVE_ACTION_DIM, PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY
from falldata.sim.pd import PdCommand, actuator_ids, apply_pd_gains, nominal_gains
from falldata.protect.controllers import bound_targets, default_joint_pos, joint_velocity_limits
from falldata.damage.metrics import DamageLayout
from falldata.errors import FalldataError
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.contracts.walking import ACTION_CLIP, CONTROL_DT_S
from falldata.sim.batch import batch_fields, load_simulation, rollout_recorded, step_serial_recorded, steps_on_batch
from falldata.sim.restore import apply_model_edits
from falldata.sim.robot import ROOT_BODY, SUBSTEPS, RobotModel
from falldata.sim.shared_model import SharedModel
from falldata.sim.restore import MUTABLE_MODEL_FIELDS
from policy.config import EnvConfig
from policy.init_sets import InitPool
from policy.observations import CRITIC_DIM, add_frame_noise, clean_frame, critic_extras, frames_batch, noisy_frame
from policy.randomization import RANDOMIZED_MODEL_FIELDS, apply_randomization, sample_randomization
from policy.rewards import (
    IMPACT_TERMS, REWARD_TERMS, ControlSample, SubstepSample, impact_penalties, regulation_penalties, reward_spec,
    touch_substep_samples, weight_vector,
)
from policy.vulnerability import PartTouch, contact_parts

#: Model fields that factor edits (the simulator's list) or domain randomisation write; restored at every reset.
MODEL_FIELDS = MUTABLE_MODEL_FIELDS + RANDOMIZED_MODEL_FIELDS
#: The ones a mujoco.batch simulation can hold per env (not the heightfield: asset data, shared).
BATCH_FIELDS = batch_fields(MODEL_FIELDS)
#: What the batch records after every substep, for the impact terms (the keys of FallEnv._records).
RECORDED = ("sensordata", "qfrc_constraint", "cfrc_int")
N_IMPACT = len(IMPACT_TERMS)
ARM_JOINT_WORDS = ("shoulder", "elbow", "wrist")         # the 14 arm joints' names contain one of these


def leg_and_waist_joints(robot: RobotModel) -> np.ndarray:
    """[J] bool: the joints that are not arm joints (by MuJoCo joint name)."""
    return np.array([not any(word in name for word in ARM_JOINT_WORDS) for name in robot.joint_names])


def action_bounds(robot: RobotModel, default_q: np.ndarray, action_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """[J] bounds on the action such that default + scale * a stays within the joint range."""
    low = np.maximum((robot.joint_range[:, 0] - default_q) / action_scale, -ACTION_CLIP)
    high = np.minimum((robot.joint_range[:, 1] - default_q) / action_scale, ACTION_CLIP)
    return low, high


class EnvModels(Sequence):
    """`models[k]`: the model env k steps on, holding env k's edited fields (domain
    randomisation, the init state's factor edits, PD gains). Envs of one thread share one
    model object, so read an item's fields before taking the next item."""

    def __init__(self, shared_of: list[SharedModel]):
        self._shared_of = shared_of

    def __len__(self) -> int:
        return len(self._shared_of)

    def __getitem__(self, k: int) -> mujoco.MjModel:
        if not 0 <= k < len(self._shared_of):
            raise IndexError(k)
        return self._shared_of[k].use(k)


class FallEnv:
    """rsl_rl.env.VecEnv protocol (duck-typed: num_envs, num_actions, max_episode_length,
    episode_length_buf, device, cfg, get_observations, step)."""

    def __init__(self, config: EnvConfig, pool: InitPool, robot: RobotModel):
        if len(pool) == 0:
            raise FalldataError("the init-state pool is empty")
        if robot.n_joints != PROTECTIVE_ACTION_DIM:
            raise FalldataError(f"the protective policy drives {PROTECTIVE_ACTION_DIM} joints, robot has {robot.n_joints}")
        if config.reward.weights.protected_clearance != 0.0 and not robot.geom_floor_gap_adr:
            raise FalldataError("the protected_clearance reward term needs the robot's floor-gap sensors: "
                                "build it with policy.scene.stage_robot(..., floor_gaps=True) (make_env does)")
        self.config, self.pool, self.robot = config, pool, robot
        self.cfg = asdict(config)
        self.num_envs = n = config.num_envs
        self.num_actions = PROTECTIVE_ACTION_DIM
        self.max_episode_length = config.episode_steps
        self.episode_length_buf = torch.zeros(n, dtype=torch.long)
        self.device = "cpu"
        self.default_q = default_joint_pos(robot)
        self.kp, self.kd = nominal_gains(robot)
        if config.leg_waist_kd_nms_per_rad is not None:
            self.kd = np.where(leg_and_waist_joints(robot), config.leg_waist_kd_nms_per_rad, self.kd)
        if config.leg_waist_kp_scale != 1.0:
            self.kp = np.where(leg_and_waist_joints(robot), self.kp * config.leg_waist_kp_scale, self.kp)
        self.ids = actuator_ids(robot, robot.model)
        self.joint_ids = np.array([mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.joint_names])
        self.root_body = mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_BODY, ROOT_BODY)
        self.action_low, self.action_high = action_bounds(robot, self.default_q, config.action_scale)
        self.velocity_limit = joint_velocity_limits(robot)
        self.layout = DamageLayout.from_robot(robot)
        self.parts = contact_parts(robot.model, self.layout, config.reward.vulnerability_file)
        self.spec = reward_spec(self.layout, self.parts, config.reward)
        self.weights = weight_vector(config.reward.weights)
        self.high_parts = self.parts.weight >= self.parts.weight.max()
        self._pristine = {f: getattr(robot.model, f).copy() for f in MODEL_FIELDS}
        self._scratch = copy.deepcopy(robot.model)          # where a reset builds an env's edits
        self.datas = [mujoco.MjData(robot.model) for _ in range(n)]
        self.rngs = [np.random.default_rng(np.random.SeedSequence([config.seed, k])) for k in range(n)]
        self.randomizations = [None] * n
        self.init_index = np.zeros(n, dtype=np.int64)
        self.history = np.zeros((n, PROTECTIVE_HISTORY, PROTECTIVE_FRAME_DIM))
        self.clean_history = np.zeros_like(self.history)
        self.extras_obs = np.zeros((n, CRITIC_DIM - PROTECTIVE_HISTORY * PROTECTIVE_FRAME_DIM))
        self.last_action = np.zeros((n, self.num_actions))
        self.prev_dq = np.zeros((n, self.num_actions))
        self.penalties = np.zeros((n, len(REWARD_TERMS)))
        self.episode_peak_force = np.zeros(n)
        self.episode_illegal = np.zeros(n, dtype=bool)
        self.diverged = np.zeros(n, dtype=bool)
        self._finished = {"max_contact_force_n": 0.0, "illegal_contact": 0.0}
        self._init_physics()
        self.reset_envs(np.arange(n))

    # -- the physics engine (mujoco.batch on CPU threads here; policy.warp_env replaces these four) --
    def _init_physics(self) -> None:
        n, config, robot = self.num_envs, self.config, self.robot
        model = robot.model
        self.touch = PartTouch.from_robot(robot, self.parts)
        # MuJoCo's threaded batch steps the envs: one persistent simulation per env, its own
        # values of BATCH_FIELDS expanded per simulation, all substeps of a control step in one
        # call that releases the GIL and records what the impact terms read after each substep.
        self._batch = Batch(model, n, nthread=max(1, config.threads), persistent=True)
        self._batch_fields = {f: self._batch.expand(f) for f in BATCH_FIELDS}
        self._batch_qpos, self._batch_qvel = self._batch.bind("qpos"), self._batch.bind("qvel")
        self._batch_ctrl, self._batch_com = self._batch.bind("ctrl"), self._batch.bind("subtree_com")
        # What each substep leaves, per env ([N, SUBSTEPS, ...], rollout's layout): the impact
        # terms are measured from these for all envs at once (part forces from the touch sensors).
        self._records = {"sensordata": np.zeros((n, SUBSTEPS, model.nsensordata)),
                         "qfrc_constraint": np.zeros((n, SUBSTEPS, model.nv)),
                         "cfrc_int": np.zeros((n, SUBSTEPS, model.nbody, 6))}
        # An env whose state has a terrain trip needs its own heightfield, asset data that the
        # batch's simulations share: it steps on MuJoCo's serial mj_step instead, on a model
        # holding its MODEL_FIELDS (falldata.sim.shared_model), with the same numbers.
        self.on_batch = np.zeros(n, dtype=bool)
        self._rollout_thread = ThreadPoolExecutor(1)
        self.datas = [mujoco.MjData(model) for _ in range(n)]
        self._serial = SharedModel(model, n, MODEL_FIELDS)
        self._shared_of = [self._serial] * n
        self.models = EnvModels(self._shared_of)

    def _load_env(self, k: int, model: mujoco.MjModel, state: np.ndarray) -> mujoco.MjData:
        """Env k steps with `model`'s MODEL_FIELDS and starts from `state` (PHYSICS_STATE_SPEC);
        returns an MjData holding that state after mj_forward (for the first frames)."""
        data = self.datas[k]
        self._serial.load_from(k, model)                  # env k's values, for EnvModels and serial steps
        mujoco.mj_resetData(model, data)
        mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
        mujoco.mj_forward(model, data)
        self.on_batch[k] = steps_on_batch(self._serial, k)
        if self.on_batch[k]:
            load_simulation(self._batch, k, self._batch_fields, {f: getattr(model, f) for f in BATCH_FIELDS}, model, data)
        return data

    def _current_q(self) -> np.ndarray:
        """[N, J] joint positions now."""
        return self.qpos()[:, self.robot.qpos_adr]

    def qpos(self) -> np.ndarray:
        """[N, nq] every env's qpos now (a copy)."""
        qpos = self._batch_qpos.copy()
        for k in np.flatnonzero(~self.on_batch):
            qpos[k] = self.datas[k].qpos
        return qpos

    def pd_targets(self) -> np.ndarray:
        """[N, J] the PD targets every env holds now (a copy)."""
        targets = self._batch_ctrl[:, self.ids]
        for k in np.flatnonzero(~self.on_batch):
            targets[k] = self.datas[k].ctrl[self.ids]
        return targets

    def _physics_step(self, targets: np.ndarray) -> tuple[list[SubstepSample], np.ndarray, np.ndarray, np.ndarray]:
        """Hold PD targets [N, J] over the substeps: (a SubstepSample of all envs per substep,
        qpos [N, nq], qvel [N, nv], the root body's subtree CoM [N, 3] of the last substep)."""
        records = self._records
        batched, serial = np.flatnonzero(self.on_batch), np.flatnonzero(~self.on_batch)
        self._batch_ctrl[np.ix_(batched, self.ids)] = targets[batched]          # held over the substeps
        if len(serial) == 0:
            rollout_recorded(self._batch, batched, records, SUBSTEPS)
        else:
            # The batch's call releases the GIL: the serial envs step meanwhile, in this thread
            # (into other rows of the records).
            rollout = self._rollout_thread.submit(rollout_recorded, self._batch, batched, records, SUBSTEPS) \
                if len(batched) else None
            for k in serial:
                self.datas[k].ctrl[self.ids] = targets[k]
                step_serial_recorded(self._serial.use(int(k)), self.datas[k], records, int(k), SUBSTEPS)
            if rollout is not None:
                rollout.result()
        samples = touch_substep_samples(self.touch, *(records[name].swapaxes(0, 1) for name in RECORDED), self.spec)
        qpos, qvel = self._batch_qpos.copy(), self._batch_qvel.copy()
        com = self._batch_com[:, self.root_body].copy()
        for k in serial:
            data = self.datas[k]
            qpos[k], qvel[k], com[k] = data.qpos, data.qvel, data.subtree_com[self.root_body]
        return samples, qpos, qvel, com

    def close(self) -> None:
        self._rollout_thread.shutdown()

    # -- reset ----------------------------------------------------------------------------------
    def reset_envs(self, envs) -> None:
        """Start new episodes in `envs` (one after another: they share the scratch model)."""
        for k in envs:
            self._reset_env(int(k))

    def _reset_env(self, k: int, index: int | None = None) -> None:
        rng, model = self.rngs[k], self._scratch
        index = int(rng.integers(len(self.pool))) if index is None else index
        self.init_index[k] = index
        for f, value in self._pristine.items():
            getattr(model, f)[...] = value
        if self.pool.factors_json[index] != "[]":
            # The recorded episode's model edits (trip geometry, dynamics mismatch, slip friction);
            # the domain randomisation below then sets the friction of every geom.
            apply_model_edits(self.robot, model, self.pool.factors_json[index], float(self.pool.time_s[index]))
        r = sample_randomization(rng, self.config.randomization, self.num_actions)
        apply_randomization(model, r, self.root_body, self.joint_ids)
        self.randomizations[k] = r
        # Gains only: the target (ctrl) is the action's, written at every step. The state's
        # dynamics mismatch multiplies them too (apply_model_edits' scaling is overwritten here).
        scale = self.pool.gain_scale(index)
        apply_pd_gains(model, self.ids, PdCommand(self.default_q, self.kp * r.kp_scale * scale.stiffness,
                                                  self.kd * r.kd_scale * scale.damping))
        data = self._load_env(k, model, self.pool.physics_state[index])
        zero = np.zeros(self.num_actions)
        if rng.random() < self.config.stored_history_prob:
            stored = self.pool.actor_history[index]
            self.clean_history[k] = stored
            self.history[k] = add_frame_noise(stored, self.config.noise, rng)
        else:
            self.clean_history[k] = clean_frame(data, self.robot.qpos_adr, self.robot.dof_adr, self.default_q, zero)
            self.history[k] = noisy_frame(data, self.robot.qpos_adr, self.robot.dof_adr, self.default_q, zero,
                                          self.config.noise, rng)
        self.last_action[k] = 0.0
        self.prev_dq[k] = data.qvel[self.robot.dof_adr]
        self.extras_obs[k] = critic_extras(data.qpos, data.qvel, data.subtree_com[self.root_body], 0.0)
        self.episode_peak_force[k] = 0.0
        self.episode_illegal[k] = False
        self.episode_length_buf[k] = 0

    def reset(self) -> TensorDict:
        self.reset_envs(np.arange(self.num_envs))
        return self.get_observations()

    # -- step -----------------------------------------------------------------------------------
    def _step_all(self, actions: np.ndarray) -> None:
        """One control step of every env: targets, 4 substeps, then penalties and observations.

        MuJoCo steps every env (the batch's threads); the impact terms of all envs
        are measured together after each substep (policy.rewards.touch_substep_samples), and the
        regulation terms once per step, as arrays over envs.
        """
        robot, n = self.robot, self.num_envs
        targets = bound_targets(self.default_q + self.config.action_scale * actions, self._current_q(),
                                robot.joint_range, self.velocity_limit)
        impact = np.zeros((n, N_IMPACT))
        samples, qpos, qvel, com = self._physics_step(targets)
        for sample in samples:
            np.maximum(impact, impact_penalties(sample, self.spec), out=impact)
            # fmax/where: a diverged env's NaN forces do not enter the episode statistics.
            np.fmax(self.episode_peak_force, sample.part_force_n.max(axis=1, initial=0.0), out=self.episode_peak_force)
            self.episode_illegal |= (sample.part_active & self.high_parts).any(axis=1)
        self.diverged[:] = ~(np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1))
        q, dq = qpos[:, robot.qpos_adr], qvel[:, robot.dof_adr]
        control = ControlSample(q, dq, (dq - self.prev_dq) / CONTROL_DT_S, actions, self.last_action)
        self.penalties[:, :N_IMPACT] = impact
        self.penalties[:, N_IMPACT:] = regulation_penalties(control, self.spec)
        ok = ~self.diverged
        self.penalties[self.diverged] = 0.0
        self.last_action[ok] = actions[ok]
        self.prev_dq[ok] = dq[ok]
        self.history[ok, :-1] = self.history[ok, 1:]
        self.clean_history[ok, :-1] = self.clean_history[ok, 1:]
        progress = (self.episode_length_buf.numpy() + 1) / self.max_episode_length
        live = np.flatnonzero(ok)
        noisy, clean = frames_batch(qpos[live], qvel[live], robot.qpos_adr, robot.dof_adr, self.default_q,
                                    actions[live], self.config.noise, [self.rngs[k] for k in live])
        self.history[live, -1] = noisy
        self.clean_history[live, -1] = clean
        self.extras_obs[live] = critic_extras(qpos[live], qvel[live], com[live], progress[live, None])

    def bounded_action(self, actions: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(actions, dtype=np.float64), self.action_low, self.action_high)

    def bounded_target(self, data: mujoco.MjData, action: np.ndarray) -> np.ndarray:
        """[J] PD target of a (position-bounded) action at the current q: within v_max * 0.02 s of it."""
        return bound_targets(self.default_q + self.config.action_scale * action, data.qpos[self.robot.qpos_adr],
                             self.robot.joint_range, self.velocity_limit)

    def step(self, actions: torch.Tensor):
        self._step_all(self.bounded_action(actions.detach().cpu().numpy()))
        terms = self.penalties * self.weights                       # [N, terms], <= 0
        rewards = np.maximum(terms.sum(axis=1), -self.config.reward.clip_per_step) * self.config.reward.scale
        self.episode_length_buf += 1
        done = (self.episode_length_buf.numpy() >= self.max_episode_length) | self.diverged
        log = {f"/reward/{name}": float(terms[:, i].mean()) for i, name in enumerate(REWARD_TERMS)}
        log["/env/diverged"] = float(self.diverged.mean())
        finished = np.flatnonzero(done)
        if len(finished):
            self._finished = {"max_contact_force_n": float(self.episode_peak_force[finished].mean()),
                              "illegal_contact": float(self.episode_illegal[finished].mean())}
            self.reset_envs(finished)
        log.update({f"/episode/{key}": value for key, value in self._finished.items()})
        extras = {"log": log}
        return (self.get_observations(), torch.as_tensor(rewards, dtype=torch.float32),
                torch.as_tensor(done, dtype=torch.long), extras)

    def get_observations(self) -> TensorDict:
        n = self.num_envs
        policy = torch.as_tensor(self.history.reshape(n, -1), dtype=torch.float32)
        critic = torch.as_tensor(np.concatenate([self.clean_history.reshape(n, -1), self.extras_obs], axis=1),
                                 dtype=torch.float32)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[n])
