"""make_env: the protective env of a training config, on its stage's scene and its backend."""

from __future__ import annotations

from pathlib import Path

from falldata.errors import FalldataError
from falldata.protect.controllers import default_joint_pos
from policy.config import EnvConfig
from policy.env import FallEnv
from policy.init_sets import pool_from_set, stage_one_pool
from policy.scene import stage_robot


def make_env(config: EnvConfig, init_dir: Path | None, work_dir: Path, stage_one_states: int = 4096) -> FallEnv:
    """A FallEnv on `config.stage`'s scene: stage 2 from the init-state set `init_dir`,
    stage 1 from `stage_one_states` random near-default states."""
    # The floor-gap sensors only where their term is on: they cost every step, and the Warp env refuses it.
    robot = stage_robot(config.stage, work_dir, floor_gaps=config.reward.weights.protected_clearance != 0.0)
    if config.stage == 2:
        if init_dir is None:
            raise FalldataError("stage 2 trains from an init-state set: give init_dir")
        pool = pool_from_set(init_dir)
    else:
        pool = stage_one_pool(robot, stage_one_states, config.seed, default_joint_pos(robot))
    if config.backend == "warp":
        from policy.warp_env import WarpFallEnv     # the optional gpu extra: imported only here

        return WarpFallEnv(config, pool, robot)
    if config.backend != "cpu":
        raise FalldataError(f"backend must be cpu or warp, got {config.backend!r}")
    return FallEnv(config, pool, robot)
