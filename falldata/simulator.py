"""The simulator loop: the nominal policy walking the G1 under failure factors.

`FallSimulator.run` steps a batch of envs in lockstep so that one ONNX call per 50 Hz
control step serves all of them; each env has its own MjModel copy (factors edit it).
Per control step and env:
  1. factors whose onset has come are applied (velocity kicks, geometry, dynamics);
  2. proprioception is read, corrupted by active factors, and turned into the policy input;
  3. the batched policy acts; the PD target enters a latency queue (system delay);
  4. 4 physics substeps of 5 ms; after each, the sensors (contact, torque) and cfrc_int are
     kept so that the step records per-substep peaks, and impact is checked at sim-step
     resolution;
  5. the step's frame is written into the env's buffers.
"""

from __future__ import annotations

import copy
import dataclasses
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import mujoco
import numpy as np

from falldata.config import GenerateConfig
from falldata.episode import EpisodeSpec, episode_rngs, max_episode_steps
from falldata.factors import FACTORS, EnvContext, Proprioception
from falldata.features import PHYSICS_STATE_SPEC, Feature, frame_features
from falldata.nominal import ACTION_CLIP, CONTROL_DT_S, OBS_DIM, GaitPhase, NominalPolicy, build_observation
from falldata.robot import SIM_DT_S, SUBSTEPS, RobotModel

#: Model fields that factors may change; restored from the pristine model before each episode.
MUTABLE_MODEL_FIELDS = (
    "actuator_gainprm", "actuator_biasprm", "body_ipos", "geom_pos", "geom_size", "geom_quat",
    "geom_aabb", "geom_rbound", "geom_contype", "geom_conaffinity", "hfield_data",
)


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

    @property
    def duration_s(self) -> float:
        return self.length * CONTROL_DT_S


def roll_pitch(quat: np.ndarray) -> tuple[float, float]:
    w, x, y, z = quat
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return float(roll), float(pitch)


def projected_gravity(quat: np.ndarray) -> np.ndarray:
    """World gravity direction (0, 0, -1) expressed in the body frame: -R^T e_z."""
    w, x, y, z = quat
    return -np.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])


def reset_pose(robot: RobotModel, model: mujoco.MjModel, data: mujoco.MjData, default_joint_pos, height_m, yaw_rad):
    """Default standing pose at `height_m`, heading `yaw_rad`, at rest."""
    mujoco.mj_resetData(model, data)
    data.qpos[0:3] = (0.0, 0.0, height_m)
    data.qpos[3:7] = (np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2))
    data.qpos[robot.qpos_adr] = default_joint_pos
    data.ctrl[:] = default_joint_pos
    mujoco.mj_forward(model, data)


class _Env:
    """One batch slot: its own model copy, data, and the episode it is running."""

    def __init__(self, robot: RobotModel, config: GenerateConfig, features, max_steps: int):
        self.robot = robot
        self.config = config
        self.model = copy.deepcopy(robot.model)
        self.data = mujoco.MjData(self.model)
        self.pristine = {name: getattr(robot.model, name).copy() for name in MUTABLE_MODEL_FIELDS}
        self.buffers = {name: np.zeros((max_steps, *f.shape), dtype=f.dtype) for name, f in features.items()}
        self.max_steps = max_steps
        self.sensor_buf = np.zeros((SUBSTEPS, self.model.nsensordata))
        self.cfrc_buf = np.zeros((SUBSTEPS, self.model.nbody, 6))
        foot = set(robot.foot_body_ids.tolist())
        self.nonfoot_rows = np.array([i for i, b in enumerate(robot.body_ids) if b not in foot])
        self.nonfoot_found_adr = robot.body_contact_adr[self.nonfoot_rows, 0]
        self.spec: EpisodeSpec | None = None
        self.command = np.zeros(3)          # idle slots stand still (gait phase held)

    # -- episode lifecycle -------------------------------------------------------------
    def start(self, spec: EpisodeSpec, default_joint_pos: np.ndarray) -> None:
        for name, value in self.pristine.items():
            getattr(self.model, name)[:] = value
        self.spec = spec
        self.buffers["factor_active"][:] = False   # only this episode's factors set flags
        _, self.rng = episode_rngs(spec.seed, spec.episode_index)
        reset_pose(self.robot, self.model, self.data, default_joint_pos,
                   self.config.episode.initial_height_m, spec.initial_yaw_rad)
        self.default_joint_pos = default_joint_pos
        self.command = spec.command_at(0.0).copy()
        self.ctx = EnvContext(self.robot, self.model, self.data, self.rng, self.command)
        self.factors = [(FACTORS[d.name](), d) for d in spec.factors]
        self.onset_done = {d.name: None for d in spec.factors}
        self.realized: dict[str, Any] = {}
        self.step = 0
        self.sim_step = 0
        self.last_action = np.zeros(self.robot.n_joints, dtype=np.float32)
        self.pending: deque[tuple[int, np.ndarray]] = deque()
        self.impact_sim_step = None
        self.impact_body = self.impact_geom = None
        self.invalid_reason = None
        self.badqacc_start = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        self.done = False

    @property
    def time_s(self) -> float:
        return self.step * CONTROL_DT_S

    def active_factors(self):
        return [(f, d) for f, d in self.factors if self.onset_done[d.name] is not None]

    # -- per control step ----------------------------------------------------------------
    def apply_onsets(self) -> None:
        t, changed = self.time_s, False
        for factor, draw in self.factors:
            if self.onset_done[draw.name] is not None or t < draw.onset_s or self.impact_sim_step is not None:
                continue
            waited_too_long = t >= draw.onset_s + self.config.episode.slip_wait_s
            if factor.ready(self.ctx, draw.params) or waited_too_long:
                realized = factor.on_onset(self.ctx, draw.params)
                if realized:
                    self.realized[draw.name] = realized
                self.onset_done[draw.name] = t
                changed = True
        if changed:
            # A kick or new geometry changes the state: recompute derived quantities and sensors.
            mujoco.mj_forward(self.model, self.data)

    def observe(self, phase: np.ndarray, out: np.ndarray) -> None:
        """Record the true state of this step and write the policy input into `out`."""
        d, robot, b, k = self.data, self.robot, self.buffers, self.step
        quat = d.qpos[3:7]
        true = Proprioception(
            base_ang_vel=d.qvel[3:6].copy(),
            projected_gravity=projected_gravity(quat),
            joint_pos=d.qpos[robot.qpos_adr].copy(),
            joint_vel=d.qvel[robot.dof_adr].copy(),
        )
        b["timestamp"][k] = self.time_s
        b["observation.state"][k] = true.joint_pos
        b["observation.joint_vel"][k] = true.joint_vel
        b["observation.pelvis_roll_pitch"][k] = roll_pitch(quat)
        b["observation.base_ang_vel"][k] = true.base_ang_vel
        b["observation.projected_gravity"][k] = true.projected_gravity
        b["privileged.root_pos"][k] = d.qpos[0:3]
        b["privileged.root_quat"][k] = quat
        b["privileged.root_lin_vel"][k] = d.qvel[0:3]
        b["command"][k] = self.command
        for factor, draw in self.factors:
            b["factor_active"][k, factor.index] = self.onset_done[draw.name] is not None
        mujoco.mj_getState(self.model, d, b["physics_state"][k], PHYSICS_STATE_SPEC)
        seen = dataclasses.replace(true)
        for factor, draw in self.active_factors():
            factor.corrupt_proprioception(self.ctx, draw.params, seen)
        build_observation(
            out[None], self.last_action[None], seen.base_ang_vel[None], self.command[None], phase[None],
            (seen.joint_pos - self.default_joint_pos)[None], seen.joint_vel[None], seen.projected_gravity[None],
        )
        b["observation.policy_input"][k] = out

    def act_and_step(self, action: np.ndarray, action_scale: float) -> None:
        """Queue the PD target, run the 4 substeps, record peaks, check impact and validity."""
        d, m, robot, b, k = self.data, self.model, self.robot, self.buffers, self.step
        action = np.clip(action, -ACTION_CLIP, ACTION_CLIP)
        self.last_action = action.astype(np.float32)
        b["action"][k] = action
        target = self.default_joint_pos + action_scale * action
        latency = max((f.action_latency_s(dr.params) for f, dr in self.active_factors()), default=0.0)
        self.pending.append((self.sim_step + int(round(latency / SIM_DT_S)), target))
        for sub in range(SUBSTEPS):
            while self.pending and self.pending[0][0] <= self.sim_step:
                d.ctrl[:] = self.pending.popleft()[1]
            mujoco.mj_step(m, d)
            self.sensor_buf[sub] = d.sensordata
            self.cfrc_buf[sub] = d.cfrc_int
            if self.impact_sim_step is None and d.sensordata[self.nonfoot_found_adr].any():
                self._record_impact()
            self.sim_step += 1
        b["pd_target"][k] = d.ctrl
        self._record_peaks(k)
        self.step += 1
        self.command[:] = self.spec.command_at(self.time_s)
        self._check_end()

    def _record_impact(self) -> None:
        """Name the first non-foot body (and geom) touching the ground at this sim step."""
        robot, d = self.robot, self.data
        rows = self.nonfoot_rows[d.sensordata[self.nonfoot_found_adr] > 0]
        forces = np.linalg.norm(d.sensordata[robot.body_contact_adr[rows, 1:4]], axis=1)
        body_id = int(robot.body_ids[rows[int(np.argmax(forces))]])
        self.impact_sim_step = self.sim_step
        self.impact_body = robot.body_names[list(robot.body_ids).index(body_id)]
        for g1, g2 in zip(d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]):
            for mine, other in ((int(g1), int(g2)), (int(g2), int(g1))):
                if self.model.geom_bodyid[mine] == body_id and self.model.geom_bodyid[other] == 0:
                    self.impact_geom = robot.geom_names[mine] or f"geom_{mine}"
                    return

    def _record_peaks(self, k: int) -> None:
        robot, b, s = self.robot, self.buffers, self.sensor_buf
        b["peak.joint_torque_nm"][k] = np.abs(s[:, robot.actuator_torque_adr]).max(axis=0)
        b["peak.joint_limit_torque_nm"][k] = np.abs(s[:, robot.limit_torque_adr]).max(axis=0)
        body_force = s[:, robot.body_contact_adr[:, 1:4]]                 # [sub, body, 3]
        body_norm = np.linalg.norm(body_force, axis=2)
        b["peak.contact_force_n"][k] = body_norm.max(axis=0)
        reaction = np.linalg.norm(self.cfrc_buf[:, robot.body_ids, 3:6], axis=2)
        b["peak.joint_reaction_force_n"][k] = reaction.max(axis=0)
        protected = np.linalg.norm(s[:, robot.protected_contact_adr[:, 1:4]], axis=2)   # [sub, geom]
        per_part = np.zeros(len(robot.protected_names))
        np.maximum.at(per_part, robot.protected_contact_part, protected.max(axis=0))
        b["peak.protected_contact_force_n"][k] = per_part
        # Net forces are in each sensor's first-contact frame; the total ground reaction is
        # bounded by the sum of per-body magnitudes, which is what an impulse peak should catch.
        b["peak.ground_impulse_ns"][k] = body_norm.sum(axis=1).max() * SIM_DT_S

    def _check_end(self) -> None:
        d, ep = self.data, self.config.episode
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            self.invalid_reason = "non-finite state"
        elif d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > self.badqacc_start:
            self.invalid_reason = "MuJoCo bad qacc warning (simulation diverged)"
        if self.invalid_reason is not None:
            self.done = True
        elif self.impact_sim_step is not None:
            self.done = self.time_s >= self.impact_sim_step * SIM_DT_S + ep.post_impact_s
        else:
            onsets = [draw.onset_s for _, draw in self.factors] or [self.spec.warmup_s]
            self.done = self.time_s >= max(onsets) + ep.slip_wait_s * any(
                d.name == "foot_slip" for d in self.spec.factors) + ep.recovery_window_s
        self.done = self.done or self.step >= self.max_steps

    def result(self) -> EpisodeResult:
        n = self.step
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
        )


class FallSimulator:
    """Runs episode specs on `n_envs` lockstep envs sharing one batched policy."""

    def __init__(self, robot: RobotModel, policy: NominalPolicy, config: GenerateConfig, n_envs: int = 16):
        self.robot, self.policy, self.config = robot, policy, config
        features = dict(frame_features(robot))
        features["timestamp"] = Feature("float32", (), None, "s", "time since episode start")
        self.max_steps = max_episode_steps(config, CONTROL_DT_S)
        self.envs = [_Env(robot, config, features, self.max_steps) for _ in range(n_envs)]
        self.phase = GaitPhase(n_envs)
        self.obs = np.zeros((n_envs, OBS_DIM), dtype=np.float32)
        self.default_joint_pos = policy.contract.default_joint_pos

    def run(self, specs: Sequence[EpisodeSpec], on_episode=None) -> list[EpisodeResult]:
        queue = deque(specs)
        results: dict[int, EpisodeResult] = {}
        running: dict[int, _Env] = {}

        def refill(slot: int) -> None:
            if queue:
                env = self.envs[slot]
                env.start(queue.popleft(), self.default_joint_pos)
                self.phase.reset([slot])
                running[slot] = env

        for slot in range(len(self.envs)):
            refill(slot)
        while running:
            slots = sorted(running)
            for slot in slots:
                env = running[slot]
                env.apply_onsets()
                env.observe(self.phase.phase[slot], self.obs[slot])
            actions = self.policy.act(self.obs[slots])
            for row, slot in enumerate(slots):
                running[slot].act_and_step(actions[row], self.policy.contract.action_scale)
            commands = np.stack([env.command for env in self.envs])
            self.phase.advance(commands)
            for slot in slots:
                env = running[slot]
                if env.done:
                    result = env.result()
                    results[result.spec.episode_index] = result
                    del running[slot]
                    if on_episode is not None:
                        on_episode(result)
                    refill(slot)
        return [results[s.episode_index] for s in specs]

