"""The episode the viewer shows, as arrays per 50 Hz step, from an episode MCAP or a dataset's shards.

`load_episode` reads either source into one `EpisodeData`: a dataset episode carries its
`physics_state` (the robot's poses are replayed from it, falldata.view.meshes); an MCAP
episode (falldata.mcap) carries the world poses of its /tf and finds its dataset again,
when it is still there and unchanged, for what the file lacks (label sets, predictor
columns: `episode_columns`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from falldata.errors import FalldataError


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
    from falldata.resimulate import episode_frames

    if episode is None:
        raise FalldataError(f"{root} is a dataset: pass the episode to view (--episode ID)")
    dataset = open_dataset(root)
    row = dataset.episode_row(int(episode))
    try:
        # A lean recording has no physics_state: the episode is re-simulated for it (~1 s).
        frames = episode_frames(dataset, int(episode), _DATASET_COLUMNS)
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
    from falldata.mcap.read import read_episode_mcap
    from falldata.mcap.schema import FORMAT, TOPIC_CONTACTS, TOPIC_JOINTS, TOPIC_PELVIS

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


def episode_columns(episode: EpisodeData, names: list[str], needed_by: str) -> dict[str, np.ndarray]:
    """Dataset columns {name: [T, ...]} in step order: those the episode carries, the rest from its dataset.

    `needed_by` names the consumer in the error when neither has them ("the predictor").
    """
    columns = dict(episode.columns)
    missing = [c for c in names if c not in columns]
    if missing:
        if episode.dataset is None:
            raise FalldataError(f"{needed_by} needs {', '.join(missing)}, which {episode.source} does not carry "
                                f"and its dataset is not available")
        try:
            frames = _sorted_by_frame(episode.dataset.episode_frames(episode.episode_index, ["frame_index", *missing]))
        except KeyError as exc:
            raise FalldataError(f"dataset {episode.dataset.root}: frame table lacks column {exc}") from None
        columns.update({c: frames[c] for c in missing})
    return {c: columns[c] for c in names}


def contact_events(row: dict) -> list[dict]:
    """The episode's recorded non-foot contacts (falldata.sim.falls), [] for datasets without them."""
    raw = row.get("contact_events_json")
    return json.loads(raw) if raw else []
