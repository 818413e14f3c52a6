"""`falldata demo`: the whole pipeline on small defaults, one numbered line ("[k/N]") per step.

    generate         a small dataset in OUT/dataset, and one episode (a fall if there is
                     one) as MCAP in OUT/dataset/mcap/ (what `generate --mcap` does)
    label            the default label set (falldata.labels: t1 = max(2T/3, onset), t2 = T-0.1)
    train-predictor  OUT/predictor, small batches, more epochs than the paper (see README)
    eval-predictor   FAR and lead time on the validation falls
    report           OUT/report.html
    sample-init      OUT/init_states: unsafe states of the dataset (threshold 0.3)
    eval-damage      the damage table of the baselines on the first 32 states
    simulate         closed loop in OUT/closed_loop: damping as the protector on detection
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from cli.common import export_first, print_summary, run

STEPS = ("generate", "label", "train-predictor", "eval-predictor", "report", "sample-init", "eval-damage",
         "simulate")
#: fall_prob threshold of the demo's sample-init and closed loop (low: a small predictor)
THRESHOLD = 0.3
DAMAGE_STATES = 32
CLOSED_LOOP_EPISODES = 16


def _step(name: str) -> str:
    return f"[{STEPS.index(name) + 1}/{len(STEPS)}] {name}"


def run_demo(out_dir: Path, episodes: int, workers: int | None, seed: int) -> None:
    """Run every step into `out_dir`, printing one summary per step."""
    from falldata.generate import generate_dataset
    from falldata.labels import DEFAULT_T1, DEFAULT_T2, label_dataset
    from falldata.protect.closed_loop import simulate_protect
    from falldata.protect.eval_damage import eval_damage
    from falldata.protect.init_states import sample_init
    from falldata.view.report import build_report
    from predictor.evaluate import eval_predictor
    from predictor.train import train_predictor

    tty = sys.stderr.isatty()
    dataset, predictor = out_dir / "dataset", out_dir / "predictor"
    summary = run(generate_dataset, dataset, episodes=episodes, seed=seed, workers=workers, progress=tty)
    print_summary(summary, header=_step("generate"))
    paths = export_first(dataset, 1, falls_first=True)
    typer.echo(f"  view it: falldata view {paths[0]}")

    run(label_dataset, dataset)
    typer.echo(f"{_step('label')}: t1 = {DEFAULT_T1}, t2 = {DEFAULT_T2}")

    # Small data: small batches and more epochs than the paper's 5 x 4096 (see README).
    train = run(train_predictor, dataset, predictor, epochs=10, batch_size=32, seed=seed)
    typer.echo(f"{_step('train-predictor')}: {train.train_episodes} train / {train.val_episodes} val episodes, "
               f"val loss {train.val_loss:.4f}")

    metrics = run(eval_predictor, predictor, dataset)
    lead = metrics["lead_time_mean_s"]
    typer.echo(f"{_step('eval-predictor')}: FAR {100 * metrics['far']:.2f}%, lead time "
               f"{'n/a' if lead is None else f'{lead:.2f} s'} over {metrics['n_falls']} validation falls")

    report_path = run(build_report, dataset, out_dir / "report.html", predictor)
    typer.echo(f"{_step('report')}: {report_path}")

    init = out_dir / "init_states"
    manifest = run(sample_init, dataset, init, predictor, stage=2, threshold=THRESHOLD, max_per_episode=4)
    typer.echo(f"{_step('sample-init')}: kept {manifest['counts']['kept']} of {manifest['counts']['offered']} "
               f"states (threshold {THRESHOLD})")

    damage = run(eval_damage, init, ["nominal", "default-pose", "damping"], workers, limit=DAMAGE_STATES)
    typer.echo(f"{_step('eval-damage')} (first {DAMAGE_STATES} states):\n" + damage["table"])

    stats = run(simulate_protect, out_dir / "closed_loop", predictor, "damping", episodes=CLOSED_LOOP_EPISODES,
                seed=seed + 1, threshold=THRESHOLD, workers=workers, log=lambda *_: None)
    typer.echo(f"{_step('simulate')} (damping on detection, {CLOSED_LOOP_EPISODES} episodes): engaged "
               f"{stats['engaged']}, false activations {stats['false_activations']}/{stats['twin_recovered']} "
               f"recovered, falls caught before impact {stats['falls_protected_before_impact']}/{stats['twin_falls']}")
