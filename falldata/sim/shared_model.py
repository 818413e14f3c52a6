"""One MjModel that many simulations step on, each with its own values of the edited fields.

Per-env edits (a factor's trip geometry or PD gains, domain randomisation, a controller's
gains) touch a few small arrays, but a model copy per env is 80 MB, and MuJoCo's step runs at
0.56-0.72x of its speed when 64 envs each step their own copy instead of sharing one
(bench/engine.py (f), falling states): the caches then hold 64 models' meshes and tables.
`SharedModel` keeps one model and, per simulation, its own values of the named fields;
`use(k)` writes simulation k's values in before it steps (skipping the fields whose values
are already there: most simulations hold the model's own values of most fields), which
gives the numbers a model copy holding those values gives, to the bit
(tests/sim/test_shared_model.py). The fields are what mujoco.batch's `expand()` would make
per-simulation; the rest of the model is shared.
"""

from __future__ import annotations

import copy as _copy
from types import SimpleNamespace
from typing import Mapping, Sequence

import mujoco
import numpy as np


class SharedModel:
    """`model`, a private copy stepped by `n_sims` simulations; `values[field][k]` is
    simulation k's value of each per-simulation field (initially the model's own)."""

    def __init__(self, model: mujoco.MjModel, n_sims: int, fields: Sequence[str], copy: bool = True):
        """`copy=False` steps on `model` itself (its fields are overwritten: the caller restores them)."""
        self.model = _copy.deepcopy(model) if copy else model
        self.fields = tuple(fields)
        self.values = {f: np.repeat(getattr(model, f)[None], n_sims, axis=0) for f in self.fields}
        self._base = {f: getattr(model, f).copy() for f in self.fields}
        # edited[k]: the fields whose simulation-k values may differ from the base (the model's
        # own); use() writes only the fields edited for the loaded simulation or the next one.
        self._edited: list[set[str]] = [set() for _ in range(n_sims)]
        self._loaded: int | None = None          # whose values the model holds now (None: unknown)
        self._version = [0] * n_sims             # bumped whenever simulation k's values may change

    @property
    def n_sims(self) -> int:
        return len(next(iter(self.values.values()))) if self.values else 0

    def use(self, k: int) -> mujoco.MjModel:
        """The model, holding simulation k's values of the per-simulation fields."""
        loaded = self._loaded
        if loaded != k:
            model, values = self.model, self.values
            names = self.fields if loaded is None else self._edited[k] | self._edited[loaded]
            for name in names:
                getattr(model, name)[...] = values[name][k]
            self._loaded = k
        return self.model

    def load_from(self, k: int, model: mujoco.MjModel, names: Sequence[str] | None = None) -> None:
        """Simulation k's values become `model`'s (e.g. an episode's edited model copy): of all
        per-simulation fields, or of `names` alone (the others were not edited)."""
        self.load_values(k, {name: getattr(model, name) for name in (self.fields if names is None else names)})

    def version(self, k: int) -> int:
        """A number that changes whenever simulation k's values may have changed (load or view)."""
        return self._version[k]

    def edited(self, k: int) -> set[str]:
        """The fields whose simulation-k values differ from the model's own (or may, after a view)."""
        return self._edited[k]

    def load_values(self, k: int, fields: Mapping[str, np.ndarray]) -> None:
        """Simulation k's values of the named per-simulation fields become `fields` ({name: value})."""
        self._version[k] += 1
        for name, value in fields.items():
            values = self.values[name]
            values[k] = value
            if np.array_equal(values[k], self._base[name]):
                self._edited[k].discard(name)
            else:
                self._edited[k].add(name)
        if self._loaded == k:
            self._loaded = None

    def view(self, k: int, names: Sequence[str]) -> SimpleNamespace:
        """Writable views of simulation k's values of `names`, as model attributes (for
        functions that edit a model's arrays in place, e.g. falldata.sim.pd.apply_pd_gains)."""
        if self._loaded == k:
            self._loaded = None                   # the caller edits k's values: reload before stepping
        self._edited[k].update(names)
        self._version[k] += 1
        return SimpleNamespace(**{name: self.values[name][k] for name in names})
