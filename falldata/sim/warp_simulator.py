"""WarpFallSimulator: FallSimulator with the physics of every env on MuJoCo Warp (`generate --backend warp`).

All the episode logic is FallSimulator's and SimEnv's own (factors, observations, the batched
walking policy (evaluated with torch on the engine's device), peaks, fall confirmation, recording); only the substeps differ. The running
envs are worlds of one falldata.sim.warp_engine.WarpEngine, stepped together once per control
step:
  1. each env's PD target is queued behind its latency on the host, which gives the controls
     of each of the step's substeps ([S, W, nu], uploaded once: a latency lands mid-step as on
     the CPU path);
  2. the worlds step; their substeps' sensordata and cfrc_int fill the batch's substep rows, so
     the per-substep peaks are the CPU path's code; the first non-foot contact is found at
     sim-step resolution from each substep's contact sensors and contacts;
  3. each env's MjData mirrors its world (qpos, qvel, warm start, ctrl, time, last sensordata),
     which is what the recorded physics_state, the fall confirmation and the factors read.
Factor onsets run on the host: the env's fields are loaded into the one host model all envs
share (an 80 MB copy per env would not fit thousands of worlds), the mirror is forwarded so
that kinematics (e.g. the slip's foot Jacobian) are current, and an onset's edits and kicks go
up to the world before the next step.

Not carried: heightfield foot trips (MuJoCo Warp shares heightfield data across worlds; the
executor runs those episodes on the CPU simulator instead, see warp_specs_and_cpu_specs),
action hooks (the closed loop) and MuJoCo's bad-qacc warning (a diverging world shows as a
non-finite state instead). Recorded states continue on the CPU engine only approximately:
float32, other collision code.
"""

from __future__ import annotations

import copy
from typing import Sequence

import mujoco
import numpy as np

from falldata.contracts.onnx_torch import TorchWalkingPolicy
from falldata.contracts.walking import NominalPolicy
from falldata.errors import FalldataError
from falldata.sim.config import GenerateConfig
from falldata.sim.episode import EpisodeSpec
from falldata.sim.restore import MUTABLE_MODEL_FIELDS
from falldata.sim.robot import SUBSTEPS, RobotModel
from falldata.sim.shared_model import SharedModel
from falldata.sim.simulator import FallSimulator, SimEnv
from falldata.sim.warp_engine import SHARED_ONLY_FIELDS, WarpConfig, WarpEngine

#: Per-world fields: the factors' edited fields less those MuJoCo Warp shares across worlds.
WARP_SIM_FIELDS = tuple(f for f in MUTABLE_MODEL_FIELDS if f not in SHARED_ONLY_FIELDS)


def has_heightfield(spec: EpisodeSpec) -> bool:
    """Whether the episode's foot trip (if any) is a heightfield patch."""
    return any(d.name == "foot_trip" and d.params.get("kind") == "heightfield" for d in spec.factors)


def warp_specs_and_cpu_specs(specs: Sequence[EpisodeSpec]) -> tuple[list[EpisodeSpec], list[EpisodeSpec]]:
    """(specs MuJoCo Warp can simulate, heightfield-trip specs that must run on the CPU engine)."""
    return [s for s in specs if not has_heightfield(s)], [s for s in specs if has_heightfield(s)]


def trip_box_model(robot: RobotModel) -> mujoco.MjModel:
    """The model all worlds share: the robot's, with the trip boxes colliding. A world without a
    trip keeps them parked at DISABLED_Z_M below the floor (world geoms never touch each other),
    one with a trip places them through its per-world geom_pos / geom_size / geom_quat."""
    model = copy.deepcopy(robot.model)
    enable_trip_boxes(robot, model)
    return model


def enable_trip_boxes(robot: RobotModel, model: mujoco.MjModel) -> None:
    """Make `model`'s trip boxes collide, as in the Warp model (its collision masks are shared by
    all worlds), so that a world's model compares equal to it there (WarpEngine.check_shared)."""
    slots = np.asarray(robot.obstacle_geom_ids)
    model.geom_contype[slots] = 1
    model.geom_conaffinity[slots] = 1


class WarpSimEnv(SimEnv):
    """A SimEnv whose simulation is a Warp world; its MjData mirrors that world."""

    def __init__(self, *args, shared: SharedModel, owner: "WarpFallSimulator", **kwargs):
        super().__init__(*args, model=shared.model, **kwargs)
        self.shared, self.owner = shared, owner

    def start(self, spec: EpisodeSpec, default_joint_pos: np.ndarray) -> None:
        if has_heightfield(spec):
            raise FalldataError("a heightfield foot trip cannot run on MuJoCo Warp (shared heightfield data)")
        self.shared.use(self.slot)
        super().start(spec, default_joint_pos)        # pristine fields, reset pose, forward (host)
        self.shared.load_from(self.slot, self._model)
        self.owner.mark_dirty(self)

    def apply_onsets(self) -> None:
        if not self.event_due(self.time_s):
            return                                     # SimEnv.apply_onsets would change nothing
        model, data = self.shared.use(self.slot), self.data
        sensordata = data.sensordata.copy()            # the world's last substep, as on the CPU path
        mujoco.mj_forward(model, data)                 # kinematics of the mirrored state
        data.sensordata[:] = sensordata
        self._fields_stale = False
        super().apply_onsets()
        if self._fields_stale:                         # an onset or end edited the model or the state
            self.shared.load_from(self.slot, model)
            self.owner.mark_dirty(self)


class WarpFallSimulator(FallSimulator):
    """FallSimulator on MuJoCo Warp: `n_envs` worlds on the default Warp device."""

    shares_model = False

    def __init__(self, robot: RobotModel, policy: NominalPolicy, config: GenerateConfig, n_envs: int = 16,
                 hook=None, warp: WarpConfig = WarpConfig()):
        if hook is not None:
            raise FalldataError("the closed loop (an action hook) runs on the CPU engine only")
        self._shared = SharedModel(trip_box_model(robot), n_envs, MUTABLE_MODEL_FIELDS)
        self._dirty: set[int] = set()
        engine = WarpEngine(self._shared.model, n_envs, WARP_SIM_FIELDS, warp, SUBSTEPS, ctrl_per_substep=True)
        # The walking policy runs with torch where the physics runs (falldata.contracts.onnx_torch).
        super().__init__(robot, TorchWalkingPolicy(policy, engine.qpos.device), config, n_envs)
        self.engine = engine
        self._ctrl_sub = np.zeros((SUBSTEPS, n_envs, robot.model.nu))
        self._parked = self._park_state()

    def make_env(self, features, slot: int) -> SimEnv:
        return WarpSimEnv(self.robot, self.config, features, self.max_steps, self.batch, slot,
                          shared=self._shared, owner=self)

    def mark_dirty(self, env: SimEnv) -> None:
        self._dirty.add(env.slot)

    def _park_state(self) -> tuple[np.ndarray, np.ndarray]:
        """A resting standing state for worlds with no episode left (so that a finished world
        keeps no diverging state that could overflow the shared contact buffers)."""
        from falldata.sim.simulator import reset_pose

        data = mujoco.MjData(self.robot.model)
        reset_pose(self.robot, self.robot.model, data, self.default_joint_pos,
                   self.config.episode.initial_height_m, 0.0)
        return data.qpos.copy(), data.qvel.copy()

    def _upload(self, running: set[int]) -> None:
        """The dirty envs' fields and states, and park the idle worlds, one upload per field."""
        engine = self.engine
        idle = [k for k in range(len(self.envs)) if k not in running and k not in self._parked_slots]
        if self._dirty:
            worlds = sorted(self._dirty)
            values = []
            for k in worlds:
                model = self._shared.use(k)
                enable_trip_boxes(self.robot, model)
                engine.check_shared(model)
                values.append({f: getattr(model, f).copy() for f in WARP_SIM_FIELDS})
                self._shared.load_from(k, model)
            engine.set_world_model(worlds, values)
            datas = [self.envs[k].data for k in worlds]
            engine.set_state(worlds, np.stack([d.qpos for d in datas]), np.stack([d.qvel for d in datas]),
                             np.array([d.time for d in datas]))
            self._dirty.clear()
            self._parked_slots.difference_update(worlds)
        if idle:
            qpos, qvel = self._parked
            engine.set_state(idle, np.tile(qpos, (len(idle), 1)), np.tile(qvel, (len(idle), 1)))
            self._ctrl_sub[:, idle] = self.default_joint_pos
            self._parked_slots.update(idle)

    def run(self, specs, on_episode=None):
        self._parked_slots: set[int] = set()
        return super().run(specs, on_episode)

    def step_physics(self, envs: Sequence[SimEnv], targets: np.ndarray) -> None:
        import torch

        engine, ctrl_sub = self.engine, self._ctrl_sub
        # 1. each env's controls per substep: its latency queue, as SimEnv._queue_and_step runs it.
        for env, target in zip(envs, targets):
            env.substep_controls(target, ctrl_sub[:, env.slot])
        self._upload({env.slot for env in envs})
        engine.ctrl_substeps[...] = torch.as_tensor(ctrl_sub, dtype=engine.ctrl_substeps.dtype,
                                                    device=engine.ctrl_substeps.device)
        # 2. the worlds' substeps.
        record = engine.step()
        sensordata = record.sensordata.cpu().numpy().astype(np.float64)     # [S, W, nsensordata]
        cfrc = record.cfrc_int.cpu().numpy().astype(np.float64)             # [S, W, nbody, 6]
        qpos, qvel = engine.qpos.cpu().numpy(), engine.qvel.cpu().numpy()
        warmstart, time_s = engine.qacc_warmstart.cpu().numpy(), engine.time.cpu().numpy()
        contacts = None
        batch = self.batch
        for env in envs:
            slot, data = env.slot, env.data
            batch.sensor[slot] = sensordata[:, slot]
            batch.cfrc[slot] = cfrc[:, slot]
            if env._watch_contact:
                touching = np.count_nonzero(sensordata[:, slot, env.nonfoot_found_adr], axis=1)
                hits = np.flatnonzero(touching)
                if len(hits):
                    if contacts is None:
                        contacts = (record.ncontact.cpu().numpy(), record.contact_geom.cpu().numpy(),
                                    record.contact_world.cpu().numpy())
                    s = int(hits[0])
                    n, geom, world = contacts[0][s], contacts[1][s], contacts[2][s]
                    pairs = [tuple(g) for g, w in zip(geom[:n], world[:n]) if w == slot]
                    env.sim_step += s
                    env._open_contact(sensordata[s, slot], pairs)
                    env.sim_step -= s
            env.sim_step += SUBSTEPS
            # 3. the mirror.
            data.qpos[:] = qpos[slot]
            data.qvel[:] = qvel[slot]
            data.qacc_warmstart[:] = warmstart[slot]
            data.time = float(time_s[slot])
            data.sensordata[:] = sensordata[-1, slot]
            batch.qpos[slot] = data.qpos
            batch.qvel[slot] = data.qvel
            batch.ctrl[slot] = data.ctrl
