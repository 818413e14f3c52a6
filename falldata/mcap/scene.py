"""The /scene geometry: the floor slab and a foot-trip factor's boxes / heightfield (Foxglove SceneEntity).

`heightfield_mesh` and the floor's size are also what the viewer (falldata.view) draws.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from falldata.mcap.schema import WORLD_FRAME

#: floor drawn in /scene: a thin square slab whose top face is z = 0
FLOOR_HALF_SIZE_M = 10.0
FLOOR_THICKNESS_M = 0.002


def floor_entity(fm, stamp) -> Any:
    """SceneEntity `floor` (world frame): a 2 * FLOOR_HALF_SIZE_M square slab whose top face is z = 0."""
    half = FLOOR_HALF_SIZE_M
    return fm.SceneEntity(
        timestamp=stamp, frame_id=WORLD_FRAME, id="floor", lifetime=fm.Duration(sec=0, nsec=0), frame_locked=False,
        metadata=[fm.KeyValuePair(key="kind", value="floor"), fm.KeyValuePair(key="top_z_m", value="0")],
        cubes=[fm.CubePrimitive(
            pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=-FLOOR_THICKNESS_M / 2),
                         orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
            size=fm.Vector3(x=2 * half, y=2 * half, z=FLOOR_THICKNESS_M),
            color=fm.Color(r=0.25, g=0.32, b=0.4, a=1.0),
        )],
    )


def _pose(fm, pos: Sequence[float], quat_wxyz: Sequence[float]) -> Any:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return fm.Pose(position=fm.Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                   orientation=fm.Quaternion(x=x, y=y, z=z, w=w))


def heightfield_mesh(field: dict) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [R*R, 3] (heightfield frame) and triangle indices [2*(R-1)^2*3] of a trip heightfield.

    Same layout as MuJoCo's hfield (robot.py): row i along y, column j along x, over
    [-HFIELD_HALF_SIZE_M, HFIELD_HALF_SIZE_M]^2; vertex height = bump * max_height_m.
    """
    from falldata.sim.robot import HFIELD_HALF_SIZE_M, HFIELD_ROWS

    rows = HFIELD_ROWS
    bumps = np.asarray(field["bumps"], dtype=np.float64).reshape(rows, rows)
    axis = np.linspace(-HFIELD_HALF_SIZE_M, HFIELD_HALF_SIZE_M, rows)
    ys, xs = np.meshgrid(axis, axis, indexing="ij")
    points = np.stack([xs, ys, bumps * float(field["max_height_m"])], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(rows - 1), indexing="ij")
    a = (i * rows + j).ravel()
    b, c, d = a + 1, a + rows, a + rows + 1
    indices = np.stack([a, b, d, a, d, c], axis=-1).ravel()    # counter-clockwise seen from +z
    return points, indices


def trip_entity(fm, stamp, geometry: dict) -> Any:
    """SceneEntity `foot_trip` (world frame) for a foot-trip factor's realised geometry."""
    cubes, triangles = [], []
    color = fm.Color(r=0.8, g=0.5, b=0.2, a=1.0)
    for box in geometry.get("boxes") or []:
        half = box["half_size"]
        cubes.append(fm.CubePrimitive(pose=_pose(fm, box["pos"], box["quat"]),
                                      size=fm.Vector3(x=2 * half[0], y=2 * half[1], z=2 * half[2]), color=color))
    field = geometry.get("heightfield")
    if field:
        points, indices = heightfield_mesh(field)
        triangles.append(fm.TriangleListPrimitive(
            pose=_pose(fm, field["pos"], field["quat"]),
            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points],
            color=fm.Color(r=0.5, g=0.6, b=0.4, a=1.0),
            indices=[int(k) for k in indices],
        ))
    return fm.SceneEntity(
        timestamp=stamp, frame_id=WORLD_FRAME, id="foot_trip", lifetime=fm.Duration(sec=0, nsec=0),
        frame_locked=False, metadata=[fm.KeyValuePair(key="kind", value="foot_trip")],
        cubes=cubes, triangles=triangles,
    )
