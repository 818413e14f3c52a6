"""train_policy: PPO (rsl_rl OnPolicyRunner) on FallEnv, Stage I then Stage II.

Stage I (`stage=1`): capsule model, Stage I init states sampled in memory. Stage II
(`stage=2`): full mesh model, an init-state set (`init_dir`, the training split). `resume`
takes a checkpoint (model_*.pt, e.g. Stage I's last) to continue from; `init_actor` instead
starts the actor from an exported ONNX (e.g. policy/pretrained/policy.onnx, to fine-tune it on
other states) with a fresh critic and optimizer. The run folder
holds rsl_rl's TensorBoard events and checkpoints (model_<it>.pt), `config.json` and
`policy.onnx` (falldata.contracts.protective contract, see policy/export.py), plus the actor
after every save interval in `curve/policy_<env steps>.onnx` (env steps of this run).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from falldata.errors import FalldataError
from policy.config import EnvConfig, PPOConfig
from policy.make_env import make_env
from policy.export import export_actor, load_actor_onnx
from policy.parallel import ProcessFallEnv

#: RUN_DIR/CURVE_DIR/policy_<env steps, 10 digits>.onnx: the actor after every save interval.
CURVE_DIR = "curve"


def set_actor_trainable(actor: torch.nn.Module, trainable: bool) -> None:
    """Freeze or free every actor parameter (MLP weights and the Gaussian std)."""
    for parameter in actor.parameters():
        parameter.requires_grad_(trainable)


def set_learning_rate(alg, learning_rate: float) -> None:
    """Set rsl_rl PPO's current learning rate (its adaptive schedule goes on from there)."""
    alg.learning_rate = learning_rate
    for group in alg.optimizer.param_groups:
        group["lr"] = learning_rate


def train_policy(out_dir: Path, stage: int = 1, init_dir: Path | None = None, resume: Path | None = None,
                 iterations: int = 100, num_envs: int = 64, seed: int = 0, env_config: EnvConfig | None = None,
                 ppo: PPOConfig = PPOConfig(), workers: int = 1, max_minutes: float | None = None,
                 init_actor: Path | None = None, critic_warmup_iterations: int = 0) -> dict:
    """Train (or continue) the protective policy; returns {"run_dir", "onnx", "checkpoint", ...}.

    One iteration = one 40-step episode of every env. `workers` > 1 steps the envs in that
    many processes (policy.parallel). `max_minutes` stops at the first checkpoint interval
    past that wall-clock budget (iterations is then an upper bound).
    `critic_warmup_iterations`: for the run's first iterations only the critic learns (the actor's
    weights and action std are frozen, so PPO's adaptive learning rate stays where it is), so
    that a fresh critic's first, poor advantages (--init-actor) do not move the actor. Counted in
    `iterations` and in the curve's env steps. `ppo.actor_start_lr`, if set, is the learning rate
    when the actor first trains.
    """
    from rsl_rl.runners import OnPolicyRunner

    if stage not in (1, 2):
        raise FalldataError(f"stage must be 1 or 2, got {stage}")
    if iterations < 1 or num_envs < 1:
        raise FalldataError("iterations and num_envs must be >= 1")
    if resume is not None and init_actor is not None:
        raise FalldataError("give --resume (a checkpoint) or --init-actor (an ONNX actor), not both")
    if not 0 <= critic_warmup_iterations < iterations:
        raise FalldataError(f"critic warm-up must be 0 <= it < iterations ({iterations}), got {critic_warmup_iterations}")
    if init_actor is not None and not Path(init_actor).is_file():
        raise FalldataError(f"actor ONNX not found: {init_actor}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = replace(env_config or EnvConfig(), stage=stage, num_envs=num_envs, seed=seed)
    torch.manual_seed(seed)
    if workers > 1 and config.backend != "cpu":
        raise FalldataError(f"--workers {workers}: the {config.backend} backend steps every env in one process")
    if workers > 1:
        env = ProcessFallEnv(config, init_dir, out_dir, workers)
    else:
        env = make_env(config, init_dir, out_dir)
    train_cfg = ppo.train_cfg(config.episode_steps, run_name=f"stage{stage}")
    runner = OnPolicyRunner(env, train_cfg, log_dir=str(out_dir), device=str(env.device))
    if resume is not None:
        if not Path(resume).is_file():
            raise FalldataError(f"checkpoint not found: {resume}")
        runner.load(str(resume), load_cfg={"actor": True, "critic": True, "optimizer": True}, strict=True)
        runner.current_learning_iteration = 0
    if init_actor is not None:
        load_actor_onnx(runner.alg.get_policy(), Path(init_actor))
    info = {"stage": stage, "init_dir": str(init_dir) if init_dir else None, "resume": str(resume) if resume else None,
            "init_actor": str(init_actor) if init_actor else None,
            "num_envs": num_envs, "seed": seed, "workers": workers, "critic_warmup_iterations": critic_warmup_iterations,
            "env": asdict(config), "ppo": asdict(ppo)}
    (out_dir / "config.json").write_text(json.dumps(info, indent=2, default=str))
    start = time.time()
    done_iterations = 0
    actor_trained = False
    chunk = max(1, min(iterations, ppo.save_interval))
    while done_iterations < iterations:      # rsl_rl's learn() in chunks: max_minutes, and one ONNX per chunk
        n = min(chunk, iterations - done_iterations)
        warming_up = done_iterations < critic_warmup_iterations
        if warming_up:
            n = min(n, critic_warmup_iterations - done_iterations)      # the warm-up ends on a chunk boundary
        set_actor_trainable(runner.alg.get_policy(), not warming_up)
        if not warming_up and not actor_trained and ppo.actor_start_lr is not None:
            set_learning_rate(runner.alg, ppo.actor_start_lr)
        actor_trained = actor_trained or not warming_up
        runner.learn(n)
        runner.current_learning_iteration += 1
        done_iterations += n
        # The actor after every chunk, for a learning curve (falldata eval-damage on held-out states
        # against env steps) without keeping an env around to export checkpoints later.
        steps = done_iterations * config.episode_steps * num_envs
        export_actor(runner.alg.get_policy(), env, out_dir / CURVE_DIR / f"policy_{steps:010d}.onnx",
                     training={"stage": stage, "resume": info["resume"], "iterations_done": done_iterations,
                               "env_steps": steps, "wall_s": time.time() - start})
        if max_minutes is not None and (time.time() - start) / 60 >= max_minutes:
            break
    wall = time.time() - start
    checkpoint = out_dir / "final.pt"
    runner.save(str(checkpoint))
    env_steps = done_iterations * config.episode_steps * num_envs
    info.update(iterations_done=done_iterations, wall_s=wall, env_steps=env_steps, env_steps_per_s=env_steps / wall)
    onnx_path = export_actor(runner.alg.get_policy(), env, out_dir / "policy.onnx", training={
        k: info[k] for k in ("stage", "init_dir", "resume", "num_envs", "seed", "iterations_done", "env_steps", "wall_s")})
    info.update(onnx=str(onnx_path), checkpoint=str(checkpoint), run_dir=str(out_dir))
    (out_dir / "config.json").write_text(json.dumps(info, indent=2, default=str))
    env.close()
    return info
