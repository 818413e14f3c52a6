"""`falldata simulate --protect`: the deployment loop of the paper's Fig. 1(d).

The nominal policy walks under the failure factors; the streaming fall predictor (its
deployment ONNX) runs every 50 Hz step on the robot's proprioception; once fall_prob
reaches the threshold the protective controller (a trained policy's ONNX, or a baseline
such as `damping`) takes over for the rest of the episode. Episodes are recorded like
generated ones (plus `protect.fall_prob` and `protect.active` per step), so
`export-mcap`/`view` show them.

The report compares each episode with its unprotected twin (same seed: identical until
the switch, which happens at the same step in both):
- engaged: episodes where protection switched on; false activations: engaged episodes
  whose twin recovered; missed: twin falls with no switch before impact;
- damage: from each switch state, the paper's 40-step protective episode under the
  protective controller against the nominal policy continuing (falldata eval-damage).

The predictor reads the true proprioception, as in the dataset it was trained on; sensor
noise corrupts what the nominal policy sees. A dynamics mismatch stays in force after the
switch: the protective controller's gains are multiplied by its stiffness/damping scales
(falldata.protect.controllers.GainScale), as in eval-damage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from falldata.sim.config import GenerateConfig
from falldata.protect.controllers import BASELINES, OnnxController, make_baseline
from falldata.sim.pd import GainScale, actuator_ids, apply_pd_gains
from falldata.dataset.layout import INFO_PATH, MANIFEST_PATH, STATS_PATH, TASKS_PATH, atomic_write_json
from falldata.dataset.manifest import aggregate_stats, falldata_json, info_json, tasks_parquet
from falldata.dataset.reader import open_dataset
from falldata.dataset.storage import Storage
from falldata.dataset.writer import write_shard
from falldata.sim.episode import max_episode_steps, sample_episode
from falldata.errors import FalldataError
from falldata.protect.eval_damage import check_controller_name, eval_damage
from falldata.sim.factors.cooccurrence import table_from_json
from falldata.sim.columns import Feature, frame_features
from falldata.generate import generate_dataset
from falldata.protect.init_states import Candidate, write_init_set
from falldata.contracts.predictor import StreamingPredictor
from falldata.contracts.protective import frames_from_recording
from falldata.contracts.walking import CONTROL_DT_S, OBS_DIM, GaitPhase, NominalPolicy
from falldata.sim.robot import build_robot
from falldata.sim.simulator import _Env

PROTECT_FEATURES = {
    "protect.fall_prob": Feature("float32", (1,), None, "1", "streaming predictor's P(falling) at this step"),
    "protect.active": Feature("bool", (1,), None, "1", "whether the protective controller acts at this step"),
}


def _controller(name: str):
    return make_baseline(name) if name in BASELINES else OnnxController(name)


def mismatch_scale_now(env: _Env) -> GainScale:
    """The gain scales of the dynamics mismatches whose onset has come in `env`'s episode."""
    return GainScale.of_mismatches(d.params for _, d in env.active_factors() if d.name == "dynamics_mismatch")


@dataclass
class ProtectedEpisode:
    result: object
    engage_step: int | None


def run_protected_episode(env: _Env, spec, policy: NominalPolicy, predictor: StreamingPredictor,
                          controller_name: str, threshold: float) -> ProtectedEpisode:
    """One episode with the predictor watching and the protective controller on standby."""
    robot, contract = env.robot, policy.contract
    env.start(spec, contract.default_joint_pos)
    phase = GaitPhase(1)
    obs = np.zeros((1, OBS_DIM), dtype=np.float32)
    hidden = predictor.initial_hidden()
    probs, active = [], []
    controller, engage_step, ids = None, None, None
    while not env.done:
        if env.has_factor_events:
            env.apply_onsets()
        env.observe(phase.phase[0], obs[0])
        k = env.step
        columns = {s["column"]: env.buffers[s["column"]][k: k + 1] for s in predictor.sources}
        prob, hidden = predictor.step(predictor.features(columns)[0], hidden)
        probs.append(prob)
        if controller is None and prob >= threshold:
            controller, engage_step = _controller(controller_name), k
            ids = actuator_ids(robot, env.model)
            controller.reset(env.model, env.data, robot)
        if controller is not None:
            command = controller.targets_and_gains(env.model, env.data, robot)
            # Gains now, times the mismatch's scales (the controller's own would drop them);
            # the target goes through the env's action path (and its latency queue).
            apply_pd_gains(env.model, ids, mismatch_scale_now(env).apply(command))
            action = (command.target_rad - contract.default_joint_pos) / contract.action_scale
        else:
            action = policy.act(obs)[0]
        active.append(controller is not None)
        env.act_and_step(action, contract.action_scale)
        phase.advance(env.command[None])
    result = env.result()
    result.frames["protect.fall_prob"] = np.asarray(probs, dtype=np.float32)
    result.frames["protect.active"] = np.asarray(active, dtype=bool)
    return ProtectedEpisode(result, engage_step)


def first_alarms(dataset, predictor: StreamingPredictor, threshold: float) -> dict[int, int | None]:
    """Per episode of the unprotected twin: the first step with fall_prob >= threshold."""
    alarms = {}
    for row in dataset.episodes().iter_rows(named=True):
        if not row["valid"]:
            continue
        frames = dataset.episode_frames(row["episode_index"], predictor.columns)
        prob = predictor.fall_prob(predictor.features(frames))
        hits = np.flatnonzero(prob >= threshold)
        alarms[row["episode_index"]] = int(hits[0]) if hits.size else None
    return alarms


def simulate_protect(out_dir: Path, predictor_run: Path, controller: str, episodes: int = 200, seed: int = 0,
                     max_factors: int = 3, threshold: float | None = None, workers: int | None = None,
                     policy: str = "ppo", progress: bool = False, log=print) -> dict:
    """Closed-loop protection over `episodes` perturbed episodes; writes OUT/{unprotected,protected,switch_states}."""
    check_controller_name(controller)
    out_dir = Path(out_dir)
    if (out_dir / "protect_summary.json").exists():
        raise FalldataError(f"{out_dir} already holds a closed-loop run; choose a new directory")
    predictor = StreamingPredictor(predictor_run)
    threshold = predictor.default_threshold() if threshold is None else threshold
    if not 0.0 < threshold < 1.0:
        raise FalldataError(f"--threshold must be in (0, 1), got {threshold}")
    start = time.monotonic()

    # 1. The unprotected twins (an ordinary, resumable generate run).
    log("[1/4] unprotected twins")
    twin_dir = out_dir / "unprotected"
    generate_dataset(twin_dir, episodes=episodes, seed=seed, max_factors=max_factors, workers=workers,
                     policy=policy, progress=progress)
    twin = open_dataset(twin_dir)
    alarms = first_alarms(twin, predictor, threshold)

    # 2. The protected closed loop, recorded like generated episodes.
    log("[2/4] protected closed loop")
    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract)
    # The twins' own config and factor table: the same episode specs, step for step.
    config = GenerateConfig.from_json(twin.manifest["config"])
    table = table_from_json(config.factor_table)
    features = {**frame_features(robot), **PROTECT_FEATURES}
    env_features = {**frame_features(robot), "timestamp": Feature("float32", (), None, "s", "")}
    env = _Env(robot, config, env_features, max_episode_steps(config, CONTROL_DT_S))
    protected_dir = out_dir / "protected"
    storage = Storage(protected_dir)
    storage.check_writable()
    storage.write_atomic(TASKS_PATH, tasks_parquet())
    shards, results, engaged_at = [], [], {}
    for index in range(episodes):
        spec = sample_episode(config, table, pol.contract.command_ranges, index)
        episode = run_protected_episode(env, spec, pol, predictor, controller, threshold)
        results.append(episode.result)
        engaged_at[index] = episode.engage_step
        if len(results) == config.episodes_per_shard or index == episodes - 1:
            first_index = shards[-1]["first_index"] + shards[-1]["frames"] if shards else 0
            shards.append(write_shard(storage, len(shards), results, features, first_index,
                                      pol.contract.sha256, robot.model_sha256))
            results = []
    storage.write_json(INFO_PATH, info_json(features, shards))
    manifest = falldata_json(config, pol.contract, robot, shards, features)
    manifest["closed_loop"] = {"predictor_run": str(Path(predictor_run).absolute()), "threshold": threshold,
                               "controller": controller}
    storage.write_json(MANIFEST_PATH, manifest)
    storage.write_json(STATS_PATH, aggregate_stats(storage, shards))

    # 3. Engagement statistics against the twins.
    twin_rows = {r["episode_index"]: r for r in twin.episodes().iter_rows(named=True)}
    valid = [i for i in range(episodes) if twin_rows[i]["valid"]]
    consistent = sum(engaged_at[i] == alarms.get(i) for i in valid)
    falls = [i for i in valid if twin_rows[i]["fell"]]
    recovered = [i for i in valid if not twin_rows[i]["fell"]]

    def before_impact(i):
        step = engaged_at[i]
        return step is not None and step * CONTROL_DT_S < twin_rows[i]["impact_time_s"]

    engaged = [i for i in valid if engaged_at[i] is not None]
    stats = {
        "episodes": episodes, "valid": len(valid), "twin_falls": len(falls), "twin_recovered": len(recovered),
        "engaged": len(engaged), "engaged_share": len(engaged) / max(len(valid), 1),
        "false_activations": sum(engaged_at[i] is not None for i in recovered),
        "false_activation_share": sum(engaged_at[i] is not None for i in recovered) / max(len(recovered), 1),
        "falls_protected_before_impact": sum(before_impact(i) for i in falls),
        "falls_missed": sum(not before_impact(i) for i in falls),
        "switch_step_matches_offline_predictor": consistent,
        "threshold": threshold, "controller": controller,
    }

    # 4. Damage from each switch state before impact: protective controller vs nominal continuing.
    log("[3/4] switch states")
    order = np.arange(len(robot.joint_names))
    candidates = []
    for i in [i for i in falls if before_impact(i)]:
        k = engaged_at[i]
        frames = twin.episode_frames(i, ["physics_state", "observation.pelvis_roll_pitch", "observation.base_ang_vel",
                                         "observation.projected_gravity", "observation.state",
                                         "observation.joint_vel", "observation.policy_input"])
        candidates.append(Candidate(
            physics_state=frames["physics_state"][k],
            actor_history=frames_from_recording(frames, order, pol.contract.default_joint_pos, k),
            factors_json=twin_rows[i]["factors_json"],
            nominal_policy_input=frames["observation.policy_input"][k],
            provenance={"episode_index": i, "frame_index": k, "time_s": k * CONTROL_DT_S, "fall_prob": float("nan"),
                        "time_to_impact_s": twin_rows[i]["impact_time_s"] - k * CONTROL_DT_S},
        ))
    damage = None
    if candidates:
        write_init_set(out_dir / "switch_states", candidates, robot, stage=2,
                       source={"closed_loop": str(out_dir), "policy": policy, "threshold": threshold},
                       counts={"offered": len(candidates), "kept": len(candidates), "rejected": {}})
        log("[4/4] damage: protective controller vs nominal continuing")
        damage = eval_damage(out_dir / "switch_states", ["nominal", controller], workers=workers)
        stats["damage_table"] = damage["table"]
        stats["damage"] = damage["summaries"]
    stats["elapsed_s"] = time.monotonic() - start
    atomic_write_json(out_dir / "protect_summary.json", stats)
    return stats
