"""Writing MCAP episodes: one falldata episode as a self-describing MCAP file (Foxglove, Rerun).

`export_episode_mcap` (one episode) and `export_episodes_mcap` (several, one robot model
shared) replay the recorded `physics_state` of every step through `mj_kinematics` of the
dataset's robot model and write the topics of falldata.mcap.schema: /tf (parent-relative
body poses, falldata.mcap.poses), /scene (falldata.mcap.scene), the JSON channels per step,
the events at their own times and the episode metadata. Each file is written to a
temporary name, checked with falldata.mcap.read's validator and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from falldata.dataset.layout import TEMP_SUFFIX
from falldata.errors import FalldataError
from falldata.mcap.poses import quat_conj, quat_mul, quat_rotate
from falldata.mcap.read import validate_mcap as _validate
from falldata.mcap.scene import floor_entity, trip_entity
from falldata.mcap.schema import (
    FORMAT, FORMAT_VERSION, JSON_SCHEMAS, MCAP_DIR, METADATA_NAME, TOPIC_CONTACTS, TOPIC_EPISODE, TOPIC_EVENTS,
    TOPIC_JOINTS, TOPIC_PELVIS, TOPIC_SCENE, TOPIC_TF, WORLD_FRAME, default_mcap_path,
)

_FRAME_COLUMNS = (
    "frame_index", "physics_state", "observation.state", "observation.joint_vel",
    "observation.pelvis_roll_pitch", "privileged.root_pos", "privileged.root_lin_vel", "pd_target",
    "peak.joint_torque_nm", "peak.joint_limit_torque_nm", "peak.contact_force_n",
    "peak.protected_contact_force_n", "peak.ground_impulse_ns",
)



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
        self.resimulator = None
        self.state_spec = PHYSICS_STATE_SPEC
        self.data = mujoco.MjData(self.robot.model)
        model = self.robot.model
        self.parent_ids = model.body_parentid[self.robot.body_ids].copy()
        names = {int(b): n for b, n in zip(self.robot.body_ids, self.robot.body_names)}
        self.parent_names = [WORLD_FRAME if int(p) == 0 else names.get(int(p), model.body(int(p)).name)
                             for p in self.parent_ids]

    def episode_frames(self, episode_index: int) -> dict[str, np.ndarray]:
        """The episode's _FRAME_COLUMNS; a lean recording's missing ones are re-simulated (falldata.resimulate)."""
        from falldata.resimulate import Resimulator, episode_frames

        if not set(_FRAME_COLUMNS) <= self.dataset.stored_columns and self.resimulator is None:
            self.resimulator = Resimulator(self.dataset)
        return episode_frames(self.dataset, episode_index, _FRAME_COLUMNS, self.resimulator)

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
        inverse = quat_conj(parent_quat)
        translation = quat_rotate(inverse, xpos[:, ids] - parent_pos)
        rotation = quat_mul(inverse, xquat[:, ids])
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
        frames = source.episode_frames(int(episode_index))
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
            put(0, scene, fm.SceneUpdate(entities=[floor_entity(fm, fm.Timestamp(sec=0, nsec=0))]))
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
