"""Quaternion algebra and pose chaining of the /tf transforms (x, y, z, qw, qx, qy, qz).

The writer (falldata.mcap.export) stores each body's pose in its parent body's frame; the
reader (falldata.mcap.read) chains them back into world poses with `compose_world_poses`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from falldata.mcap.schema import WORLD_FRAME


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of [..., 4] quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate [..., 3] vectors by [..., 4] unit quaternions (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def compose_world_poses(tf_poses: np.ndarray, frames: Sequence[str], parents: Sequence[str],
                        world_frame: str = WORLD_FRAME) -> np.ndarray:
    """Chain parent-relative poses [T, n, 7] (x, y, z, qw, qx, qy, qz) into world poses."""
    world = np.full_like(tf_poses, np.nan)
    index = {name: k for k, name in enumerate(frames)}
    done: set[int] = set()
    remaining = list(range(len(frames)))
    while remaining:
        progressed = False
        for k in list(remaining):
            parent = parents[k]
            if parent == world_frame:
                world[:, k] = tf_poses[:, k]
            elif parent in index and index[parent] in done:
                p = world[:, index[parent]]
                world[:, k, :3] = p[:, :3] + quat_rotate(p[:, 3:], tf_poses[:, k, :3])
                q = quat_mul(p[:, 3:], tf_poses[:, k, 3:])
                world[:, k, 3:] = q / np.linalg.norm(q, axis=-1, keepdims=True)
            else:
                continue
            done.add(k)
            remaining.remove(k)
            progressed = True
        if not progressed:
            break                          # frames not connected to the world stay NaN
    return world
