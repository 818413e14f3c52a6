"""Outcome rates per failure factor: each factor alone, no factor, and the default mix.

    python bench/factor_rates.py [--episodes 200] [--unperturbed 100] [--seed 9001] [--workers 2]

For each factor, `--episodes` episodes whose only factor is that one (parameters drawn from
its default ranges, i.e. the paper's); `--unperturbed` episodes with no factor at all over
the policy's command ranges; and `--episodes` episodes of the default 1-3 factor mix.
Prints a Markdown table of the outcome classes (fall / recovered with contact / recovered /
invalid) with 95% Wilson intervals of the fall rate, and writes it with per-episode rows
to `--out` (JSON). Episodes are simulated exactly as `falldata generate` does.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.sim.config import GenerateConfig  # noqa: E402
from falldata.sim.episode import sample_episode  # noqa: E402
from falldata.sim.factors import FACTOR_NAMES  # noqa: E402
from falldata.sim.factors.cooccurrence import load_table  # noqa: E402

OUTCOMES = ("fall", "recovered_contact", "recovered", "invalid")


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k/n."""
    if n == 0:
        return (0.0, 0.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _specs(config: GenerateConfig, command_ranges, group: str, first: int, count: int):
    table = load_table(None)
    specs = []
    for index in range(first, first + count):
        spec = sample_episode(config, table, command_ranges, index)
        if group == "none":
            spec.factors = []
        elif group != "mix":
            # The group's factor alone: draw with a table that only knows it.
            only = type(table)(count_weights={1: 1.0}, factor_weights={n: float(n == group) for n in FACTOR_NAMES},
                               pair_affinity={})
            spec = sample_episode(config, only, command_ranges, index)
        specs.append(spec)
    return specs


def _run(args):
    group, first, count, seed, policy, settings = args
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim.robot import build_robot
    from falldata.sim.simulator import FallSimulator

    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract)
    config = GenerateConfig(seed=seed, training_noise=dict(pol.contract.training_noise or {}),
                            factor_settings=settings)
    specs = _specs(config, pol.contract.command_ranges, group, first, count)
    results = FallSimulator(robot, pol, config, n_envs=min(16, count)).run(specs)
    rows = []
    for r in results:
        root_z = r.frames["privileged.root_pos"][:, 2]
        end_of_window = None
        if r.fell:
            k = min(int(round((r.impact_time_s + config.fall.window_s) / 0.02)), r.length - 1)
            end_of_window = float(root_z[k])
        rows.append({"group": group, "episode_index": r.spec.episode_index, "outcome": r.outcome,
                     "factors": [d.name for d in r.spec.factors], "impact_body": r.impact_body,
                     "pelvis_at_window_end_m": end_of_window, "min_pelvis_m": float(root_z.min()),
                     "contact_events": r.contact_events})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="episodes per factor and for the mix")
    parser.add_argument("--unperturbed", type=int, default=100, help="episodes without any factor")
    parser.add_argument("--seed", type=int, default=9001)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--policy", default="ppo")
    parser.add_argument("--chunk", type=int, default=32, help="episodes per task")
    parser.add_argument("--out", type=Path, default=Path("factor_rates.json"))
    parser.add_argument("--factor-settings", type=Path, default=None, help="as `falldata generate --factor-settings`")
    parser.add_argument("--groups", default=None, help="comma-separated subset: none, mix, or factor names")
    args = parser.parse_args()
    from falldata.generate import load_factor_settings

    settings = load_factor_settings(args.factor_settings)

    groups = [("none", args.unperturbed)] + [(n, args.episodes) for n in FACTOR_NAMES] + [("mix", args.episodes)]
    if args.groups:
        wanted = args.groups.split(",")
        groups = [(g, n) for g, n in groups if g in wanted]
    tasks = [(g, first, min(args.chunk, n - first), args.seed, args.policy, settings)
             for g, n in groups for first in range(0, n, args.chunk)]
    start = time.monotonic()
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for part in pool.map(_run, tasks):
            rows.extend(part)
    elapsed = time.monotonic() - start
    load = os.getloadavg()

    lines = ["| episodes with | n | fall | 95% CI | recovered with contact | recovered | invalid |",
             "|---|---|---|---|---|---|---|"]
    summary = {}
    for group, _ in groups:
        mine = [r for r in rows if r["group"] == group]
        counts = {o: sum(r["outcome"] == o for r in mine) for o in OUTCOMES}
        n = len(mine)
        lo, hi = wilson(counts["fall"], n)
        summary[group] = {"n": n, **counts, "fall_ci95": [lo, hi]}
        label = {"none": "no factor", "mix": "default mix (1-3)"}.get(group, f"{group} alone")
        lines.append(f"| {label} | {n} | {100 * counts['fall'] / n:.1f}% | {100 * lo:.1f}-{100 * hi:.1f}% | "
                     f"{100 * counts['recovered_contact'] / n:.1f}% | {100 * counts['recovered'] / n:.1f}% | "
                     f"{100 * counts['invalid'] / n:.1f}% |")
    falls = [r for r in rows if r["outcome"] == "fall"]
    high = [r for r in falls if r["pelvis_at_window_end_m"] is not None and r["pelvis_at_window_end_m"] > 0.6]
    print("\n".join(lines))
    print(f"\nfalls with the pelvis above 0.6 m at the end of the confirmation window: {len(high)} of {len(falls)}")
    print(f"{len(rows)} episodes in {elapsed:.0f} s on {args.workers} workers (load average {load[0]:.2f})")
    args.out.write_text(json.dumps({"seed": args.seed, "factor_settings": settings, "summary": summary, "table": lines, "rows": rows,
                                    "elapsed_s": elapsed, "loadavg": load}, indent=1))


if __name__ == "__main__":
    main()
