"""The interface every failure factor implements.

A factor (1) samples its parameters from the episode RNG before the episode starts, and
(2) acts on the simulation from its onset on, through one or more hooks:
`on_onset` (a one-time physical change: velocity kick, new geometry, new dynamics),
`corrupt_proprioception` (every control step while active), `action_latency_s`; a factor
that acts for a limited window (foot slip's low friction) returns its length from
`duration_s` and undoes its change in `on_end`.
Everything sampled or realised is JSON-serialisable and recorded with the episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from falldata.sim.robot import RobotModel


@dataclass
class Proprioception:
    """What the policy observes before scaling, for one env (or [n, ...] rows of envs, see
    FailureFactor.corrupt_batch). Units: rad, rad/s, unit vector."""

    base_ang_vel: np.ndarray       # [3] pelvis frame, rad/s
    projected_gravity: np.ndarray  # [3] gravity direction in pelvis frame
    joint_pos: np.ndarray          # [29] rad (absolute)
    joint_vel: np.ndarray          # [29] rad/s


@dataclass
class EnvContext:
    """One simulated env as a factor sees it. `model` is the env's own copy: factors may edit it."""

    robot: RobotModel
    model: mujoco.MjModel
    data: mujoco.MjData
    rng: np.random.Generator
    command: np.ndarray            # [3] vx, vy (m/s, heading frame), yaw rate (rad/s)
    realized: dict[str, Any] = field(default_factory=dict)


class FailureFactor:
    """Base class: all hooks are no-ops; a factor overrides the ones it needs."""

    name: ClassVar[str]
    #: Bit of this factor in the recorded `factor_active` flags.
    index: ClassVar[int]

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        return {}

    def adjust_command(self, params: dict[str, Any], command: np.ndarray) -> np.ndarray:
        """Change the episode's velocity command before it starts (default: unchanged)."""
        return command

    def ready(self, ctx: EnvContext, params: dict[str, Any]) -> bool:
        """Whether the onset may happen now (e.g. foot slip waits for a stance foot)."""
        return True

    def on_onset(self, ctx: EnvContext, params: dict[str, Any]) -> dict[str, Any] | None:
        """One-time change at onset; returns what was realised (recorded), or None."""
        return None

    def duration_s(self, params: dict[str, Any]) -> float | None:
        """How long after its onset the factor ends (`on_end` is then called); None: never."""
        return None

    def on_end(self, ctx: EnvContext, params: dict[str, Any]) -> None:
        """Undo a timed change (called `duration_s` after the onset, at control-step resolution)."""

    def corrupt_proprioception(self, ctx: EnvContext, params: dict[str, Any], proprio: Proprioception) -> None:
        """Modify `proprio` in place, every control step while active."""

    @classmethod
    def corrupt_batch(cls, factors: list["FailureFactor"], ctxs: list[EnvContext], params: list[dict[str, Any]],
                      proprio: Proprioception) -> None:
        """`corrupt_proprioception` for several envs at once: row i of `proprio`'s [n, ...] arrays
        is env i, corrupted by `factors[i]` (an instance of this class) with `ctxs[i]`, `params[i]`.
        By default one env at a time; a factor that corrupts every step may do it in one pass
        (SensorNoise), giving each env the numbers it gets alone."""
        for row, (factor, ctx, draw) in enumerate(zip(factors, ctxs, params)):
            seen = Proprioception(
                base_ang_vel=proprio.base_ang_vel[row].copy(), projected_gravity=proprio.projected_gravity[row].copy(),
                joint_pos=proprio.joint_pos[row].copy(), joint_vel=proprio.joint_vel[row].copy(),
            )
            factor.corrupt_proprioception(ctx, draw, seen)
            proprio.base_ang_vel[row], proprio.projected_gravity[row] = seen.base_ang_vel, seen.projected_gravity
            proprio.joint_pos[row], proprio.joint_vel[row] = seen.joint_pos, seen.joint_vel

    def action_latency_s(self, params: dict[str, Any]) -> float:
        """Observation-to-action latency while active, in seconds."""
        return 0.0


def heading_rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    """2x2 rotation from the robot's heading frame to the world frame (yaw only)."""
    w, x, y, z = quat_wxyz
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])
