"""The robot as the viewer draws it: visual geoms (meshes and primitives, body frames) and a model
for kinematics, from the episode's MJCF; world poses replayed from `physics_state`; torque limits.

The meshes are read from the model's binary STL files with numpy and placed with a
mesh-less compile of the MJCF (milliseconds), because MuJoCo's own mesh compilation of the
G1 takes ~0.8 s; models whose visual meshes are not binary STL files go through the full
MuJoCo compile (`model.mesh_vert` / `mesh_face`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from falldata.errors import FalldataError
from falldata.view.episode import EpisodeData
from falldata.view.geometry import cross, read_binary_stl, rotate, vertex_normals

VISUAL_GROUP = 2                    # MuJoCo convention (Menagerie): group 2 = visual, 3 = collision


@dataclass
class VisualGeom:
    body: str
    name: str
    kind: str                               # "mesh", "box", "sphere", "ellipsoid", "capsule", "cylinder"
    rgba: np.ndarray                        # [4] float 0..1
    vertices: np.ndarray | None = None      # mesh: [n, 3] float32, body frame
    triangles: np.ndarray | None = None     # mesh: [m, 3] uint32, or None = triangle soup
    normals: np.ndarray | None = None       # mesh: [n, 3] float32
    size: np.ndarray | None = None          # primitive: MuJoCo geom_size
    pos: np.ndarray | None = None           # primitive: pose in the body frame
    quat_wxyz: np.ndarray | None = None


@dataclass
class RobotView:
    model: mujoco.MjModel                   # for kinematics; visual meshes may be placeholders in it
    xml_path: Path
    geoms: list[VisualGeom]
    mesh_source: str                        # "stl" (numpy) or "mujoco" (compiled meshes)


def _geom_rgba(model: mujoco.MjModel, gid: int) -> np.ndarray:
    matid = int(model.geom_matid[gid])
    return np.array(model.mat_rgba[matid] if matid >= 0 else model.geom_rgba[gid], dtype=np.float64)


_PRIMITIVES = {
    int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid", int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
}


def _visual_geom_ids(model: mujoco.MjModel, body_ids: set[int]) -> list[int]:
    """The visual (group 2) geoms of the robot bodies; every geom of them in models without a visual group."""
    on_robot = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in body_ids]
    visual = [g for g in on_robot if int(model.geom_group[g]) == VISUAL_GROUP]
    return visual or on_robot


def _entity_name(base: str, body: str, gid: int, used: set[str]) -> str:
    """A geom's entity name under its body: its name (or mesh name), made unique per body."""
    base = (base or f"geom_{gid}").replace("/", "_")
    name, k = base, 1
    while f"{body}/{name}" in used:
        name, k = f"{base}_{k}", k + 1
    used.add(f"{body}/{name}")
    return name


def _primitive(model, gid: int, body: str, name: str) -> VisualGeom | None:
    kind = _PRIMITIVES.get(int(model.geom_type[gid]))
    if kind is None:
        return None                          # planes, heightfields, SDFs: not part of a robot's look
    return VisualGeom(body=body, name=name, kind=kind, rgba=_geom_rgba(model, gid), size=model.geom_size[gid].copy(),
                      pos=model.geom_pos[gid].copy(), quat_wxyz=model.geom_quat[gid].copy())


def _stl_points(path: Path, mesh) -> np.ndarray | None:
    """Triangle-soup vertices [3m, 3] of a binary STL mesh asset, in the frame MuJoCo gives the mesh."""
    triangles = read_binary_stl(path)
    if triangles is None:
        return None
    points = triangles.reshape(-1, 3)
    refquat = np.asarray(mesh.refquat, dtype=np.float64)
    if np.any(mesh.refpos) or np.any(refquat != [1, 0, 0, 0]):
        # MuJoCo: vertices relative to refpos, rotated by refquat's conjugate, then scaled.
        conj = refquat / np.linalg.norm(refquat) * [1, -1, -1, -1]
        points = rotate(conj, points - np.asarray(mesh.refpos, dtype=np.float32)).astype(np.float32)
    return points * np.asarray(mesh.scale, dtype=np.float32)


def _stl_robot(xml: Path, spec: mujoco.MjSpec, body_names: list[str]) -> RobotView | None:
    """Fast path: visual meshes from their binary STL files, placed by a mesh-less compile.

    Every mesh geom becomes a tiny sphere at the same (uncompiled) frame, so MuJoCo still
    resolves defaults, frames and alternative orientations, and the STL vertices (refpos,
    refquat and scale applied as MuJoCo does) are in exactly that frame. None if any
    visual mesh is not a binary STL file (or the stripped model does not compile).
    """
    meshdir = Path(spec.meshdir or "")
    meshdir = meshdir if meshdir.is_absolute() else xml.parent / meshdir
    meshes = {m.name: m for m in spec.meshes}
    robot_bodies = set(body_names)
    on_robot = [g for g in spec.geoms if g.parent.name in robot_bodies]
    visual_only = any(g.group == VISUAL_GROUP for g in on_robot)       # the rule of _visual_geom_ids
    points_of: dict[str, np.ndarray] = {}                              # per mesh: geoms may share one
    placeholders: dict[str, tuple[np.ndarray, str]] = {}
    for k, geom in enumerate(spec.geoms):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        name = f"__falldata_view_{k}"
        if geom.parent.name in robot_bodies and (geom.group == VISUAL_GROUP or not visual_only):
            mesh = meshes.get(geom.meshname)
            if mesh is None or not mesh.file:
                return None
            if mesh.name not in points_of:
                points = _stl_points(meshdir / mesh.file, mesh)
                if points is None:
                    return None
                points_of[mesh.name] = points
            placeholders[name] = (points_of[mesh.name], geom.name or geom.meshname)
        geom.name = name
        geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
        geom.size = [0.001, 0.0, 0.0]
        geom.meshname = ""
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    try:
        model = spec.compile()
    except Exception:
        return None                          # the full compile reports what is wrong
    body_ids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in body_names}
    geoms, used = [], set()
    for gid in _visual_geom_ids(model, body_ids):
        gname = model.geom(gid).name
        body = model.body(int(model.geom_bodyid[gid])).name
        if gname in placeholders:
            points, label = placeholders[gname]
            vertices = rotate(model.geom_quat[gid], points) + model.geom_pos[gid].astype(np.float32)
            face = cross(vertices[1::3] - vertices[0::3], vertices[2::3] - vertices[0::3])
            face /= np.maximum(np.linalg.norm(face, axis=-1, keepdims=True), 1e-12)
            geoms.append(VisualGeom(body=body, name=_entity_name(label, body, gid, used), kind="mesh",
                                    rgba=_geom_rgba(model, gid), vertices=vertices,
                                    normals=np.repeat(face, 3, axis=0).astype(np.float32)))
        elif not gname.startswith("__falldata_view_"):           # (a placeholder is never a primitive)
            geom = _primitive(model, gid, body, _entity_name(gname, body, gid, used))
            if geom is not None:
                geoms.append(geom)
    return RobotView(model=model, xml_path=xml, geoms=geoms, mesh_source="stl")


def _mujoco_robot(xml: Path, spec: mujoco.MjSpec, body_names: list[str]) -> RobotView:
    """General path: the compiled model's meshes (any format MuJoCo reads)."""
    try:
        model = spec.compile()
    except Exception as exc:
        raise FalldataError(f"robot model {xml} does not compile: {str(exc).splitlines()[0]}") from None
    body_ids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in body_names}
    geoms, used = [], set()
    for gid in _visual_geom_ids(model, body_ids):
        body = model.body(int(model.geom_bodyid[gid])).name
        is_mesh = int(model.geom_type[gid]) == int(mujoco.mjtGeom.mjGEOM_MESH)
        base = model.geom(gid).name or (model.mesh(int(model.geom_dataid[gid])).name if is_mesh else "")
        name = _entity_name(base, body, gid, used)
        if not is_mesh:
            geom = _primitive(model, gid, body, name)
            if geom is not None:
                geoms.append(geom)
            continue
        mesh = int(model.geom_dataid[gid])
        start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        fstart, fcount = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
        local = model.mesh_vert[start:start + count]
        vertices = (rotate(model.geom_quat[gid], local) + model.geom_pos[gid].astype(np.float32)).astype(np.float32)
        triangles = model.mesh_face[fstart:fstart + fcount].astype(np.uint32)
        geoms.append(VisualGeom(body=body, name=name, kind="mesh", rgba=_geom_rgba(model, gid), vertices=vertices,
                                triangles=triangles, normals=vertex_normals(vertices.astype(np.float64), triangles)))
    return RobotView(model=model, xml_path=xml, geoms=geoms, mesh_source="mujoco")


def _resolve_robot_xml(xml: Path, sha256: str | None) -> Path:
    if xml.is_file():
        # Not re-hashed: that costs a full mesh compile; body names and the state size
        # (checked by the callers) catch a different robot.
        return xml
    if sha256:
        # An episode recorded on another machine: the default G1 scene will do if it is the same model.
        from falldata.assets import default_scene_xml
        from falldata.sim.robot import model_hash

        try:
            default = default_scene_xml()
        except FalldataError:
            default = None
        if default is not None and default.is_file():
            try:
                same = model_hash(mujoco.MjModel.from_xml_path(str(default))) == sha256
            except Exception:
                same = False
            if same:
                return default
    detail = " (and the default G1 scene is another model)" if sha256 else ""
    raise FalldataError(f"robot model not found: {xml}{detail}")


def load_robot_view(xml: Path, body_names: list[str], sha256: str | None = None) -> RobotView:
    """The robot's visual geoms (body frames) and a model for kinematics, from its MJCF."""
    xml = _resolve_robot_xml(Path(xml), sha256)
    try:
        spec = mujoco.MjSpec.from_file(str(xml))
    except Exception as exc:
        raise FalldataError(f"robot model {xml} is not valid MJCF: {str(exc).splitlines()[0]}") from None
    names = {b.name for b in spec.bodies}
    missing = [b for b in body_names if b not in names]
    if missing:
        raise FalldataError(f"robot model {xml} lacks the episode's bodies ({', '.join(missing[:3])}...)")
    view = _stl_robot(xml, spec.copy(), body_names) if hasattr(spec, "copy") else None
    return view or _mujoco_robot(xml, spec, body_names)


def replay_world_poses(model: mujoco.MjModel, states: np.ndarray, body_names: list[str]) -> np.ndarray:
    """World poses [T, n, 7] (x y z qw qx qy qz) of `body_names` from recorded `physics_state` rows."""
    from falldata.sim.columns import PHYSICS_STATE_SPEC

    size = mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC)
    if states.ndim != 2 or states.shape[1] != size:
        raise FalldataError(f"physics_state has {states.shape[-1]} values per step, the robot model needs {size}")
    # The state's components are stored in mjtState bit order: time first, then qpos.
    start = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    qpos = states[:, start:start + model.nq]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in body_names]
    data = mujoco.MjData(model)
    out = np.empty((len(states), len(ids), 7))
    for k, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        out[k, :, :3] = data.xpos[ids]
        out[k, :, 3:] = data.xquat[ids]
    return out


def torque_limits(episode: EpisodeData, model: mujoco.MjModel) -> np.ndarray:
    if episode.torque_limit_nm is not None and len(episode.torque_limit_nm) == len(episode.joint_names):
        return episode.torque_limit_nm
    limits = []
    for joint in episode.joint_names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        limits.append(float(model.jnt_actfrcrange[jid, 1]) if jid >= 0 and model.jnt_actfrclimited[jid] else np.nan)
    return np.asarray(limits)
