"""policy.exploration: the rollouts' AR(1) action noise."""

import numpy as np
import pytest
import torch

from policy.config import PPOConfig
from policy.exploration import CorrelatedGaussianDistribution

pytestmark = pytest.mark.unit


def _rollout(dist, mean, steps):
    out = []
    for _ in range(steps):
        dist.update(mean)
        out.append(dist.sample())
    return torch.stack(out)                                    # [steps, envs, actions]


def test_noise_is_ar1_with_the_gaussian_marginal_and_restarts_each_episode():
    torch.manual_seed(0)
    dist = CorrelatedGaussianDistribution(3, init_std=0.5, noise_correlation=0.9, reset_every=40)
    mean = torch.full((4000, 3), 2.0)
    eps = ((_rollout(dist, mean, 80) - 2.0) / 0.5).numpy()    # two episodes
    assert abs(eps.std() - 1.0) < 0.02 and abs(eps.mean()) < 0.02     # each action N(mean, std)
    lag1 = np.mean([np.corrcoef(eps[t].ravel(), eps[t + 1].ravel())[0, 1] for t in range(39)])
    assert abs(lag1 - 0.9) < 0.02
    across = np.corrcoef(eps[39].ravel(), eps[40].ravel())[0, 1]   # the second episode's first step
    assert abs(across) < 0.05


def test_zero_correlation_is_independent_and_other_batches_leave_the_state_alone():
    torch.manual_seed(1)
    white = CorrelatedGaussianDistribution(2, noise_correlation=0.0)
    eps = _rollout(white, torch.zeros(5000, 2), 2).numpy()
    assert abs(np.corrcoef(eps[0].ravel(), eps[1].ravel())[0, 1]) < 0.05
    dist = CorrelatedGaussianDistribution(2, noise_correlation=0.95)
    _rollout(dist, torch.zeros(8, 2), 3)
    state = dist._eps.clone()
    dist.update(torch.zeros(80, 2))                            # a PPO minibatch's re-evaluation
    assert dist.sample().shape == (80, 2) and torch.equal(dist._eps, state)


def test_ppo_config_picks_the_distribution():
    assert PPOConfig().train_cfg(40)["actor"]["distribution_cfg"]["class_name"] == "GaussianDistribution"
    cfg = PPOConfig(noise_correlation=0.95).train_cfg(40)["actor"]["distribution_cfg"]
    assert cfg["class_name"] == "policy.exploration:CorrelatedGaussianDistribution"
    assert cfg["noise_correlation"] == 0.95 and cfg["reset_every"] == 40
