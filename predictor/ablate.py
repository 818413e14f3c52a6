"""`falldata ablate-predictor DATASET`: the paper's Table "Ablation of fall predictor design choices".

Seven runs on one dataset, same seed (so the same 80/20 episode split) and same training
budget; each row gets its label set DATASET/labels/ablate_<t1>_<t2>/ (boundary slugs, e.g.
ablate_max_0.666667T_onset_T-0.2) and its run under OUT/<row>/ (default OUT = DATASET/ablation/):

    unmasked  MLP baseline   t1 = t2 = T-0.2 s
              GRU            t1 = t2 = T-0.2 s
              GRU            t1 = t2 = 2T/3
    masked    MLP baseline   t1 = 2T/3, t2 = T-0.2 s
              GRU            t1 = 2T/3, t2 = T-0.1 s   (the paper's predictor)
              GRU            t1 = 2T/3, t2 = T-0.2 s
              GRU            t1 = 2T/3, t2 = T-0.4 s

Every "2T/3" is the onset-aware label rule max(2T/3, onset) (falldata.labels): T counts
from the episode start, so a plain 2T/3 can precede the first factor onset and the
unmasked t1 = t2 = 2T/3 row would learn unperturbed walking as "falling".

Every row is evaluated the same way (predictor.metrics): validation split, threshold 0.5,
stable steps = recovered episodes plus t <= max(2T/3, onset) of falls, whatever the row
trained on. So the T-0.2 rows are charged for alarms in (t1, T-0.2] by neither FAR nor a
different stable set, and the 2T/3 row's alarms after t1 count as (early) detections, as in the paper.
The table goes to OUT/ablation.md (and OUT/ablation.json) and is returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from falldata.dataset.layout import atomic_write_bytes, atomic_write_json
from falldata.labels import DEFAULT_T1, label_dataset, parse_boundary
from predictor.evaluate import eval_predictor
from predictor.train import Log, train_predictor

ABLATION_DIR = "ablation"
#: The paper's t1 = 2T/3, never before the episode's first factor onset.
T1_2T3 = DEFAULT_T1


@dataclass(frozen=True)
class AblationRow:
    key: str
    arch: str
    t1: str
    t2: str
    mask: bool

    @property
    def method(self) -> str:
        name = "Baseline (MLP)" if self.arch == "mlp" else "Fall Predictor (GRU)"
        t1, t2 = (_paper_term(t) for t in (self.t1, self.t2))
        bounds = f"t1 = t2 = {t1}" if t1 == t2 else f"t1 = {t1}, t2 = {t2}"
        return f"{name} ({bounds})"

    @property
    def label_set(self) -> str:
        return f"ablate_{parse_boundary(self.t1).slug}_{parse_boundary(self.t2).slug}"


def _paper_term(expr: str) -> str:
    """The table's spelling: the paper's "2T/3" for the onset-aware rule (see the footnote)."""
    return "2T/3" if expr == T1_2T3 else expr


ROWS = (
    AblationRow("unmasked_mlp_T-0.2", "mlp", "T-0.2", "T-0.2", False),
    AblationRow("unmasked_gru_T-0.2", "gru", "T-0.2", "T-0.2", False),
    AblationRow("unmasked_gru_2T3", "gru", T1_2T3, T1_2T3, False),
    AblationRow("masked_mlp_T-0.2", "mlp", T1_2T3, "T-0.2", True),
    AblationRow("masked_gru_T-0.1", "gru", T1_2T3, "T-0.1", True),
    AblationRow("masked_gru_T-0.2", "gru", T1_2T3, "T-0.2", True),
    AblationRow("masked_gru_T-0.4", "gru", T1_2T3, "T-0.4", True),
)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.2f}%"


def _sec(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def markdown_table(results: list[tuple[AblationRow, dict]]) -> str:
    lines = ["| Method | FAR ↓ | LT (s) ↑ | detected ≥ 0.1 s | missed |", "|---|---:|---:|---:|---:|"]
    for group, masked in (("*without masked D_u*", False), ("*masked D_u*", True)):
        lines.append(f"| {group} | | | | |")
        for row, m in results:
            if row.mask == masked:
                lines.append(f"| {row.method} | {_pct(m['far'])} | {_sec(m['lead_time_mean_s'])} | "
                             f"{_pct(m['detected_before_0_1s_share'])} | {_pct(m['missed_share'])} |")
    first = results[0][1]
    lines += ["", f"Validation split: {first['n_episodes']} episodes, {first['n_falls']} falls, "
                  f"{first['n_safe_steps']} stable steps; threshold {first['threshold']:g}; stable = recovered "
                  f"episodes and t <= {first['safe_until']} of falls for every row; LT = mean over detected falls; "
                  f"2T/3 stands for {T1_2T3} (T from the episode start, onset = its first factor onset)."]
    return "\n".join(lines) + "\n"


def ablate_predictor(dataset_dir: Path, out_dir: Path | None = None, epochs: int = 5, seed: int = 0,
                     batch_size: int = 4096, threshold: float = 0.5, log: Log = None) -> str:
    """Train and evaluate the seven ablation rows; returns the Markdown table (also written)."""
    dataset_dir = Path(dataset_dir)
    out = Path(out_dir) if out_dir is not None else dataset_dir / ABLATION_DIR
    for label_set in sorted({(r.label_set, r.t1, r.t2) for r in ROWS}):
        label_dataset(dataset_dir, t1=label_set[1], t2=label_set[2], name=label_set[0])
    results = []
    for row in ROWS:
        if log:
            log(f"ablation: {row.method}, {'masked' if row.mask else 'unmasked'}")
        run_dir = out / row.key
        train_predictor(dataset_dir, run_dir, labels=row.label_set, arch=row.arch, mask=row.mask,
                        epochs=epochs, seed=seed, batch_size=batch_size)
        results.append((row, eval_predictor(run_dir, dataset_dir, split="val", threshold=threshold)))
    table = markdown_table(results)
    atomic_write_bytes(out / "ablation.md", table.encode())
    atomic_write_json(out / "ablation.json", {
        "epochs": epochs, "seed": seed, "batch_size": batch_size, "threshold": threshold,
        "rows": [{"key": r.key, "method": r.method, "arch": r.arch, "t1": r.t1, "t2": r.t2, "masked": r.mask,
                  **{k: m[k] for k in ("far", "lead_time_mean_s", "detected_before_0_1s_share", "missed_share",
                                       "early_alarm_share", "n_safe_steps", "n_falls")}}
                 for r, m in results],
    })
    return table
