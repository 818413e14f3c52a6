"""How many and which failure factors one trajectory combines (see factor_weights.toml)."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from falldata.errors import FalldataError
from falldata.sim.factors import FACTOR_NAMES


@dataclass(frozen=True)
class CooccurrenceTable:
    count_weights: dict[int, float]
    factor_weights: dict[str, float]
    pair_affinity: dict[frozenset[str], float]

    def to_json(self) -> dict:
        return {
            "count_weights": {str(k): v for k, v in sorted(self.count_weights.items())},
            "factor_weights": dict(self.factor_weights),
            # Sorted by the joined names: a frozenset's str() follows the process's hash seed.
            "pair_affinity": dict(sorted(("+".join(sorted(pair)), v) for pair, v in self.pair_affinity.items())),
        }

    def draw(self, rng: np.random.Generator, max_factors: int) -> list[str]:
        counts = [n for n in sorted(self.count_weights) if n <= max_factors]
        p = np.array([self.count_weights[n] for n in counts])
        if not p.sum() > 0:
            raise FalldataError(f"factor weights: no factor count in 1..{max_factors} has a positive weight")
        n = counts[int(rng.choice(len(counts), p=p / p.sum()))]
        chosen: list[str] = []
        for _ in range(n):
            candidates = [f for f in FACTOR_NAMES if f not in chosen]
            weights = np.array([
                self.factor_weights[f] * np.prod([self.pair_affinity.get(frozenset((f, c)), 1.0) for c in chosen])
                for f in candidates
            ])
            if not weights.sum() > 0:
                raise FalldataError(f"factor weights: cannot draw {n} distinct factors with positive weight")
            chosen.append(candidates[int(rng.choice(len(candidates), p=weights / weights.sum()))])
        return sorted(chosen, key=FACTOR_NAMES.index)


def _parse(raw: dict, source: str) -> CooccurrenceTable:
    try:
        counts = {int(k): float(v) for k, v in raw["count_weights"].items()}
        factors = {str(k): float(v) for k, v in raw["factor_weights"].items()}
        pairs = {}
        for key, value in raw.get("pair_affinity", {}).items():
            a, b = key.split("+")
            pairs[frozenset((a.strip(), b.strip()))] = float(value)
    except (KeyError, ValueError, AttributeError, TypeError) as exc:
        raise FalldataError(f"factor weights {source}: malformed ({exc!r})") from None
    unknown = (set(factors) | {f for pair in pairs for f in pair}) - set(FACTOR_NAMES)
    if unknown:
        raise FalldataError(f"factor weights {source}: unknown factors {sorted(unknown)}; known: {list(FACTOR_NAMES)}")
    if set(factors) != set(FACTOR_NAMES):
        raise FalldataError(f"factor weights {source}: factor_weights must list all of {list(FACTOR_NAMES)}")
    if any(not v >= 0 or v == float("inf") for v in [*counts.values(), *factors.values(), *pairs.values()]) \
            or not set(counts) <= {1, 2, 3}:
        raise FalldataError(f"factor weights {source}: weights must be finite, >= 0 and counts in 1..3")
    if sum(factors.values()) <= 0 or sum(counts.values()) <= 0:
        raise FalldataError(f"factor weights {source}: all weights are zero")
    if max(n for n, w in counts.items() if w > 0) > sum(w > 0 for w in factors.values()):
        raise FalldataError(f"factor weights {source}: a count with positive weight exceeds the number of weighted factors")
    return CooccurrenceTable(counts, factors, pairs)


def table_from_json(raw: dict) -> CooccurrenceTable:
    """Inverse of CooccurrenceTable.to_json (as stored in a dataset manifest)."""
    return _parse(raw, "manifest")


def load_table(path: Path | None = None) -> CooccurrenceTable:
    """The default table, or one from a TOML/JSON file."""
    if path is None:
        text = resources.files("falldata.sim").joinpath("factor_weights.toml").read_text()
        return _parse(tomllib.loads(text), "default")
    return _parse(read_settings_file(Path(path), "factor weights"), str(path))


def read_settings_file(path: Path, what: str) -> dict:
    """A TOML file, or JSON when it ends in .json; one-line FalldataError naming `what` otherwise."""
    if not path.is_file():
        raise FalldataError(f"{what} file not found: {path}")
    try:
        text = path.read_text()
        return json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FalldataError(f"{what} {path}: cannot parse ({exc})") from None
