"""`falldata report`: numbers match the dataset, every figure is embedded, the page renders.

The dataset is generated for real (8 episodes). The predictor run is written here from a
trivial predictor computed over the real frames (alarm when the pelvis tilt exceeds a
threshold), so its FAR / lead-time numbers are real ones, not constants.
"""

from __future__ import annotations

import base64
import io
import json
import math
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import polars as pl
import pytest

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.view.report import DATASET_FIGURES, PREDICTOR_FIGURES, build_report, fall_directions

OPERATING_TILT_DEG = 6.0
SWEEP_TILT_DEG = (2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0, 40.0, 80.0)


# --------------------------------------------------------------------------- helpers


class Page(HTMLParser):
    """Start tags with their attributes, and the text of every element that has an id or data-*."""

    def __init__(self, text: str):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self._open: list[tuple[dict, list[str]]] = []
        self.texts: list[tuple[dict, str]] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        self.tags.append((tag, attributes))
        if tag not in ("img", "meta", "br"):
            self._open.append((attributes, []))

    def handle_endtag(self, tag):
        if tag in ("img", "meta", "br") or not self._open:
            return
        attributes, parts = self._open.pop()
        text = "".join(parts).strip()
        self.texts.append((attributes, text))
        if self._open:
            self._open[-1][1].append(text)

    def handle_data(self, data):
        if self._open:
            self._open[-1][1].append(data)

    def text_of(self, **attrs) -> str:
        attrs = {k.replace("_", "-"): v for k, v in attrs.items()}
        hits = [t for a, t in self.texts if all(a.get(k) == v for k, v in attrs.items())]
        assert len(hits) == 1, f"expected one element with {attrs}, found {len(hits)}"
        return hits[0]

    def rows(self, key: str) -> dict[str, dict]:
        return {a[key]: a for tag, a in self.tags if tag == "tr" and key in a}

    def images(self) -> list[dict]:
        return [a for tag, a in self.tags if tag == "img"]


def tilt_rad(roll_pitch: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip(np.cos(roll_pitch[:, 0]) * np.cos(roll_pitch[:, 1]), -1.0, 1.0))


def tilt_predictor_eval(ds, threshold_rad: float) -> dict:
    """FAR and lead times of "alarm when tilt > threshold", with the paper's t1 = 2T/3 safe segment.

    Safe steps: every step of a recovered episode, and steps t <= 2T/3 of a fall. Lead time:
    T minus the first alarm at t <= T (none: missed). t = frame_index / fps.
    """
    fps = float(ds.info["fps"])
    safe_alarms = safe_steps = 0
    lead_times: dict[int, float] = {}
    for row in ds.episodes().filter(pl.col("valid")).iter_rows(named=True):
        frames = ds.episode_frames(row["episode_index"], ["frame_index", "observation.pelvis_roll_pitch"])
        t = frames["frame_index"] / fps
        alarm = tilt_rad(frames["observation.pelvis_roll_pitch"].astype(np.float64)) > threshold_rad
        if not row["fell"]:
            safe_alarms, safe_steps = safe_alarms + int(alarm.sum()), safe_steps + len(t)
            continue
        impact = row["impact_time_s"]
        safe = t <= 2 * impact / 3
        safe_alarms, safe_steps = safe_alarms + int(alarm[safe].sum()), safe_steps + int(safe.sum())
        hits = np.flatnonzero(alarm & (t <= impact))
        lead_times[row["episode_index"]] = float(impact - t[hits[0]]) if hits.size else math.nan
    values = np.array(list(lead_times.values()))
    detected = values[np.isfinite(values)]
    return {
        "far": safe_alarms / safe_steps,
        "lead_time_mean_s": float(detected.mean()) if detected.size else math.nan,
        "detected_before_0_1s_share": float((detected >= 0.1).sum() / len(values)),
        "missed_share": float((~np.isfinite(values)).sum() / len(values)),
        "threshold": threshold_rad,
        "n_safe_steps": safe_steps,
        "n_falls": len(values),
        "lead_times": lead_times,
    }


def write_run(ds, run: Path) -> dict:
    """A predictor run dir with eval/metrics.json, a sweep CSV and per-fall lead times."""
    (run / "eval").mkdir(parents=True)
    operating = tilt_predictor_eval(ds, math.radians(OPERATING_TILT_DEG))
    lead_times = operating.pop("lead_times")
    (run / "eval" / "metrics.json").write_text(json.dumps(operating))
    sweep = [tilt_predictor_eval(ds, math.radians(deg)) for deg in SWEEP_TILT_DEG]
    pl.DataFrame({"threshold": [s["threshold"] for s in sweep], "far": [s["far"] for s in sweep],
                  "lead_time_mean_s": [s["lead_time_mean_s"] for s in sweep]}).write_csv(run / "eval" / "sweep.csv")
    pl.DataFrame({"episode_index": list(lead_times), "lead_time_s": [None if math.isnan(v) else v for v in lead_times.values()]},
                 schema={"episode_index": pl.Int64, "lead_time_s": pl.Float64}).write_csv(run / "eval" / "lead_times.csv")
    return operating


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report") / "ds"
    generate_dataset(root, episodes=8, workers=2, seed=2, episodes_per_shard=4, progress=False)
    episodes = open_dataset(root).episodes()
    # The checks below need both outcomes; seed 2 gives 4 falls in 8 (the generator is deterministic).
    assert 0 < episodes["fell"].sum() < episodes.height, "seed 2 no longer gives both falls and recoveries"
    return root


@pytest.fixture(scope="module")
def predictor_run(dataset_dir, tmp_path_factory) -> tuple[Path, dict]:
    run = tmp_path_factory.mktemp("run") / "tilt"
    return run, write_run(open_dataset(dataset_dir), run)


@pytest.fixture(scope="module")
def report(dataset_dir, predictor_run, tmp_path_factory) -> Path:
    return build_report(dataset_dir, tmp_path_factory.mktemp("out") / "report.html", predictor_run[0])


@pytest.fixture(scope="module")
def page(report) -> Page:
    return Page(report.read_text())


# --------------------------------------------------------------------------- numbers


def test_counts_match_episode_table(dataset_dir, page):
    episodes = open_dataset(dataset_dir).episodes()
    assert int(page.text_of(data_count="episodes")) == episodes.height
    assert int(page.text_of(data_count="falls")) == int(episodes["fell"].sum())
    assert int(page.text_of(data_count="valid")) == int(episodes["valid"].sum())
    assert int(page.text_of(data_count="invalid")) == int((~episodes["valid"]).sum())
    assert int(page.text_of(data_count="frames")) == int(episodes["length"].sum())
    rate = float(page.text_of(data_count="fall_rate").split("%")[0])
    assert rate == pytest.approx(100 * episodes["fell"].sum() / episodes["valid"].sum(), abs=0.05)


def test_factor_and_combination_counts(dataset_dir, page):
    episodes = open_dataset(dataset_dir).episodes().filter(pl.col("valid"))
    # Independent of the report's path: from the `factors` lists, not the factor.* columns.
    factor_rows = page.rows("data-factor")
    assert set(factor_rows) == set(open_dataset(dataset_dir).manifest["factor_names"])
    for name, attrs in factor_rows.items():
        with_it = [fell for fs, fell in zip(episodes["factors"].to_list(), episodes["fell"]) if name in fs]
        assert int(attrs["data-episodes"]) == len(with_it), name
        assert int(attrs["data-falls"]) == sum(with_it), name
    combos: dict[str, list[bool]] = {}
    for fs, fell in zip(episodes["factors"].to_list(), episodes["fell"]):
        combos.setdefault("+".join(sorted(fs)) or "(none)", []).append(fell)
    combo_rows = page.rows("data-combination")
    assert set(combo_rows) == set(combos)
    for key, outcomes in combos.items():
        assert int(combo_rows[key]["data-episodes"]) == len(outcomes), key
        assert int(combo_rows[key]["data-falls"]) == sum(outcomes), key


def test_fall_direction_is_the_pose_at_the_impact_step(dataset_dir, page):
    ds = open_dataset(dataset_dir)
    episodes = ds.episodes()
    directions = fall_directions(ds, episodes)
    falls = episodes.filter(pl.col("fell"))
    assert directions["episode_index"].to_list() == falls["episode_index"].to_list()
    for row, direction in zip(falls.iter_rows(named=True), directions.iter_rows(named=True)):
        frames = ds.episode_frames(row["episode_index"], ["timestamp", "observation.pelvis_roll_pitch", "peak.contact_force_n"])
        # The step whose substeps contain the impact: the last one starting at or before it.
        k = int(np.searchsorted(frames["timestamp"].astype(np.float64), row["impact_time_s"] + 1e-4, side="right")) - 1
        roll, pitch = frames["observation.pelvis_roll_pitch"][k]
        assert direction["roll_rad"] == pytest.approx(roll) and direction["pitch_rad"] == pytest.approx(pitch)
        assert direction["peak_contact_force_n"] == pytest.approx(frames["peak.contact_force_n"][k:].max())
        # The horizontal projection of the pelvis z axis points along the azimuth.
        forward, right = np.sin(pitch) * np.cos(roll), np.sin(roll)
        assert math.atan2(right, forward) == pytest.approx(direction["azimuth_rad"], abs=1e-6)
    sectors = [int(page.text_of(data_sector=s)) for s in ("forward", "right", "backward", "left")]
    assert sum(sectors) == falls.height


def test_predictor_metrics_are_printed(page, predictor_run):
    _, metrics = predictor_run
    far_pct = float(page.text_of(data_metric="far").split("%")[0])
    assert far_pct == pytest.approx(100 * metrics["far"], rel=1e-3)
    assert float(page.text_of(data_metric="lead_time_mean_s").split()[0]) == pytest.approx(metrics["lead_time_mean_s"], abs=1e-3)
    assert int(page.text_of(data_metric="n_falls")) == metrics["n_falls"]
    assert int(page.text_of(data_metric="n_safe_steps")) == metrics["n_safe_steps"]


# --------------------------------------------------------------------------- figures, self-containment


def _decoded_png(src: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix)
    payload = base64.b64decode(src[len(prefix):], validate=True)
    assert payload[:8] == b"\x89PNG\r\n\x1a\n"
    return mpimg.imread(io.BytesIO(payload), format="png")


def test_every_figure_is_embedded(page, report):
    figures = {a["id"] for tag, a in page.tags if tag == "figure"}
    assert figures == set(DATASET_FIGURES) | set(PREDICTOR_FIGURES)
    images = page.images()
    assert len(images) == len(DATASET_FIGURES) + len(PREDICTOR_FIGURES)
    assert {a["id"] for a in images} == {"img-" + f.removeprefix("fig-") for f in figures}
    for attrs in images:
        assert attrs.get("alt"), attrs["id"]
        pixels = _decoded_png(attrs["src"])
        assert pixels.shape[0] > 100 and pixels.shape[1] > 200 and pixels[..., :3].std() > 0.05, attrs["id"]
    text = report.read_text()
    for external in ("http://", "https://", "<script", "<link", "url("):
        assert external not in text, external


def test_run_without_eval_degrades_with_a_note(dataset_dir, tmp_path):
    run = tmp_path / "untrained"
    run.mkdir()
    page = Page(build_report(dataset_dir, tmp_path / "r.html", run).read_text())
    notes = [t for a, t in page.texts if a.get("class") == "note"]
    assert len(notes) == 1 and "no eval yet" in notes[0]
    figures = {a["id"] for tag, a in page.tags if tag == "figure"}
    assert figures == set(DATASET_FIGURES)


def test_partial_eval_shows_what_exists(dataset_dir, predictor_run, tmp_path):
    run = tmp_path / "partial"
    (run / "eval").mkdir(parents=True)
    shutil.copy(predictor_run[0] / "eval" / "metrics.json", run / "eval" / "metrics.json")
    page = Page(build_report(dataset_dir, tmp_path / "r.html", run).read_text())
    notes = [t for a, t in page.texts if a.get("class") == "note"]
    assert len(notes) == 2 and any("threshold sweep" in n for n in notes) and any("lead times" in n for n in notes)
    assert {a["id"] for tag, a in page.tags if tag == "figure"} == set(DATASET_FIGURES)
    assert page.text_of(data_metric="far")


def test_bad_inputs_are_one_line_errors(dataset_dir, tmp_path):
    with pytest.raises(FalldataError, match="dataset not found"):
        build_report(tmp_path / "missing", tmp_path / "r.html")
    with pytest.raises(FalldataError, match="predictor run not found"):
        build_report(dataset_dir, tmp_path / "r.html", tmp_path / "no-run")
    bad = tmp_path / "bad"
    (bad / "eval").mkdir(parents=True)
    (bad / "eval" / "metrics.json").write_text("{not json")
    with pytest.raises(FalldataError, match="not valid JSON"):
        build_report(dataset_dir, tmp_path / "r.html", bad)
    (bad / "eval" / "metrics.json").write_text("{}")
    (bad / "eval" / "sweep.csv").write_text("threshold,far,lead_time_mean_s\n0.5,low,0.3\n")
    with pytest.raises(FalldataError, match="column far is not numeric"):
        build_report(dataset_dir, tmp_path / "r.html", bad)
    with pytest.raises(FalldataError, match="is a directory"):
        build_report(dataset_dir, tmp_path)
    assert not (tmp_path / "r.html").exists()


# --------------------------------------------------------------------------- headless Chromium


CHROMIUM = shutil.which("chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"]


def _chromium(url: str, *args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args, url],
                              capture_output=True, text=True, timeout=90, check=True)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (make test installs it where apt-get works)")
def test_renders_in_headless_chromium(report, tmp_path):
    url = report.resolve().as_uri()
    dom = Page(_chromium(url, "--dump-dom").stdout)
    assert {a["id"] for tag, a in dom.tags if tag == "figure"} == set(DATASET_FIGURES) | set(PREDICTOR_FIGURES)
    # Every figure's image is an embedded PNG (9: the dataset's 7 and the predictor's 2).
    n_png = len([a for a in dom.images() if a.get("src", "").startswith("data:image/png;base64,")])
    assert n_png == len(DATASET_FIGURES) + len(PREDICTOR_FIGURES) == 9
    shot = tmp_path / "report.png"
    _chromium(url, f"--screenshot={shot}", "--window-size=1200,3000")
    assert shot.is_file()
    pixels = mpimg.imread(shot)[..., :3]
    assert pixels.shape[:2] == (3000, 1200)
    assert pixels.std() > 0.05, "screenshot is blank"
    # Plots drew: a text-and-tables page is grey-scale; the bars and markers are saturated.
    saturation = pixels.max(axis=2) - pixels.min(axis=2)
    assert (saturation > 0.3).mean() > 0.01, "no coloured plot pixels in the screenshot"
