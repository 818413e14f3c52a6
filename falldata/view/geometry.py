"""Small numpy geometry for the robot's meshes: quaternion rotation, cross products, vertex
normals and a binary STL reader (kept fast on the G1's 1.2M vertices).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

_STL_RECORD = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def rotation(quat_wxyz) -> np.ndarray:
    """The 3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat_wxyz, dtype=np.float64))
    return matrix.reshape(3, 3)


def rotate(quat_wxyz, v: np.ndarray) -> np.ndarray:
    """Rotate vectors [..., 3] by a unit quaternion (w, x, y, z).

    Spelled out per column: numpy's matmul with a 3-wide inner dimension runs ~5x slower
    (and np.cross ~10x), which is most of the mesh loading time on 1.2M G1 vertices.
    """
    v = np.asarray(v)
    r = rotation(quat_wxyz).astype(v.dtype if v.dtype == np.float32 else np.float64)
    return v[..., 0:1] * r[:, 0] + v[..., 1:2] * r[:, 1] + v[..., 2:3] * r[:, 2]


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of [n, 3] arrays (np.cross's axis shuffling costs more than the products)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=-1)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (bincount: np.add.at is ~10x slower on 200k vertices)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    face = cross(b - a, c - a)
    normals = np.stack([np.bincount(triangles.ravel(), weights=np.repeat(face[:, k], 3), minlength=len(vertices))
                        for k in range(3)], axis=-1)
    length = np.linalg.norm(normals, axis=-1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def read_binary_stl(path: Path) -> np.ndarray | None:
    """Triangles [m, 3, 3] of a binary STL file; None for anything else (ASCII STL, other formats)."""
    if path.suffix.lower() != ".stl" or not path.is_file():
        return None
    payload = path.read_bytes()
    if len(payload) < 84:
        return None
    count = int.from_bytes(payload[80:84], "little")
    if len(payload) != 84 + _STL_RECORD.itemsize * count:
        return None
    return np.frombuffer(payload, dtype=_STL_RECORD, count=count, offset=84)["vertices"]
