"""Initial states of training episodes: Stage I sampled in memory, Stage II from a set.

`InitPool` is what the env draws episode starts from. `stage_one_pool` runs falldata's
Stage I sampler (random near-default poses and orientations above the ground, invalid
ones rejected) on the stage's own robot model (the capsule model in Stage I).
`split_init_states` splits an init-state set by episode_index into a training and a
held-out set, each a complete init-state folder that `falldata eval-damage` reads.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from falldata.sim.pd import NO_GAIN_SCALE, GainScale
from falldata.contracts.protective import PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY
from falldata.damage.metrics import adjacent_bodies
from falldata.dataset.layout import atomic_write_bytes, atomic_write_json, parquet_bytes
from falldata.errors import FalldataError
from falldata.protect.init_states import (
    StageOneConfig, ValidityConfig, open_init_states, rejection_reason, stage_one_candidates, state_gain_scales,
)
from falldata.sim.restore import restore_step
from falldata.sim.robot import RobotModel


@dataclass(frozen=True, eq=False)
class InitPool:
    physics_state: np.ndarray      # [N, S] float64 (falldata.sim.columns.PHYSICS_STATE_SPEC)
    actor_history: np.ndarray      # [N, 5, 95] stored observation frames, oldest first
    factors_json: list[str]        # model edits of the recorded episode ("[]": none)
    time_s: np.ndarray             # [N] recording time (which factor edits apply)
    episode_index: np.ndarray      # [N] (-1 for Stage I)
    #: [N] per state, its episode's dynamics-mismatch scales of the PD gains (None: all 1)
    gain_scales: list[GainScale] | None = field(default=None)

    def __len__(self) -> int:
        return len(self.physics_state)

    def gain_scale(self, index: int) -> GainScale:
        """What the policy's kp / kd are multiplied by from state `index` on (dynamics mismatch)."""
        return NO_GAIN_SCALE if self.gain_scales is None else self.gain_scales[index]

    def subset(self, rows: np.ndarray) -> "InitPool":
        """The pool of states `rows` (in that order)."""
        rows = np.asarray(rows, dtype=np.int64)
        return InitPool(self.physics_state[rows], self.actor_history[rows], [self.factors_json[r] for r in rows],
                        self.time_s[rows], self.episode_index[rows],
                        None if self.gain_scales is None else [self.gain_scales[r] for r in rows])


def stage_one_pool(robot: RobotModel, n_states: int, seed: int, default_joint_pos: np.ndarray,
                   config: StageOneConfig = StageOneConfig(), validity: ValidityConfig = ValidityConfig()) -> InitPool:
    adjacent = adjacent_bodies(robot.model)
    kept = []
    for c in stage_one_candidates(robot, n_states, seed, default_joint_pos, config):
        data = restore_step(robot.model, c.physics_state)
        if rejection_reason(robot.model, data, adjacent, validity) is None:
            kept.append(c)
    if not kept:
        raise FalldataError(f"no valid Stage I state among {n_states}")
    return InitPool(np.stack([c.physics_state for c in kept]), np.stack([c.actor_history for c in kept]),
                    ["[]"] * len(kept), np.zeros(len(kept)), np.full(len(kept), -1))


def pool_from_set(init_dir: Path) -> InitPool:
    s = open_init_states(init_dir).states()
    hist = np.asarray(s["actor_obs_history"], dtype=np.float64).reshape(-1, PROTECTIVE_HISTORY, PROTECTIVE_FRAME_DIM)
    return InitPool(np.asarray(s["physics_state"], dtype=np.float64), hist, [str(f) for f in s["factors_json"]],
                    np.asarray(s["time_s"], dtype=np.float64), np.asarray(s["episode_index"]),
                    state_gain_scales(s))


def split_init_states(init_dir: Path, train_dir: Path, held_out_dir: Path, held_out_fraction: float = 0.2,
                      seed: int = 0) -> dict:
    """Split by episode_index (every state of an episode lands on one side); returns counts."""
    if not 0.0 < held_out_fraction < 1.0:
        raise FalldataError(f"held-out fraction must be in (0, 1), got {held_out_fraction}")
    for directory in (train_dir, held_out_dir):     # both checked first: nothing half-written
        if (Path(directory) / "manifest.json").exists():
            raise FalldataError(f"{directory} already holds an init-state set")
    init = open_init_states(init_dir)
    import pyarrow as pa

    table = pa.concat_tables([pq.read_table(Path(init_dir) / f["file"]) for f in init.manifest["files"]])
    episodes = np.unique(table["episode_index"].to_numpy())
    rng = np.random.default_rng(seed)
    n_held = max(1, int(round(held_out_fraction * len(episodes))))
    held = set(rng.permutation(episodes)[:n_held].tolist())
    mask = pa.array(np.isin(table["episode_index"].to_numpy(), list(held)))
    out = {}
    for name, directory, sel in (("train", train_dir, pc.invert(mask)), ("held_out", held_out_dir, mask)):
        sub = table.filter(sel)
        _write_subset(init.manifest, sub, Path(directory), {
            "parent": str(Path(init_dir).absolute()), "part": name, "held_out_fraction": held_out_fraction,
            "seed": seed, "episodes": sorted(set(sub["episode_index"].to_pylist()))})
        out[name] = {"states": sub.num_rows, "episodes": len(set(sub["episode_index"].to_pylist()))}
    return out


def _write_subset(manifest: dict, table, out_dir: Path, split: dict) -> None:
    """One side of a split as a complete init-state folder (split_init_states checked it is new)."""
    encoded = parquet_bytes(table)
    relative = "states/file-000.parquet"
    atomic_write_bytes(out_dir / relative, encoded)
    sub = json.loads(json.dumps(manifest))
    sub["files"] = [{"file": relative, "states": table.num_rows, "sha256": hashlib.sha256(encoded).hexdigest()}]
    sub["counts"] = {"kept": table.num_rows, "parent": manifest.get("counts", {})}
    sub["split"] = split
    atomic_write_json(out_dir / "manifest.json", sub)
