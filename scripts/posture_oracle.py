"""How far can a simple protective strategy lower fall damage, chosen per state with hindsight?

    python scripts/posture_oracle.py INIT_DIR [--states N] [--candidates K] [--seed S] [--workers W]
                                     [--family uniform|arms-tucked] [--policy policy/pretrained/policy.onnx]
                                     [--out FILE.json]

A diagnostic for issue 15, not a controller to deploy. On the first N states of an init-state
set (use a training-side set: the choice below looks at the outcomes), every state is run
under damping mode, under the shipped protective policy and under K open-loop "posture"
strategies. A posture strategy holds one PD target from the switch on: the joints move a
fraction `alpha` of the way from their positions at the switch towards a random posture P
(uniform within each joint's range), with the leg/waist and arm kp a multiple of the nominal
walking policy's and the kd the shipped policy's (10 on the legs and waist, nominal on the arms).
`--family arms-tucked` draws only the legs and waist so; the arms go all the way to the
default-pose baseline's arms (against the body, falldata.protect.controllers.DEFAULT_POSE_ARM_RAD).
The same K strategies are tried on every state.

It prints, against damping mode on the same states:
- the best single strategy for all states (an open-loop reflex chosen on these states),
- the per-state best strategy (hindsight: an upper bound for a controller that picks one
  posture per state from the state alone), by f_contact alone and among strategies that keep
  the head and hands off the ground,
- the shipped policy.
If the hindsight figure is far beyond the policy's, the posture class holds better falls than
the policy has found (learning is the limit); if it is close, this class cannot do better.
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

from falldata.contracts.walking import NominalPolicy  # noqa: E402
from falldata.protect.init_states import open_init_states  # noqa: E402
from falldata.protect import eval_damage as ed  # noqa: E402
from falldata.protect.controllers import DAMPING_KD_NMS_PER_RAD, default_pose  # noqa: E402
from falldata.protect.rollout import TRIAL_MODEL_FIELDS, ProtectiveTrial, rollout_protective_episodes  # noqa: E402
from falldata.sim.pd import PdCommand, nominal_gains  # noqa: E402
from falldata.sim.restore import apply_model_edits, reset_model, restore_step  # noqa: E402
from falldata.sim.robot import build_robot  # noqa: E402

ARM_WORDS = ("shoulder", "elbow", "wrist")


class PostureController:
    """Hold target q0 + alpha (P - q0) from the switch (q0: the joints at the switch)."""

    def __init__(self, posture_rad: np.ndarray, alpha: np.ndarray, kp_nm_per_rad: np.ndarray, kd_nms_per_rad: np.ndarray):
        self.posture, self.alpha, self.kp, self.kd = posture_rad, alpha, kp_nm_per_rad, kd_nms_per_rad

    def reset(self, model, data, robot) -> None:
        q0 = data.qpos[robot.qpos_adr].copy()
        self._command = PdCommand(q0 + self.alpha * (self.posture - q0), self.kp, self.kd)

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self._command


def arm_joints(robot) -> np.ndarray:
    """[J] bool: the shoulder, elbow and wrist joints."""
    return np.array([any(w in name for w in ARM_WORDS) for name in robot.joint_names])


def candidates(robot, k: int, seed: int, family: str = "uniform") -> list[dict]:
    """K posture strategies: posture uniform in the joint ranges, alpha per joint, leg and arm kp
    scales; `arms-tucked`: the arms' posture the default-pose baseline's, reached fully."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    arm, tucked = arm_joints(robot), default_pose(robot)
    out = []
    for _ in range(k):
        posture, alpha = rng.uniform(lo, hi), np.full(len(lo), rng.uniform(0.3, 1.0))
        if family == "arms-tucked":
            posture, alpha = np.where(arm, tucked, posture), np.where(arm, 1.0, alpha)
        out.append({"posture": posture.tolist(), "alpha": alpha.tolist(),
                    "leg_kp_scale": float(rng.choice([0.05, 0.15, 0.4, 1.0])),
                    "arm_kp_scale": float(rng.choice([0.05, 0.15, 0.4, 1.0]))})
    return out


def _controller(spec: dict | str, k: int):
    if isinstance(spec, str):                  # "damping" or an ONNX path: eval-damage's own
        return ed._controller(spec, k, None)
    robot = ed._WORKER["robot"]
    kp0, kd0 = nominal_gains(robot)
    arm = arm_joints(robot)
    kp = np.where(arm, spec["arm_kp_scale"], spec["leg_kp_scale"]) * kp0
    kd = np.where(arm, kd0, DAMPING_KD_NMS_PER_RAD)
    return PostureController(np.asarray(spec["posture"]), np.asarray(spec["alpha"]), kp, kd)


def run_task(task) -> list[tuple[float, float, float, bool]]:
    """(f_contact N, tau N*m, f_joint N, illegal contact) of each (row, controller spec) trial."""
    robot, base, scratch = ed._WORKER["robot"], ed._WORKER["base"], ed._WORKER["scratch"]
    trials = []
    for k, (row, spec) in enumerate(task):
        reset_model(robot, scratch)
        apply_model_edits(robot, scratch, row["factors_json"], row["time_s"])
        data = restore_step(scratch, row["physics_state"], ed._data(k))
        fields = {name: getattr(scratch, name).copy() for name in TRIAL_MODEL_FIELDS}
        trials.append(ProtectiveTrial(base, data, _controller(spec, k), row["gain_scale"], fields))
    metrics = rollout_protective_episodes(robot, trials, batch=ed._WORKER["batch"])
    return [(np.nan if m.diverged else m.max_contact_force_n, m.max_joint_torque_nm, m.max_joint_reaction_force_n,
             bool(m.illegal_contact)) for m in metrics]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("init_dir", type=Path)
    parser.add_argument("--states", type=int, default=128)
    parser.add_argument("--candidates", type=int, default=96)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--family", choices=("uniform", "arms-tucked"), default="uniform")
    parser.add_argument("--policy", default=str(Path(__file__).resolve().parents[1] / "policy/pretrained/policy.onnx"))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    init = open_init_states(args.init_dir)
    states = init.states()
    n = min(args.states, len(states["physics_state"]))
    scales = ed.state_gain_scales(states)
    rows = [{**{key: states[key][i] for key in ("physics_state", "factors_json", "time_s")}, "gain_scale": scales[i]}
            for i in range(n)]
    policy_name = init.manifest["source"].get("policy", "ppo")
    robot = build_robot(NominalPolicy(policy_name).contract)        # for the joint ranges
    context = mp.get_context("fork")
    with ProcessPoolExecutor(args.workers, mp_context=context, initializer=ed._init_worker,
                             initargs=(policy_name, None)) as pool:
        specs = ["damping", args.policy] + candidates(robot, args.candidates, args.seed, args.family)
        pairs = [(i, j) for j in range(len(specs)) for i in range(n)]
        tasks = [pairs[s: s + ed.TRIALS_PER_TASK] for s in range(0, len(pairs), ed.TRIALS_PER_TASK)]
        out = np.full((n, len(specs), 4), np.nan)
        results = pool.map(run_task, [[(rows[i], specs[j]) for i, j in t] for t in tasks])
        for count, (task, result) in enumerate(zip(tasks, results), 1):
            for (i, j), values in zip(task, result):
                out[i, j] = values
            if count % 64 == 0:
                print(f"  {count * ed.TRIALS_PER_TASK}/{len(pairs)} trials", flush=True)
    f, tau, fj, illegal = out[..., 0], out[..., 1], out[..., 2], out[..., 3].astype(bool)
    ok = np.isfinite(f).all(axis=1)
    f, tau, fj, illegal = f[ok], tau[ok], fj[ok], illegal[ok]
    damping, policy, posture = f[:, 0], f[:, 1], f[:, 2:]

    def line(name, values, ill):
        d = values - damping
        rng = np.random.default_rng(0)
        boot = [d[rng.integers(0, len(d), len(d))].mean() for _ in range(2000)]
        lo, hi = np.percentile(boot, [2.5, 97.5])
        print(f"{name:58s} f_contact {values.mean():7.0f} N  {100 * d.mean() / damping.mean():+6.1f}% "
              f"[{100 * lo / damping.mean():+.1f}, {100 * hi / damping.mean():+.1f}]  N_illegal {100 * ill.mean():4.0f}%")
        return {"f_contact_n": float(values.mean()), "vs_damping_pct": float(100 * d.mean() / damping.mean()),
                "ci_pct": [float(100 * lo / damping.mean()), float(100 * hi / damping.mean())],
                "n_illegal": float(ill.mean())}

    rows_ = np.arange(len(f))
    print(f"{len(f)} states ({n - len(f)} left out: a trial diverged), {posture.shape[1]} posture strategies")
    report = {"states": int(len(f)), "candidates": int(posture.shape[1])}
    report["damping"] = line("damping mode", damping, illegal[:, 0])
    report["policy"] = line("shipped policy", policy, illegal[:, 1])
    best_single = int(np.argmin(posture.mean(axis=0)))
    report["best_single"] = line("best single posture for all states (chosen on them)", posture[:, best_single],
                                 illegal[:, 2 + best_single])
    clean = np.where(illegal[:, 2:], np.inf, posture)
    best_clean_single = int(np.argmin(np.where(illegal[:, 2:].any(axis=0), np.inf, posture.mean(axis=0)))) \
        if (~illegal[:, 2:].any(axis=0)).any() else None
    if best_clean_single is not None:
        report["best_clean_single"] = line("best single posture without illegal contact", posture[:, best_clean_single],
                                           illegal[:, 2 + best_clean_single])
    pick = np.argmin(posture, axis=1)
    report["per_state_best"] = line("per-state best posture (hindsight)", posture[rows_, pick], illegal[rows_, 2 + pick])
    has_clean = np.isfinite(clean).any(axis=1)
    pick_clean = np.where(has_clean, np.argmin(clean, axis=1), pick)
    report["per_state_best_clean"] = line("per-state best posture, head and hands off the ground where one does",
                                          posture[rows_, pick_clean], illegal[rows_, 2 + pick_clean])
    report["share_states_with_clean_posture"] = float(has_clean.mean())
    print(f"states where some posture keeps head and hands off the ground: {100 * has_clean.mean():.0f}%")
    # The per-state best among the first k strategies: how the hindsight figure grows with k.
    curve = {}
    for k in sorted({max(1, posture.shape[1] // d) for d in (16, 8, 4, 2, 1)}):
        best_k = posture[:, :k].min(axis=1)
        curve[k] = float(100 * (best_k - damping).mean() / damping.mean())
    print("per-state best of the first k strategies, f_contact vs damping:",
          ", ".join(f"k={k} {v:+.1f}%" for k, v in curve.items()))
    report["per_state_best_by_k"] = curve
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
        # Every trial: [state, strategy (damping, policy, postures...), (f_contact, tau, f_joint, illegal)].
        np.savez_compressed(args.out.with_suffix(".npz"), trials=out, strategies=json.dumps(specs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
