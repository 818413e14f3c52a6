"""What the CLI verbs (cli.main) and the demo (cli.demo) share: one-line errors, the dataset
summary, the MCAP export of a dataset's first episodes.
"""

from __future__ import annotations

from pathlib import Path

import typer

from falldata.errors import FalldataError


def fail(message: str, code: int = 1) -> None:
    """`error: MESSAGE` on stderr, exit with `code`."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def run(fn, *args, **kwargs):
    """Call `fn`; a FalldataError becomes one line on stderr and exit code 1."""
    try:
        return fn(*args, **kwargs)
    except FalldataError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted; completed shards are kept and the next run resumes", 130)


def print_summary(summary, header: str = "dataset") -> None:
    """A GenerateSummary in four lines: counts, impact times, throughput."""
    import numpy as np

    impacts = np.asarray(summary.impact_times_s)
    spread = (
        f"impact time {impacts.mean():.2f} ± {impacts.std():.2f} s (min {impacts.min():.2f}, max {impacts.max():.2f})"
        if impacts.size else "impact time: no falls"
    )
    typer.echo(
        f"{header}: {summary.out_dir}\n"
        f"  episodes {summary.episodes} (new {summary.new_episodes}"
        + (f", re-simulated {summary.resimulated_episodes}" if getattr(summary, "resimulated_episodes", 0) else "")
        + f"), falls {summary.falls} "
        f"({100 * summary.falls / max(summary.episodes, 1):.0f}%), invalid {summary.invalid}, frames {summary.frames}\n"
        f"  {spread}\n"
        + (f"  throughput {summary.episodes_per_s:.2f} episodes/s over {summary.elapsed_s:.1f} s"
           if summary.new_episodes or getattr(summary, "resimulated_episodes", 0)
           else f"  already complete: nothing simulated ({summary.elapsed_s:.1f} s)")
    )


def export_first(dataset_dir: Path, count: int, falls_first: bool = False) -> list[Path]:
    """Export the first `count` episodes (falling ones first if `falls_first`) to DATASET/mcap/."""
    from falldata.dataset.reader import open_dataset
    from falldata.mcap.export import export_episodes_mcap

    episodes = run(open_dataset, dataset_dir).episodes()
    if falls_first:
        episodes = episodes.sort(["fell", "episode_index"], descending=[True, False])
    paths = run(export_episodes_mcap, dataset_dir, episodes["episode_index"].to_list()[:count])
    for path in paths:
        typer.echo(f"  wrote {path}")
    return paths
