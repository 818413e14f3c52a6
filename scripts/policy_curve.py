"""The protective policy's learning curve: damage against env steps, paired with damping mode.

    python scripts/policy_curve.py INIT_DIR RUN_DIR [RUN_DIR ...] --out CURVE_DIR [--every K]

Every run's `curve/policy_<env steps>.onnx` (policy.train writes one per save interval) is
evaluated with `falldata eval-damage` on INIT_DIR, in one call with damping mode as the
reference, so each point is a paired difference on the same states. Runs given in order
(e.g. Stage I, then Stage II resumed from it) are laid end to end: a later run's env steps
count from the end of the one before. Writes CURVE_DIR/curve.csv (one row per checkpoint:
cumulative env steps, each column's mean and its paired difference to damping with the 95%
interval), CURVE_DIR/curve.png and eval-damage's own files (damage.md, damage.json,
trials.parquet).

Use the training dataset's selection split (`falldata split-init --select`) to choose a
checkpoint; run it on held-out states only to report the curve of a choice already made.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

from falldata.damage.tables import TABLE_COLUMNS
from falldata.protect.eval_damage import eval_damage

CURVE_FILE = re.compile(r"policy_(\d{10})\.onnx$")
PLOTTED = ("max_contact_force_n", "max_joint_torque_nm", "max_joint_reaction_force_n", "illegal_contact")


def checkpoints(run_dirs: list[Path], every: int) -> list[tuple[int, str, Path]]:
    """(cumulative env steps, run name, ONNX path) of every run's curve actors, runs end to end."""
    points, offset = [], 0
    for run in run_dirs:
        found = sorted((int(CURVE_FILE.search(p.name).group(1)), p) for p in (run / "curve").glob("policy_*.onnx"))
        if not found:
            raise SystemExit(f"{run}/curve holds no policy_<steps>.onnx")
        for i, (steps, path) in enumerate(found):
            if i % every == every - 1 or i == len(found) - 1:
                points.append((offset + steps, run.name, path))
        offset += found[-1][0]
    return points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("init_dir", type=Path)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--every", type=int, default=1, help="Evaluate every K-th checkpoint of each run (and its last).")
    parser.add_argument("--limit", type=int, default=None, help="Only the first N states.")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--after-steps", type=int, default=-1,
                        help="Only checkpoints past this many cumulative env steps (extend an earlier curve; default: all, a 0-step actor included).")
    args = parser.parse_args()

    points = [p for p in checkpoints(args.runs, max(1, args.every)) if p[0] > args.after_steps]
    if not points:
        raise SystemExit(f"no checkpoint past {args.after_steps} env steps")
    names = [str(p) for _, _, p in points]
    result = eval_damage(args.init_dir, ["damping", *names], workers=args.workers, limit=args.limit, out_dir=args.out)
    damping = result["summaries"]["damping"]
    rows = []
    for (steps, run, path), name in zip(points, names):
        row = {"env_steps": steps, "run": run, "onnx": str(path)}
        for column, _ in TABLE_COLUMNS:
            row[column] = result["summaries"][name][column]["mean"]
            row[f"damping_{column}"] = damping[column]["mean"]
            diff = result["paired"][name][column]
            row[f"diff_{column}"], (row[f"diff_{column}_lo"], row[f"diff_{column}_hi"]) = diff["mean"], diff["ci95"]
        rows.append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out / "curve.png", f"{args.init_dir} ({result['n_states']} states)")
    print(json.dumps([{k: r[k] for k in ("env_steps", "run", "diff_max_contact_force_n", "illegal_contact")}
                      for r in rows], indent=1))
    print(f"wrote {args.out}/curve.csv and curve.png")


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = dict(TABLE_COLUMNS)
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 3.6))
    steps = [r["env_steps"] / 1e6 for r in rows]
    for ax, column in zip(axes, PLOTTED):
        damping = rows[0][f"damping_{column}"]
        share = 100.0 / damping if column != "illegal_contact" else 100.0
        mean = [r[f"diff_{column}"] * share for r in rows]
        lo = [r[f"diff_{column}_lo"] * share for r in rows]
        hi = [r[f"diff_{column}_hi"] * share for r in rows]
        ax.fill_between(steps, lo, hi, alpha=0.25)
        ax.plot(steps, mean, marker="o", ms=3)
        ax.axhline(0.0, color="k", lw=0.8)
        for prev, row in zip(rows, rows[1:]):           # where a run resumed from the one before
            if row["run"] != prev["run"]:
                ax.axvline(prev["env_steps"] / 1e6, color="grey", ls="--", lw=0.8)
                ax.text(prev["env_steps"] / 1e6, ax.get_ylim()[1], f" {row['run']}", va="top", fontsize=7)
        ax.set_xlabel("env steps (millions)")
        ax.set_ylabel("policy - damping (pp)" if column == "illegal_contact" else "policy - damping (% of damping)")
        ax.set_title(labels[column])
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
