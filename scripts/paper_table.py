"""The README's paper-scale predictor table, from the run directories scripts/paper_scale.sh wrote.

    python scripts/paper_table.py OUT_DIR

Each row reads one eval's metrics.json (FAR, mean lead time, detected >= 0.1 s, missed, with
their 95% bootstrap intervals over episodes) and, for the first row of a run, its
train_metrics.json (fit time, sequences/s). Rows whose files are missing are skipped.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

#: (label, run directory, eval directory under OUT) in table order.
ROWS = (
    ("paper defaults (4096 x 5), T-0.1", "paper_default", "paper_default/eval"),
    ("tuned (1024 x 10, cosine), T-0.1", "tuned_default", "tuned_default/eval"),
    ("tuned, T-0.1, threshold calibrated on the training split to FAR <= 0.04%", None, "tuned_default/eval_far0.04"),
    ("tuned + feature noise 1x, T-0.1", "tuned_noise1_default", "tuned_noise1_default/eval"),
    ("tuned + feature noise 1x, T-0.1, calibrated to FAR <= 0.04%", None, "tuned_noise1_default/eval_far0.04"),
    ("paper defaults (4096 x 5), T-0.2", "paper_t2_0.2", "paper_t2_0.2/eval"),
    ("tuned (1024 x 10, cosine), T-0.2", "tuned_t2_0.2", "tuned_t2_0.2/eval"),
    ("tuned, T-0.2, calibrated to FAR <= 0.06%", None, "tuned_t2_0.2/eval_far0.06"),
    ("held out (seed 20261217): tuned, T-0.1", None, "heldout/tuned_default"),
    ("held out: tuned, T-0.1, the calibrated threshold", None, "heldout/tuned_default_far0.04"),
    ("held out: paper defaults, T-0.1", None, "heldout/paper_default"),
    ("held out: tuned, T-0.2, the calibrated threshold", None, "heldout/tuned_t2_0.2_far0.06"),
)


def _pct(value: float, ci: list[float] | None, digits: int) -> str:
    text = f"{100 * value:.{digits}f}%"
    return text + (f" ({100 * ci[0]:.{digits}f}-{100 * ci[1]:.{digits}f})" if ci else "")


def row(out: Path, label: str, run: str | None, eval_dir: str) -> str | None:
    metrics_path = out / eval_dir / "metrics.json"
    if not metrics_path.is_file():
        return None
    m = json.loads(metrics_path.read_text())
    ci = m.get("ci95", {})
    fit = ""
    if run and (out / run / "train_metrics.json").is_file():
        t = json.loads((out / run / "train_metrics.json").read_text())
        fit = f"{t['fit_s']:.0f} s, {t['sequences_per_s']:,.0f} seq/s"
    lead = f"{m['lead_time_mean_s']:.3f} s"
    if "lead_time_mean_s" in ci:
        lead += f" ({ci['lead_time_mean_s'][0]:.3f}-{ci['lead_time_mean_s'][1]:.3f})"
    return (f"| {label} | {m['threshold']:.4g} | {_pct(m['far'], ci.get('far'), 3)} | {lead} | "
            f"{_pct(m['detected_before_0_1s_share'], ci.get('detected_before_0_1s_share'), 1)} | "
            f"{_pct(m['missed_share'], ci.get('missed_share'), 1)} | {fit} |")


def main() -> None:
    out = Path(sys.argv[1])
    print("| run | threshold | FAR (95% CI) | lead time (95% CI) | detected >= 0.1 s | missed | fit |")
    print("|---|---|---|---|---|---|---|")
    print("| paper, GRU t2 = T-0.1 s | | 0.04% | 0.29 s | | | |")
    print("| paper, GRU t2 = T-0.2 s | | 0.06% | 0.41 s | | | |")
    for label, run, eval_dir in ROWS:
        line = row(out, label, run, eval_dir)
        if line:
            print(line)


if __name__ == "__main__":
    main()
