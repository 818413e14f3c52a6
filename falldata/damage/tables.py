"""Many trials of fall damage: the paper's table (mean ± std per metric), paired differences
between controllers on the same states (bootstrap interval), and their Markdown."""

from __future__ import annotations

from dataclasses import fields
from typing import Mapping, Sequence

import numpy as np

from falldata.damage.metrics import DamageMetrics
from falldata.errors import FalldataError


#: (DamageMetrics field, paper column) in the paper's table order; J in both forms (J_step is
#: the paper's definition, J_cum its "cumulative impulse" remark).
TABLE_COLUMNS = (
    ("max_joint_torque_nm", "tau (N*m)"),
    ("max_joint_reaction_force_n", "f_joint (N)"),
    ("max_contact_force_n", "f_contact (N)"),
    ("max_step_ground_impulse_ns", "J_step (N*s)"),
    ("cumulative_ground_impulse_ns", "J_cum (N*s)"),
    ("illegal_contact", "N_illegal"),
    ("max_joint_limit_violations", "N_limit"),
    ("max_torque_ratio", "R_torque"),
)
_SCALAR_FIELDS = tuple(f.name for f in fields(DamageMetrics)
                       if f.name not in ("joint_torque_peak_nm", "joint_reaction_peak_n",
                                         "contact_force_peak_n", "illegal_steps_by_part"))


def summarise(trials: Sequence[DamageMetrics]) -> dict:
    """Mean and std (sample std, 0 for one trial) of every scalar metric over trials, plus
    `illegal_contact_share`: the fraction of trials with an illegal contact (the paper's %)."""
    if not trials:
        raise FalldataError("no trials to summarise")
    out: dict = {"n_trials": len(trials)}
    for name in _SCALAR_FIELDS:
        values = np.array([float(getattr(t, name)) for t in trials])
        std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
        out[name] = {"mean": float(values.mean()), "std": std}
    out["illegal_contact_share"] = out["illegal_contact"]["mean"]
    return out


def paired_difference(reference: np.ndarray, other: np.ndarray, resamples: int = 2000, seed: int = 0) -> dict:
    """Mean of other - reference over the same states, with a 95% bootstrap interval.

    Trials of two controllers from the same init states are paired: the state's own
    severity cancels in the difference, so the interval is much tighter than the two
    std columns suggest. Percentile bootstrap over states, `resamples` draws, fixed seed.
    """
    reference, other = np.asarray(reference, dtype=np.float64), np.asarray(other, dtype=np.float64)
    if reference.shape != other.shape or reference.ndim != 1 or len(reference) == 0:
        raise FalldataError("paired trials must be two equally long, non-empty series")
    delta = other - reference
    rng = np.random.default_rng(seed)
    means = delta[rng.integers(0, len(delta), size=(resamples, len(delta)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return {"mean": float(delta.mean()), "ci95": [float(low), float(high)]}


def format_paired_table(reference: str, paired: Mapping[str, dict]) -> str:
    """Markdown: per controller, the paired mean difference to `reference` [95% CI] per column."""
    header = f"| method - {reference} | " + " | ".join(label for _, label in TABLE_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(TABLE_COLUMNS) + 1)]
    for method, columns in paired.items():
        cells = []
        for name, _ in TABLE_COLUMNS:
            d = columns[name]
            scale, unit = (100.0, " pp") if name == "illegal_contact" else (1.0, "")
            cells.append(f"{scale * d['mean']:+.4g}{unit} [{scale * d['ci95'][0]:+.3g}, {scale * d['ci95'][1]:+.3g}]")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table(summaries: Mapping[str, dict]) -> str:
    """The paper's table as Markdown: one row per method (name -> summarise(...))."""
    header = "| method | n | " + " | ".join(label for _, label in TABLE_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(TABLE_COLUMNS) + 2)]
    for method, s in summaries.items():
        cells = []
        for name, _ in TABLE_COLUMNS:
            if name == "illegal_contact":
                cells.append(f"{100 * s['illegal_contact_share']:.0f}%")
            else:
                cells.append(f"{s[name]['mean']:.4g} ± {s[name]['std']:.3g}")
        lines.append(f"| {method} | {s['n_trials']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: Bin edges (s) of the time-to-impact split: states within 2 control steps of the impact,
#: up to ~3, up to 0.3 s, and earlier (the predictor's first alarms lie ~0.3-0.4 s before).
TIME_TO_IMPACT_EDGES_S = (0.0, 0.05, 0.15, 0.3, float("inf"))
#: (trial field, label) of the split table: the columns a protective policy must move.
SPLIT_COLUMNS = (("max_contact_force_n", "f_contact (N)"), ("max_joint_torque_nm", "tau (N*m)"),
                 ("max_joint_reaction_force_n", "f_joint (N)"), ("illegal_contact", "N_illegal"))


def _bin_label(low: float, high: float) -> str:
    return f">= {low:g} s" if high == float("inf") else f"{low:g}-{high:g} s"


def split_by_time_to_impact(per_controller: Mapping[str, Sequence[Mapping]], time_to_impact_s: np.ndarray,
                            edges: Sequence[float] = TIME_TO_IMPACT_EDGES_S) -> list[dict]:
    """Per time-to-impact bin [low, high): its state count and, per controller, the mean of each
    SPLIT_COLUMNS field over the bin's non-diverged trials. States without a time to impact
    (Stage I, NaN) fall in no bin."""
    time_to_impact_s = np.asarray(time_to_impact_s, dtype=np.float64)
    out = []
    for low, high in zip(edges[:-1], edges[1:]):
        members = np.flatnonzero((time_to_impact_s >= low) & (time_to_impact_s < high))
        row = {"bin": _bin_label(low, high), "low_s": low, "high_s": high, "n_states": int(len(members)),
               "controllers": {}}
        for name, trials in per_controller.items():
            kept = [trials[i] for i in members if not trials[i].get("diverged")]
            row["controllers"][name] = {"n_trials": len(kept), **{
                field: (float(np.mean([float(t[field]) for t in kept])) if kept else None)
                for field, _ in SPLIT_COLUMNS}}
        out.append(row)
    return out


def format_split_table(split: Sequence[dict]) -> str:
    """Markdown of split_by_time_to_impact: one row per (bin, controller), means per column."""
    header = "| time to impact | method | n | " + " | ".join(label for _, label in SPLIT_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(SPLIT_COLUMNS) + 3)]
    for row in split:
        for name, values in row["controllers"].items():
            cells = []
            for field, _ in SPLIT_COLUMNS:
                v = values[field]
                cells.append("" if v is None else (f"{100 * v:.0f}%" if field == "illegal_contact" else f"{v:.4g}"))
            lines.append(f"| {row['bin']} | {name} | {values['n_trials']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: (trial field naming where a peak was, label) of the peak-location table.
PEAK_LOCATION_COLUMNS = (("tau_joint", "tau at"), ("f_contact_link", "f_contact on"))


def peak_locations(per_controller: Mapping[str, Sequence[Mapping]], top: int = 3) -> dict:
    """Per controller and PEAK_LOCATION_COLUMNS field: its `top` most frequent values over the
    non-diverged trials, each as (name, share of trials). Where tau and f_contact peak says
    what a controller changed: which joint takes the load, which link lands first and hardest."""
    out: dict = {}
    for name, trials in per_controller.items():
        kept = [t for t in trials if not t.get("diverged")]
        out[name] = {}
        for field, _ in PEAK_LOCATION_COLUMNS:
            values, counts = np.unique([str(t[field]) for t in kept], return_counts=True)
            order = np.argsort(-counts, kind="stable")[:top]
            out[name][field] = [(str(values[i]), float(counts[i] / len(kept))) for i in order]
    return out


def format_peak_locations(locations: Mapping[str, dict]) -> str:
    """Markdown of peak_locations: one row per controller, 'name share' cells."""
    header = "| method | " + " | ".join(label for _, label in PEAK_LOCATION_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(PEAK_LOCATION_COLUMNS) + 1)]
    for name, fields_ in locations.items():
        cells = [", ".join(f"{where} {100 * share:.0f}%" for where, share in fields_[field])
                 for field, _ in PEAK_LOCATION_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def illegal_part_shares(per_controller: Mapping[str, Sequence[Mapping]], part_names: Sequence[str]) -> dict:
    """Per controller: {part: share of its non-diverged trials in which that protected part
    (head, a hand) had an illegal contact}, from each trial's `illegal_parts` ("a,b" names).
    N_illegal counts a trial once whatever touched; this says which part the controller fails
    to keep off the ground or the body."""
    out: dict = {}
    for name, trials in per_controller.items():
        kept = [t for t in trials if not t.get("diverged")]
        touched = [set(filter(None, str(t["illegal_parts"]).split(","))) for t in kept]
        out[name] = {part: float(sum(part in parts for parts in touched) / max(len(kept), 1)) for part in part_names}
    return out


def format_illegal_parts(shares: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown of illegal_part_shares: one row per controller, one column per part."""
    parts = list(next(iter(shares.values())))
    lines = ["| method | " + " | ".join(parts) + " |", "|" + "---|" * (len(parts) + 1)]
    for name, row in shares.items():
        lines.append(f"| {name} | " + " | ".join(f"{100 * row[p]:.0f}%" for p in parts) + " |")
    return "\n".join(lines)
