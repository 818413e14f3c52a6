"""The six failure factors of the paper (Table "Technical Causes of Humanoid Falls").

FACTORS maps each factor's name to its class; FACTOR_NAMES is the order of the recorded
`factor_active` flags.
"""

from falldata.factors.base import EnvContext, FailureFactor, Proprioception
from falldata.factors.dynamics_mismatch import DynamicsMismatch
from falldata.factors.external_force import ExternalForce
from falldata.factors.foot_slip import FootSlip
from falldata.factors.foot_trip import FootTrip
from falldata.factors.sensor_noise import SensorNoise
from falldata.factors.system_delay import SystemDelay

FACTORS: dict[str, type[FailureFactor]] = {
    cls.name: cls
    for cls in sorted(
        (SensorNoise, ExternalForce, FootSlip, FootTrip, SystemDelay, DynamicsMismatch), key=lambda c: c.index
    )
}
FACTOR_NAMES: tuple[str, ...] = tuple(FACTORS)

__all__ = ["FACTORS", "FACTOR_NAMES", "EnvContext", "FailureFactor", "Proprioception"]
