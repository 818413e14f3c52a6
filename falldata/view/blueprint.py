"""The viewer's layout: the 3D view framed on the robot's path, the event log, the time series panels."""

from __future__ import annotations

import numpy as np

from falldata.view.rerun_log import TIMELINE

FLOOR_MARGIN_M = 2.0                          # floor drawn around the robot's path
EYE_OFFSET_M = np.array([2.2, -2.2, 1.2])     # initial camera, from the pelvis's mean position


def scene_extent(poses: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (x, y) and half size of the floor drawn: the robot's path plus a margin.

    falldata.mcap.scene's 20 m floor would make Rerun frame the camera on the floor, with the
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
