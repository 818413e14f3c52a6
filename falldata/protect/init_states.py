"""`falldata sample-init`: the initial states of protective-policy episodes (paper Sec. III-D).

Stage II (`stage=2`): run the trained fall predictor (its deployment ONNX, streamed step by
step exactly as on the robot) over every valid falling episode; each step before impact
that it classifies as unsafe (fall_prob >= threshold) is offered. Stage I (`stage=1`):
random poses near the default pose, random orientations, slightly above the ground.

Every offered state is restored in MuJoCo (with the episode's model edits, see
falldata.sim.restore) and kept only if it is kinematically valid:
- no ground penetration deeper than `penetration_tolerance_m`;
- no contact between non-adjacent robot bodies deeper than `self_collision_tolerance_m`.

An init-state set is a folder: `manifest.json` (provenance, counts by rejection reason,
the actor-observation contract) and `states/file-XXX.parquet`, one row per state with the
float64 physics state, the last 5 actor-observation frames, provenance, and the
`stiffness_scale` / `damping_scale` of the episode's dynamics mismatch at that time (1 where
it had none or its onset was later): a protective controller's kp / kd are multiplied by
them (falldata.sim.pd.GainScale), so the mismatch carries on past the switch.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from falldata import SCHEMA_VERSION, __version__
from falldata.contracts.predictor import StreamingPredictor
from falldata.contracts.protective import (
    PROTECTIVE_FRAME_TERMS, PROTECTIVE_HISTORY, RECORDED_FRAME_COLUMNS, frame_from_data, frames_from_recording,
)
from falldata.sim.pd import GainScale
from falldata.damage.metrics import adjacent_bodies
from falldata.dataset.layout import atomic_write_bytes, atomic_write_json, parquet_bytes, read_json
from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.sim.columns import PHYSICS_STATE_SPEC
from falldata.contracts.walking import CONTROL_DT_S, OBS_DIM, NominalPolicy
from falldata.progress import counter
from falldata.resimulate import Resimulator, episodes_frames
from falldata.sim.restore import episode_model, mismatch_gain_scale, model_edits, restore_step
from falldata.sim.robot import RobotModel, build_robot

INIT_KIND = "falldata-init-states"
STATES_FILE = "states/file-{index:03d}.parquet"
STATES_PER_FILE = 4096
REJECT_PENETRATION = "ground_penetration"
REJECT_SELF_COLLISION = "self_collision"

#: Falling episodes whose predictor streams run in lockstep (one ONNX call per step for all).
EPISODES_PER_PREDICTOR_CALL = 64


@dataclass(frozen=True)
class ValidityConfig:
    penetration_tolerance_m: float = 0.01
    self_collision_tolerance_m: float = 0.005


@dataclass(frozen=True)
class StageOneConfig:
    """Stage I sampler: deviations from the default pose and the drop height."""

    joint_noise_rad: float = 0.3          # U[-x, x] added to the default pose, clipped to limits
    tilt_rad: float = 0.8                 # roll and pitch ~ U[-x, x]; yaw ~ U[-pi, pi]
    clearance_m: tuple[float, float] = (0.02, 0.15)   # lowest collision geom above the ground
    root_speed_m_s: float = 0.5           # root linear velocity ~ U[-x, x] per axis
    root_ang_speed_rad_s: float = 1.0     # root angular velocity ~ U[-x, x] per axis


# -- validity ------------------------------------------------------------------------------------
def rejection_reason(model: mujoco.MjModel, data: mujoco.MjData, adjacent: np.ndarray,
                     config: ValidityConfig) -> str | None:
    """Why a (forwarded) state is kinematically invalid, or None."""
    n = data.ncon
    if n == 0:
        return None
    geoms = np.stack([data.contact.geom1[:n], data.contact.geom2[:n]], axis=1)
    dist = data.contact.dist[:n]
    bodies = model.geom_bodyid[geoms]
    static = model.body_weldid[bodies] == 0
    ground = static[:, 0] ^ static[:, 1]
    if np.any(ground & (dist < -config.penetration_tolerance_m)):
        return REJECT_PENETRATION
    robot_pair = ~static[:, 0] & ~static[:, 1]
    non_adjacent = ~adjacent[bodies[:, 0], bodies[:, 1]]
    if np.any(robot_pair & non_adjacent & (dist < -config.self_collision_tolerance_m)):
        return REJECT_SELF_COLLISION
    return None


# -- samplers ----------------------------------------------------------------------------------
@dataclass
class Candidate:
    physics_state: np.ndarray
    actor_history: np.ndarray          # [5, 95]
    factors_json: str
    provenance: dict
    nominal_policy_input: np.ndarray | None = None   # [OBS_DIM] the nominal policy's input at this step


#: The recorded dataset columns `recorded_candidate` reads.
CANDIDATE_COLUMNS = ("physics_state", *RECORDED_FRAME_COLUMNS, "observation.policy_input")


def recorded_candidate(frames: dict[str, np.ndarray], robot_joint_order: np.ndarray, default_joint_pos: np.ndarray,
                       step: int, factors_json: str, provenance: dict) -> Candidate:
    """The init state of recorded step `step` of an episode (`frames`: its CANDIDATE_COLUMNS)."""
    return Candidate(
        physics_state=frames["physics_state"][step],
        actor_history=frames_from_recording(frames, robot_joint_order, default_joint_pos, step),
        factors_json=factors_json,
        nominal_policy_input=frames["observation.policy_input"][step],
        provenance=provenance,
    )


def stage_two_candidates(dataset, robot: RobotModel, predictor: StreamingPredictor, threshold: float,
                         default_joint_pos: np.ndarray, max_per_episode: int, progress=None):
    """Unsafe pre-impact steps of every valid falling episode, as the predictor sees them.

    A lean dataset lacks the physics state: the episodes with an unsafe step are re-simulated
    for it (falldata.resimulate, checked bit for bit against their recording).
    """
    episodes = dataset.episodes()
    falls = episodes.filter(episodes["valid"] & episodes["fell"])
    manifest_joints = list(dataset.manifest["robot"]["joint_names"])
    order = np.array([manifest_joints.index(j) for j in robot.joint_names])
    wanted = sorted(set(predictor.columns) | set(CANDIDATE_COLUMNS) | {"timestamp"})
    columns = [c for c in wanted if c in dataset.stored_columns]
    restored = [c for c in wanted if c not in dataset.stored_columns]
    resimulator = Resimulator(dataset) if restored else None
    rows = list(falls.iter_rows(named=True))
    for start in range(0, len(rows), EPISODES_PER_PREDICTOR_CALL):
        chunk = rows[start: start + EPISODES_PER_PREDICTOR_CALL]
        chunk_frames = [dataset.episode_frames(row["episode_index"], columns) for row in chunk]
        probs = predictor.fall_probs([predictor.features(frames) for frames in chunk_frames])
        steps = [_unsafe_steps(row, frames, prob, threshold, max_per_episode)
                 for row, frames, prob in zip(chunk, chunk_frames, probs)]
        if restored:                      # only episodes with a candidate are re-simulated
            again = [j for j, unsafe in enumerate(steps) if unsafe]
            frames_again = episodes_frames(dataset, [chunk[j]["episode_index"] for j in again],
                                           restored + CHECKED_ON_RESIM, resimulator)
            for j, frames in zip(again, frames_again):
                chunk_frames[j].update(frames)
        for row, frames, prob, unsafe in zip(chunk, chunk_frames, probs, steps):
            for k in unsafe:
                yield recorded_candidate(frames, order, default_joint_pos, k, row["factors_json"], {
                    "episode_index": row["episode_index"], "frame_index": k,
                    "time_s": float(frames["timestamp"][k]), "fall_prob": float(prob[k]),
                    "time_to_impact_s": float(row["impact_time_s"] - frames["timestamp"][k]),
                })
            if progress is not None:
                progress()


#: Stored columns re-read with the re-simulated ones, so that each is checked against its recording.
CHECKED_ON_RESIM = ["timestamp", *RECORDED_FRAME_COLUMNS]


def pick_name(max_per_episode: int) -> str:
    """How stage 2 picks its states: `first-alarm`, `spread-N` (N spread from the first alarm
    to the last pre-impact step) or `all` unsafe pre-impact steps."""
    return {0: "all", 1: "first-alarm"}.get(max_per_episode, f"spread-{max_per_episode}")


def _unsafe_steps(row: dict, frames: dict, prob: np.ndarray, threshold: float, max_per_episode: int) -> list[int]:
    """One falling episode's candidate steps: its pre-impact steps with fall_prob >= threshold."""
    impact_step = int(np.floor(row["impact_time_s"] / CONTROL_DT_S + 1e-9))
    steps = [k for k in range(min(impact_step + 1, len(prob))) if prob[k] >= threshold
             and frames["timestamp"][k] < row["impact_time_s"]]
    if max_per_episode and len(steps) > max_per_episode:
        pick = np.linspace(0, len(steps) - 1, max_per_episode).round().astype(int)
        steps = [steps[i] for i in pick]
    return steps


def _lowest_clearance_height(model, data, robot: RobotModel) -> float:
    """Pelvis height at which the robot's collision geometry just touches the floor (bisection)."""
    low, high = -0.5, 2.0
    for _ in range(30):
        mid = 0.5 * (low + high)
        data.qpos[2] = mid
        # The contacts of this pose: mj_forward's kinematics and collision stages only (the same
        # contact list, without the dynamics a full mj_forward computes 30 times per state).
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        touching = any(
            model.body_weldid[model.geom_bodyid[g1]] == 0 or model.body_weldid[model.geom_bodyid[g2]] == 0
            for g1, g2, dist in zip(data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon],
                                    data.contact.dist[: data.ncon]) if dist < 0
        )
        low, high = (mid, high) if touching else (low, mid)
    return high


def stage_one_candidates(robot: RobotModel, n_states: int, seed: int, default_joint_pos: np.ndarray,
                         config: StageOneConfig = StageOneConfig()):
    """Random near-default poses, random orientations, dropped from slightly above the ground."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    model = robot.model
    data = mujoco.MjData(model)
    low, high = robot.joint_range[:, 0], robot.joint_range[:, 1]
    for index in range(n_states):
        mujoco.mj_resetData(model, data)
        q = np.clip(default_joint_pos + rng.uniform(-1, 1, robot.n_joints) * config.joint_noise_rad, low, high)
        roll, pitch = rng.uniform(-config.tilt_rad, config.tilt_rad, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        quat = np.zeros(4)
        mujoco.mju_euler2Quat(quat, np.array([roll, pitch, yaw]), "xyz")
        data.qpos[3:7] = quat
        data.qpos[robot.qpos_adr] = q
        data.ctrl[:] = q
        touch_z = _lowest_clearance_height(model, data, robot)
        data.qpos[2] = touch_z + rng.uniform(*config.clearance_m)
        data.qvel[0:3] = rng.uniform(-1, 1, 3) * config.root_speed_m_s
        data.qvel[3:6] = rng.uniform(-1, 1, 3) * config.root_ang_speed_rad_s
        mujoco.mj_forward(model, data)
        state = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
        mujoco.mj_getState(model, data, state, PHYSICS_STATE_SPEC)
        frame = frame_from_data(data, robot.qpos_adr, robot.dof_adr, default_joint_pos)
        yield Candidate(
            physics_state=state,
            actor_history=np.stack([frame] * PROTECTIVE_HISTORY),
            factors_json="[]",
            provenance={"episode_index": -1, "frame_index": index, "time_s": 0.0, "fall_prob": float("nan"),
                        "time_to_impact_s": float("nan")},
        )


# -- writing -------------------------------------------------------------------------------------
def _states_table(kept: list[Candidate]) -> pa.Table:
    n_state = len(kept[0].physics_state)
    n_obs = kept[0].actor_history.size
    state = pa.array(np.concatenate([c.physics_state for c in kept]).astype(np.float64))
    history = pa.array(np.concatenate([c.actor_history.ravel() for c in kept]).astype(np.float32))
    columns = {
        "physics_state": pa.FixedSizeListArray.from_arrays(state, n_state),
        "actor_obs_history": pa.FixedSizeListArray.from_arrays(history, n_obs),
        "factors_json": pa.array([c.factors_json for c in kept]),
        # Zeros and has_nominal_input = False where no nominal policy ran before (Stage I).
        "nominal_policy_input": pa.FixedSizeListArray.from_arrays(pa.array(np.concatenate(
            [np.zeros(OBS_DIM) if c.nominal_policy_input is None else c.nominal_policy_input for c in kept]
        ).astype(np.float32)), OBS_DIM),
        "has_nominal_input": pa.array([c.nominal_policy_input is not None for c in kept]),
    }
    for key in ("episode_index", "frame_index"):
        columns[key] = pa.array([int(c.provenance[key]) for c in kept], pa.int64())
    for key in ("time_s", "fall_prob", "time_to_impact_s"):
        columns[key] = pa.array([float(c.provenance[key]) for c in kept], pa.float64())
    scales = [mismatch_gain_scale(c.factors_json, float(c.provenance["time_s"])) for c in kept]
    columns["stiffness_scale"] = pa.array([g.stiffness for g in scales], pa.float64())
    columns["damping_scale"] = pa.array([g.damping for g in scales], pa.float64())
    return pa.table(columns)


def state_gain_scales(states: dict[str, np.ndarray]) -> list[GainScale]:
    """Per state of `InitStateSet.states()`, the dynamics-mismatch scales of a controller's gains.

    From the `stiffness_scale` / `damping_scale` columns; sets written before them get the
    same values from each row's factors_json and time_s.
    """
    if "stiffness_scale" in states and "damping_scale" in states:
        return [GainScale(float(k), float(d)) for k, d in zip(states["stiffness_scale"], states["damping_scale"])]
    return [mismatch_gain_scale(str(f), float(t)) for f, t in zip(states["factors_json"], states["time_s"])]


def sample_init(
    dataset_dir: Path | None,
    out_dir: Path,
    predictor_run: Path | None = None,
    stage: int = 2,
    threshold: float | None = None,
    max_per_episode: int = 0,
    n_states: int = 4096,
    seed: int = 0,
    validity: ValidityConfig = ValidityConfig(),
    progress: bool = False,
    first_alarm: bool = False,
) -> dict:
    """Write an init-state set to `out_dir`; returns its manifest (with the counts).

    first_alarm: keep only each fall's first alarm, the step at which a robot running the
    predictor switches to protection (the deployment-faithful state; = max_per_episode 1).
    """
    if stage not in (1, 2):
        raise FalldataError(f"--stage must be 1 or 2, got {stage}")
    if max_per_episode < 0:
        raise FalldataError(f"--max-per-episode must be >= 0, got {max_per_episode}")
    if first_alarm:
        if stage != 2 or max_per_episode > 1:
            raise FalldataError("--first-alarm is a stage-2 pick of one state per fall; "
                                "it cannot be combined with --stage 1 or --max-per-episode > 1")
        max_per_episode = 1
    if threshold is not None and not 0.0 < threshold < 1.0:
        raise FalldataError(f"--threshold must be in (0, 1), got {threshold}")
    out_dir = Path(out_dir)
    if (out_dir / "manifest.json").exists() or (out_dir.exists() and any(out_dir.iterdir())):
        raise FalldataError(f"{out_dir} is not empty; choose a new directory for the init-state set")
    source: dict = {}
    if stage == 2:
        if dataset_dir is None or predictor_run is None:
            raise FalldataError("stage 2 needs a DATASET and --predictor RUN_DIR")
        dataset = open_dataset(dataset_dir)
        policy = NominalPolicy(dataset.manifest["policy"]["name"])
        robot = build_robot(policy.contract, _robot_xml(dataset.manifest))
        if robot.model_sha256 != dataset.manifest["robot"]["sha256"]:
            raise FalldataError("the robot model differs from the one the dataset was generated with")
        predictor = StreamingPredictor(predictor_run)
        threshold = predictor.default_threshold() if threshold is None else threshold
        episodes = dataset.episodes()
        label, total = "sample-init (falling episodes)", int((episodes["valid"] & episodes["fell"]).sum())

        def make_candidates(advance):
            return stage_two_candidates(dataset, robot, predictor, threshold, policy.contract.default_joint_pos,
                                        max_per_episode, progress=lambda: advance(1))
        source = {"dataset": str(Path(dataset_dir).absolute()), "config_hash": dataset.manifest["config_hash"],
                  "predictor_run": str(Path(predictor_run).absolute()), "threshold": threshold,
                  "policy": dataset.manifest["policy"]["name"], "pick": pick_name(max_per_episode)}
    else:
        policy = NominalPolicy("ppo")
        robot = build_robot(policy.contract)
        label, total = "sample-init (stage 1 states)", n_states

        def make_candidates(advance):
            for candidate in stage_one_candidates(robot, n_states, seed, policy.contract.default_joint_pos):
                advance(1)
                yield candidate
        source = {"seed": seed, "sampler": asdict(StageOneConfig()), "policy": "ppo"}

    adjacent = adjacent_bodies(robot.model)
    kept: list[Candidate] = []
    rejected = {REJECT_PENETRATION: 0, REJECT_SELF_COLLISION: 0}
    offered = 0
    models: dict[tuple[str, int], mujoco.MjModel] = {}
    data = mujoco.MjData(robot.model)          # reset and reused by restore_step (no MjData per state)
    with counter(label, total, progress) as advance:
        for candidate in make_candidates(advance):
            offered += 1
            time_s = candidate.provenance["time_s"]
            key = (candidate.factors_json, tuple(f["name"] for f in model_edits(candidate.factors_json, time_s)))
            if key not in models:
                models[key] = episode_model(robot, candidate.factors_json, time_s)
            model = models[key]
            data = restore_step(model, candidate.physics_state, data)
            reason = rejection_reason(model, data, adjacent, validity)
            if reason is None:
                kept.append(candidate)
            else:
                rejected[reason] += 1
            if len(models) > 16:
                models.clear()
    if not kept:
        raise FalldataError(f"no valid initial state among {offered} offered ({rejected})")

    return write_init_set(out_dir, kept, robot, stage, source,
                          {"offered": offered, "kept": len(kept), "rejected": rejected}, validity)


def write_init_set(out_dir: Path, kept: list[Candidate], robot: RobotModel, stage: int, source: dict,
                   counts: dict, validity: ValidityConfig | None = None) -> dict:
    """Write states + manifest.json (last: marks the set complete); returns the manifest."""
    files = []
    for index, start in enumerate(range(0, len(kept), STATES_PER_FILE)):
        encoded = parquet_bytes(_states_table(kept[start: start + STATES_PER_FILE]))
        relative = STATES_FILE.format(index=index)
        atomic_write_bytes(Path(out_dir) / relative, encoded)
        files.append({"file": relative, "states": min(STATES_PER_FILE, len(kept) - start),
                      "sha256": hashlib.sha256(encoded).hexdigest()})
    manifest = {
        "kind": INIT_KIND,
        "schema_version": SCHEMA_VERSION,
        "falldata_version": __version__,
        "stage": stage,
        "source": source,
        "robot": {"xml": str(robot.xml_path), "sha256": robot.model_sha256},
        "validity": asdict(validity) if validity is not None else None,
        "counts": counts,
        "actor_observation": {"frame_terms": [list(t) for t in PROTECTIVE_FRAME_TERMS],
                              "history": PROTECTIVE_HISTORY, "order": "oldest first"},
        "physics_state_spec": int(PHYSICS_STATE_SPEC),
        "files": files,
    }
    atomic_write_json(Path(out_dir) / "manifest.json", manifest)
    return manifest


def _robot_xml(manifest: dict) -> Path | None:
    xml = Path(manifest["robot"]["xml"])
    return xml if xml.is_file() else None


@dataclass
class InitStateSet:
    root: Path
    manifest: dict

    def states(self) -> dict[str, np.ndarray]:
        from falldata.dataset.reader import table_to_numpy

        tables = []
        for entry in self.manifest["files"]:
            path = self.root / entry["file"]
            try:
                tables.append(pq.read_table(path))
            except (FileNotFoundError, pa.ArrowInvalid, OSError) as exc:
                raise FalldataError(f"init-state set {self.root}: cannot read {entry['file']} ({exc})") from None
        return table_to_numpy(pa.concat_tables(tables))


def open_init_states(root: Path) -> InitStateSet:
    root = Path(root)
    manifest = read_json(root / "manifest.json")
    if manifest.get("kind") != INIT_KIND:
        raise FalldataError(f"{root} is not a falldata init-state set")
    return InitStateSet(root, manifest)
