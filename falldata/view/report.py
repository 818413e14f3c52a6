"""`falldata report`: one self-contained HTML page describing a dataset (and a predictor run).

The page is meant for a paper's appendix, so it carries everything inline: CSS in a
<style> block, every plot as a base64 PNG <img> (no scripts, fonts or links to fetch).
Sections, in order:

    counts          episodes, frames, valid / invalid (with reasons), falls
    factors         fall rate per failure factor (any / sole factor) and per combination
    impact          impact-time and impact-body distributions
    direction       pelvis roll/pitch at the impact step: polar plot and roll-pitch map
                    (cf. the paper's "improvement ... at various roll and pitch angles")
    confirmation    pelvis height at the end of each fall's confirmation window, and the
                    lowest pelvis height after each contact the robot recovered from
    predictor       with --predictor RUN: RUN/eval/metrics.json, FAR-vs-lead-time sweep
                    and lead-time histogram; a note instead where the run has no eval yet

Decisions:
  * Fall rates use valid episodes only: an invalid (diverged) episode is neither a fall
    nor a recovery. Rates carry a 95% Wilson interval because per-factor counts are small.
  * The impact step is the 50 Hz frame whose 4 substeps contain the first non-foot ground
    contact: frame floor(impact_time_s * fps). Its observation is taken at the step start,
    i.e. the last pose before the impact.
  * Fall direction is the horizontal projection of the pelvis z axis, from the stored
    world-frame roll r and pitch p (ZYX Euler, yaw removed): forward sin(p)cos(r), right
    sin(r). Tilt is the angle between the pelvis z axis and vertical: acos(cos r cos p).
  * The predictor section only reads files; it never runs the predictor. A sweep CSV is
    any CSV under RUN/eval/ with columns threshold, far, lead_time_mean_s; per-fall lead
    times come from any CSV there with a lead_time_s column (or a metrics.json list
    "lead_times_s"). Names are not fixed, so the report works with whatever the eval wrote.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")          # headless: the report never opens a window
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from falldata import __version__  # noqa: E402
from falldata.dataset.layout import atomic_write_bytes  # noqa: E402
from falldata.dataset.reader import Dataset, open_dataset  # noqa: E402
from falldata.errors import FalldataError  # noqa: E402

#: Figure ids (the <figure> id; its <img> has id "img-" + the same suffix).
DATASET_FIGURES = (
    "fig-factor-fall-rate",
    "fig-combination-fall-rate",
    "fig-impact-time",
    "fig-impact-body",
    "fig-fall-confirmation",
    "fig-fall-direction-polar",
    "fig-fall-direction-map",
)
PREDICTOR_FIGURES = ("fig-far-vs-lead-time", "fig-lead-time-hist")

DPI = 110
MIN_LEAD_TIME_S = 0.1          # the paper's minimum reliable detection horizon (t2 = T - 100 ms)
SWEEP_COLUMNS = {"threshold", "far", "lead_time_mean_s"}
METRIC_LABELS = {             # metrics.json key -> (label, formatter)
    "far": ("False alarm rate (FAR, share of safe steps)", lambda v: f"{100 * v:.4g} %"),
    "lead_time_mean_s": ("Mean lead time (first alarm to impact)", lambda v: f"{v:.3f} s"),
    "detected_before_0_1s_share": ("Falls detected at least 0.1 s before impact", lambda v: f"{100 * v:.1f} %"),
    "missed_share": ("Falls missed (no alarm before impact)", lambda v: f"{100 * v:.1f} %"),
    "threshold": ("Decision threshold", lambda v: f"{v:.4g}"),
    "n_safe_steps": ("Safe steps evaluated", lambda v: f"{int(v)}"),
    "n_falls": ("Falls evaluated", lambda v: f"{int(v)}"),
}


# --------------------------------------------------------------------------- statistics


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion; (nan, nan) for no trials."""
    if trials == 0:
        return math.nan, math.nan
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _with_rate(frame: pl.DataFrame) -> pl.DataFrame:
    """Add fall_rate and its Wilson interval to a table with `episodes` and `falls` columns."""
    bounds = [wilson_interval(f, n) for f, n in zip(frame["falls"], frame["episodes"])]
    return frame.with_columns(
        fall_rate=pl.when(pl.col("episodes") > 0).then(pl.col("falls") / pl.col("episodes")),
        rate_low=pl.Series([b[0] for b in bounds], dtype=pl.Float64),
        rate_high=pl.Series([b[1] for b in bounds], dtype=pl.Float64),
    )


def factor_names(dataset: Dataset, episodes: pl.DataFrame) -> list[str]:
    names = dataset.manifest.get("factor_names")
    return list(names) if names else sorted(c.removeprefix("factor.") for c in episodes.columns if c.startswith("factor."))


def _count_outcome(episodes: pl.DataFrame, outcome: str) -> int:
    """Episodes of one outcome class (datasets from before falldata 0.2 have no `outcome`: 0)."""
    return int((episodes["outcome"] == outcome).sum()) if "outcome" in episodes.columns else 0


def factor_table(episodes: pl.DataFrame, names: list[str]) -> pl.DataFrame:
    """Per factor, over valid episodes: with the factor at all, and as the only factor."""
    valid = episodes.filter(pl.col("valid"))
    rows = []
    for name in names:
        has = valid.filter(pl.col(f"factor.{name}"))
        sole = has.filter(pl.col("n_factors") == 1)
        rows.append({"factor": name, "episodes": has.height, "falls": int(has["fell"].sum()),
                     "sole_episodes": sole.height, "sole_falls": int(sole["fell"].sum()),
                     "sole_recovered_contact": _count_outcome(sole, "recovered_contact")})
    schema = {"factor": pl.String, **{c: pl.Int64 for c in ("episodes", "falls", "sole_episodes", "sole_falls",
                                                              "sole_recovered_contact")}}
    table = _with_rate(pl.DataFrame(rows, schema=schema))
    sole_bounds = [wilson_interval(f, n) for f, n in zip(table["sole_falls"], table["sole_episodes"])]
    return table.with_columns(
        sole_fall_rate=pl.when(pl.col("sole_episodes") > 0).then(pl.col("sole_falls") / pl.col("sole_episodes")),
        sole_rate_low=pl.Series([b[0] for b in sole_bounds], dtype=pl.Float64),
        sole_rate_high=pl.Series([b[1] for b in sole_bounds], dtype=pl.Float64),
    )


def combination_table(episodes: pl.DataFrame) -> pl.DataFrame:
    """Per exact factor set (names sorted, joined by '+'), over valid episodes."""
    valid = episodes.filter(pl.col("valid")).with_columns(
        combination=pl.col("factors").list.sort().list.join("+").replace("", "(none)"))
    table = (valid.group_by("combination")
             .agg(n_factors=pl.col("n_factors").first(), episodes=pl.len(), falls=pl.col("fell").sum().cast(pl.Int64))
             .sort(["n_factors", "combination"]))
    return _with_rate(table.with_columns(pl.col("episodes").cast(pl.Int64)))


def fall_directions(dataset: Dataset, episodes: pl.DataFrame) -> pl.DataFrame:
    """Per valid fall: impact frame, pelvis roll/pitch there, tilt, azimuth, peak contact force after it.

    Columns: episode_index, impact_time_s, impact_body, impact_frame, roll_rad, pitch_rad,
    tilt_rad, azimuth_rad (clockwise from forward: right = +pi/2), peak_contact_force_n
    (max over bodies and frames from the impact step to the episode end).
    """
    fps = float(dataset.info["fps"])
    falls = (episodes.filter(pl.col("valid") & pl.col("fell"))
             .select("episode_index", "impact_time_s", "impact_body")
             # +1e-6: impact times are sim-step multiples; keep 3.32 s * 50 from flooring to 165.
             .with_columns(impact_frame=(pl.col("impact_time_s") * fps + 1e-6).floor().cast(pl.Int64)))
    columns = ["episode_index", "frame_index", "observation.pelvis_roll_pitch", "peak.contact_force_n"]
    empty = falls.with_columns(**{c: pl.lit(None, pl.Float64) for c in
                                  ("roll_rad", "pitch_rad", "tilt_rad", "azimuth_rad", "peak_contact_force_n")})
    if falls.height == 0:
        return empty
    per_fall = (
        dataset.frames(columns)
        .filter(pl.col("episode_index").is_in(falls["episode_index"].implode()))
        .join(falls.lazy().select("episode_index", "impact_frame"), on="episode_index")
        .filter(pl.col("frame_index") >= pl.col("impact_frame"))
        .group_by("episode_index")
        .agg(pose=pl.col("observation.pelvis_roll_pitch").sort_by("frame_index").first(),
             first_frame=pl.col("frame_index").min(),
             peak_contact_force_n=pl.col("peak.contact_force_n").arr.max().max().cast(pl.Float64))
        .collect()
    )
    out = falls.join(per_fall, on="episode_index", how="left").sort("episode_index")
    broken = out.filter(pl.col("first_frame").is_null() | (pl.col("first_frame") != pl.col("impact_frame")))
    if broken.height:
        raise FalldataError(f"dataset {dataset.root}: episode {broken['episode_index'][0]} has no frame at its impact step")
    roll = out["pose"].arr.get(0).cast(pl.Float64).to_numpy()
    pitch = out["pose"].arr.get(1).cast(pl.Float64).to_numpy()
    return out.drop("pose", "first_frame").with_columns(
        roll_rad=pl.Series(roll), pitch_rad=pl.Series(pitch),
        tilt_rad=pl.Series(np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))),
        azimuth_rad=pl.Series(np.arctan2(np.sin(roll), np.sin(pitch) * np.cos(roll))),
    ).select(empty.columns)


def window_end_heights(dataset: Dataset, episodes: pl.DataFrame) -> pl.DataFrame:
    """Per valid fall: pelvis height (m) and tilt (rad) at the end of its confirmation window.

    The window's end is T + window_s of the dataset's fall confirmation (falldata.sim.falls),
    read at the last recorded frame at or before it. Columns: episode_index, impact_body,
    height_m, tilt_rad. Empty for datasets without a recorded confirmation window.
    """
    window_s = (dataset.manifest.get("config", {}).get("fall") or {}).get("window_s")
    falls = episodes.filter(pl.col("valid") & pl.col("fell")).select("episode_index", "impact_time_s", "impact_body")
    schema = {"episode_index": pl.Int64, "impact_body": pl.String, "height_m": pl.Float64, "tilt_rad": pl.Float64}
    if window_s is None or falls.height == 0:
        return pl.DataFrame(schema=schema)
    fps = float(dataset.info["fps"])
    target = falls.with_columns(end_frame=((pl.col("impact_time_s") + window_s) * fps + 1e-6).floor().cast(pl.Int64))
    rows = (dataset.frames(["episode_index", "frame_index", "privileged.root_pos", "observation.pelvis_roll_pitch"])
            .filter(pl.col("episode_index").is_in(falls["episode_index"].implode()))
            .join(target.lazy().select("episode_index", "end_frame"), on="episode_index")
            .filter(pl.col("frame_index") <= pl.col("end_frame"))
            .group_by("episode_index")
            .agg(pos=pl.col("privileged.root_pos").sort_by("frame_index").last(),
                 pose=pl.col("observation.pelvis_roll_pitch").sort_by("frame_index").last())
            .collect())
    out = falls.join(rows, on="episode_index").sort("episode_index")
    roll = out["pose"].arr.get(0).cast(pl.Float64).to_numpy()
    pitch = out["pose"].arr.get(1).cast(pl.Float64).to_numpy()
    return pl.DataFrame({
        "episode_index": out["episode_index"], "impact_body": out["impact_body"],
        "height_m": out["pos"].arr.get(2).cast(pl.Float64),
        "tilt_rad": np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0)),
    }, schema=schema)


def recovered_contact_heights(episodes: pl.DataFrame) -> np.ndarray:
    """Lowest pelvis height (m) in the window of every contact that did not become a fall."""
    if "contact_events_json" not in episodes.columns:
        return np.zeros(0)
    heights = [e["min_pelvis_height_m"] for raw in episodes.filter(pl.col("valid"))["contact_events_json"]
               for e in json.loads(raw or "[]") if not e["became_fall"]]
    return np.asarray(heights, dtype=np.float64)


def plot_confirmation_heights(window_end: pl.DataFrame, contacts_min_m: np.ndarray, thresholds: dict) -> str:
    """Pelvis height 1 s after each fall's first contact, and the lowest pelvis of contacts without a fall."""
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    bins = np.linspace(0.0, 0.9, 46)
    if window_end.height or contacts_min_m.size:
        ax.hist(window_end["height_m"].to_numpy(), bins=bins, color="tab:red", alpha=0.7,
                label=f"falls: pelvis at window end ({window_end.height})")
        ax.hist(contacts_min_m, bins=bins, color="tab:green", alpha=0.7,
                label=f"contacts without a fall: lowest pelvis ({contacts_min_m.size})")
        for name, value in thresholds.items():
            ax.axvline(value, color="0.3", ls="--", lw=1)
            ax.text(value, ax.get_ylim()[1] * 0.95, f" {name}", fontsize=8, va="top")
        _legend_above(ax, 1)
    else:
        _placeholder(ax, "no falls and no contact events")
    ax.set_xlabel("pelvis height [m]")
    ax.set_ylabel("count")
    return _png(fig)


def direction_sectors(directions: pl.DataFrame) -> dict[str, int]:
    """Falls per 90-degree sector centred on forward / right / backward / left."""
    azimuth_deg = np.degrees(directions["azimuth_rad"].to_numpy())
    sector = np.floor(((azimuth_deg + 45.0) % 360.0) / 90.0).astype(int)
    return {name: int((sector == k).sum()) for k, name in enumerate(("forward", "right", "backward", "left"))}


# --------------------------------------------------------------------------- predictor run


@dataclass
class PredictorEval:
    run: Path
    metrics: dict | None = None
    sweep: pl.DataFrame | None = None
    sweep_png: Path | None = None
    lead_times_s: np.ndarray | None = None      # per evaluated fall; nan = missed
    notes: list[str] = field(default_factory=list)


def _read_csv(path: Path, n_rows: int | None = None) -> pl.DataFrame:
    try:
        return pl.read_csv(path, n_rows=n_rows) if path.stat().st_size else pl.DataFrame()
    except (pl.exceptions.PolarsError, OSError) as exc:
        raise FalldataError(f"cannot read {path}: {str(exc).splitlines()[0]}") from None


def _float_column(frame: pl.DataFrame, column: str, path: Path) -> np.ndarray:
    try:
        return frame[column].cast(pl.Float64).fill_null(np.nan).to_numpy()
    except pl.exceptions.PolarsError:
        raise FalldataError(f"{path}: column {column} is not numeric") from None


def load_predictor_eval(run: Path) -> PredictorEval:
    """Whatever RUN/eval/ holds now; missing pieces become notes, malformed ones errors."""
    run = Path(run)
    if not run.is_dir():
        raise FalldataError(f"predictor run not found: {run}")
    result, eval_dir = PredictorEval(run=run), run / "eval"
    if not eval_dir.is_dir():
        result.notes.append(f"Run {run} has no eval yet ({eval_dir} does not exist): evaluate the predictor, "
                            "then rebuild this report.")
        return result
    metrics_path = eval_dir / "metrics.json"
    if metrics_path.is_file():
        try:
            result.metrics = json.loads(metrics_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FalldataError(f"{metrics_path} is not valid JSON ({exc})") from None
        if not isinstance(result.metrics, dict):
            raise FalldataError(f"{metrics_path} is not a JSON object")
    else:
        result.notes.append(f"Run {run} has no {metrics_path.relative_to(run)} yet: the headline metrics are missing.")
    for csv in sorted(eval_dir.glob("*.csv")):
        columns = set(_read_csv(csv, n_rows=0).columns)
        if SWEEP_COLUMNS <= columns and result.sweep is None:
            sweep = _read_csv(csv)
            result.sweep = pl.DataFrame({c: _float_column(sweep, c, csv) for c in ("threshold", "far", "lead_time_mean_s")})
            result.sweep = result.sweep.sort("threshold") if sweep.height else None
        elif "lead_time_s" in columns and result.lead_times_s is None:
            result.lead_times_s = _float_column(_read_csv(csv), "lead_time_s", csv)
    if result.lead_times_s is None and result.metrics and isinstance(result.metrics.get("lead_times_s"), list):
        result.lead_times_s = np.array([np.nan if v is None else v for v in result.metrics["lead_times_s"]], float)
    if result.sweep is None:
        pngs = sorted(p for p in eval_dir.glob("*.png") if "sweep" in p.name or "far" in p.name.lower())
        result.sweep_png = pngs[0] if pngs else None
        if result.sweep_png is None:
            result.notes.append(f"Run {run} has no threshold sweep under eval/ (a CSV with columns "
                                "threshold, far, lead_time_mean_s): the FAR-vs-lead-time curve is missing.")
    if result.lead_times_s is None:
        result.notes.append(f"Run {run} has no per-fall lead times under eval/ (a CSV with a lead_time_s column): "
                            "the lead-time histogram is missing.")
    return result


# --------------------------------------------------------------------------- figures


def _png(fig: plt.Figure) -> str:
    """Render and close `fig`; a data: URI to put in <img src>."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _placeholder(ax: plt.Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=12, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _legend_above(ax: plt.Axes, ncol: int) -> None:
    # Above the axes: inside, it would cover the bars of whichever rows sit in that corner.
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=ncol, fontsize=8, frameon=False)


def _rate_bars(ax: plt.Axes, labels: list[str], table: pl.DataFrame, rate: str, low: str, high: str,
               n: str, falls: str, color: str, offset: float = 0.0, height: float = 0.8, label: str | None = None) -> None:
    y = np.arange(len(labels)) + offset
    values = table[rate].fill_null(0.0).to_numpy() * 100
    err = np.vstack([values - table[low].fill_nan(0.0).fill_null(0.0).to_numpy() * 100,
                     table[high].fill_nan(0.0).fill_null(0.0).to_numpy() * 100 - values]).clip(0)
    ax.barh(y, values, height=height, xerr=err, color=color, ecolor="0.3", capsize=2, label=label)
    for yi, v, f, e in zip(y, values, table[falls], table[n]):
        ax.text(102, yi, f"{f}/{e}", va="center", fontsize=8, color="0.25")


def plot_factor_fall_rate(factors: pl.DataFrame) -> str:
    """Fall rate per factor: episodes with the factor, and with it as the only factor."""
    labels = factors["factor"].to_list()
    fig, ax = plt.subplots(figsize=(8.5, 0.55 * len(labels) + 1.4))
    _rate_bars(ax, labels, factors, "fall_rate", "rate_low", "rate_high", "episodes", "falls",
               "tab:red", offset=-0.2, height=0.38, label="with factor (any combination)")
    _rate_bars(ax, labels, factors, "sole_fall_rate", "sole_rate_low", "sole_rate_high", "sole_episodes", "sole_falls",
               "tab:blue", offset=0.2, height=0.38, label="only factor")
    return _rate_axes(fig, ax, labels, "Fall rate per failure factor", legend_columns=2)


def _rate_axes(fig, ax, labels: list[str], title: str, legend_columns: int, fontsize=None) -> str:
    """Finish a horizontal fall-rate bar chart (one row per label, 0-100 % plus the count column)."""
    ax.set_yticks(np.arange(len(labels)), labels, fontsize=fontsize)
    ax.invert_yaxis()
    ax.set_xlim(0, 115)
    ax.set_xlabel("fall rate [%] (95% Wilson interval; falls/episodes at right)")
    _legend_above(ax, ncol=legend_columns)
    ax.set_title(title, pad=26)
    return _png(fig)


def plot_combination_fall_rate(combinations: pl.DataFrame) -> str:
    labels = combinations["combination"].to_list()
    fig, ax = plt.subplots(figsize=(8.5, 0.3 * len(labels) + 1.4))
    colors = {1: "tab:blue", 2: "tab:orange", 3: "tab:red"}
    for k in sorted(set(combinations["n_factors"].to_list())):
        rows = combinations.with_row_index("row").filter(pl.col("n_factors") == k)
        y = rows["row"].to_numpy()
        values = rows["fall_rate"].fill_null(0.0).to_numpy() * 100
        err = np.vstack([values - rows["rate_low"].fill_nan(0.0).to_numpy() * 100,
                         rows["rate_high"].fill_nan(0.0).to_numpy() * 100 - values]).clip(0)
        ax.barh(y, values, xerr=err, color=colors.get(k, "tab:purple"), ecolor="0.3", capsize=2,
                label=f"{k} factor{'s' if k != 1 else ''}")
        for yi, f, e in zip(y, rows["falls"], rows["episodes"]):
            ax.text(102, yi, f"{f}/{e}", va="center", fontsize=7, color="0.25")
    return _rate_axes(fig, ax, labels, "Fall rate per factor combination", legend_columns=3, fontsize=8)


def plot_impact_time(episodes: pl.DataFrame) -> str:
    """Impact time from episode start, and from the first factor onset."""
    falls = episodes.filter(pl.col("valid") & pl.col("fell"))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    if falls.height == 0:
        for ax in axes:
            _placeholder(ax, "no falls in this dataset")
    else:
        since_start = falls["impact_time_s"].to_numpy()
        since_onset = (falls["impact_time_s"] - falls["onset_s"]).drop_nulls().to_numpy()
        for ax, values, xlabel in ((axes[0], since_start, "impact time since episode start [s]"),
                                   (axes[1], since_onset, "impact time since first factor onset [s]")):
            ax.hist(values, bins=min(30, max(5, len(values) // 3)), color="tab:red", alpha=0.85, edgecolor="white")
            ax.axvline(np.median(values), color="0.2", ls="--", lw=1, label=f"median {np.median(values):.2f} s")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("falls")
            ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
            ax.legend(fontsize=8)
    fig.suptitle("Impact-time distribution")
    return _png(fig)


def plot_impact_body(episodes: pl.DataFrame) -> str:
    counts = (episodes.filter(pl.col("valid") & pl.col("fell")).group_by("impact_body").len()
              .sort(["len", "impact_body"], descending=[True, False]))
    fig, ax = plt.subplots(figsize=(8.5, 0.32 * max(counts.height, 3) + 1.2))
    if counts.height == 0:
        _placeholder(ax, "no falls in this dataset")
    else:
        labels = counts["impact_body"].fill_null("(unknown)").to_list()
        ax.barh(np.arange(counts.height), counts["len"].to_numpy(), color="tab:purple")
        ax.set_yticks(np.arange(counts.height), labels, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("falls (first non-foot body to touch the ground)")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_title("Impact body distribution")
    return _png(fig)


def plot_fall_direction_polar(directions: pl.DataFrame) -> str:
    """Azimuth (forward up, right to the right) vs tilt at the impact step, coloured by peak force."""
    fig = plt.figure(figsize=(6.2, 5.4))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)          # clockwise, so "right" is on the right
    ax.set_xticks(np.radians([0, 90, 180, 270]), ["forward", "right", "backward", "left"])
    if directions.height == 0:
        ax.text(0.5, 0.5, "no falls in this dataset", ha="center", va="center", transform=ax.transAxes, color="0.4")
    else:
        points = ax.scatter(directions["azimuth_rad"].to_numpy(), np.degrees(directions["tilt_rad"].to_numpy()),
                            c=directions["peak_contact_force_n"].to_numpy(), cmap="viridis", s=28,
                            edgecolors="k", linewidths=0.3)
        fig.colorbar(points, ax=ax, pad=0.1, shrink=0.8, label="peak contact force after impact [N]")
        ax.set_rlabel_position(135)
    ax.set_title("Fall direction at impact (radius: pelvis tilt [deg])", pad=18)
    return _png(fig)


def plot_fall_direction_map(directions: pl.DataFrame) -> str:
    """Roll-pitch map at the impact step, as in the paper's directional figure."""
    fig, ax = plt.subplots(figsize=(6.2, 5.4))
    if directions.height == 0:
        _placeholder(ax, "no falls in this dataset")
    else:
        roll_deg = np.degrees(directions["roll_rad"].to_numpy())
        pitch_deg = np.degrees(directions["pitch_rad"].to_numpy())
        limit = max(10.0, float(np.ceil(max(np.abs(roll_deg).max(), np.abs(pitch_deg).max()) / 10.0) * 10.0))
        points = ax.scatter(roll_deg, pitch_deg, c=directions["peak_contact_force_n"].to_numpy(), cmap="viridis",
                            s=28, edgecolors="k", linewidths=0.3)
        fig.colorbar(points, ax=ax, label="peak contact force after impact [N]")
        ax.axhline(0, color="0.7", lw=0.8)
        ax.axvline(0, color="0.7", lw=0.8)
        ax.set_xlim(-limit, limit)
        ax.set_ylim(-limit, limit)
        ax.set_aspect("equal")
        ax.set_xlabel("pelvis roll at impact [deg] (+: leaning right)")
        ax.set_ylabel("pelvis pitch at impact [deg] (+: leaning forward)")
    ax.set_title("Roll-pitch map at impact")
    return _png(fig)


def plot_far_vs_lead_time(sweep: pl.DataFrame, operating_threshold: float | None) -> str:
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    lead_s, far_pct = sweep["lead_time_mean_s"].to_numpy(), sweep["far"].to_numpy() * 100
    ax.plot(lead_s, far_pct, "-o", color="tab:blue", ms=4, label="threshold sweep")
    for i in np.unique(np.linspace(0, len(sweep) - 1, min(len(sweep), 6)).round().astype(int)):
        ax.annotate(f"{sweep['threshold'][int(i)]:.3g}", (lead_s[i], far_pct[i]), textcoords="offset points",
                    xytext=(4, 4), fontsize=7, color="0.35")
    if operating_threshold is not None:
        at = int(np.argmin(np.abs(sweep["threshold"].to_numpy() - operating_threshold)))
        ax.plot(lead_s[at], far_pct[at], "*", color="tab:red", ms=14, label=f"operating threshold {operating_threshold:.3g}")
    positive = far_pct[far_pct > 0]
    # symlog: a sweep usually reaches FAR = 0 at high thresholds, which a log axis cannot show.
    ax.set_yscale("symlog", linthresh=float(positive.min()) if positive.size else 1e-3)
    ax.set_xlabel("mean lead time [s]")
    ax.set_ylabel("false alarm rate [% of safe steps]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("FAR vs lead time (labels: threshold)")
    return _png(fig)


def plot_lead_time_histogram(lead_times_s: np.ndarray) -> str:
    detected = lead_times_s[np.isfinite(lead_times_s)]
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    if detected.size == 0:
        _placeholder(ax, "no fall detected before impact")
    else:
        ax.hist(detected, bins=min(30, max(5, detected.size // 3)), color="tab:green", edgecolor="white")
        ax.axvline(MIN_LEAD_TIME_S, color="tab:red", ls="--", lw=1, label=f"{MIN_LEAD_TIME_S:g} s horizon")
        ax.axvline(detected.mean(), color="0.2", ls=":", lw=1.2, label=f"mean {detected.mean():.3f} s")
        ax.set_xlabel("lead time: first alarm to impact [s]")
        ax.set_ylabel("falls")
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.legend(fontsize=8)
    missed = int((~np.isfinite(lead_times_s)).sum())
    ax.set_title(f"Lead-time distribution ({detected.size} detected, {missed} missed)")
    return _png(fig)


# --------------------------------------------------------------------------- HTML

CSS = """
body { font-family: 'DejaVu Sans', Helvetica, Arial, sans-serif; max-width: 1000px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; } td { white-space: nowrap; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1.2em 0; } .row { display: flex; gap: 1em; } .row figure { flex: 1 1 0; min-width: 0; }
figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-size: 0.88em; color: #444; margin-top: 0.3em; }
.note { background: #fff6d8; border-left: 4px solid #e0b000; padding: 0.5em 0.8em; margin: 0.8em 0; }
.meta { color: #555; font-size: 0.9em; }
"""


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _pct(value: float | None) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{100 * value:.1f} %"


def _ci(low: float | None, high: float | None) -> str:
    if low is None or high is None or math.isnan(low):
        return "–"
    return f"{100 * low:.0f}–{100 * high:.0f} %"


def _figure(fig_id: str, src: str, alt: str, caption: str) -> str:
    suffix = fig_id.removeprefix("fig-")
    return (f'<figure id="{fig_id}"><img id="img-{suffix}" alt="{_e(alt)}" src="{src}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _counts_section(dataset: Dataset, episodes: pl.DataFrame) -> str:
    valid = episodes.filter(pl.col("valid"))
    n_falls, n_valid = int(valid["fell"].sum()), valid.height
    frames = int(episodes["length"].sum())
    rows = [
        ("episodes", "Episodes", episodes.height),
        ("valid", "Valid episodes", n_valid),
        ("invalid", "Invalid episodes (diverged simulation, excluded below)", episodes.height - n_valid),
        ("falls", "Falls (a non-foot contact, then down 1 s later: falldata.sim.falls)", n_falls),
        ("recoveries", "Recoveries (valid episodes without a confirmed fall)", n_valid - n_falls),
        ("recovered_contact", "  of which recovered with contact (a non-foot contact, then walked on)",
         _count_outcome(valid, "recovered_contact")),
        ("recovered", "  of which recovered without any non-foot contact", _count_outcome(valid, "recovered")),
        ("frames", f"Frames ({dataset.info.get('fps', '?')} Hz)", frames),
    ]
    body = "".join(f'<tr><td>{_e(label)}</td><td data-count="{key}">{value}</td></tr>' for key, label, value in rows)
    low, high = wilson_interval(n_falls, n_valid)
    body += (f'<tr><td>Fall rate (falls / valid episodes)</td><td data-count="fall_rate">'
             f'{_pct(n_falls / n_valid if n_valid else None)} (95% CI {_ci(low, high)})</td></tr>')
    body += f"<tr><td>Simulated time</td><td>{frames / float(dataset.info.get('fps', 50)) / 60:.1f} min</td></tr>"
    html_out = ('<h2 id="counts">Episode and fall counts</h2>'
                f'<table id="table-counts"><tr><th>quantity</th><th>value</th></tr>{body}</table>')
    invalid = episodes.filter(~pl.col("valid")).group_by("invalid_reason").len().sort("len", descending=True)
    if invalid.height:
        reasons = "".join(f'<tr><td>{_e(r or "(unknown)")}</td><td>{n}</td></tr>'
                          for r, n in zip(invalid["invalid_reason"], invalid["len"]))
        html_out += f'<table id="table-invalid"><tr><th>invalid reason</th><th>episodes</th></tr>{reasons}</table>'
    return html_out


def _factor_section(factors: pl.DataFrame, combinations: pl.DataFrame) -> str:
    rows = "".join(
        f'<tr data-factor="{_e(r["factor"])}" data-episodes="{r["episodes"]}" data-falls="{r["falls"]}">'
        f'<td>{_e(r["factor"])}</td><td>{r["episodes"]}</td><td>{r["falls"]}</td><td>{_pct(r["fall_rate"])}</td>'
        f'<td>{_ci(r["rate_low"], r["rate_high"])}</td><td>{r["sole_episodes"]}</td><td>{r["sole_falls"]}</td>'
        f'<td>{_pct(r["sole_fall_rate"])}</td><td>{r["sole_recovered_contact"]}</td>'
        f'<td>{r["sole_episodes"] - r["sole_falls"] - r["sole_recovered_contact"]}</td></tr>'
        for r in factors.iter_rows(named=True))
    factor_html = ('<table id="table-factors"><tr><th>factor</th><th>episodes</th><th>falls</th><th>fall rate</th>'
                   '<th>95% CI</th><th>episodes (only factor)</th><th>falls (only factor)</th>'
                   '<th>fall rate (only factor)</th><th>recovered with contact (only factor)</th>'
                   f'<th>recovered (only factor)</th></tr>{rows}</table>')
    combo_rows = "".join(
        f'<tr data-combination="{_e(r["combination"])}" data-episodes="{r["episodes"]}" data-falls="{r["falls"]}">'
        f'<td>{_e(r["combination"])}</td><td>{r["n_factors"]}</td><td>{r["episodes"]}</td><td>{r["falls"]}</td>'
        f'<td>{_pct(r["fall_rate"])}</td><td>{_ci(r["rate_low"], r["rate_high"])}</td></tr>'
        for r in combinations.iter_rows(named=True))
    combo_html = ('<table id="table-combinations"><tr><th>factor combination</th><th>factors</th><th>episodes</th>'
                  f'<th>falls</th><th>fall rate</th><th>95% CI</th></tr>{combo_rows}</table>')
    return (
        '<h2 id="factors">Failure factors</h2>'
        "<p>Counts over valid episodes. An episode samples one to several factors; “with factor” counts every "
        "episode that has it, “only factor” those where it is the sole factor.</p>"
        + factor_html
        + _figure("fig-factor-fall-rate", plot_factor_fall_rate(factors), "Fall rate per failure factor",
                  "Fall rate per failure factor, with the factor in any combination (red) and alone (blue). "
                  "Error bars: 95% Wilson intervals.")
        + '<h3 id="combinations">Factor combinations</h3>' + combo_html
        + _figure("fig-combination-fall-rate", plot_combination_fall_rate(combinations),
                  "Fall rate per factor combination",
                  "Fall rate per exact set of sampled factors, coloured by the number of factors.")
    )


def _impact_section(episodes: pl.DataFrame, directions: pl.DataFrame) -> str:
    sectors = direction_sectors(directions)
    sector_rows = "".join(f'<tr><td>{name}</td><td data-sector="{name}">{n}</td></tr>' for name, n in sectors.items())
    tilt_deg = np.degrees(directions["tilt_rad"].to_numpy()) if directions.height else np.array([])
    tilt_text = (f"Median pelvis tilt at the impact step: {np.median(tilt_deg):.1f}° "
                 f"(range {tilt_deg.min():.1f}–{tilt_deg.max():.1f}°).") if tilt_deg.size else "No falls."
    return (
        '<h2 id="impact">Impact</h2>'
        + _figure("fig-impact-time", plot_impact_time(episodes), "Impact-time distribution",
                  "Time of the first non-foot ground contact, from the episode start (left) and from the first "
                  "factor onset (right).")
        + _figure("fig-impact-body", plot_impact_body(episodes), "Impact body distribution",
                  "Body that made the first non-foot ground contact, per fall.")
        + '<h2 id="direction">Fall direction</h2>'
        f"<p>Pelvis roll and pitch (world frame, yaw removed) at the impact step. {_e(tilt_text)}</p>"
        f'<table id="table-direction"><tr><th>direction (±45°)</th><th>falls</th></tr>{sector_rows}</table>'
        + '<div class="row">'
        + _figure("fig-fall-direction-polar", plot_fall_direction_polar(directions), "Fall direction polar plot",
                  "Direction of the pelvis tilt at impact (forward up, right to the right; radius: tilt from "
                  "vertical), coloured by the peak ground contact force over all bodies from the impact to the "
                  "episode end.")
        + _figure("fig-fall-direction-map", plot_fall_direction_map(directions), "Roll-pitch map at impact",
                  "Pelvis roll and pitch at the impact step, coloured by the peak contact force after impact "
                  "(the axes of the paper's directional improvement figure).") + "</div>"
    )


def _predictor_section(pred: PredictorEval) -> str:
    out = f'<h2 id="predictor">Fall predictor</h2><p class="meta">Run: <code>{_e(pred.run)}</code></p>'
    out += "".join(f'<p class="note">{_e(note)}</p>' for note in pred.notes)
    if pred.metrics:
        rows = ""
        for key, value in pred.metrics.items():
            if key not in METRIC_LABELS and not isinstance(value, (int, float, str)):
                continue            # lists / nested objects stay in metrics.json
            label, fmt = METRIC_LABELS.get(key, (key, str))
            try:
                shown = fmt(value)
            except (TypeError, ValueError):
                shown = str(value)
            rows += f'<tr><td>{_e(label)}</td><td data-metric="{_e(key)}">{_e(shown)}</td></tr>'
        out += f'<table id="table-predictor"><tr><th>metric (eval/metrics.json)</th><th>value</th></tr>{rows}</table>'
    threshold = pred.metrics.get("threshold") if pred.metrics else None
    if pred.sweep is not None:
        out += _figure("fig-far-vs-lead-time", plot_far_vs_lead_time(pred.sweep, threshold), "FAR vs lead time",
                       "False alarm rate against mean lead time over the decision-threshold sweep; the star is the "
                       "operating threshold of metrics.json.")
    elif pred.sweep_png is not None:
        src = "data:image/png;base64," + base64.b64encode(pred.sweep_png.read_bytes()).decode("ascii")
        out += _figure("fig-far-vs-lead-time", src, "FAR vs lead time",
                       f"Threshold sweep as plotted by the eval ({_e(pred.sweep_png.name)}).")
    if pred.lead_times_s is not None:
        out += _figure("fig-lead-time-hist", plot_lead_time_histogram(pred.lead_times_s), "Lead-time histogram",
                       "Time from the first alarm to the impact, per evaluated fall, at the operating threshold.")
    return out


def _confirmation_section(dataset: Dataset, episodes: pl.DataFrame) -> str:
    """Are the falls falls? Pelvis height at the end of every fall's confirmation window."""
    window_end = window_end_heights(dataset, episodes)
    contacts = recovered_contact_heights(episodes)
    fall = dataset.manifest.get("config", {}).get("fall") or {}
    high = int((window_end["height_m"] > 0.6).sum()) if window_end.height else 0
    upright_high = (int(((window_end["height_m"] > 0.6) & (window_end["tilt_rad"] < np.deg2rad(60))).sum())
                    if window_end.height else 0)
    thresholds = {k: v for k, v in (("fall below", fall.get("min_pelvis_height_m")),
                                    ("resting below", fall.get("resting_pelvis_height_m"))) if v is not None}
    text = (f"{window_end.height} falls: {high} with the pelvis above 0.6 m at the end of the confirmation window "
            f"({fall.get('window_s', '?')} s after the first non-foot contact), {upright_high} of them upright "
            f"(pelvis tilt below 60°). {contacts.size} non-foot contacts were not followed by a fall.")
    return ('<h2 id="confirmation">Fall confirmation</h2>'
            f'<p data-window-end-high="{high}">{_e(text)}</p>'
            + _figure("fig-fall-confirmation", plot_confirmation_heights(window_end, contacts, thresholds),
                      "Pelvis height after contacts",
                      "Red: pelvis height at the end of each fall's confirmation window. Green: lowest pelvis "
                      "height within the window of each contact that the robot recovered from."))


def render_report(dataset: Dataset, predictor: PredictorEval | None = None) -> str:
    """The complete HTML page as a string."""
    episodes = dataset.episodes()
    names = factor_names(dataset, episodes)
    directions = fall_directions(dataset, episodes)
    config = dataset.manifest.get("config", {})
    meta = (f"Dataset <code>{_e(dataset.root.resolve())}</code>"
            f" · falldata {_e(dataset.manifest.get('falldata_version', '?'))}"
            f" · config {_e(dataset.manifest.get('config_hash', '?'))} · seed {_e(config.get('seed', '?'))}"
            f" · policy {_e(config.get('policy', '?'))} · report by falldata {_e(__version__)},"
            f" {dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}")
    body = (
        f"<h1>falldata report: {_e(dataset.root.resolve().name)}</h1><p class=\"meta\">{meta}</p>"
        + _counts_section(dataset, episodes)
        + _factor_section(factor_table(episodes, names), combination_table(episodes))
        + _impact_section(episodes, directions)
        + _confirmation_section(dataset, episodes)
        + (_predictor_section(predictor) if predictor is not None else "")
    )
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>falldata report: {_e(dataset.root.resolve().name)}'
            f"</title><style>{CSS}</style></head><body>{body}</body></html>\n")


def build_report(dataset_dir: Path, out_path: Path, predictor_run: Path | None = None) -> Path:
    """Write the self-contained HTML report of `dataset_dir` (and `predictor_run`) to `out_path`."""
    dataset = open_dataset(Path(dataset_dir))
    predictor = load_predictor_eval(Path(predictor_run)) if predictor_run is not None else None
    page = render_report(dataset, predictor)
    out_path = Path(out_path)
    if out_path.is_dir():
        raise FalldataError(f"report output {out_path} is a directory; give a file name such as report.html")
    try:
        atomic_write_bytes(out_path, page.encode("utf-8"))
    except OSError as exc:
        raise FalldataError(f"cannot write report {out_path}: {exc.strerror or exc}") from None
    return out_path
