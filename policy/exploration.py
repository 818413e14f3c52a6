"""Temporally correlated action noise for PPO's rollouts (falldata's lever; the paper gives none).

rsl_rl's Gaussian actor draws fresh noise at every control step. Around a mean PD target,
white noise at 50 Hz mostly averages out through the PD loop, so exploration rarely commits
the body to another posture for long, while the open-loop postures of
scripts/posture_oracle.py, held for the whole fall, find much softer landings (README, "How
much softer can these falls be?"). Here each env's noise is an AR(1) process in time,

    eps_t = rho * eps_{t-1} + sqrt(1 - rho^2) * xi_t,    xi_t ~ N(0, I),    action = mean + std * eps_t,

restarted every `reset_every` rollout samples (one protective episode: every env of FallEnv
starts its episode at the same step). Each action is still N(mean, std) marginally, and PPO's
likelihood ratios use that marginal, as for colored-noise exploration in the literature; the
correlation only changes which sequences of actions are tried. rho = 0 is rsl_rl's Gaussian.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.modules.distribution import GaussianDistribution


class CorrelatedGaussianDistribution(GaussianDistribution):
    """rsl_rl's GaussianDistribution whose rollout samples carry AR(1) noise per env and action.

    A sample of another batch shape than the rollout's (PPO's update re-evaluates minibatches
    through the same `sample` call, and discards the draw) leaves the noise state alone."""

    def __init__(self, output_dim: int, init_std: float = 1.0, noise_correlation: float = 0.9,
                 reset_every: int | None = None, **kwargs) -> None:
        super().__init__(output_dim, init_std=init_std, **kwargs)
        if not 0.0 <= noise_correlation < 1.0:
            raise ValueError(f"noise_correlation must be in [0, 1), got {noise_correlation}")
        self.rho, self.reset_every = float(noise_correlation), reset_every
        self._eps: torch.Tensor | None = None       # [num_envs, output_dim]: the rollout's noise state
        self._samples = 0                           # rollout samples since the last restart

    @torch.no_grad()
    def sample(self) -> torch.Tensor:
        """[batch, output_dim] actions (no gradient, as torch's Normal.sample)."""
        mean, std = self._distribution.mean, self._distribution.stddev
        xi = torch.randn_like(mean)
        if self._eps is not None and self._eps.shape != mean.shape:
            return mean + std * xi                  # not the rollout's batch: independent draw
        if self._eps is None or (self.reset_every and self._samples % self.reset_every == 0):
            self._eps = xi
        else:
            self._eps = self.rho * self._eps + math.sqrt(1.0 - self.rho ** 2) * xi
        self._samples += 1
        return mean + std * self._eps
