"""ProcessFallEnv: FallEnv's envs split over worker processes (one per CPU core).

Each worker process owns a FallEnv over a slice of the envs (its own seed stream, one MuJoCo
thread) and the parent concatenates. Same VecEnv interface as FallEnv. Since FallEnv steps on
mujoco.batch (threads in C++, the GIL released), one process with 2 threads trains as fast as
2 processes on 2 cores (README, "Engine, fourth pass").
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from policy.make_env import make_env


def _worker(conn, config, init_dir, work_dir) -> None:
    import torch as _torch

    _torch.set_num_threads(1)

    env = make_env(config, init_dir, work_dir)
    conn.send(("ready", env.action_low, env.action_high, env.default_q, env.kp, env.kd))
    while True:
        cmd, payload = conn.recv()
        if cmd == "step":
            obs, rew, done, extras = env.step(torch.as_tensor(payload))
            conn.send((obs["policy"].numpy(), obs["critic"].numpy(), rew.numpy(), done.numpy(), extras["log"]))
        elif cmd == "obs":
            obs = env.get_observations()
            conn.send((obs["policy"].numpy(), obs["critic"].numpy()))
        elif cmd == "close":
            env.close()
            conn.close()
            return


class ProcessFallEnv:
    def __init__(self, config, init_dir: Path | None, work_dir: Path, workers: int = 2):
        from dataclasses import asdict

        self.config, self.cfg = config, asdict(config)
        self.num_envs = config.num_envs
        self.num_actions = 29
        self.max_episode_length = config.episode_steps
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        self.device = "cpu"
        sizes = [len(s) for s in np.array_split(np.arange(self.num_envs), workers)]
        self._slices = np.cumsum([0] + sizes)
        context = mp.get_context("fork")
        self._conns, self._procs = [], []
        for w, size in enumerate(sizes):
            parent, child = context.Pipe()
            sub = replace(config, num_envs=size, seed=config.seed * 1000 + w, threads=1)
            proc = context.Process(target=_worker, args=(child, sub, init_dir, work_dir), daemon=True)
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        ready = [c.recv() for c in self._conns]
        _, self.action_low, self.action_high, self.default_q, self.kp, self.kd = ready[0]

    def step(self, actions: torch.Tensor):
        a = actions.detach().cpu().numpy()
        for w, conn in enumerate(self._conns):
            conn.send(("step", a[self._slices[w]: self._slices[w + 1]]))
        parts = [c.recv() for c in self._conns]
        policy = np.concatenate([p[0] for p in parts])
        critic = np.concatenate([p[1] for p in parts])
        rew = torch.as_tensor(np.concatenate([p[2] for p in parts]))
        done = torch.as_tensor(np.concatenate([p[3] for p in parts]))
        self.episode_length_buf = torch.where(done.bool(), 0, self.episode_length_buf + 1)
        log = {k: float(np.mean([p[4][k] for p in parts])) for k in parts[0][4]}
        obs = TensorDict({"policy": torch.as_tensor(policy), "critic": torch.as_tensor(critic)}, batch_size=[self.num_envs])
        return obs, rew, done, {"log": log}

    def get_observations(self) -> TensorDict:
        for conn in self._conns:
            conn.send(("obs", None))
        parts = [c.recv() for c in self._conns]
        return TensorDict({"policy": torch.as_tensor(np.concatenate([p[0] for p in parts])),
                           "critic": torch.as_tensor(np.concatenate([p[1] for p in parts]))},
                          batch_size=[self.num_envs])

    def close(self) -> None:
        for conn, proc in zip(self._conns, self._procs):
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            proc.join(timeout=5)
