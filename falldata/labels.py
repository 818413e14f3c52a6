"""`falldata label`: segment every episode into safe / ambiguous / falling steps (paper Sec. III-C).

For a valid falling episode with ground impact at T (seconds from episode start) and a
step at time t = frame_index / fps (the time its observation was taken):

    t <= t1         safe       (0)   includes recoverable instabilities, on purpose
    t1 < t <= t2    ambiguous  (1)   masked out of the predictor loss by default
    t2 < t <= T     falling    (2)
    t > T           excluded  (-1)   post-impact steps

Defaults t1 = max(2T/3, onset) and t2 = T - 0.1 s. A boundary is written in the paper's
terms: a fraction of T ("2T/3", "0.5T", "T/2", "T") or T minus seconds ("T-0.1", "T - 200ms"),
measured from the episode start, so a plain one may precede the perturbation; or either of
those wrapped as "max(EXPR, onset)", never before the episode's first factor onset (the
episode table's `onset_s`; an episode without factors has none and uses EXPR as written).

Decisions:
  * t1 defaults to max(2T/3, onset): T counts from the episode start, which includes
    1-2.5 s of unperturbed walking, so a plain 2T/3 can fall before the first factor's
    onset and call plain walking ambiguous (masked) or, with t1 = t2, "falling". Nothing
    before the onset is a sign of a fall, so it is safe.
  * t2 is left as written (T - 0.1 s keeps the paper's 100 ms falling window even when the
    onset is later than that, e.g. a fall without or before its perturbation); an
    onset-aware t2 ("max(T-0.1, onset)") is clipped to T, never past the impact.
  * Post-impact steps are excluded (-1), not falling: the paper's trajectories end at the
    impact ("a trajectory of length T where T is the time of ground impact"), a predictor
    is only useful before impact, and the robot lying on the ground would otherwise add
    ~25 trivially-easy "falling" steps per fall (the generator records 0.5 s after impact).
    Training ignores them and evaluation (predictor.evaluate) only looks at t <= T.
  * Recovered (valid, no impact) episodes are safe at every step.
  * Invalid episodes (diverged simulation) are excluded at every step.
  * Segments never invert: t1 is clipped to t2, so t1 <= t2 always. This happens when T is
    short (2T/3 > T - 0.1 s means T < 0.3 s) or the onset is after t2 (max(2T/3, onset)
    > T - 0.1 s): then t1 = t2 = T - 0.1 s, the smaller, and there is no ambiguous segment.
  * Boundaries are compared with a 1 ns tolerance, so "T-0.1" with T = 3.84 s puts the
    step at t = 3.74 s into the ambiguous segment as written, despite float rounding.

A label set is stored beside the data, never touching the raw shards:

    DATASET/labels/NAME/labels.parquet    episode_index, frame_index, label (int8), every frame
    DATASET/labels/NAME/episodes.parquet  per episode: status, impact_time_s, onset_s, t1_s, t2_s, counts
    DATASET/labels/NAME/manifest.json     parameters, dataset config_hash, counts, file hashes

Relabelling with the same inputs rewrites byte-identical files (no timestamps are stored).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from falldata import __version__
from falldata.dataset.layout import atomic_write_bytes, atomic_write_json, parquet_bytes, read_json
from falldata.dataset.reader import Dataset, open_dataset
from falldata.errors import FalldataError

SAFE, AMBIGUOUS, FALLING, EXCLUDED = 0, 1, 2, -1
LABEL_NAMES = {SAFE: "safe", AMBIGUOUS: "ambiguous", FALLING: "falling", EXCLUDED: "excluded"}
LABELS_DIR = "labels"
LABELS_FILE = "labels.parquet"
EPISODES_FILE = "episodes.parquet"
MANIFEST_FILE = "manifest.json"
LABELS_SCHEMA_VERSION = "1.0"
DEFAULT_T1 = "max(2T/3, onset)"
DEFAULT_T2 = "T-0.1"
#: Tolerance (seconds) of boundary comparisons: far below a 20 ms step, far above float error.
TOLERANCE_S = 1e-9
POST_IMPACT_POLICY = "excluded"

_NUMBER = r"(\d+(?:\.\d*)?|\.\d+)"
_FRACTION = re.compile(rf"^(?:{_NUMBER}\s*\*?\s*)?T(?:\s*/\s*{_NUMBER})?$")
_OFFSET = re.compile(rf"^T\s*-\s*{_NUMBER}\s*(s|ms)?$")
_AFTER_ONSET = re.compile(r"^max\s*\(\s*(.+?)\s*,\s*onset\s*\)$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.=+-]*$")


@dataclass(frozen=True)
class Boundary:
    """A segmentation boundary: `fraction` * T, or T - `offset_s` (exactly one is set);
    with `after_onset`, never before the episode's first factor onset."""

    fraction: float | None = None
    offset_s: float | None = None
    after_onset: bool = False

    def time_s(self, impact_time_s: float, onset_s: float | None = None) -> float:
        """Seconds from episode start; `onset_s` (s from episode start, None: no factor)."""
        if self.fraction is not None:
            t = self.fraction * impact_time_s
        else:
            t = impact_time_s - self.offset_s
        return max(t, onset_s) if self.after_onset and onset_s is not None else t

    @property
    def canonical(self) -> str:
        """A normalised spelling ("0.666667T", "T-0.1", "max(0.666667T,onset)"), for manifests and tables."""
        if self.fraction is not None:
            plain = "T" if self.fraction == 1.0 else f"{self.fraction:.6g}T"
        else:
            plain = "T" if self.offset_s == 0.0 else f"T-{self.offset_s:.6g}"
        return f"max({plain},onset)" if self.after_onset else plain

    @property
    def slug(self) -> str:
        """The canonical spelling in label-set-name characters ("max_0.666667T_onset")."""
        return self.canonical.replace("max(", "max_").replace(",onset)", "_onset")


def parse_boundary(expr: str) -> Boundary:
    """Parse "2T/3", "0.5T", "T/2", "T", "T-0.1", "T-200ms", or one of them as "max(EXPR, onset)";
    anything else is a FalldataError."""
    text = str(expr).strip()
    match = _AFTER_ONSET.match(text)
    if match:
        inner = _parse_plain(match.group(1), expr)
        return Boundary(fraction=inner.fraction, offset_s=inner.offset_s, after_onset=True)
    return _parse_plain(text, expr)


def _parse_plain(text: str, expr: str) -> Boundary:
    """A fraction of T or T minus seconds (no max); `expr` is the user's spelling, for errors."""
    match = _FRACTION.match(text)
    if match:
        numerator = float(match.group(1)) if match.group(1) is not None else 1.0
        denominator = float(match.group(2)) if match.group(2) is not None else 1.0
        if denominator == 0.0:
            raise FalldataError(f"bad boundary {expr!r}: division by zero")
        fraction = numerator / denominator
        if not 0.0 < fraction <= 1.0:
            raise FalldataError(f"bad boundary {expr!r}: the fraction of T must be in (0, 1]")
        return Boundary(fraction=fraction)
    match = _OFFSET.match(text)
    if match:
        offset_s = float(match.group(1)) * (1e-3 if match.group(2) == "ms" else 1.0)
        return Boundary(offset_s=offset_s)
    raise FalldataError(
        f"bad boundary {expr!r}: write a fraction of T (2T/3, 0.5T, T/2) or T minus seconds (T-0.1, T-200ms), "
        f"optionally as max(EXPR, onset)"
    )


def check_order(t1: Boundary, t2: Boundary) -> None:
    """Refuse boundary pairs where t1 would come after t2 for every impact time (before the
    onset's max: with an early onset, the plain expressions decide)."""
    if t1.fraction is not None and t2.fraction is not None and t1.fraction > t2.fraction:
        raise FalldataError(f"t1 = {t1.canonical} is after t2 = {t2.canonical}")
    if t1.offset_s is not None and t2.offset_s is not None and t1.offset_s < t2.offset_s:
        raise FalldataError(f"t1 = {t1.canonical} is after t2 = {t2.canonical}")


def episode_boundaries(impact_time_s: float, t1: Boundary, t2: Boundary,
                       onset_s: float | None = None) -> tuple[float, float]:
    """(t1_s, t2_s) of one fall, s from episode start; `onset_s` is its first factor onset
    (None: no factor). t2 is clipped to T and t1 to t2, so segments never invert."""
    t2_s = min(t2.time_s(impact_time_s, onset_s), impact_time_s)
    return min(t1.time_s(impact_time_s, onset_s), t2_s), t2_s


def frame_labels(length: int, fps: float, status: str, impact_time_s: float | None,
                 t1: Boundary, t2: Boundary, *, onset_s: float | None = None) -> np.ndarray:
    """int8 labels of one episode's `length` steps; status is "fall", "recovered" or "invalid";
    `onset_s`: the episode's first factor onset (s from episode start, None: no factor)."""
    if status == "invalid":
        return np.full(length, EXCLUDED, dtype=np.int8)
    if status == "recovered":
        return np.full(length, SAFE, dtype=np.int8)
    t = np.arange(length, dtype=np.float64) / fps
    t1_s, t2_s = episode_boundaries(impact_time_s, t1, t2, onset_s)
    labels = np.full(length, FALLING, dtype=np.int8)
    labels[t <= t2_s + TOLERANCE_S] = AMBIGUOUS
    labels[t <= t1_s + TOLERANCE_S] = SAFE
    labels[t > impact_time_s + TOLERANCE_S] = EXCLUDED
    return labels


def episode_status(valid: bool, fell: bool) -> str:
    return "invalid" if not valid else ("fall" if fell else "recovered")


@dataclass
class LabelSummary:
    name: str
    path: Path
    t1: str
    t2: str
    counts: dict[str, int]          # steps per label name
    episodes: dict[str, int]        # episodes per status


def _check_name(name: str) -> None:
    if not _NAME.match(name or ""):
        raise FalldataError(f"bad label set name {name!r}: use letters, digits and _ . = + - (no slashes)")


def dataset_fps(dataset: Dataset) -> float:
    sim = dataset.manifest.get("sim", {})
    fps = sim.get("fps") or dataset.info.get("fps")
    if not fps:
        raise FalldataError(f"dataset {dataset.root}: manifest has no fps")
    return float(fps)


def label_dataset(dataset_dir: Path, t1: str = DEFAULT_T1, t2: str = DEFAULT_T2, name: str = "default") -> LabelSummary:
    """Write label set `name` of the dataset at `dataset_dir` (see module docstring)."""
    _check_name(name)
    b1, b2 = parse_boundary(t1), parse_boundary(t2)
    check_order(b1, b2)
    dataset = open_dataset(Path(dataset_dir))
    fps = dataset_fps(dataset)
    episodes = dataset.episodes()

    label_parts, episode_rows = [], []
    for row in episodes.iter_rows(named=True):
        status = episode_status(bool(row["valid"]), bool(row["fell"]))
        impact = row["impact_time_s"] if status == "fall" else None
        if status == "fall" and impact is None:
            raise FalldataError(f"dataset {dataset.root}: episode {row['episode_index']} fell but has no impact time")
        onset = row.get("onset_s")
        labels = frame_labels(int(row["length"]), fps, status, impact, b1, b2, onset_s=onset)
        label_parts.append(labels)
        t1_s, t2_s = episode_boundaries(impact, b1, b2, onset) if impact is not None else (None, None)
        counts = {LABEL_NAMES[code]: int((labels == code).sum()) for code in (SAFE, AMBIGUOUS, FALLING, EXCLUDED)}
        episode_rows.append({"episode_index": int(row["episode_index"]), "length": int(row["length"]),
                             "status": status, "impact_time_s": impact, "onset_s": onset, "t1_s": t1_s, "t2_s": t2_s,
                             **{f"n_{k}": v for k, v in counts.items()}})

    lengths = episodes["length"].to_numpy()
    labels_all = np.concatenate(label_parts) if label_parts else np.zeros(0, np.int8)
    labels_table = pa.table({
        "episode_index": pa.array(np.repeat(episodes["episode_index"].to_numpy(), lengths), pa.int64()),
        "frame_index": pa.array(np.concatenate([np.arange(n) for n in lengths]), pa.int64()),
        "label": pa.array(labels_all, pa.int8()),
    })
    episodes_table = pa.Table.from_pylist(episode_rows, schema=pa.schema([
        ("episode_index", pa.int64()), ("length", pa.int64()), ("status", pa.string()),
        ("impact_time_s", pa.float64()), ("onset_s", pa.float64()), ("t1_s", pa.float64()), ("t2_s", pa.float64()),
        ("n_safe", pa.int64()), ("n_ambiguous", pa.int64()), ("n_falling", pa.int64()), ("n_excluded", pa.int64()),
    ]))
    labels_bytes, episodes_bytes = parquet_bytes(labels_table), parquet_bytes(episodes_table)

    out = dataset.root / LABELS_DIR / name
    step_counts = {LABEL_NAMES[code]: int((labels_all == code).sum()) for code in (SAFE, AMBIGUOUS, FALLING, EXCLUDED)}
    status_counts = {s: sum(r["status"] == s for r in episode_rows) for s in ("fall", "recovered", "invalid")}
    manifest = {
        "schema_version": LABELS_SCHEMA_VERSION,
        "falldata_version": __version__,
        "name": name,
        "t1": str(t1), "t2": str(t2),
        "t1_canonical": b1.canonical, "t2_canonical": b2.canonical,
        "codes": {str(code): label for code, label in LABEL_NAMES.items()},
        "time_of_step": "frame_index / fps (s from episode start)",
        "onset": "episodes onset_s: the first factor onset (s from episode start), none without factors; "
                 "max(EXPR, onset) = EXPR where there is none",
        "fps": fps,
        "post_impact": POST_IMPACT_POLICY,
        "rules": "fall: safe t<=t1, ambiguous t1<t<=t2, falling t2<t<=T, excluded t>T (t2 clipped to T, "
                 "t1 clipped to t2: t1 <= t2 always); recovered: safe; invalid: excluded",
        "dataset": {"config_hash": dataset.manifest.get("config_hash"), "episodes": int(episodes.height),
                    "frames": int(lengths.sum())},
        "counts": {"steps": step_counts, "episodes": status_counts},
        "files": {
            LABELS_FILE: hashlib.sha256(labels_bytes).hexdigest(),
            EPISODES_FILE: hashlib.sha256(episodes_bytes).hexdigest(),
        },
    }
    atomic_write_bytes(out / LABELS_FILE, labels_bytes)
    atomic_write_bytes(out / EPISODES_FILE, episodes_bytes)
    atomic_write_json(out / MANIFEST_FILE, manifest)      # last: marks the label set complete
    return LabelSummary(name=name, path=out, t1=str(t1), t2=str(t2), counts=step_counts, episodes=status_counts)


@dataclass
class LabelSet:
    name: str
    path: Path
    manifest: dict
    episode_index: np.ndarray       # [frames] int64
    frame_index: np.ndarray         # [frames] int64
    label: np.ndarray               # [frames] int8

    def of_episode(self) -> dict[int, np.ndarray]:
        """Labels per episode (views into `label`)."""
        starts = np.flatnonzero(np.r_[True, self.episode_index[1:] != self.episode_index[:-1]])
        ends = np.r_[starts[1:], len(self.episode_index)]
        return {int(self.episode_index[s]): self.label[s:e] for s, e in zip(starts, ends)}


def available_label_sets(dataset_dir: Path) -> list[str]:
    root = Path(dataset_dir) / LABELS_DIR
    return sorted(p.name for p in root.iterdir() if (p / MANIFEST_FILE).is_file()) if root.is_dir() else []


def open_labels(dataset: Dataset, name: str = "default") -> LabelSet:
    """Load label set `name` of `dataset`, refusing a missing, stale or corrupted one."""
    _check_name(name)
    path = dataset.root / LABELS_DIR / name
    if not (path / MANIFEST_FILE).is_file():
        available = available_label_sets(dataset.root)
        if not available:
            raise FalldataError(f"dataset {dataset.root} has no labels; run `falldata label {dataset.root}` first")
        raise FalldataError(f"label set {name!r} not found in {dataset.root / LABELS_DIR} "
                            f"(available: {', '.join(available)})")
    manifest = read_json(path / MANIFEST_FILE)
    frames = int(sum(s["frames"] for s in dataset.shards))
    recorded = manifest.get("dataset", {})
    if (recorded.get("config_hash") != dataset.manifest.get("config_hash") or recorded.get("frames") != frames
            or recorded.get("episodes") != sum(s["episodes"] for s in dataset.shards)):
        raise FalldataError(f"label set {name!r} is stale (dataset changed since labelling); "
                            f"rerun `falldata label {dataset.root} --name {name}`")
    try:
        table = pq.read_table(path / LABELS_FILE)
    except (FileNotFoundError, pa.ArrowInvalid, OSError) as exc:
        raise FalldataError(f"label set {path}: unreadable {LABELS_FILE} ({str(exc).splitlines()[0]})") from None
    if table.num_rows != frames:
        raise FalldataError(f"label set {path}: {table.num_rows} rows for {frames} dataset frames; relabel")
    return LabelSet(
        name=name, path=path, manifest=manifest,
        episode_index=table.column("episode_index").to_numpy(),
        frame_index=table.column("frame_index").to_numpy(),
        label=table.column("label").to_numpy(),
    )
