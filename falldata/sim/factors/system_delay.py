"""System delay: observation-to-action latency, applied at sim-step (5 ms) resolution."""

from __future__ import annotations

from dataclasses import dataclass

from falldata.sim.factors.base import FailureFactor


@dataclass(frozen=True)
class SystemDelayConfig:
    latency_s: tuple[float, float] = (0.0, 0.2)


class SystemDelay(FailureFactor):
    name = "system_delay"
    index = 4

    def __init__(self, config: SystemDelayConfig = SystemDelayConfig()):
        self.config = config

    def sample(self, rng):
        return {"latency_s": float(rng.uniform(*self.config.latency_s))}

    def action_latency_s(self, params):
        return params["latency_s"]
