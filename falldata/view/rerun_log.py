"""Logging an episode to a Rerun recording: the robot, the scene, the plots, the impact and the event log.

`Logger` wraps a RecordingStream with the episode's time columns (timelines `sim_time` and
`step`). Every time series and every body's transforms go out in one `send_columns` call
per entity and meshes are logged once (static), so logging costs ~150 calls whatever the
episode length. The entity paths are listed in falldata.view.viewer.
"""

from __future__ import annotations

import numpy as np

from falldata.mcap.scene import FLOOR_THICKNESS_M, heightfield_mesh
from falldata.view.episode import EpisodeData, contact_events
from falldata.view.geometry import rotate, vertex_normals
from falldata.view.meshes import RobotView

TIMELINE = "sim_time"
STEP_TIMELINE = "step"
FLOOR_RGBA = (0.25, 0.32, 0.4, 1.0)          # the colours of falldata.mcap.scene's /scene
TRIP_BOX_RGBA = (0.8, 0.5, 0.2, 1.0)
TRIP_FIELD_RGBA = (0.5, 0.6, 0.4, 1.0)
IMPACT_RGBA = (0.9, 0.1, 0.1, 1.0)
LABEL_LEVEL = {0: 0.0, 1: 0.5, 2: 1.0}       # safe, ambiguous, falling on the [0, 1] P(falling) axis
LABEL_TEXT = {0: "safe", 1: "ambiguous", 2: "falling", -1: "excluded"}


def rgba8(rgba) -> np.ndarray:
    return np.clip(np.round(np.asarray(rgba, dtype=np.float64) * 255), 0, 255).astype(np.uint8)


class Logger:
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
        self.static(path, rr.SeriesLines(names=names, colors=None if colors is None else [rgba8(c) for c in colors]))
        self.columns(path, rr.Scalars.columns(scalars=values[keep]), mask=keep)


def log_robot(log: Logger, robot: RobotView, body_names: list[str], poses: np.ndarray) -> None:
    rr = log.rr
    for geom in robot.geoms:
        path = f"world/robot/{geom.body}/{geom.name}"
        color = rgba8(geom.rgba)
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
                                  translations=[pos - rotate(quat, np.array([0.0, 0.0, size[1]]))],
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


def log_scene(log: Logger, factors: list[dict], floor_center: np.ndarray, floor_half_m: float) -> None:
    rr = log.rr
    log.static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
    log.static("world/scene/floor", rr.Boxes3D(
        centers=[[floor_center[0], floor_center[1], -FLOOR_THICKNESS_M / 2]],
        half_sizes=[[floor_half_m, floor_half_m, FLOOR_THICKNESS_M / 2]],
        colors=[rgba8(FLOOR_RGBA)], fill_mode="solid"))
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
                colors=[rgba8(TRIP_BOX_RGBA)] * len(boxes), fill_mode="solid"))
        field_ = geometry.get("heightfield")
        if field_:
            points, indices = heightfield_mesh(field_)
            world = np.asarray(field_["pos"], dtype=np.float64) + rotate(np.asarray(field_["quat"]), points)
            triangles = indices.reshape(-1, 3).astype(np.uint32)
            log.at("world/scene/foot_trip/terrain", onset, rr.Mesh3D(
                vertex_positions=world.astype(np.float32), triangle_indices=triangles,
                vertex_normals=vertex_normals(world, triangles), albedo_factor=rgba8(TRIP_FIELD_RGBA)))


def log_plots(log: Logger, episode: EpisodeData, limits: np.ndarray) -> None:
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
                                                          colors=[rgba8(IMPACT_RGBA)]))
        log.at("plots/events/impact", float(impact), rr.Scalars(0.0))


def log_impact(log: Logger, episode: EpisodeData, poses: np.ndarray) -> None:
    impact, body = episode.row.get("impact_time_s"), episode.row.get("impact_body")
    if impact is None:
        return
    k = int(np.argmin(np.abs(episode.times_s - float(impact))))
    position = poses[k, episode.body_names.index(body), :3] if body in episode.body_names else poses[k, 0, :3]
    log.at("world/impact", float(impact), log.rr.Points3D(
        [position], radii=[0.05], colors=[rgba8(IMPACT_RGBA)], labels=[f"impact: {body} at {float(impact):.3f} s"]))


def log_events(log: Logger, episode: EpisodeData, labels: np.ndarray | None) -> None:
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


def log_prediction(log: Logger, labels: np.ndarray | None, prob: np.ndarray | None) -> None:
    if labels is not None:
        level = np.array([LABEL_LEVEL.get(int(v), np.nan) for v in labels])   # excluded steps: no point
        log.series("plots/prediction/label", level, ["label (0 safe, 0.5 ambiguous, 1 falling)"],
                   colors=[(0.35, 0.35, 0.35, 1.0)])
    if prob is not None:
        log.series("plots/prediction/fall_prob", prob, ["P(falling)"], colors=[IMPACT_RGBA])
