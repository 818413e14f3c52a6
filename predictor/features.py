"""The predictor's state vector s_t (paper Sec. III-C): 63 features per 50 Hz step.

    pelvis roll, pitch (world frame)          2   observation.pelvis_roll_pitch[0..1]
    base angular velocity x, y, z             3   observation.base_ang_vel[0..2]
    q - q_default per joint                  29   observation.state[j] - default_joint_pos[j]
    dq per joint                             29   observation.joint_vel[j]

All are raw onboard measurements (IMU, encoders); normalisation happens in the model
(and inside the exported ONNX graph), never here. `FeatureSpec.sources` is what a
deployment reads to build the vector, so it goes into the run's config.json verbatim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from falldata.errors import FalldataError

ROLL_PITCH = "observation.pelvis_roll_pitch"
ANG_VEL = "observation.base_ang_vel"
JOINT_POS = "observation.state"
JOINT_VEL = "observation.joint_vel"
COLUMNS = (ROLL_PITCH, ANG_VEL, JOINT_POS, JOINT_VEL)

#: A robot-like sensor noise level per feature group (uniform half-widths, raw units), for
#: `train-predictor --feature-noise K`: the walking policy's own training noise on the encoders
#: (q 0.01 rad, dq 0.1 rad/s, holosoma's G1 config) and the sensor-noise factor's IMU terms at
#: the top of their ranges (angular velocity 0.1 rad/s; projected gravity 0.02, i.e. ~0.02 rad
#: of roll/pitch). The dataset's feature columns are noise-free, a real robot's are not.
ROBOT_NOISE_HALF_WIDTH = {ROLL_PITCH: 0.02, ANG_VEL: 0.1, JOINT_POS: 0.01, JOINT_VEL: 0.1}


@dataclass(frozen=True)
class FeatureSpec:
    joint_names: tuple[str, ...]
    default_joint_pos_rad: tuple[float, ...]

    @property
    def names(self) -> list[str]:
        return (["pelvis_roll", "pelvis_pitch", "base_ang_vel_x", "base_ang_vel_y", "base_ang_vel_z"]
                + [f"q_rel.{j}" for j in self.joint_names] + [f"dq.{j}" for j in self.joint_names])

    @property
    def size(self) -> int:
        return 5 + 2 * len(self.joint_names)

    @property
    def sources(self) -> list[dict]:
        """Per feature, in order: dataset column, element, offset to add, unit."""
        out = [{"name": "pelvis_roll", "column": ROLL_PITCH, "element": 0, "offset": 0.0, "unit": "rad"},
               {"name": "pelvis_pitch", "column": ROLL_PITCH, "element": 1, "offset": 0.0, "unit": "rad"}]
        out += [{"name": f"base_ang_vel_{a}", "column": ANG_VEL, "element": i, "offset": 0.0, "unit": "rad/s"}
                for i, a in enumerate("xyz")]
        out += [{"name": f"q_rel.{j}", "column": JOINT_POS, "element": i, "offset": -float(d), "unit": "rad"}
                for i, (j, d) in enumerate(zip(self.joint_names, self.default_joint_pos_rad))]
        out += [{"name": f"dq.{j}", "column": JOINT_VEL, "element": i, "offset": 0.0, "unit": "rad/s"}
                for i, j in enumerate(self.joint_names)]
        return out

    def noise_half_width(self, scale: float = 1.0) -> np.ndarray:
        """[size] float32: `scale` x ROBOT_NOISE_HALF_WIDTH per feature (raw units)."""
        return np.array([scale * ROBOT_NOISE_HALF_WIDTH[s["column"]] for s in self.sources], dtype=np.float32)

    def compute(self, columns: dict[str, np.ndarray]) -> np.ndarray:
        """[n, size] float32 features from the dataset columns (arrays [n, k])."""
        default = np.asarray(self.default_joint_pos_rad, dtype=np.float64)
        parts = [columns[ROLL_PITCH], columns[ANG_VEL], columns[JOINT_POS] - default, columns[JOINT_VEL]]
        return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts], axis=1).astype(np.float32)


def feature_spec(manifest: dict) -> FeatureSpec:
    """The spec of a dataset, from its manifest's joint order and the policy's default pose."""
    try:
        joints = tuple(manifest["robot"]["joint_names"])
        default = [float(x) for x in manifest["policy"]["default_joint_pos"]]
        dof_names = list(manifest["policy"].get("dof_names") or joints)
    except (KeyError, TypeError):
        raise FalldataError("dataset manifest lacks robot.joint_names or policy.default_joint_pos") from None
    if len(dof_names) != len(default) or sorted(dof_names) != sorted(joints):
        raise FalldataError(f"dataset manifest: policy joints do not match the robot's {len(joints)} joints")
    # The default pose is in the policy's joint order; observation.state is in the robot's.
    by_name = dict(zip(dof_names, default))
    return FeatureSpec(joints, tuple(by_name[j] for j in joints))
