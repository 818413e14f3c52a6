"""The `falldata` command line (Typer). Each verb is a thin wrapper over a library function.

Option defaults are read from the typed configs (GenerateConfig, EpisodeConfig,
FallConfirmConfig, policy's EnvConfig, the label defaults), not restated here. The
shared helpers are in cli.common, the `demo` pipeline in cli.demo.
"""

from __future__ import annotations

import math
from dataclasses import asdict
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from cli.common import export_first, fail, print_summary, run
from falldata.labels import DEFAULT_T1, DEFAULT_T2
from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.sim.falls import FallConfirmConfig
from policy.config import EnvConfig, PPOConfig

GENERATE = GenerateConfig()
EPISODE = EpisodeConfig()
FALL = FallConfirmConfig()
ENV = EnvConfig()
#: `generate` without --episodes or --falls
DEFAULT_EPISODES = 32

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Simulated Unitree G1 fall data: generate, label, learn, view.",
    pretty_exceptions_enable=False,
)


GENERATE_HELP = """Simulate perturbed G1 walking episodes and store them as a LeRobot-v3 dataset.

    Each episode walks nominally for {warmup} s, then 1..K failure factors start. A non-foot
    contact with the world is a fall when {window} s later the robot is down (pelvis < {low} m, tilt
    > {tilt} deg, or resting on a non-foot part with the pelvis < {resting} m); the episode then runs to
    --post-impact-s after that contact. Otherwise the contact is a recorded event and the
    episode goes on; no fall within --recovery-window-s of the last onset = recovered.

    Factors (paper ranges): sensor noise 2-10x the policy's training noise (+ IMU noise and
    tilt bias); pelvis push U[-2,2] m/s forward, U[-1,1] m/s lateral; stance-foot slip
    (1 m/s kick, friction 0.05-0.2 for 0.2-0.5 s); obstacles or terrain 0-15 cm high;
    0-200 ms observation-to-action delay; PD gains 0.2-3x with a 0.1 m torso CoM offset.

    Without --episodes or --falls, {episodes} episodes are generated.
    """.format(
    warmup="{:.1f}-{:.1f}".format(*EPISODE.warmup_s), window=f"{FALL.window_s:g}", low=f"{FALL.min_pelvis_height_m:g}",
    tilt=f"{math.degrees(FALL.max_tilt_rad):.0f}", resting=f"{FALL.resting_pelvis_height_m:g}",
    episodes=DEFAULT_EPISODES,
)


@app.command(help=GENERATE_HELP)
def generate(
    out_dir: str = typer.Argument(
        ..., help="Dataset directory or pyarrow filesystem URI (created, or resumed if it holds the same config)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Stop at this many episodes (falls + recoveries)."),
    falls: Optional[int] = typer.Option(None, "--falls", help="Stop once this many episodes fell."),
    factors: int = typer.Option(
        GENERATE.max_factors, "--factors", help="Most failure factors combined in one trajectory, 1..3."),
    seed: int = typer.Option(GENERATE.seed, "--seed", help="Base seed; episode i uses (seed, i) alone."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: all cores)."),
    mcap: int = typer.Option(0, "--mcap", help="Also export the first N episodes as MCAP into OUT_DIR/mcap/."),
    policy: str = typer.Option(
        GENERATE.policy, "--policy", help="Nominal policy: ppo, fastsac, or PATH.onnx (see README contract)."),
    robot_xml: Optional[Path] = typer.Option(None, "--robot-xml", help="MJCF with the G1 joint names (default: Menagerie G1)."),
    factor_weights: Optional[Path] = typer.Option(
        None, "--factor-weights", help="TOML/JSON co-occurrence table (default: falldata/sim/factor_weights.toml)."),
    factor_settings: Optional[Path] = typer.Option(
        None, "--factor-settings",
        help="TOML/JSON overrides of factor settings, e.g. \\[sensor_noise] scale_range = [20, 50] "
             "(fields: see each factor's config in falldata/sim/factors/; part of the config hash)."),
    shard_size: int = typer.Option(GENERATE.episodes_per_shard, "--shard-size", help="Episodes per Parquet shard."),
    record: str = typer.Option(
        GENERATE.record, "--record",
        help="Recording profile: full (every column, ~2.2 kB/step) or lean (~0.63 kB/step: no physics_state, "
             "policy_input, pd_target; re-simulated exactly where needed, e.g. sample-init, view)."),
    post_impact_s: float = typer.Option(
        EPISODE.post_impact_s, "--post-impact-s",
        help="Seconds recorded after a fall's first non-foot contact (s, >= 0; the fall is confirmed "
             f"{FALL.window_s:g} s after it, and the episode runs at least that long)."),
    recovery_window_s: float = typer.Option(
        EPISODE.recovery_window_s, "--recovery-window-s",
        help="Seconds after the last onset without impact that count as recovered."),
    command_resample_s: float = typer.Option(
        EPISODE.command_resample_s, "--command-resample-s",
        help="Draw a new velocity command every this many seconds (0: one per episode)."),
    executor: str = typer.Option("process", "--executor", help="process (local workers) or ray (one task per shard)."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address (default: start a local Ray)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    backend: str = typer.Option(
        "cpu", "--backend",
        help="Physics: cpu (MuJoCo, float64, bit-reproducible) or warp (MuJoCo Warp on the GPU when there is "
             "one, float32; one process; heightfield foot trips still run on the CPU; needs "
             "pip install 'falldata\\[gpu]')."),
    warp_worlds: Optional[int] = typer.Option(
        None, "--warp-worlds", min=1,
        help="--backend warp: simulations stepped together (default 1024 on a GPU, 16 on Warp's CPU device)."),
) -> None:
    from falldata.generate import generate_dataset

    if episodes is None and falls is None:
        episodes = DEFAULT_EPISODES
    if mcap < 0:
        fail("--mcap must be >= 0")
    summary = run(
        generate_dataset, out_dir, episodes=episodes, falls=falls, max_factors=factors, seed=seed,
        workers=workers, policy=policy, robot_xml=robot_xml, factor_weights=factor_weights,
        factor_settings=factor_settings, episodes_per_shard=shard_size, progress=progress and sys.stderr.isatty(),
        episode_config=EpisodeConfig(post_impact_s=post_impact_s, recovery_window_s=recovery_window_s,
                                     command_resample_s=command_resample_s),
        executor=executor, ray_address=address, record=record, backend=backend, warp_worlds=warp_worlds,
    )
    print_summary(summary)
    if mcap:
        if "://" in out_dir:
            fail("--mcap needs a local dataset directory; run export-mcap on a local copy")
        export_first(Path(out_dir), mcap)


@app.command("export-mcap")
def export_mcap(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    episode: int = typer.Option(..., "--episode", help="Episode index."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output .mcap (default: DATASET/mcap/episode_ID.mcap)."),
) -> None:
    """Export one episode as MCAP (Foxglove FrameTransforms + joint states, contacts, events)."""
    from falldata.mcap.export import export_episode_mcap

    out = out or dataset / "mcap" / f"episode_{episode:06d}.mcap"
    path = run(export_episode_mcap, dataset, episode, out)
    typer.echo(f"wrote {path}")


@app.command()
def validate(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    checksums: bool = typer.Option(True, "--checksums/--no-checksums", help="Also verify shard SHA-256 sums."),
) -> None:
    """Check a dataset's manifests against schemas/ and its shards against their checksums."""
    from falldata.dataset.validate import validate_dataset

    run(validate_dataset, dataset, checksums)
    typer.echo(f"{dataset}: valid")


@app.command()
def label(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    t1: str = typer.Option(DEFAULT_T1, "--t1",
                           help="End of the safe phase: a fraction of T (2T/3, 0.5T) or T-SECONDS, from the episode "
                                "start (may precede the perturbation), or max(EXPR, onset): never before the first "
                                "factor onset."),
    t2: str = typer.Option(DEFAULT_T2, "--t2", help="Start of the falling phase, same forms (T-0.1 = 100 ms before "
                                                 "impact); t1 is clipped to t2."),
    name: str = typer.Option("default", "--name", help="Label set name, stored in DATASET/labels/NAME/."),
) -> None:
    """Segment each falling episode into safe (t <= t1), ambiguous, falling (t > t2); T = impact time."""
    from falldata.labels import label_dataset

    summary = run(label_dataset, dataset, t1, t2, name)
    counts = ", ".join(f"{k} {v}" for k, v in summary.counts.items())
    typer.echo(f"label set {summary.name!r} (t1={summary.t1}, t2={summary.t2}) -> {summary.path}\n  steps: {counts}")


@app.command("train-predictor")
def train_predictor_cmd(
    dataset: Path = typer.Argument(..., help="Dataset directory (labelled with falldata label)."),
    out: Path = typer.Option(..., "--out", help="Run directory to write."),
    labels: str = typer.Option("default", "--labels", help="Label set name."),
    arch: str = typer.Option("gru", "--arch", help="gru (1 layer, 64 units) or mlp (5-frame window baseline)."),
    mask: bool = typer.Option(True, "--mask/--no-mask", help="Mask ambiguous steps out of the loss (paper default)."),
    epochs: int = typer.Option(5, "--epochs", help="Training epochs."),
    seed: int = typer.Option(0, "--seed", help="Seed of the 80/20 episode split and initialisation."),
    batch_size: int = typer.Option(4096, "--batch-size", help="Sequences per batch."),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate (> 0)."),
    lr_schedule: str = typer.Option("constant", "--lr-schedule",
                                    help="constant, or cosine (annealed to 0 over all optimizer steps)."),
    hidden_size: int = typer.Option(64, "--hidden-size", help="GRU units (the paper's 64; gru only)."),
    feature_noise: float = typer.Option(
        0.0, "--feature-noise", min=0.0, max=100.0,
        help="Training-time uniform feature noise, K x a robot-like level (q 0.01 rad, dq 0.1 rad/s, "
             "angular velocity 0.1 rad/s, roll/pitch 0.02 rad); 0 = off, range 0-100."),
) -> None:
    """Train the GRU fall predictor (Adam 1e-3, weight decay 1e-4) and export predictor.onnx."""
    from predictor.train import train_predictor

    summary = run(train_predictor, dataset, out, labels=labels, arch=arch, mask=mask, epochs=epochs, seed=seed,
                  batch_size=batch_size, lr=lr, lr_schedule=lr_schedule, hidden_size=hidden_size,
                  feature_noise=feature_noise, log=typer.echo)
    typer.echo(f"{summary.run_dir}: {summary.arch}, {summary.train_episodes} train / {summary.val_episodes} val "
               f"episodes, val loss {summary.val_loss:.4f}, {summary.sequences_per_s:.0f} sequences/s, "
               f"{summary.elapsed_s:.1f} s")


@app.command("eval-predictor")
def eval_predictor_cmd(
    run_dir: Path = typer.Argument(..., help="Predictor run directory."),
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    split: str = typer.Option("val", "--split", help="val (the run's validation episodes), train, or all."),
    threshold: float = typer.Option(0.5, "--threshold", help="Alarm threshold on fall_prob, in (0, 1]."),
    safe_until: str = typer.Option(DEFAULT_T1, "--safe-until",
                                   help="Stable steps of a fall: t <= this boundary (label --t1 forms; a plain 2T/3 "
                                        "counts from the episode start, before the perturbation's onset)."),
    target_far: Optional[float] = typer.Option(
        None, "--target-far",
        help="FAR in percent (e.g. 0.04): use the lowest threshold whose FAR on the run's training split is at "
             "most this, instead of --threshold."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: RUN_DIR/eval)."),
) -> None:
    """FAR (false alarms on safe steps), lead time before impact, misses, per factor, threshold sweep."""
    from predictor.evaluate import eval_predictor

    metrics = run(eval_predictor, run_dir, dataset, split=split, threshold=threshold, safe_until=safe_until,
                  out_dir=out, target_far=None if target_far is None else target_far / 100.0)
    lead = metrics.get("lead_time_mean_s")
    typer.echo(
        f"FAR {100 * metrics['far']:.3f}% over {metrics['n_safe_steps']} safe steps; lead time "
        f"{'n/a' if lead is None else f'{lead:.3f} s'} over {metrics['n_falls']} falls; detected >= 0.1 s before "
        f"impact {100 * metrics['detected_before_0_1s_share']:.1f}%, missed {100 * metrics['missed_share']:.1f}%\n"
        f"95% intervals over episodes: FAR {_pct_range(metrics['ci95']['far'])}, lead time "
        f"{_range(metrics['ci95']['lead_time_mean_s'], 's')}, missed {_pct_range(metrics['ci95']['missed_share'])}\n"
        f"at threshold {metrics['threshold']:.6g}"
        f"{' (calibrated on the training split)' if metrics.get('threshold_calibration') else ''}; "
        f"wrote {out or Path(run_dir) / 'eval'}"
    )


def _range(bounds, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if bounds is None else f"{scale * bounds[0]:.{digits}f}-{scale * bounds[1]:.{digits}f}{unit and ' ' + unit}"


def _pct_range(bounds) -> str:
    return _range(bounds, "%", 100.0)


@app.command("ablate-predictor")
def ablate_predictor_cmd(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: DATASET/ablation)."),
    epochs: int = typer.Option(5, "--epochs", help="Training epochs per row."),
    seed: int = typer.Option(0, "--seed"),
    batch_size: int = typer.Option(4096, "--batch-size", help="Sequences per batch."),
    threshold: float = typer.Option(0.5, "--threshold", help="Alarm threshold for every row's FAR/LT."),
) -> None:
    """The paper's predictor ablation (MLP vs GRU, masked vs unmasked, t2 choices) as a Markdown table."""
    from predictor.ablate import ablate_predictor

    table = run(ablate_predictor, dataset, out, epochs=epochs, seed=seed, batch_size=batch_size,
                threshold=threshold, log=typer.echo)
    typer.echo(table)


@app.command()
def view(
    source: Path = typer.Argument(..., help="An episode .mcap file, or a dataset directory with --episode."),
    episode: Optional[int] = typer.Option(None, "--episode", help="Episode index (when SOURCE is a dataset)."),
    save: Optional[Path] = typer.Option(None, "--save", help="Write a .rrd file instead of opening a viewer."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Stream to a running Rerun viewer (URL or host:port)."),
    predictor: Optional[Path] = typer.Option(None, "--predictor", help="Predictor run: adds its fall probability."),
    labels: str = typer.Option("default", "--labels", help="Label set drawn as the safe/ambiguous/falling band."),
    spawn: bool = typer.Option(True, "--spawn/--no-spawn", help="Spawn a Rerun viewer when neither --save nor --connect."),
) -> None:
    """Watch an episode in Rerun: G1 meshes over sim time, scene, pelvis, contacts, torques, events, labels."""
    from falldata.view.viewer import view_episode

    info = run(view_episode, source, episode, save, connect, predictor, labels, spawn)
    timings = ", ".join(f"{k} {v:.2f} s" for k, v in info["timings_s"].items() if isinstance(v, (int, float)))
    typer.echo(f"episode {info['episode_index']}: {info['steps']} steps ({info['duration_s']:.2f} s), "
               f"{len(info['entities'])} entities; {timings}" + (f"; wrote {save}" if save else ""))


@app.command()
def report(
    dataset: Path = typer.Argument(..., help="Dataset directory."),
    predictor: Optional[Path] = typer.Option(None, "--predictor", help="Predictor run directory (adds FAR/lead-time plots)."),
    out: Path = typer.Option(Path("report.html"), "--out", help="Self-contained HTML file to write."),
) -> None:
    """One self-contained HTML report: counts, fall rate per factor, impact times/bodies, fall directions."""
    from falldata.view.report import build_report

    path = run(build_report, dataset, out, predictor)
    typer.echo(f"wrote {path}")


@app.command("sample-init")
def sample_init_cmd(
    dataset: Optional[Path] = typer.Argument(None, help="Dataset directory (stage 2)."),
    out: Path = typer.Option(..., "--out", help="New directory for the init-state set."),
    predictor: Optional[Path] = typer.Option(None, "--predictor", help="Predictor run directory (stage 2)."),
    stage: int = typer.Option(2, "--stage", help="2: unsafe states from the dataset; 1: random near-default poses."),
    threshold: Optional[float] = typer.Option(
        None, "--threshold", help="fall_prob threshold in (0, 1) (default: the run's eval threshold, else 0.5)."),
    max_per_episode: int = typer.Option(0, "--max-per-episode", min=0,
                                        help="At most this many states per episode, spread from the first alarm "
                                             "to the last pre-impact step (0: all)."),
    first_alarm: bool = typer.Option(False, "--first-alarm",
                                     help="One state per fall: the predictor's first alarm, where a robot "
                                          "switches to protection (the deployment-faithful states)."),
    states: int = typer.Option(4096, "--states", help="Stage 1: number of random states offered."),
    seed: int = typer.Option(0, "--seed", help="Stage 1 sampler seed."),
) -> None:
    """Initial states for protective episodes, restored and filtered for penetration and self-collision."""
    from falldata.protect.init_states import sample_init

    manifest = run(sample_init, dataset, out, predictor, stage, threshold, max_per_episode, states, seed,
                   progress=sys.stderr.isatty(), first_alarm=first_alarm)
    counts = manifest["counts"]
    rejected = ", ".join(f"{k} {v}" for k, v in counts["rejected"].items())
    typer.echo(f"{out}: offered {counts['offered']}, kept {counts['kept']}, rejected {rejected}")


@app.command("split-init")
def split_init_cmd(
    init_dir: Path = typer.Argument(..., help="Init-state set (falldata sample-init)."),
    train_out: Path = typer.Option(..., "--train", help="New directory: the states the policy trains on."),
    select_out: Path = typer.Option(..., "--select", help="New directory: the states that choose settings and checkpoints."),
    fraction: float = typer.Option(0.2, "--fraction", min=0.01, max=0.99, help="Share of episodes for --select."),
    seed: int = typer.Option(0, "--seed", help="Seed of the episode permutation."),
) -> None:
    """Split a training dataset's init states by episode into a training and a selection set.

    Every state of an episode lands on one side. Report on states of a dataset generated with
    another seed (README, "Protective policy: the held-out protocol"), not on --select.
    """
    from policy.init_sets import split_init_states

    counts = run(split_init_states, init_dir, train_out, select_out, fraction, seed)
    typer.echo(f"{train_out}: {counts['train']['states']} states of {counts['train']['episodes']} episodes; "
               f"{select_out}: {counts['held_out']['states']} states of {counts['held_out']['episodes']} episodes")


@app.command("eval-damage")
def eval_damage_cmd(
    init_dir: Path = typer.Argument(..., help="Init-state set (falldata sample-init)."),
    controller: list[str] = typer.Option(
        ..., "--controller", help="nominal, default-pose, damping, or PATH.onnx; repeat for one row each."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: all cores)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Evaluate only the first N states."),
    robot_xml: Optional[Path] = typer.Option(None, "--robot-xml", help="Robot MJCF (must match the set's)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: INIT_DIR/eval)."),
) -> None:
    """The paper's damage table (tau, f_joint, f_contact, J, N_illegal, N_limit, R_torque) per controller.

    Each trial runs 40 control steps at 50 Hz (PD at 200 Hz) from an init state. With several
    controllers, each is also compared with the first on the same states (paired mean
    difference, 95% bootstrap interval). Every trial is kept in OUT/trials.parquet.
    """
    from falldata.protect.eval_damage import eval_damage

    if limit is not None and limit < 1:
        fail("--limit must be positive")
    result = run(eval_damage, init_dir, controller, workers, limit, robot_xml, out, progress=sys.stderr.isatty())
    typer.echo(result["table"])
    typer.echo(f"wrote {result['out_dir']}/damage.md, damage.json and trials.parquet ({result['n_states']} states)")


@app.command()
def simulate(
    out_dir: Path = typer.Argument(..., help="New directory: unprotected/, protected/, switch_states/, summary."),
    protect: str = typer.Option(..., "--protect", help="Protective controller: PATH.onnx, damping or default-pose."),
    predictor: Path = typer.Option(..., "--predictor", help="Predictor run directory (its predictor.onnx streams)."),
    episodes: int = typer.Option(200, "--episodes", help="Perturbed episodes."),
    factors: int = typer.Option(GENERATE.max_factors, "--factors", help="Most failure factors per episode, 1..3."),
    seed: int = typer.Option(GENERATE.seed, "--seed"),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="Switch when fall_prob >= this, in (0, 1)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: all cores)."),
) -> None:
    """Closed loop: nominal walking, streaming predictor every 50 Hz step, protective controller on detection."""
    from falldata.protect.closed_loop import simulate_protect

    if episodes < 1:
        fail("--episodes must be positive")
    stats = run(simulate_protect, out_dir, predictor, protect, episodes=episodes, seed=seed, max_factors=factors,
                threshold=threshold, workers=workers, progress=sys.stderr.isatty(), log=typer.echo)
    typer.echo(
        f"engaged {stats['engaged']}/{stats['valid']} episodes; false activations {stats['false_activations']}/"
        f"{stats['twin_recovered']} recovered; falls caught before impact {stats['falls_protected_before_impact']}/"
        f"{stats['twin_falls']}"
    )
    if "damage_table" in stats:
        typer.echo(stats["damage_table"])
    typer.echo(f"wrote {out_dir}/protect_summary.json")


@app.command("train-policy")
def train_policy_cmd(
    out: Path = typer.Option(..., "--out", help="Run directory (checkpoints, TensorBoard events, policy.onnx)."),
    stage: int = typer.Option(
        ENV.stage, "--stage", help="1: capsule colliders, random near-default falls; 2: mesh colliders, init set."),
    init_dir: Optional[Path] = typer.Option(None, "--init", help="Stage 2: init-state set (falldata sample-init)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Checkpoint (model_*.pt) to continue from, e.g. Stage I's."),
    init_actor: Optional[Path] = typer.Option(
        None, "--init-actor", help="Start the actor from an exported ONNX (e.g. policy/pretrained/policy.onnx); "
                                   "fresh critic and optimizer. Not with --resume."),
    iterations: int = typer.Option(
        100, "--iterations", help=f"PPO iterations (one {ENV.episode_steps}-step episode of every env each)."),
    num_envs: int = typer.Option(ENV.num_envs, "--envs", help="Parallel MuJoCo envs."),
    workers: int = typer.Option(1, "--workers", help="Processes stepping the envs."),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Wall-clock budget; stops at a checkpoint."),
    seed: int = typer.Option(ENV.seed, "--seed"),
    leg_waist_kd: float = typer.Option(
        ENV.leg_waist_kd_nms_per_rad, "--leg-waist-kd", min=0.0,
        help="PD damping kd of the 15 leg and waist joints while the policy acts (N*m*s/rad; 10 = damping "
             "mode's). Every other gain stays the nominal walking policy's; the ONNX carries them all."),
    leg_waist_kp_scale: float = typer.Option(
        ENV.leg_waist_kp_scale, "--leg-waist-kp-scale", min=0.01, max=1.0,
        help="PD stiffness kp of the 15 leg and waist joints while the policy acts, as a multiple of the "
             "nominal walking policy's (0.01..1; 1 = nominal). The ONNX carries the gains."),
    reward_weight: list[str] = typer.Option(
        [], "--reward-weight",
        help="NAME=W: replace one reward term's weight (<= 0; repeat for several). Terms and defaults: "
             + ", ".join(f"{k}={v:g}" for k, v in asdict(ENV.reward.weights).items()) + "."),
    entropy_coef: float = typer.Option(
        PPOConfig.entropy_coef, "--entropy-coef", min=0.0,
        help="PPO entropy bonus (>= 0): lower lets the policy's action noise shrink."),
    init_std: float = typer.Option(
        PPOConfig.init_std, "--init-std", min=0.01, max=5.0,
        help="Initial std of the actor's Gaussian action noise, in action units (x 0.25 rad of PD target; "
             "0.01..5). Used for a new actor and with --init-actor (an ONNX has no std); --resume keeps "
             "the checkpoint's."),
    noise_correlation: float = typer.Option(
        PPOConfig.noise_correlation, "--noise-correlation", min=0.0, max=0.99,
        help="Correlation of the rollouts' action noise from one control step to the next (AR(1), "
             "restarted each episode; 0..0.99, 0 = independent per step). Higher holds a perturbed posture longer."),
    critic_warmup: int = typer.Option(
        0, "--critic-warmup", min=0,
        help="First N iterations train the critic alone (the actor and its std frozen): for a fresh critic "
             "under --init-actor. Counted in --iterations."),
    reward_scale: float = typer.Option(
        ENV.reward.scale, "--reward-scale", min=1e-4, max=1.0,
        help="Factor on the step reward PPO sees (1e-4..1; 1 = the paper's scale, 0.02 = Isaac Lab's and "
             "mjlab's x control dt). The logged /reward/* terms stay unscaled."),
    actor_start_lr: Optional[float] = typer.Option(
        None, "--actor-start-lr", min=1e-6, max=1e-2,
        help="Learning rate (Adam) that PPO's adaptive schedule starts from when the actor first trains "
             "(after --critic-warmup; 1e-6..1e-2). Default: the schedule's 1e-3. For --init-actor: fresh Adam "
             "moments move every weight by about this much in the first steps."),
    backend: str = typer.Option(
        ENV.backend, "--backend",
        help="Physics: cpu (MuJoCo on CPU threads) or warp (MuJoCo Warp on the GPU when there is one, "
             "else Warp's CPU device; needs pip install 'falldata\\[gpu]'; one process, PPO on that device)."),
) -> None:
    """Train the protective policy with PPO (rsl_rl, asymmetric actor-critic) and export its ONNX actor."""
    from dataclasses import replace

    from policy.config import reward_weights
    from policy.train import train_policy

    overrides = {}
    for item in reward_weight:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError(item)
            overrides[name.strip()] = float(value)
        except ValueError:
            fail(f"--reward-weight wants NAME=NUMBER, got {item!r}")
    weights = run(reward_weights, overrides)
    if backend not in ("cpu", "warp"):
        fail(f"--backend must be cpu or warp, got {backend!r}")
    env_config = EnvConfig(leg_waist_kd_nms_per_rad=leg_waist_kd, leg_waist_kp_scale=leg_waist_kp_scale,
                           reward=replace(ENV.reward, weights=weights, scale=reward_scale),
                           backend=backend)
    result = run(train_policy, out, stage=stage, init_dir=init_dir, resume=resume, iterations=iterations,
                 num_envs=num_envs, seed=seed, workers=workers, max_minutes=max_minutes, env_config=env_config,
                 ppo=PPOConfig(entropy_coef=entropy_coef, init_std=init_std, noise_correlation=noise_correlation,
                               actor_start_lr=actor_start_lr), init_actor=init_actor,
                 critic_warmup_iterations=critic_warmup)
    typer.echo(f"{result['run_dir']}: {result['iterations_done']} iterations, {result['env_steps']} env steps in "
               f"{result['wall_s']:.0f} s ({result['env_steps_per_s']:.0f}/s); actor: {result['onnx']}")


@app.command()
def demo(
    out_dir: Path = typer.Argument(Path("demo_out"), help="Where the demo writes its dataset and files."),
    episodes: int = typer.Option(32, "--episodes", help="Episodes to generate."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: all cores)."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The whole pipeline on small defaults: generate (+ one fall as MCAP), label, train + evaluate the
    predictor, report, initial states, damage baselines, closed-loop protection (damping as the protector)."""
    from cli.demo import run_demo

    run_demo(out_dir, episodes=episodes, workers=workers, seed=seed)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    app()
