"""FAR and lead time (paper Sec. IV-B) from per-step fall probabilities; pure functions.

Definitions (one for every run, so ablation rows compare):
  * stable steps: safe under the evaluation segmentation - every step of a recovered
    episode, and steps t <= t1 of a falling one (`safe_until`, default "max(2T/3, onset)",
    the paper's t1 never before the first factor onset, see falldata.labels), whatever
    boundaries the model was trained with.
  * an alarm is a step with fall_prob >= threshold; only steps t <= T count (post-impact
    steps are excluded, as in the labels).
  * FAR = alarms on stable steps / stable steps, over all evaluated episodes.
  * lead time of a fall = T - time of its first alarm (anywhere before impact, since a
    deployed predictor hands over to the fall policy on its first alarm); a fall with no
    alarm at t <= T is missed and has no lead time. lead_time_mean_s is over detected falls.
  * detected_before_0_1s_share = falls with lead time >= 0.1 s / all falls;
    missed_share = missed falls / all falls; early_alarm_share = falls whose first alarm
    is on a stable step (t <= t1: probably a false alarm rather than a detection).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_LEAD_S = 0.1
TOLERANCE_S = 1e-9
DEFAULT_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999)


@dataclass
class EpisodePrediction:
    episode_index: int
    fall_prob: np.ndarray             # [L] per step, steps t = k / fps
    stable: np.ndarray                # [L] bool: stable step (counts towards FAR)
    counted: np.ndarray               # [L] bool: t <= T (or every step of a recovered episode)
    impact_time_s: float | None       # None: recovered
    times_s: np.ndarray               # [L]
    factors: tuple[str, ...] = ()


def first_alarm(pred: EpisodePrediction, threshold: float) -> int | None:
    alarms = np.flatnonzero((pred.fall_prob >= threshold) & pred.counted)
    return int(alarms[0]) if alarms.size else None


def per_fall(preds: list[EpisodePrediction], threshold: float) -> list[dict]:
    """One row per falling episode: impact, first alarm, lead time (None: missed)."""
    rows = []
    for p in preds:
        if p.impact_time_s is None:
            continue
        k = first_alarm(p, threshold)
        rows.append({"episode_index": p.episode_index, "impact_time_s": p.impact_time_s,
                     "first_alarm_s": None if k is None else round(float(p.times_s[k]), 9),
                     "lead_time_s": None if k is None else round(float(p.impact_time_s - p.times_s[k]), 9),
                     "early_alarm": False if k is None else bool(p.stable[k])})
    return rows


def stable_counts(preds: list[EpisodePrediction], threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: (stable steps, alarms on stable steps), int64 [N] each."""
    n_stable = np.array([int(p.stable.sum()) for p in preds], dtype=np.int64)
    n_false = np.array([int(((p.fall_prob >= threshold) & p.stable).sum()) for p in preds], dtype=np.int64)
    return n_stable, n_false


def compute_metrics(preds: list[EpisodePrediction], threshold: float) -> dict:
    stable, false = stable_counts(preds, threshold)
    n_stable, n_false = int(stable.sum()), int(false.sum())
    falls = per_fall(preds, threshold)
    detected = np.asarray([f["lead_time_s"] for f in falls if f["lead_time_s"] is not None], dtype=np.float64)
    n_falls = len(falls)
    share = (lambda k: k / n_falls) if n_falls else (lambda k: None)
    return {
        "threshold": float(threshold),
        "far": n_false / n_stable if n_stable else None,
        "n_false_alarms": n_false,
        "n_safe_steps": n_stable,
        "n_episodes": len(preds),
        "n_falls": n_falls,
        "n_detected": int(detected.size),
        "lead_time_mean_s": float(detected.mean()) if detected.size else None,
        "lead_time_median_s": float(np.median(detected)) if detected.size else None,
        "detected_before_0_1s_share": share(int((detected >= MIN_LEAD_S - TOLERANCE_S).sum())),
        "missed_share": share(n_falls - int(detected.size)),
        "early_alarm_share": share(sum(f["early_alarm"] for f in falls)),
    }


def bootstrap_intervals(preds: list[EpisodePrediction], threshold: float, resamples: int = 1000,
                        seed: int = 0, level: float = 0.95) -> dict[str, list[float] | None]:
    """Percentile bootstrap intervals over episodes (resampled with replacement, `resamples`
    times) of FAR, mean lead time, detected-before-0.1-s share and missed share."""
    n_stable, n_false = (c.astype(np.float64) for c in stable_counts(preds, threshold))
    is_fall = np.array([p.impact_time_s is not None for p in preds], dtype=np.float64)
    lead = np.full(len(preds), np.nan)                    # per detected fall: T - first alarm, as per_fall
    lead[is_fall > 0] = [np.nan if f["lead_time_s"] is None else f["lead_time_s"] for f in per_fall(preds, threshold)]
    detected = np.isfinite(lead).astype(np.float64)
    early_enough = (np.nan_to_num(lead, nan=-1.0) >= MIN_LEAD_S - TOLERANCE_S).astype(np.float64)
    rng = np.random.default_rng([seed, 0xB007])
    draws = rng.integers(0, len(preds), size=(resamples, len(preds)))
    counts = np.stack([np.bincount(row, minlength=len(preds)) for row in draws]).astype(np.float64)  # [R, N]
    n_falls = counts @ is_fall
    n_detected = counts @ detected
    with np.errstate(invalid="ignore", divide="ignore"):
        samples = {
            "far": (counts @ n_false) / (counts @ n_stable),
            "lead_time_mean_s": (counts @ np.nan_to_num(lead)) / n_detected,
            "detected_before_0_1s_share": (counts @ early_enough) / n_falls,
            "missed_share": (n_falls - n_detected) / n_falls,
        }
    tail = 100 * (1 - level) / 2
    out = {}
    for name, values in samples.items():
        values = values[np.isfinite(values)]
        out[name] = [float(np.percentile(values, tail)), float(np.percentile(values, 100 - tail))] if values.size else None
    return out


def calibrated_threshold(preds: list[EpisodePrediction], far_target: float) -> float:
    """The lowest threshold whose FAR on `preds` is <= `far_target` (a fraction): chosen on the
    training split, it is then applied unchanged to held-out episodes."""
    stable = np.sort(np.concatenate([p.fall_prob[p.stable] for p in preds]))[::-1]
    allowed = int(np.floor(far_target * len(stable) + 1e-9))     # false alarms the target permits
    one = stable.dtype.type(1.0)
    if allowed >= len(stable):
        return float(np.nextafter(stable.dtype.type(0.0), one))
    # Alarms are fall_prob >= threshold, compared in the probabilities' own precision (float32
    # from a model: a float64 threshold one ulp above would round back onto the value itself).
    return float(min(np.nextafter(stable[allowed], one), one))


def lead_time_distribution(lead_times: list[float | None]) -> dict:
    detected = np.asarray([x for x in lead_times if x is not None], dtype=np.float64)
    if detected.size == 0:
        return {"quantiles_s": {}, "histogram": {"edges_s": [], "counts": []}}
    edges = np.round(np.arange(0.0, max(detected.max(), 0.1) + 0.1, 0.1), 6)
    counts, _ = np.histogram(detected, bins=edges)
    quantiles = {f"p{q}": float(np.percentile(detected, q)) for q in (5, 10, 25, 50, 75, 90, 95)}
    return {"min_s": float(detected.min()), "max_s": float(detected.max()), "std_s": float(detected.std()),
            "quantiles_s": quantiles, "histogram": {"edges_s": edges.tolist(), "counts": counts.tolist()}}


def threshold_sweep(preds: list[EpisodePrediction], thresholds=DEFAULT_THRESHOLDS) -> list[dict]:
    rows = []
    for threshold in thresholds:
        m = compute_metrics(preds, threshold)
        rows.append({k: m[k] for k in ("threshold", "far", "lead_time_mean_s", "lead_time_median_s",
                                       "detected_before_0_1s_share", "missed_share", "early_alarm_share")})
    return rows
