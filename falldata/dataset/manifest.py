"""The dataset's JSON manifests: meta/info.json (LeRobot v3), meta/falldata.json, meta/stats.json."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pyarrow as pa

from falldata import SCHEMA_VERSION, __version__
from falldata.sim.config import GenerateConfig
from falldata.dataset.layout import CHUNK_SIZE, CODEBASE_VERSION, DATA_PATH, TASK, parquet_bytes, shard_files
from falldata.dataset.storage import Storage
from falldata.sim.factors import FACTOR_NAMES
from falldata.sim.columns import INDEX_FEATURES, Feature
from falldata.contracts.walking import CONTROL_DT_S, PolicyContract
from falldata.sim.robot import SIM_DT_S, SUBSTEPS, RobotModel

FPS = int(round(1.0 / CONTROL_DT_S))


def totals(shards: list[dict]) -> dict[str, int]:
    keys = ("episodes", "frames", "falls", "recovered_contact", "invalid")
    return {key: sum(s.get(key, 0) for s in shards) for key in keys}


def info_json(features: dict[str, Feature], shards: list[dict], record: str = "full") -> dict:
    """LeRobot v3 meta/info.json; `recording_profile` (falldata's key) names the columns' profile."""
    count = totals(shards)
    feats = {name: {"dtype": f.dtype, "shape": list(f.shape), "names": None} for name, f in INDEX_FEATURES.items()}
    for name, f in features.items():
        feats[name] = {"dtype": f.dtype, "shape": list(f.shape), "names": list(f.names) if f.names else None,
                       "unit": f.unit, "description": f.description}
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "unitree_g1_29dof",
        "total_episodes": count["episodes"],
        "total_frames": count["frames"],
        "total_tasks": 1,
        "chunks_size": CHUNK_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": FPS,
        "splits": {"train": f"0:{count['episodes']}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
        "recording_profile": record,
    }


def falldata_json(config: GenerateConfig, policy: PolicyContract, robot: RobotModel, shards, features) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "falldata_version": __version__,
        "config_hash": config.config_hash(),
        "config": config.to_json(),
        "policy": {
            "name": config.policy, "sha256": policy.sha256, "training_noise": policy.training_noise,
            "dof_names": list(policy.dof_names), "kp": policy.kp.tolist(), "kd": policy.kd.tolist(),
            "default_joint_pos": policy.default_joint_pos.tolist(), "action_scale": policy.action_scale,
            "command_ranges": {k: list(v) for k, v in policy.command_ranges.items()},
        },
        "robot": {
            "xml": str(robot.xml_path), "sha256": robot.model_sha256,
            "joint_names": list(robot.joint_names), "body_names": list(robot.body_names),
            "protected_parts": {p: [robot.geom_names[g] for g in ids] for p, ids in robot.protected_geom_ids.items()},
            "torque_limit_nm": robot.torque_limit.tolist(), "joint_range_rad": robot.joint_range.tolist(),
            "body_mass_kg": robot.body_mass.tolist(),
            "dof_armature": robot.model.dof_armature[robot.dof_adr].tolist(),
            "dof_frictionloss": robot.model.dof_frictionloss[robot.dof_adr].tolist(),
        },
        "outcomes": {
            "fall": "a non-foot contact with the world confirmed by a loss of support within the window "
                    "(falldata.sim.falls); impact_time_s = that contact",
            "recovered_contact": "non-foot contacts (contact_events_json), none followed by a fall",
            "recovered": "no non-foot contact", "invalid": "simulation diverged (invalid_reason)",
            "confirmation": config.to_json()["fall"],
        },
        "sim": {"sim_dt_s": SIM_DT_S, "substeps": SUBSTEPS, "control_dt_s": CONTROL_DT_S, "fps": FPS,
                "mujoco_version": mujoco.__version__},
        "factor_names": list(FACTOR_NAMES),
        "units": {name: f.unit for name, f in features.items()},
        "totals": totals(shards),
        "shards": shards,
    }


def physics_build_problem(manifest: dict) -> str | None:
    """Why this MuJoCo cannot add to or re-simulate a dataset's episodes, or None.

    The same seed and config give the same trajectories only on the same MuJoCo build: another
    release changes contacts and solver details, so resuming would mix physics and re-simulated
    episodes would not match their recorded frames. Manifests written before the version was
    recorded (no `sim.mujoco_version`) are taken as they are.
    """
    recorded = manifest.get("sim", {}).get("mujoco_version")
    if recorded is None or recorded == mujoco.__version__:
        return None
    return (f"its episodes were simulated on MuJoCo {recorded} and this is MuJoCo {mujoco.__version__}, "
            f"which gives other trajectories for the same seed; install mujoco=={recorded} or use a new directory")


def shard_problem(storage: Storage, entry: dict, stats_keys: set[str] | None = None) -> tuple[str, str] | None:
    """The first thing wrong with a recorded shard's files, as (relative path, what), or None.

    The data and episode files are hashed against the manifest's sha256 ("missing" or
    "checksum mismatch"). With `stats_keys`, the shard's partial statistics (not checksummed)
    must also read back as JSON with exactly those features ("missing" or "unreadable").
    """
    for key in ("data", "episodes"):
        relative = entry.get(f"{key}_file") or shard_files(entry["shard_index"])[key]
        if not storage.exists(relative):
            return relative, "missing"
        if storage.sha256(relative) != entry.get(f"{key}_sha256"):
            return relative, "checksum mismatch"
    if stats_keys is not None:
        relative = shard_files(entry["shard_index"])["stats"]
        if not storage.exists(relative):
            return relative, "missing"
        try:
            part = json.loads(storage.read_bytes(relative))
        except (json.JSONDecodeError, UnicodeDecodeError):
            return relative, "unreadable"
        if not isinstance(part, dict) or set(part) != stats_keys:
            return relative, "unreadable"
    return None


def aggregate_stats(storage: Storage, shards: list[dict]) -> dict:
    """meta/stats.json from the shards' partial sums (LeRobot's mean/std/min/max/count)."""
    acc: dict[str, dict] = {}
    for entry in shards:
        part = json.loads(storage.read_bytes(shard_files(entry["shard_index"])["stats"]))
        for name, s in part.items():
            t = acc.setdefault(name, {"count": 0, "sum": 0.0, "sumsq": 0.0, "min": np.inf, "max": -np.inf})
            t["count"] += s["count"]
            t["sum"] = t["sum"] + np.asarray(s["sum"])
            t["sumsq"] = t["sumsq"] + np.asarray(s["sumsq"])
            t["min"] = np.minimum(t["min"], s["min"])
            t["max"] = np.maximum(t["max"], s["max"])
    stats = {}
    for name, t in acc.items():
        count = max(t["count"], 1)
        mean = t["sum"] / count
        std = np.sqrt(np.maximum(t["sumsq"] / count - mean**2, 0.0))
        stats[name] = {"mean": mean.tolist(), "std": std.tolist(), "min": np.asarray(t["min"]).tolist(),
                       "max": np.asarray(t["max"]).tolist(), "count": [t["count"]]}
    return stats


#: pandas metadata marking `task` as the table's index, as LeRobot writes it
#: (`pd.DataFrame({"task_index": ...}, index=tasks).to_parquet`); LeRobot looks a frame's task
#: string up as `tasks.iloc[task_index].name`. Plain Parquet readers still see two columns.
_TASKS_PANDAS_METADATA = {
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ],
    "attributes": {},
    "creator": {"library": "pyarrow", "version": pa.__version__},
}


def tasks_parquet() -> bytes:
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([TASK], pa.string())})
    table = table.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS_METADATA)})
    return parquet_bytes(table)
