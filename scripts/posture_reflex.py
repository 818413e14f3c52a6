"""Does the posture oracle's hindsight choice generalise to states it has not seen?

    python scripts/posture_reflex.py FIT_INIT_DIR ORACLE.npz EVAL_INIT_DIR [--neighbours 20] [--workers 2]
                                     [--policy policy/pretrained/policy.onnx] [--out FILE.json]

A diagnostic for issue 15, not a controller to deploy. `scripts/posture_oracle.py` found, with
hindsight, one open-loop posture per state that lands far softer than the protective policy.
This script asks whether that choice can be read off the state. A nearest-neighbour "posture
reflex" is fitted on the oracle run's states (FIT_INIT_DIR, ORACLE.npz: its `--out`): for a new
state it takes the `--neighbours` training states closest in the actor's own terms (projected
gravity, pelvis angular velocity, joint positions and velocities; no privileged height, world
velocity or time to impact), averages their f_contact / damping-mode ratio per posture, and
holds the posture with the lowest. It is then run on EVAL_INIT_DIR's states (use a held-out
set), next to damping mode, the shipped policy and the posture best on average over the
training states, with paired differences and 95% bootstrap intervals.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from falldata.contracts.attitude import roll_pitch_gravity  # noqa: E402
from falldata.contracts.walking import NominalPolicy  # noqa: E402
from falldata.protect import eval_damage as ed  # noqa: E402
from falldata.protect.init_states import open_init_states  # noqa: E402
from falldata.sim.robot import build_robot  # noqa: E402
from posture_oracle import run_task  # noqa: E402

#: Joint velocities enter the distance at a tenth of their rad/s (they span ~10x the positions' rad).
JOINT_VEL_WEIGHT = 0.1


def state_features(robot, physics_state: np.ndarray) -> np.ndarray:
    """[n, 64]: what the actor observes of each recorded state (PHYSICS_STATE_SPEC rows: time,
    qpos, qvel, ...): projected gravity (3), pelvis angular velocity in its frame (3), joint
    positions (29, rad) and joint velocities (29, rad/s, weighted by JOINT_VEL_WEIGHT)."""
    nq = robot.model.nq
    qpos, qvel = physics_state[:, 1: 1 + nq], physics_state[:, 1 + nq: 1 + nq + robot.model.nv]
    _, gravity = roll_pitch_gravity(qpos[:, 3:7])
    return np.hstack([gravity, qvel[:, 3:6], qpos[:, robot.qpos_adr], JOINT_VEL_WEIGHT * qvel[:, robot.dof_adr]])


class NearestPostureReflex:
    """Per new state, the posture whose mean f_contact ratio over the k nearest training states
    (standardised features, Euclidean) is lowest."""

    def __init__(self, features: np.ndarray, ratio: np.ndarray, neighbours: int):
        """features [n, F] of the training states; ratio [n, K]: each posture's f_contact over
        damping mode's on that state."""
        self.mean, self.std = features.mean(axis=0), features.std(axis=0) + 1e-9
        self.x, self.ratio, self.k = (features - self.mean) / self.std, ratio, neighbours

    def choose(self, features: np.ndarray) -> np.ndarray:
        """[m] posture index for each of m states' features [m, F]."""
        x = (features - self.mean) / self.std
        distance = ((x[:, None, :] - self.x[None, :, :]) ** 2).sum(axis=2)
        nearest = np.argsort(distance, axis=1)[:, : self.k]
        return np.argmin(self.ratio[nearest].mean(axis=1), axis=1)


def _rows(states: dict, n: int) -> list[dict]:
    scales = ed.state_gain_scales(states)
    return [{**{key: states[key][i] for key in ("physics_state", "factors_json", "time_s")}, "gain_scale": scales[i]}
            for i in range(n)]


def _paired(d: np.ndarray, scale: float | None = None) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    boot = [d[rng.integers(0, len(d), len(d))].mean() for _ in range(2000)]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    s = 1.0 if scale is None else 100.0 / scale
    return float(d.mean() * s), float(lo * s), float(hi * s)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("fit_init_dir", type=Path)
    parser.add_argument("oracle_npz", type=Path)
    parser.add_argument("eval_init_dir", type=Path)
    parser.add_argument("--neighbours", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", default=str(Path(__file__).resolve().parents[1] / "policy/pretrained/policy.onnx"))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    saved = np.load(args.oracle_npz)
    trials, specs = saved["trials"], json.loads(str(saved["strategies"]))
    fit_init, eval_init = open_init_states(args.fit_init_dir), open_init_states(args.eval_init_dir)
    policy_name = fit_init.manifest["source"].get("policy", "ppo")
    if eval_init.manifest["source"].get("policy", "ppo") != policy_name:
        raise SystemExit("the two init-state sets come from different walking policies")
    robot = build_robot(NominalPolicy(policy_name).contract)
    fit_states, eval_states = fit_init.states(), eval_init.states()

    f = trials[..., 0]
    ok = np.isfinite(f).all(axis=1)
    ratio = f[ok, 2:] / f[ok, :1]
    fit_features = state_features(robot, np.asarray(fit_states["physics_state"][: len(f)])[ok])
    reflex = NearestPostureReflex(fit_features, ratio, args.neighbours)
    best_single = int(np.argmin(ratio.mean(axis=0)))

    n = len(eval_states["physics_state"])
    chosen = reflex.choose(state_features(robot, np.asarray(eval_states["physics_state"])))
    rows = _rows(eval_states, n)
    arms = {"damping": lambda i: "damping", "policy": lambda i: args.policy,
            "best_single": lambda i: specs[2 + best_single], "reflex": lambda i: specs[2 + chosen[i]],
            # The policy's arms with the reflex's legs and waist (PolicyArmsPostureLegs).
            "reflex_legs": lambda i: {**specs[2 + chosen[i]], "policy_arms": args.policy}}
    jobs = [(i, name, rows[i], spec(i)) for name, spec in arms.items() for i in range(n)]
    tasks = [jobs[s: s + ed.TRIALS_PER_TASK] for s in range(0, len(jobs), ed.TRIALS_PER_TASK)]
    out = {}
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("fork"), initializer=ed._init_worker,
                             initargs=(policy_name, None)) as pool:
        for task, result in zip(tasks, pool.map(run_task, [[(job[2], job[3]) for job in task] for task in tasks])):
            for (i, name, _, _), values in zip(task, result):
                out[i, name] = values
    values = {name: np.array([out[i, name] for i in range(n)], dtype=float) for name in arms}
    kept = np.all([np.isfinite(v[:, 0]) for v in values.values()], axis=0)
    print(f"fitted on {ok.sum()} states x {ratio.shape[1]} postures ({args.neighbours} neighbours); "
          f"evaluated on {kept.sum()} of {n} states ({n - kept.sum()} left out: a trial diverged); "
          f"{len(set(chosen[kept].tolist()))} distinct postures chosen")
    damping = values["damping"][kept]
    report = {"fit_states": int(ok.sum()), "postures": int(ratio.shape[1]), "neighbours": args.neighbours,
              "eval_states": int(kept.sum()), "arms": {}}
    print(f"{'':12s} {'f_contact (N), vs damping':>38s} {'tau (N*m)':>26s} {'f_joint (N)':>26s}  N_illegal")
    for name in arms:
        v = values[name][kept]
        fc = _paired(v[:, 0] - damping[:, 0], damping[:, 0].mean())
        tau, fj = _paired(v[:, 1] - damping[:, 1]), _paired(v[:, 2] - damping[:, 2])
        illegal = float(v[:, 3].mean())
        print(f"{name:12s} {v[:, 0].mean():6.0f}  {fc[0]:+6.1f}% [{fc[1]:+.1f}, {fc[2]:+.1f}]   "
              f"{tau[0]:+7.1f} [{tau[1]:+.1f}, {tau[2]:+.1f}]   {fj[0]:+7.0f} [{fj[1]:+.0f}, {fj[2]:+.0f}]   "
              f"{100 * illegal:4.0f}%")
        report["arms"][name] = {"f_contact_n": float(v[:, 0].mean()), "f_contact_vs_damping_pct": fc,
                                "tau_vs_damping_nm": tau, "f_joint_vs_damping_n": fj, "n_illegal": illegal}
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
