"""Foot trip: unseen obstacles or a heightfield patch, 0-15 cm high, in the walking path.

The geometry is new every episode: it is sampled from the episode RNG, placed at onset
ahead of the robot along its commanded walking direction, and recorded in world
coordinates so that the episode's scene can be rebuilt (see `apply_trip_geometry`).
The model keeps disabled slots for it (robot.py), so nothing is recompiled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from falldata.sim.factors.base import EnvContext, FailureFactor, heading_rotation
from falldata.sim.robot import HFIELD_HALF_SIZE_M, HFIELD_MAX_HEIGHT_M, HFIELD_ROWS, N_OBSTACLE_SLOTS, RobotModel


@dataclass(frozen=True)
class FootTripConfig:
    height_m: tuple[float, float] = (0.0, 0.15)
    heightfield_probability: float = 0.4
    obstacle_count: tuple[int, int] = (1, 4)
    obstacle_depth_m: tuple[float, float] = (0.05, 0.2)     # along the path
    obstacle_width_m: tuple[float, float] = (0.3, 1.0)      # across the path
    distance_ahead_m: tuple[float, float] = (0.25, 1.0)     # from the pelvis at onset
    min_walking_speed_m_s: float = 0.4                      # a trip needs a walking robot


def _yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _smooth_bumps(rng: np.random.Generator, coarse: int = 8) -> np.ndarray:
    """[HFIELD_ROWS, HFIELD_ROWS] values in [0, 1]: bilinear upsampling of a coarse random grid."""
    grid = rng.uniform(0.0, 1.0, (coarse, coarse))
    fine = np.linspace(0, coarse - 1, HFIELD_ROWS)
    rows = np.array([np.interp(fine, np.arange(coarse), grid[r]) for r in range(coarse)])
    return np.array([np.interp(fine, np.arange(coarse), rows[:, c]) for c in range(HFIELD_ROWS)]).T


class FootTrip(FailureFactor):
    name = "foot_trip"
    index = 3

    def __init__(self, config: FootTripConfig = FootTripConfig()):
        self.config = config

    def sample(self, rng):
        c = self.config
        if rng.uniform() < c.heightfield_probability:
            return {
                "kind": "heightfield",
                "max_height_m": float(rng.uniform(*c.height_m)),
                "distance_ahead_m": float(rng.uniform(*c.distance_ahead_m)),
                "bumps": np.round(_smooth_bumps(rng), 4).ravel().tolist(),
            }
        count = int(rng.integers(c.obstacle_count[0], c.obstacle_count[1] + 1))
        return {
            "kind": "obstacles",
            "obstacles": [
                {
                    "height_m": float(rng.uniform(*c.height_m)),
                    "depth_m": float(rng.uniform(*c.obstacle_depth_m)),
                    "width_m": float(rng.uniform(*c.obstacle_width_m)),
                    "distance_ahead_m": float(rng.uniform(*c.distance_ahead_m)),
                    "lateral_m": float(rng.uniform(-0.2, 0.2)),
                }
                for _ in range(count)
            ],
        }

    def adjust_command(self, params, command):
        speed = float(np.hypot(command[0], command[1]))
        if speed >= self.config.min_walking_speed_m_s:
            return command
        command = command.copy()
        if speed < 1e-6:
            command[0] = self.config.min_walking_speed_m_s
        else:
            command[:2] *= self.config.min_walking_speed_m_s / speed
        return command

    def on_onset(self, ctx: EnvContext, params):
        rotation = heading_rotation(ctx.data.qpos[3:7])
        walk = rotation @ ctx.command[:2]
        direction = walk / np.linalg.norm(walk) if np.linalg.norm(walk) > 1e-6 else rotation[:, 0]
        side = np.array([-direction[1], direction[0]])
        yaw = float(np.arctan2(direction[1], direction[0]))
        origin = ctx.data.qpos[0:2].copy()
        geometry: dict[str, Any] = {"boxes": [], "heightfield": None}
        if params["kind"] == "obstacles":
            for ob in params["obstacles"][:N_OBSTACLE_SLOTS]:
                center = origin + direction * ob["distance_ahead_m"] + side * ob["lateral_m"]
                half = [ob["depth_m"] / 2, ob["width_m"] / 2, max(ob["height_m"], 1e-4) / 2]
                geometry["boxes"].append(
                    {"pos": [float(center[0]), float(center[1]), half[2]], "half_size": half, "quat": _yaw_quat(yaw)}
                )
        else:
            center = origin + direction * (params["distance_ahead_m"] + HFIELD_HALF_SIZE_M)
            geometry["heightfield"] = {
                "pos": [float(center[0]), float(center[1]), 0.0],
                "quat": _yaw_quat(yaw),
                "max_height_m": params["max_height_m"],
                "bumps": params["bumps"],
            }
        apply_trip_geometry(ctx.robot, ctx.model, geometry)
        return {"geometry": geometry}


def apply_trip_geometry(robot: RobotModel, model, geometry: dict[str, Any]) -> None:
    """Move the model's trip slots into the recorded geometry (used at onset and to rebuild scenes)."""
    floor_type = 1
    for slot, box in zip(robot.obstacle_geom_ids, geometry.get("boxes", [])):
        model.geom_pos[slot] = box["pos"]
        model.geom_size[slot] = box["half_size"]
        model.geom_quat[slot] = box["quat"]
        model.geom_aabb[slot] = [0, 0, 0, *box["half_size"]]
        model.geom_rbound[slot] = float(np.linalg.norm(box["half_size"]))
        model.geom_contype[slot] = floor_type
        model.geom_conaffinity[slot] = floor_type
    field = geometry.get("heightfield")
    if field:
        adr, n = model.hfield_adr[robot.hfield_id], HFIELD_ROWS * HFIELD_ROWS
        scale = field["max_height_m"] / HFIELD_MAX_HEIGHT_M
        model.hfield_data[adr: adr + n] = np.asarray(field["bumps"], dtype=np.float32) * scale
        geom = robot.hfield_geom_id
        # hfield surface = pos_z + data * size_z; a tiny sink keeps zero cells flush with the floor.
        model.geom_pos[geom] = [field["pos"][0], field["pos"][1], -1e-4]
        model.geom_quat[geom] = field["quat"]
        model.geom_contype[geom] = floor_type
        model.geom_conaffinity[geom] = floor_type
