"""Typed configuration of fall generation. Units are in the field names."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

from falldata.sim.falls import FallConfirmConfig
from falldata.contracts.walking import HOLOSOMA_G1_LOCO_NOISE


@dataclass(frozen=True)
class EpisodeConfig:
    """Timing of one perturbed episode (seconds)."""

    warmup_s: tuple[float, float] = (1.0, 2.5)     # nominal walking before the factors' onset
    onset_jitter_s: float = 0.2                    # each factor's onset = common onset + U[0, jitter]
    recovery_window_s: float = 4.0                 # no impact this long after the last onset = recovered
    post_impact_s: float = 1.0                     # recorded after a fall's first contact (>= its confirmation)
    command_resample_s: float = 0.0                # 0 = one velocity command per episode
    stand_probability: float = 0.1                 # share of episodes commanded to stand still
    initial_height_m: float = 0.78                 # pelvis height at reset, default pose
    slip_wait_s: float = 0.5                       # foot slip waits this long for a stance foot


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines the episodes' data (hashed into the dataset manifest)."""

    seed: int = 0
    max_factors: int = 3
    policy: str = "ppo"
    policy_sha256: str = ""
    robot_sha256: str = ""
    factor_table: dict = field(default_factory=dict)
    episodes_per_shard: int = 16
    episode: EpisodeConfig = EpisodeConfig()
    fall: FallConfirmConfig = FallConfirmConfig()
    #: The nominal policy's training observation noise (PolicyContract.training_noise):
    #: the 1x level of the sensor-noise factor.
    training_noise: dict = field(default_factory=lambda: dict(HOLOSOMA_G1_LOCO_NOISE))
    #: Per-factor overrides of the factors' default settings (factor -> field -> value), e.g.
    #: {"sensor_noise": {"scale_range": [20, 50]}}; `generate --factor-settings FILE`.
    factor_settings: dict = field(default_factory=dict)
    #: Recording profile (falldata.sim.columns.RECORD_PROFILES): which frame columns are stored.
    record: str = "full"
    #: Physics engine: "cpu" (MuJoCo) or "warp" (MuJoCo Warp, float32: falldata.sim.warp_simulator).
    backend: str = "cpu"

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, raw: dict) -> "GenerateConfig":
        """Inverse of to_json (as stored in meta/falldata.json: tuples come back as lists)."""
        episode = {k: tuple(v) if isinstance(v, list) else v for k, v in raw["episode"].items()}
        fall = FallConfirmConfig(**raw["fall"]) if "fall" in raw else FallConfirmConfig()
        return cls(**{**raw, "episode": EpisodeConfig(**episode), "fall": fall})

    def config_hash(self) -> str:
        """Hash of the data-determining config: a dataset only ever resumes with the same one.

        The policy and robot enter by content hash, not by path; the falldata version and every
        factor's resolved settings (`factor_configs`) enter too, so that a dataset never mixes
        episodes simulated by different code or ranges.
        """
        from falldata import __version__

        payload = self.to_json()
        payload.pop("policy")
        if payload["record"] == "full":
            payload.pop("record")     # full datasets written before profiles existed keep their hash
        if payload["backend"] == "cpu":
            payload.pop("backend")    # and those written before the Warp backend existed
        payload["falldata_version"] = __version__
        payload["factor_configs"] = self.factor_configs()
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def factor_configs(self) -> dict[str, dict]:
        """Every factor's settings as it runs (its config dataclass: the paper's ranges, with
        `factor_settings` overrides and `training_noise`), factor -> field -> value. Part of the
        config hash, so that a changed default range can never resume an older dataset."""
        from falldata.sim.factors import FACTOR_NAMES, factor_settings

        return {name: asdict(factor_settings(name, self.factor_settings.get(name, {}), self.training_noise))
                for name in FACTOR_NAMES}
