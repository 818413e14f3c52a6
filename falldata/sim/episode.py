"""What one episode will be, drawn before it runs: command, warm-up, factors and onsets.

Every episode has its own RNG streams derived from (seed, episode_index) alone, so an
episode's data does not depend on which worker, shard or batch slot runs it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from falldata.sim.config import GenerateConfig
from falldata.sim.factors import make_factor
from falldata.sim.factors.cooccurrence import CooccurrenceTable


@dataclass
class FactorDraw:
    name: str
    params: dict[str, Any]
    onset_s: float


@dataclass
class EpisodeSpec:
    episode_index: int
    seed: int
    commands: np.ndarray              # [n_segments, 3] vx, vy (m/s), yaw rate (rad/s)
    command_period_s: float           # each command lasts this long (inf: one command)
    initial_yaw_rad: float
    warmup_s: float
    factors: list[FactorDraw] = field(default_factory=list)

    def command_at(self, time_s: float) -> np.ndarray:
        segment = 0 if not np.isfinite(self.command_period_s) else int(time_s // self.command_period_s)
        return self.commands[min(segment, len(self.commands) - 1)]


def episode_rngs(seed: int, episode_index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(draw RNG, runtime RNG) of an episode: the plan, and in-episode noise."""
    draw, runtime = np.random.SeedSequence([seed, episode_index]).spawn(2)
    return np.random.default_rng(draw), np.random.default_rng(runtime)


def _sample_command(rng: np.random.Generator, ranges: dict[str, tuple[float, float]], stand_probability: float):
    if rng.uniform() < stand_probability:
        return np.zeros(3)
    return np.array([
        rng.uniform(*ranges.get("lin_vel_x", (-1.0, 1.0))),
        rng.uniform(*ranges.get("lin_vel_y", (-1.0, 1.0))),
        rng.uniform(*ranges.get("ang_vel_yaw", (-1.0, 1.0))),
    ])


def sample_episode(
    config: GenerateConfig,
    table: CooccurrenceTable,
    command_ranges: dict[str, tuple[float, float]],
    episode_index: int,
) -> EpisodeSpec:
    rng, _ = episode_rngs(config.seed, episode_index)
    ep = config.episode
    warmup_s = float(rng.uniform(*ep.warmup_s))
    names = table.draw(rng, config.max_factors)
    factors = []
    for name in names:
        params = make_factor(name, config).sample(rng)
        factors.append(FactorDraw(name, params, warmup_s + float(rng.uniform(0.0, ep.onset_jitter_s))))
    period = ep.command_resample_s if ep.command_resample_s > 0 else float("inf")
    horizon_s = warmup_s + ep.onset_jitter_s + ep.slip_wait_s + ep.recovery_window_s + ep.post_impact_s
    n_segments = 1 if not np.isfinite(period) else int(np.ceil(horizon_s / period))
    commands = np.stack([_sample_command(rng, command_ranges, ep.stand_probability) for _ in range(n_segments)])
    for draw in factors:
        commands = np.stack([make_factor(draw.name).adjust_command(draw.params, c) for c in commands])
    return EpisodeSpec(
        episode_index=episode_index,
        seed=config.seed,
        commands=commands,
        command_period_s=period,
        initial_yaw_rad=float(rng.uniform(-np.pi, np.pi)),
        warmup_s=warmup_s,
        factors=factors,
    )


def max_episode_steps(config: GenerateConfig, control_dt_s: float) -> int:
    ep = config.episode
    # A contact just before the recovery deadline keeps the episode going for its
    # confirmation window, and a fall confirmed then records post_impact_s more.
    horizon_s = (ep.warmup_s[1] + ep.onset_jitter_s + ep.slip_wait_s + ep.recovery_window_s
                 + config.fall.window_s + ep.post_impact_s)
    return int(np.ceil(horizon_s / control_dt_s)) + 2
