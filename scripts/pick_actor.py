"""The tau attempts' checkpoint rule, over a `policy_curve.py` curve.csv.

    python scripts/pick_actor.py CURVE_CSV --runs RUN [RUN ...] --out PATH [--only-if-better] [--illegal-gate]

Among the rows of the named runs: the lowest tau/tau_damping + f_contact/f_contact_damping
among actors with N_illegal <= 10%, else among all. The curve's first row is the incumbent
(the actor chosen before). The pick is copied to PATH; with --only-if-better, only if it
also scores below the incumbent. With --illegal-gate, "all" is only the actors whose
N_illegal is no higher than the incumbent's on the same states (the first fine-tune's pick
traded N_illegal for tau, policy/pretrained/README.md); with none such, nothing is picked.
"""

from __future__ import annotations

import argparse
import csv
import shutil


def score(row: dict) -> float:
    """tau and f_contact, each as a fraction of damping mode's on the same states."""
    return (float(row["max_joint_torque_nm"]) / float(row["damping_max_joint_torque_nm"])
            + float(row["max_contact_force_n"]) / float(row["damping_max_contact_force_n"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("curve_csv")
    parser.add_argument("--runs", nargs="+", required=True, help="run names (curve.csv's `run`) to pick from")
    parser.add_argument("--out", required=True, help="where the picked ONNX is copied")
    parser.add_argument("--only-if-better", action="store_true", help="copy only if it scores below the first row")
    parser.add_argument("--illegal-gate", action="store_true",
                        help="pick only among actors with N_illegal no higher than the first row's")
    args = parser.parse_args()
    rows = list(csv.DictReader(open(args.curve_csv)))
    incumbent, candidates = rows[0], [r for r in rows if r["run"] in args.runs]
    if not candidates:
        raise SystemExit(f"no rows of runs {args.runs} in {args.curve_csv}")
    legal = [r for r in candidates if float(r["illegal_contact"]) <= 0.10]
    if args.illegal_gate and not legal:
        candidates = [r for r in candidates if float(r["illegal_contact"]) <= float(incumbent["illegal_contact"])]
        if not candidates:
            raise SystemExit(f"no actor of runs {args.runs} has N_illegal <= the incumbent's "
                             f"{float(incumbent['illegal_contact']):.3f}: nothing picked")
    pick = min(legal or candidates, key=score)
    better = score(pick) < score(incumbent)
    print(f"incumbent: {incumbent['onnx']} score {score(incumbent):.4f}; pick: {pick['onnx']} at "
          f"{pick['env_steps']} env steps, score {score(pick):.4f}, tau {pick['max_joint_torque_nm']}, "
          f"f_contact {pick['max_contact_force_n']}")
    print("the pick scores below the incumbent" if better else "the incumbent scores lower")
    if better or not args.only_if_better:
        shutil.copy(pick["onnx"], args.out)
        print(f"{args.out} <- the pick")


if __name__ == "__main__":
    main()
