"""Damage-aware reward (paper: "Damage-Aware Reward"): one small function per term.

r_total = r_impact + r_regulation, r_impact = w_c r_contact + w_j r_joint + w_e r_torque,
plus three terms of falldata's own: r_peak_contact and r_peak_torque (the unweighted largest
part force and joint torque, what eval-damage's f_contact and tau measure), r_protected_touch
(how many protected parts touch, what N_illegal counts) and r_protected_clearance (how close to the
floor they are); see config.RewardWeights for why.
Every term returns a penalty >= 0 per env; the (negative) weights are
config.RewardWeights. Impact terms are measured after every 5 ms sim step from
falldata.damage.metrics's per-step quantities and the control step keeps the largest of its 4
substeps (the damage metrics are peaks too); regulation terms are evaluated once per 50 Hz
control step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import mujoco
import numpy as np

from falldata.damage.metrics import (
    CONTACT_FORCE_EPS_N, CapturedStep, DamageLayout, capture_step, decode_contacts, joint_reaction_forces_from_cfrc,
    joint_reaction_forces_of,
)
from policy.config import RewardConfig, RewardWeights
from policy.vulnerability import ContactParts, PartTouch

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True, eq=False)
class RewardSpec:
    """Model-side constants of the reward terms."""

    parts: ContactParts
    layout: DamageLayout
    joint_force_threshold_n: np.ndarray   # [L]
    soft_low: np.ndarray                  # [J] rad
    soft_high: np.ndarray                 # [J] rad
    alpha: float
    force_unit_n: float
    peak_force_threshold_n: float
    peak_torque_threshold_nm: float
    torque_unit_nm: float
    clearance_margin_m: float


def reward_spec(layout: DamageLayout, parts: ContactParts, config: RewardConfig) -> RewardSpec:
    low, high = layout.joint_range[:, 0], layout.joint_range[:, 1]
    mid, half = 0.5 * (low + high), 0.5 * (high - low) * config.soft_limit_fraction
    return RewardSpec(parts, layout, np.full(len(layout.link_body_ids), config.joint_force_threshold_n),
                      mid - half, mid + half, config.contact_alpha, config.force_unit_n,
                      config.peak_force_threshold_n, config.peak_torque_threshold_nm, config.torque_unit_nm,
                      config.clearance_margin_m)


# -- what a sim step gives ---------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SubstepSample:
    """One sim step of one env ([P], [L], [J]) or of n envs ([n, P], ... from measure_captured_substeps)."""

    part_force_n: np.ndarray        # [P] |net contact force| per part (ground + non-adjacent links)
    part_active: np.ndarray         # [P] bool, in contact
    joint_reaction_n: np.ndarray    # [L]
    joint_torque_nm: np.ndarray     # [J] constraint load torque
    #: [P] each part's signed distance to the floor plane (m, +inf where not measured); None where
    #: the model has no floor-gap sensors (RobotModel.geom_floor_gap_adr).
    floor_gap_m: np.ndarray | None = None


def part_forces(contacts, model: mujoco.MjModel, n: int, spec: RewardSpec) -> tuple[np.ndarray, np.ndarray]:
    """[n, P] |vector sum of contact forces| per part and in-contact flags, from n envs' decoded
    contacts. Counts ground contacts and contacts between non-adjacent robot links (each side
    gets its force); contacts between adjacent links are filtered as in falldata.damage.metrics."""
    n_parts = len(spec.parts.names)
    force = np.zeros((n * n_parts, 3))
    active = np.zeros(n * n_parts, dtype=bool)
    if len(contacts.normal_force_n):
        g = contacts.geom
        bodies = model.geom_bodyid[g]
        keep = ~spec.layout.adjacent[bodies[:, 0], bodies[:, 1]] & (contacts.normal_force_n > CONTACT_FORCE_EPS_N)
        for side, sign in ((1, 1.0), (0, -1.0)):        # the force acts on geom2, its opposite on geom1
            part = spec.parts.geom_part[g[:, side]]
            sel = keep & (part >= 0)
            rows = contacts.sim[sel] * n_parts + part[sel]
            np.add.at(force, rows, sign * contacts.force_world_n[sel])
            active[rows] = True
    return np.linalg.norm(force, axis=1).reshape(n, n_parts), active.reshape(n, n_parts)


def measure_substep(model: mujoco.MjModel, data: mujoco.MjData, spec: RewardSpec) -> SubstepSample:
    """The impact terms' inputs after one env's mj_step."""
    s = measure_captured_substeps(model, [capture_step(model, data, spec.layout)], spec)
    return SubstepSample(s.part_force_n[0], s.part_active[0], s.joint_reaction_n[0], s.joint_torque_nm[0])


def touch_substep_samples(touch: PartTouch, sensordata: np.ndarray, qfrc_constraint: np.ndarray,
                          cfrc_int: np.ndarray, spec: RewardSpec) -> list[SubstepSample]:
    """The impact terms' inputs of n envs' S sim steps, from what MuJoCo left after each: sensordata
    [S, n, nsensordata] (part forces from the touch sensors), qfrc_constraint [S, n, nv] and
    cfrc_int [S, n, nbody, 6]; the same quantities as measure_captured_substeps from the contact list."""
    force, active = touch.forces(sensordata)
    gaps = touch.floor_gaps(sensordata)
    reaction = joint_reaction_forces_from_cfrc(cfrc_int, spec.layout)
    torque = qfrc_constraint[:, :, spec.layout.dof_adr]
    return [SubstepSample(force[s], active[s], reaction[s], torque[s], None if gaps is None else gaps[s])
            for s in range(len(sensordata))]


def measure_captured_substeps(model: mujoco.MjModel, steps: Sequence[CapturedStep], spec: RewardSpec) -> SubstepSample:
    """The impact terms' inputs of n envs' captured sim steps (falldata.damage.metrics.capture_step)."""
    force, active = part_forces(decode_contacts(model, [s.contacts for s in steps]), model, len(steps), spec)
    return SubstepSample(force, active, joint_reaction_forces_of(steps),
                         np.stack([s.joint_torque_nm for s in steps]))


# -- impact terms (per sim step): each a penalty per env, [...] over the sample's leading axes ------
def r_contact(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """mean over in-contact parts + alpha * max of w_s [f - m g]_+ (kN); 0 without contact."""
    excess = spec.parts.weight * np.maximum(s.part_force_n - spec.parts.mass_kg * GRAVITY_M_S2, 0.0) / spec.force_unit_n
    excess = np.where(s.part_active, excess, 0.0)                     # >= 0: the max needs no mask
    count = s.part_active.sum(axis=-1)
    value = excess.sum(axis=-1) / np.maximum(count, 1) + spec.alpha * excess.max(axis=-1, initial=0.0)
    return np.where(count > 0, value, 0.0)[()]


def r_peak_contact(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """[max over in-contact parts of f - f_threshold]_+ (kN), every part alike (not in the paper)."""
    peak = np.where(s.part_active, s.part_force_n, -np.inf).max(axis=-1, initial=-np.inf)
    return (np.maximum(peak - spec.peak_force_threshold_n, 0.0) / spec.force_unit_n)[()]


def r_protected_touch(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """number of protected parts (head, hands) in contact, however light (not in the paper)."""
    return (s.part_active & spec.parts.protected).sum(axis=-1).astype(np.float64)[()]


def r_protected_clearance(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """sum over protected parts of [1 - floor gap / margin] clipped to [0, 1] (not in the paper)."""
    if s.floor_gap_m is None:
        return np.zeros(s.part_active.shape[:-1])[()]
    inside = np.clip(1.0 - s.floor_gap_m / spec.clearance_margin_m, 0.0, 1.0)    # +inf gap -> 0
    return np.where(spec.parts.protected, inside, 0.0).sum(axis=-1)[()]


def r_joint(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """sum over joints of [f_joint - f_thresh]_+ (kN)."""
    return (np.maximum(s.joint_reaction_n - spec.joint_force_threshold_n, 0.0).sum(axis=-1) / spec.force_unit_n)[()]


def r_torque(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """sum over joints of [|tau| / rated - 1]_+ (tau: constraint load torque, motor excluded)."""
    return np.maximum(np.abs(s.joint_torque_nm) / spec.layout.torque_limit_nm - 1.0, 0.0).sum(axis=-1)[()]


def r_peak_torque(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """[max over joints of |tau| - tau_threshold]_+ (per 100 N*m), every joint alike (not in the paper)."""
    peak = np.abs(s.joint_torque_nm).max(axis=-1, initial=0.0)
    return (np.maximum(peak - spec.peak_torque_threshold_nm, 0.0) / spec.torque_unit_nm)[()]


# -- regulation terms (per control step): each a penalty per env --------------------------------------
@dataclass(frozen=True, eq=False)
class ControlSample:
    """One control step of one env ([J]) or of n envs ([n, J])."""

    q: np.ndarray            # [J] rad
    dq: np.ndarray           # [J] rad/s
    ddq: np.ndarray          # [J] rad/s^2, (dq - dq_prev) / control dt
    action: np.ndarray       # [J]
    previous_action: np.ndarray


def r_joint_limit(c: ControlSample, spec: RewardSpec) -> np.ndarray:
    """sum over joints of the distance beyond the soft position range (rad)."""
    return (np.maximum(spec.soft_low - c.q, 0.0) + np.maximum(c.q - spec.soft_high, 0.0)).sum(axis=-1)[()]


def r_joint_vel(c: ControlSample, spec: RewardSpec) -> np.ndarray:
    """sum of dq^2 ((rad/s)^2)."""
    return np.square(c.dq).sum(axis=-1)[()]


def r_joint_acc(c: ControlSample, spec: RewardSpec) -> np.ndarray:
    """sum of ddq^2 ((rad/s^2)^2)."""
    return np.square(c.ddq).sum(axis=-1)[()]


def r_action_rate(c: ControlSample, spec: RewardSpec) -> np.ndarray:
    """sum of (a - a_prev)^2."""
    return np.square(c.action - c.previous_action).sum(axis=-1)[()]


IMPACT_TERMS: dict[str, Callable[[SubstepSample, RewardSpec], np.ndarray]] = {
    "contact": r_contact, "joint": r_joint, "torque": r_torque, "peak_contact": r_peak_contact,
    "peak_torque": r_peak_torque, "protected_touch": r_protected_touch, "protected_clearance": r_protected_clearance,
}
REGULATION_TERMS: dict[str, Callable[[ControlSample, RewardSpec], np.ndarray]] = {
    "joint_limit": r_joint_limit, "joint_vel": r_joint_vel, "joint_acc": r_joint_acc, "action_rate": r_action_rate,
}
REWARD_TERMS = {**IMPACT_TERMS, **REGULATION_TERMS}


def impact_penalties(s: SubstepSample, spec: RewardSpec) -> np.ndarray:
    """[..., len(IMPACT_TERMS)]: every impact term of the sample (per env for a batched one)."""
    return np.stack([np.asarray(fn(s, spec), dtype=np.float64) for fn in IMPACT_TERMS.values()], axis=-1)


def regulation_penalties(c: ControlSample, spec: RewardSpec) -> np.ndarray:
    """[..., len(REGULATION_TERMS)]: every regulation term of the sample."""
    return np.stack([np.asarray(fn(c, spec), dtype=np.float64) for fn in REGULATION_TERMS.values()], axis=-1)


def weight_vector(weights: RewardWeights) -> np.ndarray:
    """Weights in REWARD_TERMS order."""
    return np.array([getattr(weights, name) for name in REWARD_TERMS])
