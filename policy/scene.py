"""The robot model of each curriculum stage.

Stage I: the Menagerie capsule model (scene_mjx.xml). It disables all geom-geom collision
(contype = conaffinity = 0) and collides only through explicit <pair>s. In the installed
asset 21 of its 25 robot collision geoms already have a floor pair (feet capsules, hips,
thighs, shins, pelvis, torso, head, shoulders, elbows, wrists, hands); the knee linkage
braces and the foot boxes have none. `stage_scene_xml(1)` adds a floor pair for every
robot collision geom that lacks one (MjSpec, written beside the run), so no part of a
falling robot passes through the floor. Stage II: the full mesh model (scene.xml).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import mujoco

from falldata.assets import default_scene_xml, g1_dir
from falldata.errors import FalldataError
from falldata.contracts.walking import NominalPolicy
from falldata.sim.robot import RobotModel, build_robot

FLOOR_GEOM = "floor"
COLLISION_GROUPS = (3, 4)      # capsule model: collision geoms (4: foot boxes)


def capsule_scene_with_floor_pairs(out_dir: Path) -> tuple[Path, list[str]]:
    """scene_mjx.xml plus a floor pair per collision geom that has none; (path, added geoms)."""
    spec = mujoco.MjSpec.from_file(str(default_scene_xml(simplified_colliders=True)))
    paired = {p.geomname1 for p in spec.pairs if p.geomname2 == FLOOR_GEOM}
    paired |= {p.geomname2 for p in spec.pairs if p.geomname1 == FLOOR_GEOM}
    added = []
    for geom in spec.geoms:
        if geom.name and geom.name != FLOOR_GEOM and geom.group in COLLISION_GROUPS and geom.name not in paired:
            spec.add_pair(name=f"{geom.name}_floor", geomname1=geom.name, geomname2=FLOOR_GEOM, condim=3)
            added.append(geom.name)
    spec.meshdir = str(g1_dir() / "assets")
    spec.texturedir = str(g1_dir() / "assets")
    out = Path(out_dir) / "scene_mjx_floor_pairs.xml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(spec.to_xml())
    return out, added


def stage_scene_xml(stage: int, work_dir: Path | None = None) -> Path:
    if stage == 1:
        return capsule_scene_with_floor_pairs(Path(work_dir or tempfile.mkdtemp(prefix="falldata_scene_")))[0]
    if stage == 2:
        return default_scene_xml(simplified_colliders=False)
    raise FalldataError(f"stage must be 1 or 2, got {stage}")


def stage_robot(stage: int, work_dir: Path | None = None, xml: Path | None = None,
                floor_gaps: bool = False) -> RobotModel:
    """The instrumented robot (falldata.sim.robot.build_robot) of a stage, PD gains of holosoma's ppo,
    with the touch sensors the protective env measures part forces by (policy.vulnerability.PartTouch)
    and, with `floor_gaps`, the protected parts' floor-gap sensors (what r_protected_clearance reads;
    not for the Warp engine, which would count them as contacts)."""
    return build_robot(NominalPolicy("ppo").contract, xml or stage_scene_xml(stage, work_dir), touch_sensors=True,
                       floor_gap_sensors=floor_gaps)
