"""WarpFallEnv: FallEnv's protective episodes with the physics on MuJoCo Warp (`--backend warp`).

Everything but the physics is FallEnv's own code: init-state resets (the recorded episode's
model edits, domain randomisation, PD gains, built on one scratch MjModel and MjData on the
host), observations and their noise, every reward term, the episode logic. Only the four
engine methods differ: all envs are worlds of one falldata.sim.warp_engine.WarpEngine, the
per-env model fields are per-world rows of it, and each substep's damage quantities come
from the Warp data (contact forces decoded by MuJoCo Warp, `cfrc_int`, `qfrc_constraint`),
brought to the host once per control step and measured by the same functions as on the CPU
(policy.rewards.part_forces, the same joint force and torque reads).

Scenes MuJoCo Warp cannot hold per world: it shares the geoms' collision masks and the
heightfield data across worlds. The foot-trip boxes are therefore enabled in every world and
parked at the robot's disabled depth (falldata.sim.robot.DISABLED_Z_M, metres below the floor)
where a world has none; init states of a heightfield trip (whose terrain is per episode) are
left out of the pool, with the count printed.
"""

from __future__ import annotations

import json
import sys

import mujoco
import numpy as np

from falldata.damage.metrics import ContactSet
from falldata.errors import FalldataError
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.sim.robot import SUBSTEPS, RobotModel
from falldata.sim.warp_engine import SHARED_ONLY_FIELDS, WarpConfig, WarpEngine
from falldata.sim.warp_simulator import enable_trip_boxes, trip_box_model
from policy.config import EnvConfig
from policy.env import MODEL_FIELDS, FallEnv
from policy.init_sets import InitPool
from policy.rewards import SubstepSample, part_forces

#: The per-world fields: FallEnv's edited fields less those MuJoCo Warp shares across worlds.
WARP_WORLD_FIELDS = tuple(f for f in MODEL_FIELDS if f not in SHARED_ONLY_FIELDS)


def has_heightfield_trip(factors_json: str) -> bool:
    """Whether a recorded episode's foot trip is a heightfield patch (per-episode terrain)."""
    return any(f["name"] == "foot_trip" and f.get("onset_s") is not None and f["params"].get("kind") == "heightfield"
               for f in json.loads(factors_json))


def warp_pool(pool: InitPool) -> InitPool:
    """`pool` without the states MuJoCo Warp cannot simulate per world (heightfield trips)."""
    keep = np.array([not has_heightfield_trip(f) for f in pool.factors_json], dtype=bool)
    if keep.all():
        return pool
    if not keep.any():
        raise FalldataError("--backend warp: every init state is a heightfield trip, which MuJoCo Warp cannot "
                            "hold per world")
    print(f"--backend warp: {int((~keep).sum())} of {len(pool)} init states (heightfield foot trips) left out: "
          "MuJoCo Warp shares the heightfield across worlds", file=sys.stderr)
    return pool.subset(np.flatnonzero(keep))


class WarpFallEnv(FallEnv):
    """FallEnv on MuJoCo Warp: `num_envs` worlds of one device-side model."""

    def __init__(self, config: EnvConfig, pool: InitPool, robot: RobotModel, warp: WarpConfig = WarpConfig()):
        if config.reward.weights.protected_clearance != 0.0:
            # Its floor gaps come from geom-distance sensors, which MuJoCo Warp counts as contacts.
            raise FalldataError("the protected_clearance reward term runs on the CPU backend only; "
                                "train with --backend cpu or without that weight")
        self.warp_config = warp
        super().__init__(config, warp_pool(pool), robot)

    # -- the four engine methods ------------------------------------------------------------------
    def _init_physics(self) -> None:
        self._shared_model = trip_box_model(self.robot)
        self.engine = WarpEngine(self._shared_model, self.num_envs, WARP_WORLD_FIELDS, self.warp_config, SUBSTEPS)
        self._scratch_data = mujoco.MjData(self.robot.model)
        self._qpos = np.zeros((self.num_envs, self.robot.model.nq))
        self._qvel = np.zeros((self.num_envs, self.robot.model.nv))
        self._pending: dict[int, dict] = {}          # env -> its per-world fields, until uploaded
        self.device = str(self.engine.qpos.device)        # rsl_rl learns where the physics runs

    def close(self) -> None:
        """Nothing to shut down: no worker threads (the device steps every world)."""

    def get_observations(self):
        return super().get_observations().to(self.device)

    def step(self, actions):
        obs, rewards, dones, extras = super().step(actions)
        return obs, rewards.to(self.device), dones.to(self.device), extras

    def _load_env(self, k: int, model: mujoco.MjModel, state: np.ndarray) -> mujoco.MjData:
        data = self._scratch_data
        mujoco.mj_resetData(model, data)
        mujoco.mj_setState(model, data, state, PHYSICS_STATE_SPEC)
        mujoco.mj_forward(model, data)
        # The shared-only fields: the trip boxes are enabled in every world (parked ones sit far
        # below the floor, where nothing reaches them); anything else must equal the engine's.
        enable_trip_boxes(self.robot, model)
        self.engine.check_shared(model)
        self._pending[k] = {f: getattr(model, f).copy() for f in WARP_WORLD_FIELDS}
        self._qpos[k], self._qvel[k] = data.qpos, data.qvel      # uploaded with the fields
        return data

    def reset_envs(self, envs) -> None:
        super().reset_envs(envs)
        self._flush_resets()

    def _flush_resets(self) -> None:
        """Upload the pending resets' fields and states to their worlds, one copy per field."""
        if not self._pending:
            return
        worlds = sorted(self._pending)
        self.engine.set_world_model(worlds, [self._pending[k] for k in worlds])
        self.engine.set_state(worlds, self._qpos[worlds], self._qvel[worlds])
        self._pending.clear()

    def _current_q(self) -> np.ndarray:
        return self._qpos[:, self.robot.qpos_adr]

    def _physics_step(self, targets: np.ndarray):
        import torch

        engine = self.engine
        ids = torch.as_tensor(np.asarray(self.ids, dtype=np.int64), device=engine.ctrl.device)
        engine.ctrl[:, ids] = torch.as_tensor(targets, dtype=engine.ctrl.dtype, device=engine.ctrl.device)
        record = engine.step()
        host = {name: getattr(record, name).cpu().numpy() for name in (
            "cfrc_int", "qfrc_constraint", "contact_force", "contact_frame", "contact_geom", "contact_world",
            "ncontact")}
        layout, n = self.layout, self.num_envs
        samples = []
        for s in range(SUBSTEPS):
            k = int(host["ncontact"][s])
            contacts = contacts_of(host["contact_force"][s, :k], host["contact_frame"][s, :k],
                                   host["contact_geom"][s, :k], host["contact_world"][s, :k])
            force, active = part_forces(contacts, self.robot.model, n, self.spec)
            cfrc = host["cfrc_int"][s][:, layout.link_body_ids, 3:6].astype(np.float64)
            reaction = np.sqrt((cfrc * cfrc).sum(axis=-1))
            torque = host["qfrc_constraint"][s][:, layout.dof_adr].astype(np.float64)
            samples.append(SubstepSample(force, active, reaction, torque))
        self._qpos[:] = engine.qpos.cpu().numpy()
        self._qvel[:] = engine.qvel.cpu().numpy()
        com = engine.subtree_com[:, self.root_body].cpu().numpy().astype(np.float64)
        return samples, self._qpos.copy(), self._qvel.copy(), com


def contacts_of(local_force: np.ndarray, frame: np.ndarray, geom: np.ndarray, world: np.ndarray) -> ContactSet:
    """A ContactSet (falldata.damage.metrics) of MuJoCo Warp contacts: contact-frame forces
    [k, 6] (normal, two tangents, torques), frames [k, 3, 3] (rows: normal, tangents), geom
    pairs [k, 2] and world ids [k]; the world-frame force is local @ frame, as decode_contacts does."""
    local = local_force[:, :3].astype(np.float64)
    world_force = np.einsum("ki,kij->kj", local, frame.astype(np.float64).reshape(-1, 3, 3))
    return ContactSet(geom=geom.astype(np.int64), force_world_n=world_force, normal_force_n=local[:, 0],
                      sim=world.astype(np.int64))
