"""MCAP episodes: one falldata episode as a self-describing MCAP file (Foxglove, Rerun).

`export_episode_mcap` replays the recorded `physics_state` of every step through
`mj_kinematics` of the dataset's robot model and writes (times are episode time in ns,
step k at k * 20 ms; log time = publish time = message timestamp):

    /tf              foxglove.FrameTransforms (Protobuf), one per step: world->pelvis and
                     parent body->body for every robot body (frame ids = MuJoCo body names)
    /scene           foxglove.SceneUpdate (Protobuf): the floor at t=0; the foot-trip boxes
                     (cubes) / heightfield (triangle list) at the trip's onset
    /joint_states    JSON: joint names, positions, velocities, peak actuator/limit torques,
                     PD targets, per step
    /contact_forces  JSON: per-body peak ground contact force, protected parts, impulse, per step
    /pelvis          JSON: pelvis height, roll, pitch, position and linear velocity, per step
    /events          JSON: factor onsets (with params and realised values), the impact
                     (body, geom, sim step) and the episode end, at their own times
    /episode         JSON: the episode metadata (also written as the MCAP metadata record
                     `falldata.sim.episode`), one message at t=0

The JSON channels carry a JSON Schema (`jsonschema` schema encoding). `read_episode_mcap`
validates a file (magic, chunk / data-section / summary CRCs) and decodes it back.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zlib
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from falldata.dataset.layout import TEMP_SUFFIX
from falldata.errors import FalldataError

FORMAT = "falldata.episode_mcap"
FORMAT_VERSION = 1
METADATA_NAME = "falldata.sim.episode"
WORLD_FRAME = "world"
MCAP_DIR = "mcap"
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: floor drawn in /scene: a thin square slab whose top face is z = 0
FLOOR_HALF_SIZE_M = 10.0
FLOOR_THICKNESS_M = 0.002

TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene"
TOPIC_JOINTS = "/joint_states"
TOPIC_CONTACTS = "/contact_forces"
TOPIC_PELVIS = "/pelvis"
TOPIC_EVENTS = "/events"
TOPIC_EPISODE = "/episode"

_FRAME_COLUMNS = (
    "frame_index", "physics_state", "observation.state", "observation.joint_vel",
    "observation.pelvis_roll_pitch", "privileged.root_pos", "privileged.root_lin_vel", "pd_target",
    "peak.joint_torque_nm", "peak.joint_limit_torque_nm", "peak.contact_force_n",
    "peak.protected_contact_force_n", "peak.ground_impulse_ns",
)


# -- small helpers -------------------------------------------------------------------------
def default_mcap_path(dataset_dir: Path, episode_index: int) -> Path:
    """DATASET/mcap/episode_XXXXXX.mcap (see falldata.dataset.layout)."""
    return Path(dataset_dir) / MCAP_DIR / f"episode_{episode_index:06d}.mcap"


def _ns(seconds: float) -> int:
    return int(round(float(seconds) * 1e9))


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars/arrays unpacked, non-finite floats -> None."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return str(value)


def _floats(values: np.ndarray) -> list[float | None]:
    """JSON numbers; a non-finite value (a diverged, invalid episode) becomes null."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=np.float64).ravel()]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of [..., 4] quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate [..., 3] vectors by [..., 4] unit quaternions (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


# -- JSON schemas of the non-Foxglove channels ------------------------------------------------
_TIME = {
    "type": "object", "description": "episode time",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
_STRINGS = {"type": "array", "items": {"type": "string"}}
_NUMBER = {"type": ["number", "null"]}


def _schema(title: str, description: str, properties: dict, required: Sequence[str] = ()) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
        "type": "object", "properties": properties, "required": list(required),
    }


_STEP = {"timestamp": _TIME, "time_s": {"type": "number"}, "frame_index": {"type": "integer"}}
JSON_SCHEMAS = {
    TOPIC_JOINTS: _schema(
        "falldata.JointStates", "Joint state of one 50 Hz step (policy joint order)",
        {**_STEP, "name": _STRINGS, "position": _NUMBERS | {"description": "rad"},
         "velocity": _NUMBERS | {"description": "rad/s"},
         "peak_torque_nm": _NUMBERS | {"description": "max |actuator torque| over the step's substeps, N*m"},
         "peak_limit_torque_nm": _NUMBERS | {"description": "max |joint-limit torque| over the substeps, N*m"},
         "pd_target": _NUMBERS | {"description": "PD joint target as applied, rad"}},
        ["timestamp", "name", "position", "velocity", "peak_torque_nm"],
    ),
    TOPIC_CONTACTS: _schema(
        "falldata.ContactForces", "Peak ground contact forces of one 50 Hz step",
        {**_STEP, "body": _STRINGS,
         "peak_force_n": _NUMBERS | {"description": "max |net ground contact force| per body, N"},
         "in_contact": _STRINGS | {"description": "bodies with a non-zero peak force"},
         "protected_part": _STRINGS, "protected_peak_force_n": _NUMBERS,
         "ground_impulse_ns": {"type": ["number", "null"], "description": "max |total ground force| * dt, N*s"}},
        ["timestamp", "body", "peak_force_n"],
    ),
    TOPIC_PELVIS: _schema(
        "falldata.Pelvis", "Pelvis state of one 50 Hz step (world frame)",
        {**_STEP, "height_m": _NUMBER, "roll_rad": _NUMBER, "pitch_rad": _NUMBER,
         "position_m": _NUMBERS, "lin_vel_m_s": _NUMBERS},
        ["timestamp", "height_m", "roll_rad", "pitch_rad"],
    ),
    TOPIC_EVENTS: _schema(
        "falldata.Event", "A factor onset, a non-foot contact without a fall, the fall's first non-foot contact, or the episode end",
        {"timestamp": _TIME, "time_s": {"type": "number"},
         "kind": {"type": "string", "enum": ["factor_onset", "contact", "impact", "episode_end"]},
         "factor": {"type": "string"}, "params": {"type": "object"}, "planned_onset_s": {"type": ["number", "null"]},
         "realized": {"type": ["object", "null"]}, "body": {"type": ["string", "null"]},
         "geom": {"type": ["string", "null"]}, "sim_step": {"type": ["integer", "null"]},
         "fell": {"type": "boolean"}, "valid": {"type": "boolean"}, "invalid_reason": {"type": ["string", "null"]},
         "peak_force_n": {"type": "number"}, "min_pelvis_height_m": {"type": "number"},
         "became_fall": {"type": "boolean"}, "confirmed_by": {"type": ["string", "null"]}},
        ["timestamp", "time_s", "kind"],
    ),
    TOPIC_EPISODE: _schema(
        "falldata.Episode", "Episode metadata: the dataset's episode row, factors, robot and policy",
        {"format": {"type": "string"}, "format_version": {"type": "integer"}, "episode_index": {"type": "integer"},
         "episode": {"type": "object"}, "factors": {"type": "array"}, "robot": {"type": "object"},
         "policy": {"type": "object"}, "dataset": {"type": "object"}, "topics": {"type": "object"}},
        ["format", "format_version", "episode_index", "episode", "robot"],
    ),
}


# -- scene ------------------------------------------------------------------------------------
def _floor_entity(fm, stamp) -> Any:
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


# -- export -----------------------------------------------------------------------------------
class _Source:
    """A dataset plus the rebuilt robot model, shared by the episodes exported from it."""

    def __init__(self, dataset_dir: Path):
        import mujoco

        from falldata.dataset.reader import open_dataset
        from falldata.sim.columns import PHYSICS_STATE_SPEC
        from falldata.contracts.walking import NominalPolicy
        from falldata.sim.robot import build_robot

        self.dataset = open_dataset(Path(dataset_dir))
        manifest = self.dataset.manifest
        policy, robot = manifest.get("policy"), manifest.get("robot")
        if not isinstance(policy, dict) or not isinstance(robot, dict) or "name" not in policy or "xml" not in robot:
            raise FalldataError(f"dataset {self.dataset.root}: manifest lacks the policy name or robot xml path")
        xml = Path(robot["xml"])
        if not xml.is_file() and robot.get("sha256"):
            # A dataset copied from another machine: the default G1 scene will do if its hash matches.
            from falldata.assets import default_scene_xml

            xml = default_scene_xml()
        self.robot = build_robot(NominalPolicy(policy["name"]).contract, xml)
        if robot.get("sha256") and robot["sha256"] != self.robot.model_sha256:
            raise FalldataError(
                f"dataset {self.dataset.root}: robot model {xml} is not the one it was generated with "
                f"(sha256 {self.robot.model_sha256[:12]} != {str(robot['sha256'])[:12]})"
            )
        if list(self.robot.body_names) != list(robot.get("body_names", self.robot.body_names)):
            raise FalldataError(f"dataset {self.dataset.root}: robot bodies differ from the dataset's")
        self.mujoco = mujoco
        self.state_spec = PHYSICS_STATE_SPEC
        self.data = mujoco.MjData(self.robot.model)
        model = self.robot.model
        self.parent_ids = model.body_parentid[self.robot.body_ids].copy()
        names = {int(b): n for b, n in zip(self.robot.body_ids, self.robot.body_names)}
        self.parent_names = [WORLD_FRAME if int(p) == 0 else names.get(int(p), model.body(int(p)).name)
                             for p in self.parent_ids]

    def body_poses(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World poses (xpos [T, n, 3], xquat [T, n, 4] wxyz) of all model bodies per stored state."""
        mj, model, data = self.mujoco, self.robot.model, self.data
        size = mj.mj_stateSize(model, self.state_spec)
        if states.ndim != 2 or states.shape[1] != size:
            raise FalldataError(
                f"dataset {self.dataset.root}: physics_state has {states.shape[-1]} values per step, "
                f"the robot model needs {size}"
            )
        xpos = np.empty((len(states), model.nbody, 3))
        xquat = np.empty((len(states), model.nbody, 4))
        for k, state in enumerate(states):
            mj.mj_setState(model, data, np.ascontiguousarray(state, dtype=np.float64), self.state_spec)
            mj.mj_kinematics(model, data)
            xpos[k], xquat[k] = data.xpos, data.xquat
        return xpos, xquat

    def relative_poses(self, xpos: np.ndarray, xquat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each robot body's pose in its parent body's frame (the world for the root): [T, n, 3], [T, n, 4]."""
        ids, parents = self.robot.body_ids, self.parent_ids
        parent_pos, parent_quat = xpos[:, parents], xquat[:, parents]
        inverse = _quat_conj(parent_quat)
        translation = _quat_rotate(inverse, xpos[:, ids] - parent_pos)
        rotation = _quat_mul(inverse, xquat[:, ids])
        rotation /= np.linalg.norm(rotation, axis=-1, keepdims=True)
        return translation, rotation


def _episode_metadata(source: _Source, row: dict) -> dict:
    from falldata.assets import sha256_file

    manifest = source.dataset.manifest
    robot, policy = manifest["robot"], manifest["policy"]
    xml, used = Path(robot["xml"]), Path(source.robot.xml_path)
    try:
        xml_file_sha256 = sha256_file(used)
    except OSError:
        xml_file_sha256 = None
    try:
        factors = json.loads(row.get("factors_json") or "[]")
    except json.JSONDecodeError:
        raise FalldataError(
            f"dataset {source.dataset.root}: episode {row.get('episode_index')} has corrupt factors_json"
        ) from None
    sim = manifest.get("sim", {})
    return _jsonable({
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "episode_index": row["episode_index"],
        "episode": row,
        "factors": factors,
        "robot": {
            "xml": str(xml), "sha256": robot.get("sha256"),       # as in the dataset manifest
            "xml_used": str(used), "xml_file_sha256": xml_file_sha256,   # the MJCF file replayed here
            "root_body": source.robot.body_names[0], "world_frame": WORLD_FRAME,
            "body_names": list(source.robot.body_names), "body_parents": source.parent_names,
            "joint_names": list(source.robot.joint_names),
            "protected_parts": robot.get("protected_parts"),
        },
        "policy": {"name": policy.get("name"), "sha256": policy.get("sha256")},
        "dataset": {
            "root": str(source.dataset.root.resolve()), "falldata_version": manifest.get("falldata_version"),
            "schema_version": manifest.get("schema_version"), "config_hash": manifest.get("config_hash"),
            "fps": source.dataset.info.get("fps"), "sim": sim,
        },
        "topics": {
            TOPIC_TF: "foxglove.FrameTransforms: world->root and parent->child body poses per step",
            TOPIC_SCENE: "foxglove.SceneUpdate: floor (t=0) and foot-trip geometry (at its onset)",
            TOPIC_JOINTS: "falldata.JointStates", TOPIC_CONTACTS: "falldata.ContactForces",
            TOPIC_PELVIS: "falldata.Pelvis", TOPIC_EVENTS: "falldata.Event", TOPIC_EPISODE: "falldata.Episode",
        },
        "time": "episode time in ns since the episode start (log time = publish time = message timestamp)",
        "pose_layout": "x, y, z, qw, qx, qy, qz",
    })


def _events(row: dict, factors: list[dict], end_ns: int) -> list[tuple[int, dict]]:
    events = []
    for factor in factors:
        if factor.get("onset_s") is None:
            continue
        t = _ns(factor["onset_s"])
        events.append((t, {
            "timestamp": _stamp(t), "time_s": t / 1e9, "kind": "factor_onset", "factor": factor["name"],
            "params": factor.get("params") or {}, "planned_onset_s": factor.get("planned_onset_s"),
            "realized": factor.get("realized"),
        }))
    for contact in json.loads(row.get("contact_events_json") or "[]"):
        if contact.get("became_fall"):
            continue                      # the fall's own contact is the impact event below
        t = _ns(contact["time_s"])
        events.append((t, {"timestamp": _stamp(t), "time_s": t / 1e9, "kind": "contact", **contact}))
    if row.get("impact_time_s") is not None:
        t = _ns(row["impact_time_s"])
        events.append((t, {
            "timestamp": _stamp(t), "time_s": t / 1e9, "kind": "impact", "body": row.get("impact_body"),
            "geom": row.get("impact_geom"), "sim_step": row.get("impact_sim_step"), "fell": bool(row.get("fell")),
        }))
    events.append((end_ns, {
        "timestamp": _stamp(end_ns), "time_s": end_ns / 1e9, "kind": "episode_end", "fell": bool(row.get("fell")),
        "valid": bool(row.get("valid", True)), "invalid_reason": row.get("invalid_reason"),
    }))
    return events


def _write_episode(source: _Source, episode_index: int, out_path: Path) -> Path:
    import foxglove
    import foxglove.messages
    from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
    from foxglove.mcap import MCAPWriteOptions

    from falldata.contracts.walking import CONTROL_DT_S

    fm = foxglove.messages
    dataset, robot = source.dataset, source.robot
    row = dataset.episode_row(int(episode_index))
    try:
        frames = dataset.episode_frames(int(episode_index), _FRAME_COLUMNS)
    except KeyError as exc:
        raise FalldataError(f"dataset {dataset.root}: frame table lacks column {exc}") from None
    steps = len(frames["frame_index"])
    if steps == 0:
        raise FalldataError(f"dataset {dataset.root}: episode {episode_index} has no frames")
    if row.get("length") is not None and steps != row["length"]:
        raise FalldataError(
            f"dataset {dataset.root}: episode {episode_index} has {steps} frames, its row says {row['length']}"
        )
    order = np.argsort(frames["frame_index"], kind="stable")
    frames = {name: values[order] for name, values in frames.items()}
    meta = _episode_metadata(source, row)
    factors = meta["factors"]

    xpos, xquat = source.body_poses(frames["physics_state"])
    translation, rotation = source.relative_poses(xpos, xquat)
    step_ns = int(round(CONTROL_DT_S * 1e9))
    times = frames["frame_index"].astype(np.int64) * step_ns

    out_path = Path(out_path)
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=out_path.parent, prefix=out_path.name + ".", suffix=TEMP_SUFFIX)
    except OSError as exc:
        raise FalldataError(f"cannot write {out_path}: {exc.strerror or exc}") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        ctx = foxglove.Context()
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx,
                                    writer_options=MCAPWriteOptions(profile="", compression_threads=0))
        try:
            channel_meta = {"falldata.format": FORMAT, "falldata.episode_index": str(episode_index)}
            tf = FrameTransformsChannel(TOPIC_TF, context=ctx, metadata=channel_meta)
            scene = SceneUpdateChannel(TOPIC_SCENE, context=ctx, metadata=channel_meta)
            json_channels = {
                topic: foxglove.Channel(
                    topic, context=ctx, message_encoding="json", metadata=channel_meta,
                    schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                           data=json.dumps(schema, separators=(",", ":")).encode()),
                )
                for topic, schema in JSON_SCHEMAS.items()
            }
            writer.write_metadata(METADATA_NAME, {
                "format": FORMAT, "format_version": str(FORMAT_VERSION), "episode_index": str(episode_index),
                "fell": json.dumps(bool(row.get("fell"))),
                "impact_time_s": json.dumps(meta["episode"].get("impact_time_s")),
                "impact_body": str(row.get("impact_body") or ""), "robot_xml": meta["robot"]["xml"],
                "robot_sha256": str(meta["robot"]["sha256"] or ""),
                "episode_json": json.dumps(meta, separators=(",", ":")),
            })

            # Everything goes out in time order (ties: the order appended), so chunks stay sorted.
            queue: list[tuple[int, int, Any, Any]] = []

            def put(t_ns: int, channel, message) -> None:
                queue.append((int(t_ns), len(queue), channel, message))

            put(0, json_channels[TOPIC_EPISODE], meta)
            put(0, scene, fm.SceneUpdate(entities=[_floor_entity(fm, fm.Timestamp(sec=0, nsec=0))]))
            for factor in factors:
                geometry = (factor.get("realized") or {}).get("geometry") if factor["name"] == "foot_trip" else None
                if geometry and factor.get("onset_s") is not None:
                    t = _ns(factor["onset_s"])
                    put(t, scene, fm.SceneUpdate(entities=[trip_entity(fm, fm.Timestamp(**_stamp(t)), geometry)]))
            for t, event in _events(row, factors, int(times[-1])):
                put(t, json_channels[TOPIC_EVENTS], event)

            bodies, joints = list(robot.body_names), list(robot.joint_names)
            parents = source.parent_names
            protected = list(robot.protected_names)
            for k in range(steps):
                t = int(times[k])
                stamp = fm.Timestamp(**_stamp(t))
                tr, rot = translation[k], rotation[k]
                put(t, tf, fm.FrameTransforms(transforms=[
                    fm.FrameTransform(
                        timestamp=stamp, parent_frame_id=parents[b], child_frame_id=bodies[b],
                        translation=fm.Vector3(x=float(tr[b, 0]), y=float(tr[b, 1]), z=float(tr[b, 2])),
                        rotation=fm.Quaternion(x=float(rot[b, 1]), y=float(rot[b, 2]), z=float(rot[b, 3]),
                                               w=float(rot[b, 0])),
                    )
                    for b in range(len(bodies))
                ]))
                step = {"timestamp": _stamp(t), "time_s": t / 1e9, "frame_index": int(frames["frame_index"][k])}
                put(t, json_channels[TOPIC_JOINTS], {
                    **step, "name": joints, "position": _floats(frames["observation.state"][k]),
                    "velocity": _floats(frames["observation.joint_vel"][k]),
                    "peak_torque_nm": _floats(frames["peak.joint_torque_nm"][k]),
                    "peak_limit_torque_nm": _floats(frames["peak.joint_limit_torque_nm"][k]),
                    "pd_target": _floats(frames["pd_target"][k]),
                })
                force = frames["peak.contact_force_n"][k]
                put(t, json_channels[TOPIC_CONTACTS], {
                    **step, "body": bodies, "peak_force_n": _floats(force),
                    "in_contact": [bodies[b] for b in np.flatnonzero(force > 0)],
                    "protected_part": protected,
                    "protected_peak_force_n": _floats(frames["peak.protected_contact_force_n"][k]),
                    "ground_impulse_ns": _floats(frames["peak.ground_impulse_ns"][k])[0],
                })
                roll, pitch = _floats(frames["observation.pelvis_roll_pitch"][k])
                position = _floats(frames["privileged.root_pos"][k])
                put(t, json_channels[TOPIC_PELVIS], {
                    **step, "height_m": position[2], "roll_rad": roll, "pitch_rad": pitch,
                    "position_m": position, "lin_vel_m_s": _floats(frames["privileged.root_lin_vel"][k]),
                })

            queue.sort(key=lambda item: (item[0], item[1]))
            for t_ns, _, channel, message in queue:
                channel.log(message, log_time=t_ns)
        finally:
            writer.close()
        _validate(tmp)          # never publish a file that our own reader rejects
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out_path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def export_episode_mcap(dataset_dir: Path, episode_index: int, out_path: Path | None = None) -> Path:
    """Write episode `episode_index` of `dataset_dir` to `out_path` (default DATASET/mcap/episode_XXXXXX.mcap).

    Written to a temporary name in the same folder and renamed into place, so a failure
    leaves no partial file. Raises FalldataError for a missing/invalid dataset or episode.
    """
    source = _Source(Path(dataset_dir))
    target = Path(out_path) if out_path is not None else default_mcap_path(dataset_dir, episode_index)
    return _write_episode(source, int(episode_index), target)


def export_episodes_mcap(dataset_dir: Path, episodes: int | Iterable[int],
                         out_dir: Path | None = None) -> list[Path]:
    """Export several episodes (an int N = the first N) into `out_dir` (default DATASET/mcap/)."""
    source = _Source(Path(dataset_dir))
    if isinstance(episodes, int):
        if episodes < 0:
            raise FalldataError("--mcap must be a non-negative episode count")
        available = source.dataset.episodes()["episode_index"].to_list()
        episodes = available[:episodes]
    out_dir = Path(out_dir) if out_dir is not None else Path(dataset_dir) / MCAP_DIR
    return [_write_episode(source, int(i), out_dir / f"episode_{int(i):06d}.mcap") for i in episodes]


# -- reading ----------------------------------------------------------------------------------
def _validate(path: Path) -> list:
    """All records of an MCAP file, after checking both magics and every CRC; FalldataError otherwise."""
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader

    path = Path(path)
    try:
        payload = path.read_bytes()
    except FileNotFoundError:
        raise FalldataError(f"MCAP file not found: {path}") from None
    except OSError as exc:
        raise FalldataError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not payload.startswith(MCAP_MAGIC):
        raise FalldataError(f"{path} is not an MCAP file (bad magic)")
    if len(payload) < 2 * len(MCAP_MAGIC) or not payload.endswith(MCAP_MAGIC):
        raise FalldataError(f"{path} is a truncated MCAP file (no closing magic)")
    try:
        records = list(StreamReader(io.BytesIO(payload), validate_crcs=True).records)
    except Exception as exc:   # McapError, CRCValidationError, struct.error, zstd/lz4 errors...
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise FalldataError(
            f"{path} is a corrupted or truncated MCAP file ({type(exc).__name__}{': ' + detail if detail else ''})"
        ) from None
    footer = next((r for r in reversed(records) if isinstance(r, Footer)), None)
    if footer is None:
        raise FalldataError(f"{path} is a truncated MCAP file (no footer)")
    if footer.summary_start and footer.summary_crc:
        # Footer = opcode(1) length(8) summary_start(8) summary_offset_start(8) summary_crc(4), then magic.
        end = len(payload) - len(MCAP_MAGIC) - 4
        if footer.summary_start > end or zlib.crc32(payload[footer.summary_start:end]) != footer.summary_crc:
            raise FalldataError(f"{path} is a corrupted MCAP file (summary CRC mismatch)")
    return records


def _protobuf_class(schema):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    pending = list(files.file)
    while pending:                         # add files after their dependencies
        progressed = False
        for proto in list(pending):
            try:
                pool.Add(proto)
            except TypeError:
                continue
            pending.remove(proto)
            progressed = True
        if not progressed:
            for proto in pending:
                pool.Add(proto)            # raise the real error
            break
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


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
                world[:, k, :3] = p[:, :3] + _quat_rotate(p[:, 3:], tf_poses[:, k, :3])
                q = _quat_mul(p[:, 3:], tf_poses[:, k, 3:])
                world[:, k, 3:] = q / np.linalg.norm(q, axis=-1, keepdims=True)
            else:
                continue
            done.add(k)
            remaining.remove(k)
            progressed = True
        if not progressed:
            break                          # frames not connected to the world stay NaN
    return world


def read_episode_mcap(path: Path, json_topics: bool = False) -> dict:
    """Validate an episode MCAP and decode it.

    Returns a dict with
      topics        {topic: message count}      schemas  {topic: schema name}
      metadata      {record name: {key: value}} (raw MCAP metadata records)
      episode       the episode metadata (dict, see export_episode_mcap)
      frames, parents       child / parent frame ids of the /tf transforms (message order)
      tf_times_ns   int64 [T] log times of /tf;  tf_times_s  float64 [T]
      tf_poses      float64 [T, n_frames, 7] parent-relative x, y, z, qw, qx, qy, qz as stored
      world_poses   float64 [T, n_frames, 7] the same chained to the world frame
      events        [(log_time_ns, event dict)] from /events
      scene         [(log_time_ns, SceneUpdate as a dict)] from /scene (protobuf field names)
      messages      {topic: [(log_time_ns, dict)]} for every JSON topic (only if json_topics)
    Raises FalldataError (one line) for a non-MCAP, truncated or corrupted file.
    """
    from mcap.records import Channel, Message, Metadata, Schema

    path = Path(path)
    records = _validate(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict] = {}
    counts: dict[str, int] = {}
    tf_messages: list[tuple[int, bytes]] = []
    scene_messages: list[tuple[int, bytes]] = []
    decoded: dict[str, list] = {}
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise FalldataError(f"{path} is a corrupted MCAP file (message on unknown channel {record.channel_id})")
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == TOPIC_TF:
                tf_messages.append((record.log_time, record.data))
            elif channel.topic == TOPIC_SCENE:
                scene_messages.append((record.log_time, record.data))
            elif channel.message_encoding == "json" and (json_topics or channel.topic in (TOPIC_EVENTS, TOPIC_EPISODE)):
                try:
                    decoded.setdefault(channel.topic, []).append((record.log_time, json.loads(record.data)))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise FalldataError(f"{path}: a {channel.topic} message is not valid JSON") from None
    topic_schemas = {c.topic: (schemas[c.schema_id].name if c.schema_id in schemas else "") for c in channels.values()}
    for channel in channels.values():
        counts.setdefault(channel.topic, 0)

    episode = None
    if METADATA_NAME in metadata and "episode_json" in metadata[METADATA_NAME]:
        try:
            episode = json.loads(metadata[METADATA_NAME]["episode_json"])
        except json.JSONDecodeError:
            raise FalldataError(f"{path}: metadata record {METADATA_NAME} holds invalid JSON") from None
    elif decoded.get(TOPIC_EPISODE):
        episode = decoded[TOPIC_EPISODE][0][1]

    frames: list[str] = []
    parents: list[str] = []
    poses = np.zeros((0, 0, 7))
    if tf_messages:
        tf_channel = next(c for c in channels.values() if c.topic == TOPIC_TF)
        schema = schemas.get(tf_channel.schema_id)
        if schema is None or schema.encoding != "protobuf" or schema.name != "foxglove.FrameTransforms":
            raise FalldataError(f"{path}: {TOPIC_TF} is not foxglove.FrameTransforms in Protobuf")
        try:
            message_class = _protobuf_class(schema)
        except Exception as exc:
            raise FalldataError(f"{path}: unusable {TOPIC_TF} schema ({str(exc).splitlines()[0]})") from None
        tf_messages.sort(key=lambda item: item[0])
        rows = []
        for _, data in tf_messages:
            try:
                message = message_class.FromString(data)
            except Exception:
                raise FalldataError(f"{path}: a {TOPIC_TF} message does not decode") from None
            if not frames:
                frames = [t.child_frame_id for t in message.transforms]
                parents = [t.parent_frame_id for t in message.transforms]
            elif [t.child_frame_id for t in message.transforms] != frames:
                raise FalldataError(f"{path}: {TOPIC_TF} messages do not all carry the same frames")
            rows.append([(t.translation.x, t.translation.y, t.translation.z,
                          t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z) for t in message.transforms])
        poses = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(frames), 7)
    times = np.asarray(sorted(t for t, _ in tf_messages), dtype=np.int64)
    scene = []
    if scene_messages:
        from google.protobuf.json_format import MessageToDict

        scene_channel = next(c for c in channels.values() if c.topic == TOPIC_SCENE)
        schema = schemas.get(scene_channel.schema_id)
        if schema is None or schema.encoding != "protobuf" or schema.name != "foxglove.SceneUpdate":
            raise FalldataError(f"{path}: {TOPIC_SCENE} is not foxglove.SceneUpdate in Protobuf")
        scene_class = _protobuf_class(schema)
        for t, data in sorted(scene_messages, key=lambda item: item[0]):
            try:
                message = scene_class.FromString(data)
            except Exception:
                raise FalldataError(f"{path}: a {TOPIC_SCENE} message does not decode") from None
            scene.append((t, MessageToDict(message, preserving_proto_field_name=True,
                                           always_print_fields_with_no_presence=True)))
    result = {
        "path": path,
        "topics": counts,
        "schemas": topic_schemas,
        "metadata": metadata,
        "episode": episode,
        "frames": frames,
        "parents": parents,
        "tf_times_ns": times,
        "tf_times_s": times / 1e9,
        "tf_poses": poses,
        "world_poses": compose_world_poses(poses, frames, parents) if frames else poses.copy(),
        "events": decoded.get(TOPIC_EVENTS, []),
        "scene": scene,
    }
    if json_topics:
        result["messages"] = decoded
    return result
