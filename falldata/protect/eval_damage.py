"""`falldata eval-damage`: roll every initial state under each controller, report the damage.

Each trial switches to the controller at the init state and runs the paper's protective
episode (40 control steps at 50 Hz, PD at 200 Hz); the metrics are falldata.damage.metrics's. A
state of an episode with dynamics mismatch keeps it: the controller's gains are multiplied
by the state's stiffness/damping scales (falldata.protect.init_states.state_gain_scales).
Trials run in worker processes (each builds the robot, with its touch sensors, and one
mujoco.batch of TRIALS_PER_TASK simulations once), TRIALS_PER_TASK at a time in lockstep, each
with its own edited fields (falldata.protect.rollout); results are the paper's
table, one row per controller, as Markdown and JSON, every trial in `trials.parquet` (with the
joint where its tau peaked and the link where its f_contact did), and,
with two or more controllers, each one's paired difference to the first (same states,
95% bootstrap interval).
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import mujoco
from mujoco.batch import Batch
import numpy as np
import pyarrow as pa

from falldata.protect.controllers import check_controller_name, make_controller
from falldata.protect.rollout import TRIAL_MODEL_FIELDS, ProtectiveTrial, rollout_protective_episodes
from falldata.damage.metrics import DamageLayout
from falldata.damage.tables import (TABLE_COLUMNS, format_illegal_parts, format_paired_table, format_peak_locations,
                                    format_split_table, format_table, illegal_part_shares, paired_difference,
                                    peak_locations, split_by_time_to_impact, summarise)
from falldata.dataset.layout import atomic_write_bytes, atomic_write_json, parquet_bytes
from falldata.errors import FalldataError
from falldata.protect.init_states import open_init_states, state_gain_scales
from falldata.contracts.walking import NominalPolicy
from falldata.progress import counter
from falldata.sim.restore import apply_model_edits, reset_model, restore_step
from falldata.sim.robot import build_robot


#: Trials a worker runs in lockstep (one task). Fixed, so that a trial's batch does not depend
#: on the worker count (trials do not interact anyway: see rollout_protective_episodes).
TRIALS_PER_TASK = 16

_WORKER: dict = {}


def _init_worker(policy_name: str, robot_xml: str | None) -> None:
    policy = NominalPolicy(policy_name)
    robot = build_robot(policy.contract, robot_xml, touch_sensors=True)     # the damage metrics read them
    # `base`: the one model a task's trials step on (rollout_protective_episodes); `scratch`:
    # where each trial's factor edits are built; one MjData per slot.
    base = copy.deepcopy(robot.model)
    _WORKER.update(policy=policy, robot=robot, base=base, scratch=copy.deepcopy(robot.model),
                   layout=DamageLayout.from_robot(robot), datas=[], controllers={},
                   batch=Batch(base, TRIALS_PER_TASK, nthread=1, persistent=True))


def _data(k: int) -> mujoco.MjData:
    """Worker slot k's MjData, made once and reused by every task."""
    datas = _WORKER["datas"]
    while len(datas) <= k:
        datas.append(mujoco.MjData(_WORKER["robot"].model))
    return datas[k]


def _controller(name: str, k: int, nominal_input: np.ndarray | None):
    """Slot k's controller: `nominal` continues from the recorded policy input when there is one;
    a PATH.onnx policy is loaded once per slot and reset by each trial."""
    policy = _WORKER["policy"]
    if name == "nominal":
        return make_controller(name, policy, observation_history=nominal_input)
    key = (name, k)
    if key not in _WORKER["controllers"]:
        _WORKER["controllers"][key] = make_controller(name, policy)
    return _WORKER["controllers"][key]


def _run_trials(controller_name: str, rows: list[dict]) -> list[dict]:
    """One task: the rows' trials in lockstep on the worker's slots."""
    robot, base, scratch = _WORKER["robot"], _WORKER["base"], _WORKER["scratch"]
    trials = []
    for k, row in enumerate(rows):
        reset_model(robot, scratch)
        apply_model_edits(robot, scratch, row["factors_json"], row["time_s"])
        data = restore_step(scratch, row["physics_state"], _data(k))
        fields = {name: getattr(scratch, name).copy() for name in TRIAL_MODEL_FIELDS}
        nominal_input = row["nominal_policy_input"][None] if row["has_nominal_input"] else None
        trials.append(ProtectiveTrial(base, data, _controller(controller_name, k, nominal_input), row["gain_scale"],
                                      fields))
    metrics = rollout_protective_episodes(robot, trials, batch=_WORKER["batch"])
    layout = _WORKER["layout"]
    return [{**{key: v for key, v in asdict(m).items() if np.isscalar(v)},
             "tau_joint": robot.joint_names[int(np.argmax(m.joint_torque_peak_nm))],
             "f_contact_link": layout.link_names[int(np.argmax(m.contact_force_peak_n))],
             "illegal_parts": ",".join(part for part, steps in m.illegal_steps_by_part.items() if steps)} for m in metrics]


def eval_damage(init_dir: Path, controllers: list[str], workers: int | None = None, limit: int | None = None,
                robot_xml: Path | None = None, out_dir: Path | None = None, progress: bool = False) -> dict:
    """Evaluate `controllers` on the init-state set; returns {controller: summary}."""
    if not controllers:
        raise FalldataError("give at least one --controller")
    for name in controllers:
        check_controller_name(name)
    init = open_init_states(init_dir)
    policy_name = init.manifest["source"].get("policy", "ppo")
    policy = NominalPolicy(policy_name)
    xml = robot_xml or (init.manifest["robot"]["xml"] if Path(init.manifest["robot"]["xml"]).is_file() else None)
    robot = build_robot(policy.contract, xml, touch_sensors=True)
    if robot.model_sha256 != init.manifest["robot"]["sha256"]:
        raise FalldataError(f"init-state set {init_dir} was made with another robot model (sha256 differs)")
    states = init.states()
    n = len(states["physics_state"]) if limit is None else min(limit, len(states["physics_state"]))
    scales = state_gain_scales(states)
    rows = [{**{key: states[key][i] for key in ("physics_state", "factors_json", "time_s", "nominal_policy_input",
                                                "has_nominal_input")}, "gain_scale": scales[i]} for i in range(n)]
    workers = max(1, workers or os.cpu_count() or 1)
    batches = [rows[i: i + TRIALS_PER_TASK] for i in range(0, n, TRIALS_PER_TASK)]
    summaries: dict[str, dict] = {}
    per_controller: dict[str, list[dict]] = {}
    context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with counter("eval-damage", n * len(controllers), progress) as advance, ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_init_worker,
            initargs=(policy_name, xml and str(xml))) as pool:
        for name in controllers:
            trials: list[dict] = []
            for result in pool.map(_run_trials, [name] * len(batches), batches):
                trials.extend(result)
                advance(len(result))
            summaries[name] = summarise([_Metrics(t) for t in trials if not t["diverged"]])
            summaries[name]["diverged_trials"] = sum(bool(t["diverged"]) for t in trials)
            per_controller[name] = trials
    out_dir = Path(out_dir) if out_dir else Path(init_dir) / "eval"
    reference = controllers[0]
    # Pairs on the states where neither trial diverged.
    paired = {}
    for name, trials in per_controller.items():
        if name == reference:
            continue
        kept = [i for i, (a, b) in enumerate(zip(per_controller[reference], trials))
                if not (a["diverged"] or b["diverged"])]
        paired[name] = {column: paired_difference([per_controller[reference][i][column] for i in kept],
                                                  [trials[i][column] for i in kept])
                        for column, _ in TABLE_COLUMNS}
    table = format_table(summaries)
    diverged = {name: s["diverged_trials"] for name, s in summaries.items() if s["diverged_trials"]}
    if diverged:
        table += ("\n\nLeft out, diverged (MuJoCo bad-qacc warning): "
                  + ", ".join(f"{name} {k} trial{'s' if k != 1 else ''}" for name, k in diverged.items()))
    if paired:
        table += "\n\nPaired differences (same states; mean [95% bootstrap interval]):\n\n"
        table += format_paired_table(reference, paired)
    time_to_impact = np.asarray(states.get("time_to_impact_s", np.full(n, np.nan))[:n], dtype=np.float64)
    split = split_by_time_to_impact(per_controller, time_to_impact) if np.isfinite(time_to_impact).any() else []
    if split:
        table += "\n\nBy time to impact of the state (means over the bin's trials):\n\n" + format_split_table(split)
    locations = peak_locations(per_controller)
    table += ("\n\nWhere the peaks are (most frequent joint of tau and link of f_contact, share of trials):\n\n"
              + format_peak_locations(locations))
    parts = illegal_part_shares(per_controller, DamageLayout.from_robot(robot).part_names)
    table += ("\n\nWhich protected parts touched (share of trials with an illegal contact of that part):\n\n"
              + format_illegal_parts(parts))
    atomic_write_bytes(out_dir / "trials.parquet", _trials_parquet(per_controller))
    atomic_write_bytes(out_dir / "damage.md", (table + "\n").encode())
    atomic_write_json(out_dir / "damage.json", {"n_states": n, "controllers": summaries, "reference": reference,
                                                "paired_vs_reference": paired, "by_time_to_impact": split,
                                                "peak_locations": locations, "illegal_parts": parts})
    return {"table": table, "summaries": summaries, "paired": paired, "n_states": n, "out_dir": str(out_dir)}


def _trials_parquet(per_controller: dict[str, list[dict]]) -> bytes:
    """One row per (controller, state): `controller`, `state_index` and every scalar metric."""
    rows = [{"controller": name, "state_index": i, **trial}
            for name, trials in per_controller.items() for i, trial in enumerate(trials)]
    return parquet_bytes(pa.Table.from_pylist(rows))


class _Metrics:
    """Attribute view of a metrics dict (what summarise reads)."""

    def __init__(self, values: dict):
        self.__dict__.update(values)
