"""`falldata view`: one episode in the Rerun viewer, from an episode MCAP or a dataset's shards.

`view_episode` reads the episode (falldata.view.episode: falldata.mcap's MCAP, or DATASET +
episode id), poses the robot model's visual meshes over sim time (falldata.view.meshes),
takes the label band and the predictor's P(falling) (falldata.view.prediction), routes the
recording (falldata.view.sinks) with its layout (falldata.view.blueprint) and logs
(falldata.view.rerun_log), on the timelines `sim_time` (episode time) and `step` (frame_index):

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
of the ~0.1 s flush). Reading the G1's meshes takes milliseconds (binary STL read with
numpy, not MuJoCo's ~0.8 s mesh compile; see falldata.view.meshes).
"""

from __future__ import annotations

import os
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from falldata.errors import FalldataError
from falldata.view.blueprint import build_blueprint, scene_extent
from falldata.view.episode import load_episode
from falldata.view.meshes import load_robot_view, replay_world_poses, torque_limits
from falldata.view.prediction import episode_labels, predict_fall_probability
from falldata.view.rerun_log import (
    Logger, log_events, log_impact, log_plots, log_prediction, log_robot, log_scene,
)
from falldata.view.sinks import check_listening, grpc_url, open_sinks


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

    url = grpc_url(connect) if connect else None
    if url:
        check_listening(url)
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
    limits = torque_limits(data, robot.model)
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
        memory = open_sinks(rec, tmp, url, spawn, blueprint)
        rec.send_recording_name(f"episode {data.episode_index} ({data.source.name})")
        t = lap("connect_s", t)

        log = Logger(rec, data.times_s, data.frame_index)
        log_scene(log, data.factors, floor_center, floor_half_m)
        log_robot(log, robot, data.body_names, poses)
        log_impact(log, data, poses)
        log_plots(log, data, limits)
        log_prediction(log, band, prob)
        log_events(log, data, band)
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
