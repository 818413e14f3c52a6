"""What an episode MCAP holds: format name, topics, the JSON Schemas of its JSON channels, file layout.

Shared by the writer (falldata.mcap.export), the reader (falldata.mcap.read) and the
viewer. The topics (times are episode time in ns, step k at k * 20 ms; log time =
publish time = message timestamp):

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

The JSON channels carry the JSON Schemas below (`jsonschema` schema encoding).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

FORMAT = "falldata.episode_mcap"
FORMAT_VERSION = 1
METADATA_NAME = "falldata.sim.episode"
WORLD_FRAME = "world"
MCAP_DIR = "mcap"
MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene"
TOPIC_JOINTS = "/joint_states"
TOPIC_CONTACTS = "/contact_forces"
TOPIC_PELVIS = "/pelvis"
TOPIC_EVENTS = "/events"
TOPIC_EPISODE = "/episode"


def default_mcap_path(dataset_dir: Path, episode_index: int) -> Path:
    """DATASET/mcap/episode_XXXXXX.mcap (see falldata.dataset.layout)."""
    return Path(dataset_dir) / MCAP_DIR / f"episode_{episode_index:06d}.mcap"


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
