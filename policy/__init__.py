"""The protective ("safe-fall") policy: environment, damage-aware reward, PPO training.

- config.py: typed dataclasses (env, domain randomisation, observation noise, reward
  weights, PPO), units in the field comments; vulnerability.toml: w_s per geom/body.
- scene.py: the stage's robot (I: capsules + a floor pair for every collision geom;
  II: full meshes). init_sets.py: Stage I states in memory, Stage II sets, episode split.
- rewards.py: one function per reward term, registered in REWARD_TERMS.
- observations.py, randomization.py, env.py (FallEnv, an rsl_rl VecEnv), parallel.py
  (the same over worker processes), export.py (ONNX under falldata.contracts.protective's
  protective contract), train.py (`train_policy`).
"""
