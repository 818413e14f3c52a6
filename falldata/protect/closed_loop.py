"""`falldata simulate --protect`: the deployment loop of the paper's Fig. 1(d).

The nominal policy walks under the failure factors; the streaming fall predictor (its
deployment ONNX) runs every 50 Hz step on the robot's proprioception; once fall_prob
reaches the threshold the protective controller (a trained policy's ONNX, or a baseline
such as `damping`) takes over for the rest of the episode. Episodes are recorded like
generated ones (plus `protect.fall_prob` and `protect.active` per step), so
`export-mcap`/`view` show them.

Each episode has an unprotected twin (same seed: identical until the switch, which happens
at the same step in both). Hence only the episodes whose predictor stream reaches the
threshold are simulated under protection; the others are written from their twins
(`TwinEpisodes`), the same bytes simulating them again would give. The report compares
each episode with its twin:
- engaged: episodes where protection switched on; false activations: engaged episodes
  whose twin recovered; missed: twin falls with no switch before impact;
- damage: from each switch state, the paper's 40-step protective episode under the
  protective controller against the nominal policy continuing (falldata eval-damage).

The predictor reads the true proprioception, as in the dataset it was trained on; sensor
noise corrupts what the nominal policy sees. A dynamics mismatch stays in force after the
switch: the protective controller's gains are multiplied by its stiffness/damping scales
(falldata.sim.pd.GainScale), as in eval-damage.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from falldata.contracts.predictor import StreamingPredictor
from falldata.contracts.walking import CONTROL_DT_S, NominalPolicy
from falldata.dataset.layout import atomic_write_json
from falldata.dataset.reader import open_dataset
from falldata.dataset.storage import Storage
from falldata.dataset.writer import DatasetWriter
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.protect.controllers import check_controller_name, make_controller, step_commands
from falldata.protect.eval_damage import eval_damage
from falldata.protect.init_states import CANDIDATE_COLUMNS, recorded_candidate, write_init_set
from falldata.sim.columns import Feature, frame_features
from falldata.sim.config import GenerateConfig
from falldata.sim.episode import EpisodeSpec, sample_episode
from falldata.sim.executors import WorkerSetup, run_shards, shard_episode_ids
from falldata.sim.factors.cooccurrence import table_from_json
from falldata.sim.pd import PD_GAIN_FIELDS, GainScale, actuator_ids, apply_pd_gains
from falldata.sim.robot import RobotModel, build_robot
from falldata.sim.simulator import EpisodeResult, SimEnv

PROTECT_FEATURES = {
    "protect.fall_prob": Feature("float32", (1,), None, "1", "streaming predictor's P(falling) at this step"),
    "protect.active": Feature("bool", (1,), None, "1", "whether the protective controller acts at this step"),
}


def mismatch_scale_now(env: SimEnv) -> GainScale:
    """The gain scales of the dynamics mismatches whose onset has come in `env`'s episode."""
    return GainScale.of_mismatches(d.params for _, d in env.active_factors() if d.name == "dynamics_mismatch")


@dataclass
class _Watch:
    """One env's episode under protection: the predictor's stream and, after the switch, the controller."""

    hidden: np.ndarray
    probs: list
    active: list
    controller: object = None
    ids: np.ndarray | None = None          # the controller's actuator ids in this env's model


class ProtectionHook:
    """falldata.sim.simulator.ActionHook: predictor on every step, protective controller from the first alarm."""

    def __init__(self, predictor: StreamingPredictor, controller_name: str, threshold: float,
                 robot: RobotModel, policy: NominalPolicy):
        self.predictor, self.controller_name, self.threshold = predictor, controller_name, threshold
        self.robot, self.contract = robot, policy.contract
        self.watch: dict[int, _Watch] = {}
        #: One controller per env slot, reused across its episodes (`reset` starts each afresh),
        #: so that an ONNX policy's session is loaded once per slot, not once per engagement.
        self.controllers: dict[int, object] = {}

    def start(self, env: SimEnv) -> None:
        self.watch[env.slot] = _Watch(self.predictor.initial_hidden(), [], [])

    def override(self, envs: Sequence[SimEnv], actions: np.ndarray) -> dict[int, np.ndarray]:
        predictor, robot, contract = self.predictor, self.robot, self.contract
        watches = [self.watch[env.slot] for env in envs]
        # One predictor call for all envs (a row's result is the one it gets alone: checked
        # in tests/protect/test_closed_loop.py); each env keeps its own hidden-state slice.
        columns = {c: np.stack([env.buffers[c][env.step] for env in envs]) for c in predictor.columns}
        probs, hidden = predictor.step(predictor.features(columns), np.concatenate([w.hidden for w in watches], axis=1))
        replaced = {}
        for row, (env, watch) in enumerate(zip(envs, watches)):
            watch.hidden = hidden[:, row: row + 1]
            prob = float(probs[row])
            watch.probs.append(prob)
            if watch.controller is None and prob >= self.threshold:
                if env.slot not in self.controllers:
                    self.controllers[env.slot] = make_controller(self.controller_name)
                watch.controller = self.controllers[env.slot]
                watch.ids = actuator_ids(robot, env.own_model)
                watch.controller.reset(env.own_model, env.data, robot)
            watch.active.append(watch.controller is not None)
        protected = [row for row, watch in enumerate(watches) if watch.controller is not None]
        if not protected:
            return replaced
        commands = step_commands([watches[row].controller for row in protected],
                                 [envs[row].own_model for row in protected], [envs[row].data for row in protected], robot)
        for row, command in zip(protected, commands):
            env = envs[row]
            # Gains now, times the mismatch's scales (the controller's own would drop them);
            # the target goes through the env's action path (and its latency queue).
            apply_pd_gains(env.edit_model(PD_GAIN_FIELDS), watches[row].ids, mismatch_scale_now(env).apply(command))
            replaced[row] = (command.target_rad - contract.default_joint_pos) / contract.action_scale
        return replaced

    def finish(self, env: SimEnv, result: EpisodeResult) -> None:
        watch = self.watch.pop(env.slot)
        result.frames["protect.fall_prob"] = np.asarray(watch.probs, dtype=np.float32)
        result.frames["protect.active"] = np.asarray(watch.active, dtype=bool)


@dataclass(frozen=True)
class Protection:
    """What a worker needs to build its ProtectionHook (picklable; WorkerSetup.action_hook)."""

    predictor_run: str
    controller: str
    threshold: float

    def build(self, robot: RobotModel, policy: NominalPolicy) -> ProtectionHook:
        return ProtectionHook(StreamingPredictor(self.predictor_run), self.controller, self.threshold, robot, policy)


def engage_step(result: EpisodeResult) -> int | None:
    """The step at which protection switched on in a protected episode (None: never)."""
    active = result.frames["protect.active"]
    return int(np.argmax(active)) if active.any() else None


def recorded_result(spec: EpisodeSpec, row: dict, frames: dict[str, np.ndarray],
                    features: dict[str, Feature]) -> EpisodeResult:
    """A stored episode as the EpisodeResult its simulation gave: `row` from the episodes table,
    `frames` its stored columns (each reshaped to [length, *feature shape], as the simulator's
    buffers are), `spec` the spec it was simulated from."""
    factors = json.loads(row["factors_json"])
    length = int(row["length"])
    kept = {name: np.asarray(frames[name]).reshape(length, *features[name].shape) for name in features}
    return EpisodeResult(
        spec=spec, frames={"timestamp": frames["timestamp"], **kept}, length=length, fell=bool(row["fell"]),
        impact_time_s=row["impact_time_s"], impact_sim_step=row["impact_sim_step"],
        impact_body=row["impact_body"], impact_geom=row["impact_geom"], valid=bool(row["valid"]),
        invalid_reason=row["invalid_reason"],
        factor_onsets_s={f["name"]: f["onset_s"] for f in factors},
        realized={f["name"]: f["realized"] for f in factors if f["realized"] is not None},
        contact_events=json.loads(row["contact_events_json"]),
    )


class TwinEpisodes:
    """The unprotected twins as protected episodes that never engage: the closed loop's episode
    is its twin step for step until the switch, so one whose predictor stream never reaches
    the threshold is the twin itself, plus `protect.fall_prob` (the same stream) and
    `protect.active` (all False). Only the engaged episodes need simulating again."""

    def __init__(self, twin, config: GenerateConfig, command_ranges, fall_probs: dict[int, np.ndarray],
                 threshold: float, features: dict[str, Feature]):
        self.twin, self.config, self.command_ranges = twin, config, command_ranges
        self.fall_probs = fall_probs
        self.rows = {r["episode_index"]: r for r in twin.episodes().iter_rows(named=True)}
        self.engaged = {i for i, prob in fall_probs.items() if (prob >= threshold).any()}
        self.table = table_from_json(config.factor_table)
        self.frame_features = {name: f for name, f in features.items() if name not in PROTECT_FEATURES}
        self.frame_columns = ["timestamp", *self.frame_features]
        self._shard: dict[int, dict[str, np.ndarray]] = {}    # the frames of the last shard read

    def result(self, episode_index: int) -> EpisodeResult:
        """Episode `episode_index` of the protected run, which never engages (not in `engaged`)."""
        spec = sample_episode(self.config, self.table, self.command_ranges, episode_index)
        if episode_index not in self._shard:
            self._shard = self.twin.shard_frames(episode_index, self.frame_columns)
        frames = self._shard[episode_index]
        result = recorded_result(spec, self.rows[episode_index], frames, self.frame_features)
        prob = self.fall_probs[episode_index]
        result.frames["protect.fall_prob"] = np.asarray(prob, dtype=np.float32)
        result.frames["protect.active"] = np.zeros(len(prob), dtype=bool)
        return result


def simulate_protected(writer: DatasetWriter, config: GenerateConfig, policy: str, protection: Protection,
                       episodes: int, workers: int, twins: TwinEpisodes | None = None) -> dict[int, tuple[int, float] | None]:
    """Episodes 0..episodes-1 of `config` under `protection`, written through `writer` shard by
    shard; per episode, its switch (step, fall_prob there), or None where protection never engaged.

    With `twins`, only the episodes in `twins.engaged` are simulated, `n_envs` of them per task
    (whatever their shards), and the others are the twins'; a shard is written once all its
    engaged episodes are back."""
    n_envs = min(config.episodes_per_shard, 16)
    setup = WorkerSetup(policy=policy, robot_xml=None, config=config, n_envs=n_envs, action_hook=protection)
    shards = range(-(-episodes // config.episodes_per_shard))
    switches: dict[int, tuple[int, float] | None] = {}

    def shard_ids(shard: int):
        return shard_episode_ids(shard, config.episodes_per_shard, episodes)

    def write(shard: int, results: list) -> None:
        for result in results:
            k = engage_step(result)
            switches[result.spec.episode_index] = (
                None if k is None else (k, float(result.frames["protect.fall_prob"][k])))
        writer.add(shard, results)

    if twins is None:
        tasks = iter([(shard, episodes) for shard in shards])
        deliver = write
    else:
        engaged = [i for i in range(episodes) if i in twins.engaged]
        tasks = iter(enumerate(tuple(engaged[a: a + n_envs]) for a in range(0, len(engaged), n_envs)))
        simulated: dict[int, EpisodeResult] = {}
        waiting = {shard: [i for i in shard_ids(shard) if i in twins.engaged] for shard in shards}

        def deliver(_task: int, results: list) -> None:
            simulated.update((r.spec.episode_index, r) for r in results)
            for shard in [s for s, ids in waiting.items() if all(i in simulated for i in ids)]:
                del waiting[shard]
                write(shard, [simulated.pop(i) if i in simulated else twins.result(i) for i in shard_ids(shard)])

        deliver(-1, [])                                   # the shards without an engaged episode

    def next_tasks(capacity: int):
        for _ in range(max(capacity, 0)):
            task = next(tasks, None)
            if task is None:
                return
            yield task

    run_shards(setup, next_tasks, deliver, lambda fell: None, workers)
    return switches


def stream_fall_probs(dataset, predictor: StreamingPredictor) -> dict[int, np.ndarray]:
    """Per episode of the unprotected twin (valid or not): fall_prob at every step, streamed as
    the closed loop streams it (each row of a batched step is what it would be alone)."""
    frames = {}
    for shard in dataset.shards:
        frames.update(dataset.shard_frames(shard["first_episode"], predictor.columns))
    ids = sorted(frames)
    return dict(zip(ids, predictor.fall_probs([predictor.features(frames[i]) for i in ids])))


def first_alarms(fall_probs: dict[int, np.ndarray], threshold: float) -> dict[int, int | None]:
    """Per episode: the first step with fall_prob >= threshold (None: never)."""
    alarms = {}
    for i, prob in fall_probs.items():
        hits = np.flatnonzero(prob >= threshold)
        alarms[i] = int(hits[0]) if hits.size else None
    return alarms


def simulate_protect(out_dir: Path, predictor_run: Path, controller: str, episodes: int = 200, seed: int = 0,
                     max_factors: int = 3, threshold: float | None = None, workers: int | None = None,
                     policy: str = "ppo", progress: bool = False, log=print, reuse_twins: bool = True) -> dict:
    """Closed-loop protection over `episodes` perturbed episodes; writes OUT/{unprotected,protected,switch_states}.

    `reuse_twins=False` simulates every protected episode again, engaged or not (the same data:
    a test compares the two)."""
    check_controller_name(controller)
    if controller == "nominal":
        raise FalldataError("--protect nominal is the unprotected twin itself; choose damping, default-pose or PATH.onnx")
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
    fall_probs = stream_fall_probs(twin, predictor)
    alarms = first_alarms(fall_probs, threshold)

    # 2. The protected closed loop, recorded like generated episodes.
    log("[2/4] protected closed loop")
    pol = NominalPolicy(policy)
    robot = build_robot(pol.contract)
    # The twins' own config (factor table included): the same episode specs, step for step.
    config = GenerateConfig.from_json(twin.manifest["config"])
    features = {**frame_features(robot), **PROTECT_FEATURES}
    protection = Protection(str(Path(predictor_run).absolute()), controller, threshold)
    writer = DatasetWriter(Storage(out_dir / "protected"), config, pol.contract, robot, features, manifest_extra={
        "closed_loop": {"predictor_run": str(Path(predictor_run).absolute()), "threshold": threshold,
                        "controller": controller}})
    writer.open()
    # Only the episodes whose stream reaches the threshold are simulated again; the rest are
    # their twins (TwinEpisodes), to the bit (tests/protect/test_closed_loop.py).
    twins = TwinEpisodes(twin, config, pol.contract.command_ranges, fall_probs, threshold, features) if reuse_twins else None
    try:
        switches = simulate_protected(writer, config, policy, protection, episodes, workers or os.cpu_count() or 1,
                                      twins)
    finally:
        writer.close()          # every stored shard in the manifest, also when the simulation fails
    engaged_at = {i: None if s is None else s[0] for i, s in switches.items()}
    writer.finalize()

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
    manifest_joints = list(twin.manifest["robot"]["joint_names"])
    order = np.array([manifest_joints.index(j) for j in robot.joint_names])
    candidates = []
    for i in [i for i in falls if before_impact(i)]:
        k = engaged_at[i]
        frames = twin.episode_frames(i, list(CANDIDATE_COLUMNS))
        candidates.append(recorded_candidate(frames, order, pol.contract.default_joint_pos, k, twin_rows[i]["factors_json"], {
            "episode_index": i, "frame_index": k, "time_s": k * CONTROL_DT_S,
            "fall_prob": switches[i][1],
            "time_to_impact_s": twin_rows[i]["impact_time_s"] - k * CONTROL_DT_S}))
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
