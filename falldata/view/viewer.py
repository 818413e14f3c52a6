"""`falldata view`: one episode in the Rerun viewer, from an episode MCAP or a dataset's shards.

`view_episode` reads the episode (falldata.mcap.export's MCAP, or DATASET + episode id),
poses the robot model's visual meshes over sim time and logs, on the timelines `sim_time`
(episode time) and `step` (frame_index):

    world                              ViewCoordinates: right-handed, z up (static)
    world/scene/floor                  Boxes3D, top face at z = 0, around the robot's path (static)
    world/scene/foot_trip/{boxes,terrain}  the trip's boxes (Boxes3D) / heightfield (Mesh3D), from its onset
    world/robot/<body>                 Transform3D: the body's world pose, every step
    world/robot/<body>/<geom>          Mesh3D (or a primitive) of each visual geom, body frame (static)
    world/impact                       Points3D at the impact body, from the impact instant
    plots/pelvis/{height_m,roll_rad,pitch_rad}
    plots/contact_force_n/<body>       peak ground contact force, bodies that ever touch the ground
    plots/joint_torque/fraction_of_limit   peak |torque| / limit, one series per joint (+ the limit, 1)
    plots/joint_torque_nm/<joint>      peak |torque| and the joint's torque limit, N*m
    plots/events/<factor>, .../impact  markers at y = 0 at each factor onset and at the impact
    plots/prediction/label             label band: 0 safe, 0.5 ambiguous, 1 falling (post-impact: none)
    plots/prediction/fall_prob         the predictor's P(falling) (with `predictor`)
    events                             TextLog: onsets, label band changes, impact, episode end

Every time series and every body's transforms go out in one `send_columns` call per
entity and meshes are logged once (static), so logging costs ~150 calls whatever the
episode length (a 10 s episode logs in ~0.05 s; encoding the 1.2M mesh vertices is most
of the ~0.1 s flush). The meshes are read from the model's binary STL files with numpy and
placed with a mesh-less compile of the MJCF (milliseconds), because MuJoCo's own mesh
compilation of the G1 takes ~0.8 s; models whose visual meshes are not binary STL files
go through the full MuJoCo compile (`model.mesh_vert` / `mesh_face`).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import mujoco
import numpy as np

from falldata.errors import FalldataError

TIMELINE = "sim_time"
STEP_TIMELINE = "step"
VISUAL_GROUP = 2                    # MuJoCo convention (Menagerie): group 2 = visual, 3 = collision
DEFAULT_VIEWER_PORT = 9876
FLOOR_RGBA = (0.25, 0.32, 0.4, 1.0)          # the colours of mcap_export's /scene
TRIP_BOX_RGBA = (0.8, 0.5, 0.2, 1.0)
TRIP_FIELD_RGBA = (0.5, 0.6, 0.4, 1.0)
IMPACT_RGBA = (0.9, 0.1, 0.1, 1.0)
LABEL_LEVEL = {0: 0.0, 1: 0.5, 2: 1.0}       # safe, ambiguous, falling on the [0, 1] P(falling) axis
LABEL_TEXT = {0: "safe", 1: "ambiguous", 2: "falling", -1: "excluded"}
FLOOR_MARGIN_M = 2.0                          # floor drawn around the robot's path
EYE_OFFSET_M = np.array([2.2, -2.2, 1.2])     # initial camera, from the pelvis's mean position
_STL_RECORD = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


# -- the episode, whatever its source ------------------------------------------------------------
@dataclass
class EpisodeData:
    """One episode as arrays, per 50 Hz step (index k = frame_index order)."""

    source: Path
    kind: str                               # "mcap" or "dataset"
    episode_index: int
    fps: float
    frame_index: np.ndarray                 # [T] int64
    body_names: list[str]
    joint_names: list[str]
    pelvis_height_m: np.ndarray             # [T]
    roll_rad: np.ndarray                    # [T]
    pitch_rad: np.ndarray                   # [T]
    contact_force_n: np.ndarray             # [T, n_bodies]
    joint_torque_nm: np.ndarray             # [T, n_joints] peak |actuator torque|
    factors: list[dict]
    row: dict                               # the dataset's episode row (fell, valid, impact_*, length...)
    robot_xml: Path
    robot_sha256: str | None
    torque_limit_nm: np.ndarray | None      # [n_joints], from the dataset manifest when known
    world_poses: np.ndarray | None = None   # [T, n_bodies, 7] x y z qw qx qy qz (MCAP)
    physics_state: np.ndarray | None = None  # [T, state] (dataset: poses are replayed from it)
    columns: dict[str, np.ndarray] = field(default_factory=dict)   # raw dataset columns at hand
    dataset: Any = None                     # the episode's Dataset, where it can be opened
    dataset_hint: str | None = None         # where an MCAP's dataset was (for error messages)

    @property
    def times_s(self) -> np.ndarray:
        return self.frame_index / self.fps

    @property
    def steps(self) -> int:
        return len(self.frame_index)


def _sorted_by_frame(frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    order = np.argsort(frames["frame_index"], kind="stable")
    return {name: values[order] for name, values in frames.items()}


_DATASET_COLUMNS = (
    "frame_index", "physics_state", "observation.pelvis_roll_pitch", "privileged.root_pos",
    "peak.contact_force_n", "peak.joint_torque_nm",
)


def _load_dataset(root: Path, episode: int | None) -> EpisodeData:
    from falldata.dataset.reader import open_dataset

    if episode is None:
        raise FalldataError(f"{root} is a dataset: pass the episode to view (--episode ID)")
    dataset = open_dataset(root)
    row = dataset.episode_row(int(episode))
    try:
        frames = dataset.episode_frames(int(episode), _DATASET_COLUMNS)
    except KeyError as exc:
        raise FalldataError(f"dataset {root}: frame table lacks column {exc}") from None
    if len(frames["frame_index"]) == 0:
        raise FalldataError(f"dataset {root}: episode {episode} has no frames")
    frames = _sorted_by_frame(frames)
    robot = dataset.manifest.get("robot") or {}
    if "xml" not in robot or "body_names" not in robot or "joint_names" not in robot:
        raise FalldataError(f"dataset {root}: manifest lacks the robot xml, body or joint names")
    try:
        factors = json.loads(row.get("factors_json") or "[]")
    except json.JSONDecodeError:
        raise FalldataError(f"dataset {root}: episode {episode} has corrupt factors_json") from None
    limits = robot.get("torque_limit_nm")
    root_pos = frames["privileged.root_pos"].astype(np.float64)
    roll_pitch = frames["observation.pelvis_roll_pitch"].astype(np.float64)
    return EpisodeData(
        source=root, kind="dataset", episode_index=int(episode), fps=_fps(dataset.manifest, dataset.info),
        frame_index=frames["frame_index"].astype(np.int64),
        body_names=list(robot["body_names"]), joint_names=list(robot["joint_names"]),
        pelvis_height_m=root_pos[:, 2], roll_rad=roll_pitch[:, 0], pitch_rad=roll_pitch[:, 1],
        contact_force_n=frames["peak.contact_force_n"].astype(np.float64),
        joint_torque_nm=frames["peak.joint_torque_nm"].astype(np.float64),
        factors=factors, row=row, robot_xml=Path(robot["xml"]), robot_sha256=robot.get("sha256"),
        torque_limit_nm=np.asarray(limits, dtype=np.float64) if limits is not None else None,
        physics_state=frames["physics_state"],
        columns={"observation.pelvis_roll_pitch": frames["observation.pelvis_roll_pitch"]},
        dataset=dataset,
    )


def _fps(manifest: dict, info: dict) -> float:
    fps = (manifest.get("sim") or {}).get("fps") or info.get("fps")
    if not fps:
        raise FalldataError("the dataset records no fps")
    return float(fps)


def _episode_dataset(meta: dict):
    """The dataset an MCAP was exported from, if it is still there and unchanged; else None."""
    from falldata.dataset.reader import open_dataset

    recorded = meta.get("dataset") or {}
    root = recorded.get("root")
    if not root or not Path(root).is_dir():
        return None
    try:
        dataset = open_dataset(Path(root))
    except FalldataError:
        return None
    if dataset.manifest.get("config_hash") != recorded.get("config_hash"):
        return None
    return dataset


def _messages(decoded: dict, topic: str, steps: int, path: Path) -> list[dict]:
    items = sorted(decoded["messages"].get(topic, []), key=lambda item: item[0])
    if len(items) != steps:
        raise FalldataError(f"{path}: {topic} has {len(items)} messages for {steps} /tf steps")
    return [message for _, message in items]


def _numbers(rows: list) -> np.ndarray:
    """JSON number lists (null = a non-finite value) as float64."""
    return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=np.float64)


def _load_mcap(path: Path, episode: int | None) -> EpisodeData:
    from falldata.mcap.export import FORMAT, TOPIC_CONTACTS, TOPIC_JOINTS, TOPIC_PELVIS, read_episode_mcap

    decoded = read_episode_mcap(path, json_topics=True)
    meta = decoded["episode"]
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise FalldataError(f"{path} is an MCAP file but not a falldata episode (no episode metadata)")
    if episode is not None and int(meta["episode_index"]) != int(episode):
        raise FalldataError(f"{path} holds episode {meta['episode_index']}, not episode {episode}")
    steps = len(decoded["tf_times_ns"])
    if steps == 0:
        raise FalldataError(f"{path}: the episode has no /tf steps")
    robot = meta.get("robot") or {}
    bodies = list(decoded["frames"])
    if robot.get("body_names") and list(robot["body_names"]) != bodies:
        raise FalldataError(f"{path}: /tf frames differ from the episode's robot bodies")
    # The recorded model, else the one the export replayed (e.g. its default-scene fallback).
    candidates = [Path(p) for p in (robot.get("xml"), robot.get("xml_used")) if p]
    if not candidates:
        raise FalldataError(f"{path}: the episode metadata names no robot model")
    robot_xml = next((p for p in candidates if p.is_file()), candidates[0])
    pelvis = _messages(decoded, TOPIC_PELVIS, steps, path)
    joints = _messages(decoded, TOPIC_JOINTS, steps, path)
    contacts = _messages(decoded, TOPIC_CONTACTS, steps, path)
    try:
        frame_index = np.array([m["frame_index"] for m in pelvis], dtype=np.int64)
        roll_pitch = _numbers([[m["roll_rad"], m["pitch_rad"]] for m in pelvis])
        height = _numbers([[m["height_m"]] for m in pelvis])[:, 0]
        positions = _numbers([m["position"] for m in joints])
        velocities = _numbers([m["velocity"] for m in joints])
        torques = _numbers([m["peak_torque_nm"] for m in joints])
        forces = _numbers([m["peak_force_n"] for m in contacts])
        joint_names = list(joints[0]["name"])
    except (KeyError, TypeError, ValueError) as exc:       # ragged or missing fields
        raise FalldataError(f"{path}: malformed episode messages ({type(exc).__name__}: {exc})") from None
    if forces.shape[1] != len(bodies) or torques.shape[1] != len(joint_names):
        raise FalldataError(f"{path}: contact/torque messages do not match the robot's bodies and joints")
    fps = (meta.get("dataset") or {}).get("fps")
    if not fps:
        fps = 1.0 / (np.median(np.diff(decoded["tf_times_s"])) if steps > 1 else 0.02)
    return EpisodeData(
        source=path, kind="mcap", episode_index=int(meta["episode_index"]), fps=float(fps),
        frame_index=frame_index, body_names=bodies, joint_names=joint_names,
        pelvis_height_m=height, roll_rad=roll_pitch[:, 0], pitch_rad=roll_pitch[:, 1],
        contact_force_n=forces, joint_torque_nm=torques,
        factors=list(meta.get("factors") or []), row=dict(meta.get("episode") or {}),
        robot_xml=robot_xml, robot_sha256=robot.get("sha256"),
        torque_limit_nm=None, world_poses=decoded["world_poses"],
        # The dataset columns the MCAP carries (for the predictor's features).
        columns={"observation.pelvis_roll_pitch": roll_pitch, "observation.state": positions,
                 "observation.joint_vel": velocities},
        dataset=_episode_dataset(meta), dataset_hint=(meta.get("dataset") or {}).get("root"),
    )


def load_episode(source: Path, episode: int | None = None) -> EpisodeData:
    """An episode MCAP file, or episode `episode` of the dataset folder `source`."""
    source = Path(source)
    if source.is_dir():
        return _load_dataset(source, episode)
    if not source.exists():
        raise FalldataError(f"not found: {source} (expected an episode .mcap file or a dataset folder)")
    return _load_mcap(source, episode)


# -- the robot's visual geometry -----------------------------------------------------------------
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


def _rotation(quat_wxyz) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat_wxyz, dtype=np.float64))
    return matrix.reshape(3, 3)


def _rotate(quat_wxyz, v: np.ndarray) -> np.ndarray:
    """Rotate vectors [..., 3] by a unit quaternion (w, x, y, z).

    Spelled out per column: numpy's matmul with a 3-wide inner dimension runs ~5x slower
    (and np.cross ~10x), which is most of the mesh loading time on 1.2M G1 vertices.
    """
    v = np.asarray(v)
    r = _rotation(quat_wxyz).astype(v.dtype if v.dtype == np.float32 else np.float64)
    return v[..., 0:1] * r[:, 0] + v[..., 1:2] * r[:, 1] + v[..., 2:3] * r[:, 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of [n, 3] arrays (np.cross's axis shuffling costs more than the products)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=-1)


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (bincount: np.add.at is ~10x slower on 200k vertices)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    face = _cross(b - a, c - a)
    normals = np.stack([np.bincount(triangles.ravel(), weights=np.repeat(face[:, k], 3), minlength=len(vertices))
                        for k in range(3)], axis=-1)
    length = np.linalg.norm(normals, axis=-1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def _read_binary_stl(path: Path) -> np.ndarray | None:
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
    triangles = _read_binary_stl(path)
    if triangles is None:
        return None
    points = triangles.reshape(-1, 3)
    refquat = np.asarray(mesh.refquat, dtype=np.float64)
    if np.any(mesh.refpos) or np.any(refquat != [1, 0, 0, 0]):
        # MuJoCo: vertices relative to refpos, rotated by refquat's conjugate, then scaled.
        conj = refquat / np.linalg.norm(refquat) * [1, -1, -1, -1]
        points = _rotate(conj, points - np.asarray(mesh.refpos, dtype=np.float32)).astype(np.float32)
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
            vertices = _rotate(model.geom_quat[gid], points) + model.geom_pos[gid].astype(np.float32)
            face = _cross(vertices[1::3] - vertices[0::3], vertices[2::3] - vertices[0::3])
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
        vertices = (_rotate(model.geom_quat[gid], local) + model.geom_pos[gid].astype(np.float32)).astype(np.float32)
        triangles = model.mesh_face[fstart:fstart + fcount].astype(np.uint32)
        geoms.append(VisualGeom(body=body, name=name, kind="mesh", rgba=_geom_rgba(model, gid), vertices=vertices,
                                triangles=triangles, normals=_vertex_normals(vertices.astype(np.float64), triangles)))
    return RobotView(model=model, xml_path=xml, geoms=geoms, mesh_source="mujoco")


def _resolve_robot_xml(xml: Path, sha256: str | None) -> Path:
    if xml.is_file():
        # Not re-hashed: that costs a full mesh compile; body names and the state size
        # (checked by the callers) catch a different robot.
        return xml
    if sha256:
        # An episode recorded on another machine: the default G1 scene will do if it is the same model.
        from falldata.assets import default_scene_xml
        from falldata.sim.robot import _model_hash

        try:
            default = default_scene_xml()
        except FalldataError:
            default = None
        if default is not None and default.is_file():
            try:
                same = _model_hash(mujoco.MjModel.from_xml_path(str(default))) == sha256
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


def _torque_limits(episode: EpisodeData, model: mujoco.MjModel) -> np.ndarray:
    if episode.torque_limit_nm is not None and len(episode.torque_limit_nm) == len(episode.joint_names):
        return episode.torque_limit_nm
    limits = []
    for joint in episode.joint_names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        limits.append(float(model.jnt_actfrcrange[jid, 1]) if jid >= 0 and model.jnt_actfrclimited[jid] else np.nan)
    return np.asarray(limits)


# -- labels and predictor ------------------------------------------------------------------------
def episode_labels(episode: EpisodeData, name: str = "default") -> tuple[np.ndarray, str]:
    """Per-step labels (0 safe, 1 ambiguous, 2 falling, -1 excluded) and where they came from.

    The dataset's label set `name` when there is one; for `default` without a label set,
    the default band (safe t <= max(2T/3, onset), ambiguous <= T - 0.1 s, falling to the
    impact T) is computed from the episode's impact and onset times, as `falldata label` would.
    """
    from falldata.labels import (DEFAULT_T1, DEFAULT_T2, available_label_sets, episode_status, frame_labels,
                                 open_labels, parse_boundary)

    dataset = episode.dataset
    if dataset is not None and (name != "default" or name in available_label_sets(dataset.root)):
        labels = open_labels(dataset, name).of_episode().get(episode.episode_index)
        if labels is None or len(labels) != episode.steps:
            raise FalldataError(f"label set {name!r} has no labels for episode {episode.episode_index}; relabel")
        return np.asarray(labels)[np.asarray(episode.frame_index)], f"label set {name!r}"
    if name != "default":
        raise FalldataError(f"label set {name!r} needs the episode's dataset, which is not available "
                            f"(the episode was exported from {episode.dataset_hint or 'an unknown dataset'})")
    row = episode.row
    status = episode_status(bool(row.get("valid", True)), bool(row.get("fell")))
    impact = row.get("impact_time_s") if status == "fall" else None
    if status == "fall" and impact is None:
        raise FalldataError(f"episode {episode.episode_index} fell but has no impact time")
    length = int(episode.frame_index.max()) + 1
    labels = frame_labels(length, episode.fps, status, impact, parse_boundary(DEFAULT_T1), parse_boundary(DEFAULT_T2),
                          onset_s=row.get("onset_s"))
    return labels[episode.frame_index], f"default band (t1 {DEFAULT_T1}, t2 {DEFAULT_T2}) computed, no label set"


def _predictor_features(episode: EpisodeData, sources: list[dict]) -> np.ndarray:
    needed = sorted({s["column"] for s in sources})
    columns = dict(episode.columns)
    missing = [c for c in needed if c not in columns]
    if missing:
        if episode.dataset is None:
            raise FalldataError(f"the predictor needs {', '.join(missing)}, which {episode.source} does not carry "
                                f"and its dataset is not available")
        try:
            frames = _sorted_by_frame(episode.dataset.episode_frames(episode.episode_index, ["frame_index", *missing]))
        except KeyError as exc:
            raise FalldataError(f"dataset {episode.dataset.root}: frame table lacks column {exc}") from None
        columns.update({c: frames[c] for c in missing})
    out = np.empty((episode.steps, len(sources)), dtype=np.float32)
    for k, s in enumerate(sources):
        values = np.asarray(columns[s["column"]], dtype=np.float64)
        values = values[:, int(s.get("element", 0))] if values.ndim == 2 else values
        out[:, k] = values + float(s.get("offset", 0.0))
    return out


def predict_fall_probability(run_dir: Path, episode: EpisodeData) -> np.ndarray:
    """Stream RUN_DIR/predictor.onnx over the episode, one step at a time from a zero state: P(falling) [T]."""
    run_dir = Path(run_dir)
    config_path, onnx_path = run_dir / "config.json", run_dir / "predictor.onnx"
    if not config_path.is_file() or not onnx_path.is_file():
        raise FalldataError(f"{run_dir} is not a predictor run (needs config.json and predictor.onnx)")
    try:
        config = json.loads(config_path.read_text())
        sources = list(config["feature_sources"])
        names = list(config["feature_names"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        raise FalldataError(f"{config_path} is not a predictor config ({type(exc).__name__}: {exc})") from None
    if [s.get("name") for s in sources] != names or not all("column" in s for s in sources):
        raise FalldataError(f"{config_path}: feature_sources do not match feature_names")
    try:
        import onnxruntime as ort
    except ImportError:
        raise FalldataError("--predictor needs onnxruntime (pip install onnxruntime)") from None
    try:
        session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise FalldataError(f"{onnx_path} does not load ({str(exc).splitlines()[0]})") from None
    inputs = {i.name: i.shape for i in session.get_inputs()}
    outputs = [o.name for o in session.get_outputs()]
    if set(inputs) != {"features", "hidden"} or not {"fall_prob", "hidden_out"} <= set(outputs):
        raise FalldataError(f"{onnx_path}: expected inputs features, hidden and outputs fall_prob, hidden_out")
    if inputs["features"][-1] != len(names):
        raise FalldataError(f"{onnx_path} takes {inputs['features'][-1]} features, its config lists {len(names)}")
    state = config.get("state_size") or inputs["hidden"][-1]
    if not isinstance(state, int):
        raise FalldataError(f"{config_path}: no state_size and the ONNX hidden size is symbolic")
    features = _predictor_features(episode, sources)
    hidden = np.zeros((1, 1, state), dtype=np.float32)       # zero state at the episode start
    prob = np.empty(episode.steps, dtype=np.float64)
    for k in range(episode.steps):                            # recurrent: one step at a time
        p, hidden = session.run(["fall_prob", "hidden_out"], {"features": features[k:k + 1], "hidden": hidden})
        prob[k] = float(np.asarray(p).ravel()[0])
    return prob


# -- output --------------------------------------------------------------------------------------
def _grpc_url(connect: str) -> str:
    return connect if "://" in connect else f"rerun+http://{connect}/proxy"


def _check_listening(url: str) -> None:
    """Fail now, in one line, rather than with the gRPC sink's background retries."""
    parsed = urlparse(url.replace("rerun+", "", 1))
    host, port = parsed.hostname or "127.0.0.1", parsed.port or DEFAULT_VIEWER_PORT
    try:
        with socket.create_connection((host, port), timeout=1.0):
            pass
    except OSError:
        raise FalldataError(f"no Rerun viewer listening at {url} (start one with `rerun`, or use --save)") from None


def _spawn(rec, blueprint) -> None:
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise FalldataError("no display to open the Rerun viewer on: use --save out.rrd or --connect URL")
    old_path = os.environ.get("PATH", "")
    venv_bin = str(Path(sys.executable).parent)
    if shutil.which("rerun") is None and (Path(venv_bin) / "rerun").exists():
        os.environ["PATH"] = venv_bin + os.pathsep + old_path   # `falldata` run without activating its venv
    try:
        rec.spawn(default_blueprint=blueprint)
    except Exception as exc:
        raise FalldataError(f"cannot start the Rerun viewer ({str(exc).splitlines()[0]})") from None
    finally:
        os.environ["PATH"] = old_path


def _open_sinks(rec, file_path: Path | None, url: str | None, spawn: bool, blueprint):
    """Route the recording: a file and/or a viewer at `url`, else a spawned viewer, else memory."""
    import rerun as rr

    if file_path is not None:
        rec.set_sinks(rr.FileSink(str(file_path)), *([rr.GrpcSink(url)] if url else []), default_blueprint=blueprint)
    elif url:
        rec.connect_grpc(url, default_blueprint=blueprint)
    elif spawn:
        _spawn(rec, blueprint)
    else:
        return rec.memory_recording()       # nowhere to send it: only build (and time) the recording
    return None


# -- logging -------------------------------------------------------------------------------------
def _rgba8(rgba) -> np.ndarray:
    return np.clip(np.round(np.asarray(rgba, dtype=np.float64) * 255), 0, 255).astype(np.uint8)


class _Logger:
    """A RecordingStream plus the time columns of the episode; remembers the entities it logs."""

    def __init__(self, rec, times_s: np.ndarray, steps: np.ndarray):
        import rerun as rr

        self.rr, self.rec = rr, rec
        self.times_s, self.steps = times_s, steps
        self.entities: set[str] = set()
        self.calls = 0

    def indexes(self, mask: np.ndarray | None = None) -> list:
        t, s = (self.times_s, self.steps) if mask is None else (self.times_s[mask], self.steps[mask])
        return [self.rr.TimeColumn(TIMELINE, duration=t), self.rr.TimeColumn(STEP_TIMELINE, sequence=s)]

    def static(self, path: str, *archetypes) -> None:
        self.rec.log(path, *archetypes, static=True)
        self.entities.add(path)
        self.calls += 1

    def at(self, path: str, time_s: float, *archetypes) -> None:
        """One row at `time_s` (for the few one-off rows: obstacles, markers, the impact)."""
        step = int(self.steps[int(np.argmin(np.abs(self.times_s - time_s)))]) if len(self.steps) else 0
        self.rec.set_time(TIMELINE, duration=float(time_s))
        self.rec.set_time(STEP_TIMELINE, sequence=step)
        self.rec.log(path, *archetypes)
        self.rec.reset_time()
        self.entities.add(path)
        self.calls += 1

    def columns(self, path: str, columns, mask: np.ndarray | None = None) -> None:
        self.rec.send_columns(path, indexes=self.indexes(mask), columns=columns)
        self.entities.add(path)
        self.calls += 1

    def series(self, path: str, values: np.ndarray, names: list[str], colors=None, mask=None) -> None:
        """A time series (values [T] or [T, k]); non-finite rows left out."""
        rr = self.rr
        values = np.asarray(values, dtype=np.float64)
        finite = np.isfinite(values) if values.ndim == 1 else np.isfinite(values).all(axis=1)
        keep = finite if mask is None else finite & mask
        if not keep.any():
            return
        self.static(path, rr.SeriesLines(names=names, colors=None if colors is None else [_rgba8(c) for c in colors]))
        self.columns(path, rr.Scalars.columns(scalars=values[keep]), mask=keep)


def _log_robot(log: _Logger, robot: RobotView, body_names: list[str], poses: np.ndarray) -> None:
    rr = log.rr
    for geom in robot.geoms:
        path = f"world/robot/{geom.body}/{geom.name}"
        color = _rgba8(geom.rgba)
        if geom.kind == "mesh":
            log.static(path, rr.Mesh3D(vertex_positions=geom.vertices, triangle_indices=geom.triangles,
                                       vertex_normals=geom.normals, albedo_factor=color))
            continue
        size, pos, quat = geom.size, geom.pos, geom.quat_wxyz
        xyzw = [quat[1], quat[2], quat[3], quat[0]]
        if geom.kind == "box":
            shape = rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=[xyzw], colors=[color], fill_mode="solid")
        elif geom.kind in ("sphere", "ellipsoid"):
            radii = [size[0]] * 3 if geom.kind == "sphere" else size
            shape = rr.Ellipsoids3D(half_sizes=[radii], centers=[pos], quaternions=[xyzw], colors=[color],
                                    fill_mode="solid")
        elif geom.kind == "capsule":          # Rerun's capsule runs from its origin along +z
            shape = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                                  translations=[pos - _rotate(quat, np.array([0.0, 0.0, size[1]]))],
                                  quaternions=[xyzw])
        else:
            shape = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos], quaternions=[xyzw],
                                   colors=[color], fill_mode="solid")
        log.static(path, shape)
    for b, body in enumerate(body_names):
        pose = poses[:, b]
        finite = np.isfinite(pose).all(axis=1)            # a diverged (invalid) episode may hold NaNs
        if not finite.any():
            continue
        pose = pose[finite]
        log.columns(f"world/robot/{body}", rr.Transform3D.columns(
            translation=pose[:, :3], quaternion=pose[:, [4, 5, 6, 3]]), mask=finite)


def _log_scene(log: _Logger, factors: list[dict], floor_center: np.ndarray, floor_half_m: float) -> None:
    from falldata.mcap.export import FLOOR_THICKNESS_M, heightfield_mesh

    rr = log.rr
    log.static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
    log.static("world/scene/floor", rr.Boxes3D(
        centers=[[floor_center[0], floor_center[1], -FLOOR_THICKNESS_M / 2]],
        half_sizes=[[floor_half_m, floor_half_m, FLOOR_THICKNESS_M / 2]],
        colors=[_rgba8(FLOOR_RGBA)], fill_mode="solid"))
    for factor in factors:
        geometry = (factor.get("realized") or {}).get("geometry") if factor.get("name") == "foot_trip" else None
        if not geometry or factor.get("onset_s") is None:
            continue
        onset = float(factor["onset_s"])          # the obstacles appear at the trip's onset, as in the sim
        boxes = geometry.get("boxes") or []
        if boxes:
            log.at("world/scene/foot_trip/boxes", onset, rr.Boxes3D(
                centers=[b["pos"] for b in boxes], half_sizes=[b["half_size"] for b in boxes],
                quaternions=[[b["quat"][1], b["quat"][2], b["quat"][3], b["quat"][0]] for b in boxes],
                colors=[_rgba8(TRIP_BOX_RGBA)] * len(boxes), fill_mode="solid"))
        field_ = geometry.get("heightfield")
        if field_:
            points, indices = heightfield_mesh(field_)
            world = np.asarray(field_["pos"], dtype=np.float64) + _rotate(np.asarray(field_["quat"]), points)
            triangles = indices.reshape(-1, 3).astype(np.uint32)
            log.at("world/scene/foot_trip/terrain", onset, rr.Mesh3D(
                vertex_positions=world.astype(np.float32), triangle_indices=triangles,
                vertex_normals=_vertex_normals(world, triangles), albedo_factor=_rgba8(TRIP_FIELD_RGBA)))


def _log_plots(log: _Logger, episode: EpisodeData, limits: np.ndarray) -> None:
    rr = log.rr
    log.series("plots/pelvis/height_m", episode.pelvis_height_m, ["pelvis height (m)"])
    log.series("plots/pelvis/roll_rad", episode.roll_rad, ["roll (rad)"])
    log.series("plots/pelvis/pitch_rad", episode.pitch_rad, ["pitch (rad)"])
    force = episode.contact_force_n
    for b, body in enumerate(episode.body_names):
        if np.nanmax(force[:, b], initial=0.0) > 0:       # bodies never on the ground would be flat noise
            log.series(f"plots/contact_force_n/{body}", force[:, b], [body])
    torque = episode.joint_torque_nm
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = torque / np.where(limits > 0, limits, np.nan)
    usable = np.isfinite(limits) & (limits > 0)
    if usable.any():
        joints = [j for j, ok in zip(episode.joint_names, usable) if ok]
        log.series("plots/joint_torque/fraction_of_limit", np.nan_to_num(fraction[:, usable]), joints)
        ends = np.zeros(len(log.times_s), dtype=bool)
        ends[[0, -1]] = True
        log.series("plots/joint_torque/limit", np.ones(len(log.times_s)), ["limit"], colors=[(0.5, 0.5, 0.5, 1)],
                   mask=ends)
    for j, joint in enumerate(episode.joint_names):
        both = np.stack([torque[:, j], np.full(len(torque), limits[j])], axis=1)
        if not np.isfinite(limits[j]):
            both = both[:, :1]
        log.series(f"plots/joint_torque_nm/{joint}", both, [f"{joint} |torque|", f"{joint} limit"][:both.shape[1]])
    # Markers at y = 0 in every time series view: Rerun plots have no vertical rules.
    for factor in episode.factors:
        if factor.get("onset_s") is not None:
            log.static(f"plots/events/{factor['name']}", rr.SeriesPoints(
                names=[f"onset: {factor['name']}"], markers=["diamond"], marker_sizes=[6.0]))
            log.at(f"plots/events/{factor['name']}", float(factor["onset_s"]), rr.Scalars(0.0))
    stumbles = [e for e in contact_events(episode.row) if not e.get("became_fall")]
    if stumbles:
        log.static("plots/events/contact", rr.SeriesPoints(names=["contact, no fall"], markers=["circle"],
                                                           marker_sizes=[6.0]))
        for event in stumbles:
            log.at("plots/events/contact", float(event["time_s"]), rr.Scalars(0.0))
    impact = episode.row.get("impact_time_s")
    if impact is not None:
        log.static("plots/events/impact", rr.SeriesPoints(names=[f"impact: {episode.row.get('impact_body')}"],
                                                          markers=["cross"], marker_sizes=[9.0],
                                                          colors=[_rgba8(IMPACT_RGBA)]))
        log.at("plots/events/impact", float(impact), rr.Scalars(0.0))


def contact_events(row: dict) -> list[dict]:
    """The episode's recorded non-foot contacts (falldata.sim.falls), [] for datasets without them."""
    raw = row.get("contact_events_json")
    return json.loads(raw) if raw else []


def _log_impact(log: _Logger, episode: EpisodeData, poses: np.ndarray) -> None:
    impact, body = episode.row.get("impact_time_s"), episode.row.get("impact_body")
    if impact is None:
        return
    k = int(np.argmin(np.abs(episode.times_s - float(impact))))
    position = poses[k, episode.body_names.index(body), :3] if body in episode.body_names else poses[k, 0, :3]
    log.at("world/impact", float(impact), log.rr.Points3D(
        [position], radii=[0.05], colors=[_rgba8(IMPACT_RGBA)], labels=[f"impact: {body} at {float(impact):.3f} s"]))


def _log_events(log: _Logger, episode: EpisodeData, labels: np.ndarray | None) -> None:
    rr = log.rr
    rows: list[tuple[float, str, str]] = []
    for factor in episode.factors:
        if factor.get("onset_s") is not None:
            params = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                               for k, v in (factor.get("params") or {}).items() if not isinstance(v, (list, dict)))
            rows.append((float(factor["onset_s"]), "INFO", f"onset: {factor['name']} ({params})"))
    if labels is not None and len(labels):
        changes = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
        for k in changes:
            rows.append((float(log.times_s[k]), "DEBUG", f"label: {LABEL_TEXT.get(int(labels[k]), labels[k])}"))
    row = episode.row
    for event in contact_events(row):
        if not event.get("became_fall"):
            rows.append((float(event["time_s"]), "INFO",
                         f"contact, no fall: {event['body']} (geom {event.get('geom')}), peak "
                         f"{event.get('peak_force_n', 0):.0f} N, lowest pelvis {event.get('min_pelvis_height_m', 0):.2f} m"))
    if row.get("impact_time_s") is not None:
        rows.append((float(row["impact_time_s"]), "WARN",
                     f"impact: {row.get('impact_body')} (geom {row.get('impact_geom')}) hits the ground"))
    if not row.get("valid", True):
        end = f"invalid: {row.get('invalid_reason')}"
    else:
        end = "fell" if row.get("fell") else (
            "recovered after a non-foot contact" if row.get("outcome") == "recovered_contact" else "recovered")
    rows.append((float(log.times_s[-1]), "INFO", f"episode end ({end})"))
    rows.sort(key=lambda r: r[0])
    times = np.array([r[0] for r in rows])
    steps = np.array([int(log.steps[int(np.argmin(np.abs(log.times_s - t)))]) for t in times])
    log.rec.send_columns("events", indexes=[rr.TimeColumn(TIMELINE, duration=times),
                                            rr.TimeColumn(STEP_TIMELINE, sequence=steps)],
                         columns=rr.TextLog.columns(text=[r[2] for r in rows], level=[r[1] for r in rows]))
    log.entities.add("events")
    log.calls += 1


def _log_prediction(log: _Logger, labels: np.ndarray | None, prob: np.ndarray | None) -> None:
    if labels is not None:
        level = np.array([LABEL_LEVEL.get(int(v), np.nan) for v in labels])   # excluded steps: no point
        log.series("plots/prediction/label", level, ["label (0 safe, 0.5 ambiguous, 1 falling)"],
                   colors=[(0.35, 0.35, 0.35, 1.0)])
    if prob is not None:
        log.series("plots/prediction/fall_prob", prob, ["P(falling)"], colors=[IMPACT_RGBA])


def scene_extent(poses: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (x, y) and half size of the floor drawn: the robot's path plus a margin.

    mcap_export's 20 m floor would make Rerun frame the camera on the floor, with the
    robot a speck in its middle.
    """
    root = poses[:, 0, :2]
    root = root[np.isfinite(root).all(axis=1)]
    if not len(root):
        return np.zeros(2), FLOOR_MARGIN_M
    low, high = root.min(axis=0), root.max(axis=0)
    return (low + high) / 2, float(max(high - low) / 2 + FLOOR_MARGIN_M)


def build_blueprint(has_prediction: bool = False, look_at: np.ndarray | None = None):
    """3D view (robot, scene, impact) and event log on the left; time series on the right."""
    import rerun.blueprint as rrb

    def plot(name: str, contents: list[str], legend: bool = False, **kwargs):
        return rrb.TimeSeriesView(name=name, contents=[*contents, "/plots/events/**"],
                                  plot_legend=rrb.PlotLegend("LeftTop", visible=legend), **kwargs)

    target = np.zeros(3) if look_at is None else np.asarray(look_at, dtype=np.float64)
    eye = rrb.EyeControls3D(position=target + EYE_OFFSET_M, look_target=target, tracking_entity="/world/robot/pelvis")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="G1", origin="/world", eye_controls=eye),
                rrb.TextLogView(name="Events", origin="/events"),
                row_shares=[5, 1],
            ),
            rrb.Vertical(
                plot("Pelvis height (m)", ["/plots/pelvis/height_m"]),
                plot("Pelvis roll / pitch (rad)", ["/plots/pelvis/roll_rad", "/plots/pelvis/pitch_rad"], legend=True),
                plot("Ground contact force (N)", ["/plots/contact_force_n/**"]),
                rrb.Tabs(
                    plot("Joint torque / limit", ["/plots/joint_torque/**"],
                         axis_y=rrb.ScalarAxis(range=(0.0, 1.05))),
                    plot("Joint torque (N·m)", ["/plots/joint_torque_nm/**"]),
                ),
                plot("Label band" + (" & P(falling)" if has_prediction else ""), ["/plots/prediction/**"],
                     legend=True, axis_y=rrb.ScalarAxis(range=(-0.05, 1.05))),
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE),
    )


# -- entry point ---------------------------------------------------------------------------------
def view_episode(source: Path, episode: int | None = None, save: Path | None = None, connect: str | None = None,
                 predictor: Path | None = None, labels: str = "default", spawn: bool = True) -> dict:
    """Log one episode to Rerun: `source` an episode MCAP, or a dataset folder with `episode`.

    Output: `save` writes an .rrd file (written to a temporary name and renamed, so a
    failure leaves none); `connect` streams to a running viewer (URL, or host:port);
    neither: `spawn` starts a viewer (else the recording is only built, e.g. to time it).
    `predictor` is a predictor run folder (config.json + predictor.onnx) whose P(falling)
    is plotted; `labels` names the label set of the band. Returns what was logged and the
    time each phase took (seconds).
    """
    import rerun as rr

    started = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = now - since
        return now

    url = _grpc_url(connect) if connect else None
    if url:
        _check_listening(url)
    save = Path(save) if save is not None else None
    if save is not None and not save.parent.is_dir():
        raise FalldataError(f"cannot write {save}: folder {save.parent} does not exist")
    t = time.perf_counter()
    data = load_episode(Path(source), episode)
    t = lap("read_s", t)
    robot = load_robot_view(data.robot_xml, data.body_names, data.robot_sha256)
    t = lap("robot_model_s", t)
    poses = data.world_poses if data.world_poses is not None else replay_world_poses(
        robot.model, data.physics_state, data.body_names)
    limits = _torque_limits(data, robot.model)
    t = lap("poses_s", t)
    band, label_source = episode_labels(data, labels)
    t = lap("labels_s", t)
    prob = predict_fall_probability(Path(predictor), data) if predictor is not None else None
    t = lap("predictor_s", t)

    floor_center, floor_half_m = scene_extent(poses)
    blueprint = build_blueprint(prob is not None, look_at=np.r_[floor_center, 0.5])
    rec = rr.RecordingStream("falldata", recording_id=f"episode_{data.episode_index:06d}_{uuid.uuid4().hex[:8]}")
    tmp: Path | None = None
    try:
        if save is not None:
            fd, name = tempfile.mkstemp(dir=save.parent, prefix=save.name + ".", suffix=".tmp")
            os.close(fd)
            tmp = Path(name)
        memory = _open_sinks(rec, tmp, url, spawn, blueprint)
        rec.send_recording_name(f"episode {data.episode_index} ({data.source.name})")
        t = lap("connect_s", t)

        log = _Logger(rec, data.times_s, data.frame_index)
        _log_scene(log, data.factors, floor_center, floor_half_m)
        _log_robot(log, robot, data.body_names, poses)
        _log_impact(log, data, poses)
        _log_plots(log, data, limits)
        _log_prediction(log, band, prob)
        _log_events(log, data, band)
        t = lap("log_s", t)
        rec.flush()                           # encodes and writes / sends everything
        if memory is not None:
            memory.drain_as_bytes()
        rec.disconnect()                      # closes the file (footer) / the gRPC stream
        t = lap("flush_s", t)
        if tmp is not None:
            os.replace(tmp, save)
            tmp = None
    except OSError as exc:
        raise FalldataError(f"cannot write {save}: {exc.strerror or exc}") from None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    timings["total_s"] = time.perf_counter() - started
    return {
        "source": str(data.source), "kind": data.kind, "episode_index": data.episode_index,
        "steps": data.steps, "duration_s": float(data.times_s[-1]) if data.steps else 0.0,
        "time_points": int(len(np.unique(data.frame_index))),
        "entities": sorted(log.entities), "log_calls": log.calls,
        "bodies": len(data.body_names), "meshes": sum(g.kind == "mesh" for g in robot.geoms),
        "mesh_vertices": int(sum(len(g.vertices) for g in robot.geoms if g.vertices is not None)),
        "mesh_source": robot.mesh_source, "robot_xml": str(robot.xml_path),
        "labels": label_source, "fell": bool(data.row.get("fell")), "impact_time_s": data.row.get("impact_time_s"),
        "fall_prob": None if prob is None else {"max": float(np.max(prob)), "mean": float(np.mean(prob))},
        "save": str(save) if save is not None else None, "connect": url,
        "spawned": bool(spawn and save is None and not url),
        "timings_s": timings,
    }
