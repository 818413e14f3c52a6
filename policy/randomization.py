"""Domain randomisation (paper table) applied to one env's model copy at reset.

`sample_randomization` draws one env's parameters; `apply_randomization` writes them into
the env's model after its pristine values were restored (env.restore_model). The PD gains
are not written here: the env scales the policy's kp/kd by `kp_scale`/`kd_scale` when it
sets the PD (falldata.sim.pd.apply_pd_command semantics).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from policy.config import RandomizationConfig

#: Model fields `apply_randomization` writes beyond the factors' (falldata.sim.restore.MUTABLE_MODEL_FIELDS).
RANDOMIZED_MODEL_FIELDS = ("body_mass", "geom_solref", "pair_friction", "pair_solref", "jnt_range")


@dataclass(frozen=True, eq=False)
class Randomization:
    friction: float
    restitution: float
    damping_ratio: float               # solref[1] that realises `restitution`
    base_mass_offset_kg: float
    base_com_offset_m: np.ndarray      # [3]
    kp_scale: np.ndarray               # [J]
    kd_scale: np.ndarray               # [J]
    joint_limit_offset_rad: np.ndarray  # [J, 2]


def restitution_to_damping_ratio(e: float) -> float:
    """Damping ratio of a linear spring-damper contact with coefficient of restitution e."""
    if e <= 0.0:
        return 1.0
    log_e = np.log(min(e, 0.999))
    return float(-log_e / np.sqrt(np.pi ** 2 + log_e ** 2))


def nominal_randomization(n_joints: int) -> Randomization:
    """The identity: what a disabled randomisation applies."""
    return Randomization(np.nan, 0.0, np.nan, 0.0, np.zeros(3), np.ones(n_joints), np.ones(n_joints),
                         np.zeros((n_joints, 2)))


def sample_randomization(rng: np.random.Generator, config: RandomizationConfig, n_joints: int) -> Randomization:
    if not config.enabled:
        return nominal_randomization(n_joints)
    e = rng.uniform(*config.restitution)
    xy, z = config.base_com_offset_xy_m, config.base_com_offset_z_m
    log_u = lambda lo_hi: np.exp(rng.uniform(np.log(lo_hi[0]), np.log(lo_hi[1]), n_joints))  # noqa: E731
    return Randomization(
        friction=rng.uniform(*config.friction), restitution=e, damping_ratio=restitution_to_damping_ratio(e),
        base_mass_offset_kg=rng.uniform(*config.base_mass_offset_kg),
        base_com_offset_m=np.array([rng.uniform(-xy, xy), rng.uniform(-xy, xy), rng.uniform(-z, z)]),
        kp_scale=log_u(config.joint_stiffness_scale), kd_scale=log_u(config.joint_damping_scale),
        joint_limit_offset_rad=rng.normal(0.0, config.joint_limit_std_rad, (n_joints, 2)) if config.joint_limit_std_rad
        else np.zeros((n_joints, 2)),
    )


def apply_randomization(model: mujoco.MjModel, r: Randomization, root_body: int, joint_ids: np.ndarray) -> None:
    """Write r into `model` (pristine values already restored). Friction and restitution go
    to every geom and every explicit contact pair (pairs override the geoms' values)."""
    if np.isfinite(r.friction):
        model.geom_friction[:, 0] = r.friction
        if model.npair:
            model.pair_friction[:, :2] = r.friction
    if np.isfinite(r.damping_ratio):
        model.geom_solref[:, 1] = r.damping_ratio
        if model.npair:
            model.pair_solref[:, 1] = r.damping_ratio
    model.body_mass[root_body] += r.base_mass_offset_kg
    model.body_ipos[root_body] += r.base_com_offset_m
    model.jnt_range[joint_ids] += r.joint_limit_offset_rad
    bad = model.jnt_range[joint_ids, 0] >= model.jnt_range[joint_ids, 1]
    if bad.any():  # never invert a range
        model.jnt_range[joint_ids[bad]] -= r.joint_limit_offset_rad[bad]
