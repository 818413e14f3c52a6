"""The six failure factors of the paper (Table "Technical Causes of Humanoid Falls").

FACTORS maps each factor's name to its class; FACTOR_NAMES is the order of the recorded
`factor_active` flags.
"""

from dataclasses import fields, replace

from falldata.errors import FalldataError
from falldata.sim.factors.base import EnvContext, FailureFactor, Proprioception
from falldata.sim.factors.dynamics_mismatch import DynamicsMismatch
from falldata.sim.factors.external_force import ExternalForce
from falldata.sim.factors.foot_slip import FootSlip
from falldata.sim.factors.foot_trip import FootTrip
from falldata.sim.factors.sensor_noise import SensorNoise
from falldata.sim.factors.system_delay import SystemDelay

FACTORS: dict[str, type[FailureFactor]] = {
    cls.name: cls
    for cls in sorted(
        (SensorNoise, ExternalForce, FootSlip, FootTrip, SystemDelay, DynamicsMismatch), key=lambda c: c.index
    )
}
FACTOR_NAMES: tuple[str, ...] = tuple(FACTORS)


def factor_settings(name: str, overrides: dict, training_noise: dict | None = None):
    """Factor `name`'s config dataclass: its defaults, with `overrides` (field -> value) applied.

    Unknown factors or fields are a FalldataError; list values become tuples (ranges).
    """
    if name not in FACTORS:
        raise FalldataError(f"unknown factor {name!r} (known: {', '.join(FACTOR_NAMES)})")
    default = FACTORS[name]().config
    known = {f.name for f in fields(default)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise FalldataError(f"factor {name} has no setting {unknown[0]!r} (settings: {', '.join(sorted(known))})")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    if name == SensorNoise.name and training_noise is not None:
        values["training_noise"] = dict(training_noise)
    return replace(default, **values)


def make_factor(name: str, config=None) -> FailureFactor:
    """Factor `name` for a generation `config` (falldata.sim.config.GenerateConfig; None: defaults).

    Its settings are the defaults (the paper's ranges) with the config's `factor_settings`
    overrides; sensor noise takes its 1x level from the config's `training_noise` (the
    nominal policy's own, from its contract).
    """
    if config is None:
        return FACTORS[name]()
    settings = factor_settings(name, config.factor_settings.get(name, {}), config.training_noise)
    return FACTORS[name](settings)


__all__ = ["FACTORS", "FACTOR_NAMES", "EnvContext", "FailureFactor", "Proprioception", "make_factor"]
