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


class PolicyArmsPostureLegs:
    """The shipped policy on the arms, a posture strategy on the legs and waist (targets and
    gains): does a posture's softer landing survive the policy keeping the hands off? (The
    policy still observes its own leg actions as its last action.)"""

    def __init__(self, policy_path: str, posture: PostureController):
        from falldata.protect.controllers import OnnxController

        self.policy, self.posture = OnnxController(policy_path), posture
        self.batch_key = self.policy.batch_key

    def reset(self, model, data, robot) -> None:
        self.policy.reset(model, data, robot)
        self.posture.reset(model, data, robot)
        self._legs = ~arm_joints(robot)

    def observe(self, model, data, robot) -> np.ndarray:
        return self.policy.observe(model, data, robot)

    def act_batch(self, observations: np.ndarray) -> np.ndarray:
        return self.policy.act_batch(observations)

    def command_from_action(self, action, model, data, robot) -> PdCommand:
        arms, legs = self.policy.command_from_action(action, model, data, robot), self.posture._command
        return PdCommand(*(np.where(self._legs, getattr(legs, f), getattr(arms, f))
                           for f in ("target_rad", "kp_nm_per_rad", "kd_nms_per_rad")))

    def targets_and_gains(self, model, data, robot) -> PdCommand:
        return self.command_from_action(self.act_batch(self.observe(model, data, robot)[None])[0], model, data, robot)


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
    posture = PostureController(np.asarray(spec["posture"]), np.asarray(spec["alpha"]), kp, kd)
    return PolicyArmsPostureLegs(spec["policy_arms"], posture) if spec.get("policy_arms") else posture


def jitter_state(robot, model, data, seed: int, joint_vel_rad_s: float, root_vel_m_s: float) -> None:
    """Add U(-x, x) to every joint velocity and to the root's linear velocity (a velocity-only
    jitter: positions, and so contacts and penetrations, stay as recorded), then mj_forward."""
    import mujoco

    rng = np.random.default_rng(seed)
    data.qvel[robot.dof_adr] += rng.uniform(-joint_vel_rad_s, joint_vel_rad_s, len(robot.dof_adr))
    data.qvel[:3] += rng.uniform(-root_vel_m_s, root_vel_m_s, 3)
    mujoco.mj_forward(model, data)


def run_task(task) -> list[tuple[float, float, float, bool]]:
    """(f_contact N, tau N*m, f_joint N, illegal contact) of each (row, controller spec) trial."""
    robot, base, scratch = ed._WORKER["robot"], ed._WORKER["base"], ed._WORKER["scratch"]
    trials = []
    for k, (row, spec) in enumerate(task):
        reset_model(robot, scratch)
        apply_model_edits(robot, scratch, row["factors_json"], row["time_s"])
        data = restore_step(scratch, row["physics_state"], ed._data(k))
        if row.get("jitter") is not None:
            jitter_state(robot, scratch, data, *row["jitter"])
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
    parser.add_argument("--recheck", type=Path, default=None, metavar="FILE.npz",
                        help="re-run a finished run's hindsight picks (its --out .npz) on jittered copies of "
                             "the same states instead of searching (the winner's-curse check)")
    parser.add_argument("--copies", type=int, default=3, help="--recheck: jittered copies per state")
    parser.add_argument("--joint-vel-jitter", type=float, default=0.1, help="--recheck: U(-x, x) rad/s per joint")
    parser.add_argument("--root-vel-jitter", type=float, default=0.02, help="--recheck: U(-x, x) m/s on the root")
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
    if args.recheck is not None:
        return recheck(args, rows, policy_name, context)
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


def _bootstrap_pct(d: np.ndarray, scale: float) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    boot = [d[rng.integers(0, len(d), len(d))].mean() for _ in range(2000)]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return 100 * d.mean() / scale, 100 * lo / scale, 100 * hi / scale


def recheck(args, rows: list[dict], policy_name: str, context) -> int:
    """The winner's-curse check of a finished run: its hindsight picks per state (the best posture,
    the best clean one) and its best single posture, re-run unjittered (they must reproduce the
    run's numbers) and on `--copies` copies of each state with velocity jitter (jitter_state),
    each against damping mode on the same copy. A pick whose gain survives the jitter is a
    property of the state, which a controller reading the state could learn; one that vanishes
    was the luck of the best of K trials on a chaotic fall."""
    saved = np.load(args.recheck)
    trials, specs = saved["trials"], json.loads(str(saved["strategies"]))
    f, illegal = trials[..., 0], trials[..., 3].astype(bool)
    ok = np.flatnonzero(np.isfinite(f).all(axis=1))
    posture, posture_illegal = f[ok, 2:], illegal[ok, 2:]
    pick = np.argmin(posture, axis=1)
    clean = np.where(posture_illegal, np.inf, posture)
    has_clean = np.isfinite(clean).any(axis=1)
    pick_clean = np.where(has_clean, np.argmin(clean, axis=1), pick)
    best_single = int(np.argmin(posture.mean(axis=0)))
    # Per state: (name, spec index) of what to re-run.
    arms = {"damping": lambda i: 0, "policy": lambda i: 1, "best_single": lambda i: 2 + best_single,
            "per_state_best": lambda i: 2 + pick[i], "per_state_best_clean": lambda i: 2 + pick_clean[i]}
    copies = [None] + [(c, args.joint_vel_jitter, args.root_vel_jitter) for c in range(1, args.copies + 1)]
    jobs = []                                       # (copy index, state position, arm name, row, spec)
    for c, jitter in enumerate(copies):
        for i, state in enumerate(ok):
            row = {**rows[state], "jitter": None if jitter is None else (int(state) * 1000 + jitter[0], *jitter[1:])}
            for name, index in arms.items():
                jobs.append((c, i, name, row, specs[index(i)]))
    tasks = [jobs[s: s + ed.TRIALS_PER_TASK] for s in range(0, len(jobs), ed.TRIALS_PER_TASK)]
    with ProcessPoolExecutor(args.workers, mp_context=context, initializer=ed._init_worker,
                             initargs=(policy_name, None)) as pool:
        results = pool.map(run_task, [[(job[3], job[4]) for job in task] for task in tasks])
        out = {}
        for task, result in zip(tasks, results):
            for (c, i, name, _, _), values in zip(task, result):
                out[c, i, name] = values
    n = len(ok)
    fc = {(c, name): np.array([out[c, i, name][0] for i in range(n)]) for c in range(len(copies)) for name in arms}
    ill = {(c, name): np.array([out[c, i, name][3] for i in range(n)]) for c in range(len(copies)) for name in arms}
    stored = {name: np.array([f[ok[i], arms[name](i)] for i in range(n)]) for name in arms}
    stored_ill = {name: np.array([illegal[ok[i], arms[name](i)] for i in range(n)]) for name in arms}
    reproduced = all(np.array_equal(fc[0, name], stored[name], equal_nan=True) for name in arms)
    print(f"{n} states, {args.copies} jittered copies each (joint velocities U(+-{args.joint_vel_jitter}) rad/s, "
          f"root velocity U(+-{args.root_vel_jitter}) m/s); the unjittered re-run reproduces the search's "
          f"numbers: {reproduced}")
    report = {"states": n, "copies": args.copies, "joint_vel_jitter_rad_s": args.joint_vel_jitter,
              "root_vel_jitter_m_s": args.root_vel_jitter, "reproduced": bool(reproduced), "arms": {}}
    jittered = range(1, len(copies))
    for name in arms:
        # f_contact vs damping on the same copy, pooled over the copies (per state: the copies' mean).
        d_search = stored[name] - stored["damping"]
        d_jit = np.mean([fc[c, name] - fc[c, "damping"] for c in jittered], axis=0)
        damping_jit = np.mean([fc[c, "damping"] for c in jittered])
        s = _bootstrap_pct(d_search, stored["damping"].mean())
        j = _bootstrap_pct(d_jit, damping_jit)
        ill_jit = float(np.mean([ill[c, name] for c in jittered]))
        print(f"{name:22s} search {s[0]:+6.1f}% [{s[1]:+.1f}, {s[2]:+.1f}] N_illegal {100 * stored_ill[name].mean():3.0f}%"
              f"   jittered {j[0]:+6.1f}% [{j[1]:+.1f}, {j[2]:+.1f}] N_illegal {100 * ill_jit:3.0f}%")
        report["arms"][name] = {"search_pct": s, "jittered_pct": j, "search_illegal": float(stored_ill[name].mean()),
                                "jittered_illegal": ill_jit}
    # Damping mode itself under jitter: how much a fall's peak moves with the jitter alone.
    spread = np.mean([np.abs(fc[c, "damping"] - stored["damping"]) for c in jittered], axis=0)
    print(f"damping mode's f_contact moves by {spread.mean():.0f} N on average under the jitter "
          f"(median {np.median(spread):.0f} N; its mean {stored['damping'].mean():.0f} N)")
    report["damping_jitter_abs_change_n"] = float(spread.mean())
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
