"""Where an actor's reward goes: each weighted reward term summed over the episode, for the episodes
with an illegal contact (a head or hand touch) against the clean ones.

    python scripts/reward_by_outcome.py INIT_DIR [--actor policy/pretrained/policy.onnx] [--envs 256]
        [--reward-weight NAME=W ...] [--seed 4]

One 40-step episode of the protective env (its domain randomisation and observation noise) per env,
from states drawn from INIT_DIR, with the actor's mean action (what eval-damage runs). The weights
default to the shipped policy's last fine-tune (policy/pretrained/README.md). A diagnostic: it says
whether the reward already prices illegal contacts above clean landings, not how to train.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from falldata.protect.controllers import OnnxController
from policy.config import EnvConfig, RewardConfig, reward_weights
from policy.make_env import make_env
from policy.rewards import REWARD_TERMS

SHIPPED_WEIGHTS = {"torque": -0.5, "joint": -0.25, "peak_torque": -3.0, "protected_touch": -1.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("init_dir", type=Path)
    parser.add_argument("--actor", type=Path, default=Path("policy/pretrained/policy.onnx"))
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--reward-weight", action="append", default=[], help="NAME=W over the shipped weights")
    args = parser.parse_args()
    overrides = dict(SHIPPED_WEIGHTS)
    for item in args.reward_weight:
        name, _, value = item.partition("=")
        overrides[name] = float(value)
    config = EnvConfig(stage=2, num_envs=args.envs, threads=2, seed=args.seed,
                       reward=RewardConfig(weights=reward_weights(overrides)))
    env = make_env(config, args.init_dir, Path(tempfile.mkdtemp(prefix="reward_by_outcome_")))
    actor = OnnxController(args.actor)      # the protective contract's checks and its batched call
    names = list(REWARD_TERMS)
    touch = names.index("protected_touch")
    per_episode = np.zeros((args.envs, len(names)))      # weighted, summed over the episode
    illegal = np.zeros(args.envs, dtype=bool)
    obs = env.reset()
    for _ in range(config.episode_steps):
        action = actor.act_batch(obs["policy"].numpy())
        obs, *_ = env.step(torch.as_tensor(action))
        per_episode += env.penalties * env.weights
        illegal |= env.penalties[:, touch] > 0
    env.close()
    print(f"{args.envs} episodes, {illegal.mean():.1%} with an illegal contact")
    print(f"| term | illegal episodes ({illegal.sum()}) | clean episodes ({(~illegal).sum()}) |")
    print("|---|---|---|")
    for i, name in enumerate(names):
        print(f"| {name} | {per_episode[illegal, i].mean():.2f} | {per_episode[~illegal, i].mean():.2f} |")
    print(f"| total | {per_episode[illegal].sum(1).mean():.2f} | {per_episode[~illegal].sum(1).mean():.2f} |")


if __name__ == "__main__":
    main()
