"""Are a dataset's falls falls? Pelvis height at the end of every fall's confirmation window.

    python bench/fall_check.py DATASET

Prints the outcome classes, the falls whose pelvis is above 0.6 m at the end of their
confirmation window (and how many of those are upright, pelvis tilt < 60 deg), the
impact bodies, the lowest pelvis heights of contacts without a fall, and the fall rate of
each factor alone in the dataset. Exit status 1 when more than 1% of falls are high.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falldata.dataset.reader import open_dataset  # noqa: E402
from falldata.view.report import factor_names, recovered_contact_heights, window_end_heights  # noqa: E402


def main(root: str) -> int:
    dataset = open_dataset(Path(root))
    episodes = dataset.episodes()
    outcomes = episodes.group_by("outcome").len().sort("outcome")
    print("outcomes:", dict(zip(outcomes["outcome"], outcomes["len"])))
    ends = window_end_heights(dataset, episodes)
    high = ends.filter(pl.col("height_m") > 0.6)
    upright = high.filter(pl.col("tilt_rad") < np.deg2rad(60))
    share = high.height / max(ends.height, 1)
    print(f"falls: {ends.height}; pelvis above 0.6 m at the window's end: {high.height} ({100 * share:.2f}%), "
          f"of them upright: {upright.height}")
    if high.height:
        print(high)
    heights = ends["height_m"].to_numpy()
    if heights.size:
        print("pelvis at window end (m): median %.3f, p95 %.3f, max %.3f" % (np.median(heights),
              np.percentile(heights, 95), heights.max()))
    contacts = recovered_contact_heights(episodes)
    if contacts.size:
        print(f"contacts without a fall: {contacts.size}; lowest pelvis min {contacts.min():.3f} m, "
              f"median {np.median(contacts):.3f} m")
    bodies = episodes.filter(pl.col("outcome") == "fall").group_by("impact_body").len().sort("len", descending=True)
    print("impact bodies:", dict(zip(bodies["impact_body"], bodies["len"])))
    valid = episodes.filter(pl.col("valid"))
    for name in factor_names(dataset, episodes):
        sole = valid.filter(pl.col(f"factor.{name}") & (pl.col("n_factors") == 1))
        if sole.height:
            rc = int((sole["outcome"] == "recovered_contact").sum())
            print(f"  {name} alone: {sole.height} episodes, falls {100 * sole['fell'].mean():.1f}%, "
                  f"recovered with contact {100 * rc / sole.height:.1f}%")
    return 1 if share > 0.01 else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
