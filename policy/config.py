"""Typed configuration of the protective-policy environment, reward and training.

Units are SI unless a field name says otherwise. Defaults follow the paper (SafeFall,
Table "Domain randomization and observation noise", "Training and Implementation Details").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from falldata.contracts.protective import PROTECTIVE_EPISODE_STEPS

POLICY_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class RandomizationConfig:
    """Physical parameters resampled per env at every episode reset (paper table)."""

    enabled: bool = True
    friction: tuple[float, float] = (0.3, 1.0)              # U: sliding friction of every robot geom and pair
    #: U: coefficient of restitution e. MuJoCo contacts have no restitution coefficient; e is
    #: mapped to the contact spring-damper's damping ratio (solref[1]) through the linear
    #: oscillator's e = exp(-zeta*pi/sqrt(1-zeta^2)), i.e. zeta = -ln e / sqrt(pi^2 + ln^2 e)
    #: (e = 0 -> zeta = 1, MuJoCo's default critical damping; e = 0.5 -> zeta = 0.215).
    restitution: tuple[float, float] = (0.0, 0.5)
    base_mass_offset_kg: tuple[float, float] = (-1.0, 3.0)  # U: added to the pelvis mass
    base_com_offset_xy_m: float = 0.05                      # U(-x, x): pelvis CoM, x and y
    base_com_offset_z_m: float = 0.01                       # U(-x, x): pelvis CoM, z
    joint_stiffness_scale: tuple[float, float] = (0.7, 1.5)  # log-U: per-joint PD kp scale
    joint_damping_scale: tuple[float, float] = (0.5, 3.0)    # log-U: per-joint PD kd scale
    joint_limit_std_rad: float = 0.02                        # N(0, x): added to each joint range bound


@dataclass(frozen=True)
class NoiseConfig:
    """Uniform observation noise U(-x, x) on the actor's inputs (paper table)."""

    enabled: bool = True
    quat: float = 0.05                # per root-quaternion component, renormalised; feeds roll/pitch and gravity
    joint_pos_rad: float = 0.01
    joint_vel_rad_s: float = 1.5
    ang_vel_rad_s: float = 0.2
    gravity: float = 0.05             # on top of the noisy quaternion's projected gravity


@dataclass(frozen=True)
class RewardWeights:
    """Weight per reward term (policy/rewards.py REWARD_TERMS); every term is a penalty >= 0.

    Normalisation: forces enter in kN and torque ratios are dimensionless, so with these
    weights a robot landing flat on its torso (a few kN on 0.5-weighted links) costs O(1)
    per control step, a head or hand strike (w_s = 1000) O(100-1000): the paper's
    vulnerability ordering, kept, at magnitudes PPO's value function can follow.
    """

    contact: float = -0.1           # w_c
    joint: float = -0.05            # w_j, per kN beyond threshold, summed over joints
    torque: float = -0.1            # w_e, per unit of torque ratio beyond 1, summed over joints
    joint_limit: float = -1.0       # per rad beyond the soft position limits, summed
    joint_vel: float = -1e-4        # per (rad/s)^2, summed
    joint_acc: float = -1e-7        # per (rad/s^2)^2, summed
    action_rate: float = -0.01      # per (action unit)^2, summed
    #: falldata's addition to the paper's terms: the largest part force of the step, unweighted
    #: by vulnerability (kN beyond RewardConfig.peak_force_threshold_n). With w_s = 1000 on
    #: head and hands the paper's r_contact is all about those parts: a torso landing at
    #: 3.5 kN on w_s = 0.5 costs ~1/2000 of a hand strike, too little for PPO to learn from
    #: under the hand strikes' variance. This term is what eval-damage's f_contact measures.
    #: -6: fine-tuning at -1 and then -3 left the held-out f_contact above damping mode's
    #: (policy/pretrained/README.md).
    peak_contact: float = -6.0
    #: falldata's addition, the torque counterpart of peak_contact: the largest joint load
    #: torque of the step in N*m, unnormalised (per RewardConfig.torque_unit_nm beyond
    #: RewardConfig.peak_torque_threshold_nm). The paper's r_torque sums rated-torque ratios,
    #: so the 5-25 N*m arm joints dominate it while eval-damage's tau, the largest N*m of any
    #: joint, sits on the 50 N*m waist (55-80% of peaks, README "Where the peaks are").
    #: 0 = off (the default; scripts/protective_policy.sh's tau step turns it on).
    peak_torque: float = 0.0
    #: falldata's addition: per protected part (the damage layout's: head, hands) in contact
    #: during the control step, whatever the force. eval-damage's N_illegal counts any touch,
    #: while r_contact only sees force beyond the part's own weight m_i g, and the head, a geom
    #: of the 7.8 kg torso link, gets the torso's 77 N: a head resting on the ground, or a
    #: hand brushing it, costs r_contact little or nothing. 0 = off (the default).
    protected_touch: float = 0.0
    #: falldata's addition: per protected part, how far it is inside RewardConfig.clearance_margin_m
    #: of the floor (0 at the margin, 1 on the floor; MuJoCo's signed distance of the part's geom
    #: to the floor plane). protected_touch and r_contact only speak once a part has touched; this
    #: term already grows while a hand or the head is on its way down, so the policy can learn
    #: which motion keeps it off before the strike. 0 = off (the default).
    protected_clearance: float = 0.0


def reward_weights(overrides: dict[str, float], base: RewardWeights = RewardWeights()) -> RewardWeights:
    """`base` with the named weights replaced; a weight must be a term's name and <= 0 (a penalty)."""
    from dataclasses import fields, replace

    from falldata.errors import FalldataError

    names = [f.name for f in fields(RewardWeights)]
    for name, value in overrides.items():
        if name not in names:
            raise FalldataError(f"unknown reward term {name!r}; terms: {', '.join(names)}")
        if not value <= 0.0:
            raise FalldataError(f"reward weight {name} must be <= 0 (every term is a penalty), got {value}")
    return replace(base, **overrides)


@dataclass(frozen=True)
class RewardConfig:
    weights: RewardWeights = field(default_factory=RewardWeights)
    contact_alpha: float = 0.3                     # paper: alpha, weight of the peak link
    force_unit_n: float = 1000.0                   # forces are penalised in kN
    #: f_joint threshold per link (N). The G1's per-joint mechanical load ratings are not
    #: public; one threshold for every joint stands in, ~5x the robot's weight (35 kg * g).
    joint_force_threshold_n: float = 1700.0
    #: peak_contact penalises the largest part force beyond this: the robot's weight (35 kg * g),
    #: what the ground must carry anyway once the robot lies still.
    peak_force_threshold_n: float = 343.0
    #: peak_torque penalises the largest joint load torque beyond this: the waist roll and pitch
    #: motors' rating (G1 actuatorfrcrange), the joints that carry eval-damage's tau peaks.
    peak_torque_threshold_nm: float = 50.0
    torque_unit_nm: float = 100.0                  # peak_torque is penalised per 100 N*m
    #: protected_clearance grows from 0 at this floor gap (m) to 1 at contact: about 2 control
    #: steps of a hand falling at 2-3 m/s.
    clearance_margin_m: float = 0.1
    soft_limit_fraction: float = 0.95              # joint_limit penalises beyond this share of the range
    #: The step reward is clipped below at -clip_per_step: a solver artifact (a one-step
    #: force spike of many kN) must not swamp the value function's scale.
    clip_per_step: float = 200.0
    #: PPO sees the clipped step reward times this. 1 is the paper's scale (episode returns of
    #: -100 to -300); Isaac Lab and mjlab multiply every term by the control step (0.02 s). rsl_rl
    #: normalises advantages, so the actor's update barely depends on it, but its clipped value loss
    #: lets a value move at most clip_param (0.2) from the rollout's per iteration. falldata's lever.
    scale: float = 1.0
    vulnerability_file: Path = POLICY_DIR / "vulnerability.toml"


@dataclass(frozen=True)
class EnvConfig:
    stage: int = 1                                  # 1: capsule colliders, 2: full meshes
    num_envs: int = 64
    episode_steps: int = PROTECTIVE_EPISODE_STEPS   # paper: fixed episode length (50 Hz)
    action_scale: float = 0.25                      # target = default + scale * action (rad)
    #: PD damping kd of the leg and waist joints while the protective policy acts
    #: (N*m*s/rad); their stiffness kp, and both gains of the arms, stay the nominal walking
    #: policy's. 10 is damping mode's kd: holding the switch pose with nominal kp and kd = 10
    #: lands as softly as damping mode, the nominal kd (0.9-6.3) ~10% harder (README,
    #: "Protective policy"). The arms keep their nominal kd = 0.9-1.1: at kd = 10 their
    #: kp = 14 moves them with a 0.7 s time constant, too slow to keep the hands off the
    #: ground within a 0.8 s episode. None: nominal kd everywhere.
    leg_waist_kd_nms_per_rad: float | None = 10.0
    #: Stiffness kp of the leg and waist joints while the protective policy acts, as a multiple
    #: of the nominal walking policy's (1 = nominal). Below 1 the legs and waist yield more on
    #: impact; falldata's lever, not the paper's (which does not give its policy's gains).
    leg_waist_kp_scale: float = 1.0
    #: Share of episodes whose initial observation history is the init state's stored
    #: frames (real pre-switch frames for dataset states); the rest fill the history with
    #: the switch frame, as falldata.protect.controllers.OnnxController does at deployment.
    stored_history_prob: float = 0.5
    threads: int = 2                                # mujoco.batch threads stepping the envs (GIL released)
    seed: int = 0
    #: Physics engine: "cpu" (MuJoCo, `threads` threads) or "warp" (MuJoCo Warp on the default
    #: Warp device, CUDA when present: policy.warp_env; needs the `falldata[gpu]` extra).
    backend: str = "cpu"
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)


@dataclass(frozen=True)
class PPOConfig:
    """rsl_rl PPO + asymmetric MLP actor-critic (paper: 3-layer MLPs, Adam 1e-3, adaptive)."""

    actor_hidden: tuple[int, ...] = (256, 128, 64)
    critic_hidden: tuple[int, ...] = (256, 128, 64)
    activation: str = "elu"
    init_std: float = 1.0
    learning_rate: float = 1e-3
    schedule: str = "adaptive"
    desired_kl: float = 0.01
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    max_grad_norm: float = 1.0
    save_interval: int = 25
    #: AR(1) correlation of the rollouts' action noise from one control step to the next, restarted
    #: every episode (policy.exploration; 0 = rsl_rl's independent Gaussian noise). falldata's
    #: lever, not the paper's.
    noise_correlation: float = 0.0
    #: Learning rate the adaptive schedule restarts from when the actor first trains (after the
    #: critic warm-up, or at once); None keeps `learning_rate`. A fine-tuned actor gets fresh Adam
    #: moments, whose first steps move every weight by about the learning rate whatever its
    #: gradient: at 1e-3 the schedule saw a KL past 2 x desired_kl within the first iteration and fell
    #: to its 1e-5 floor (policy/pretrained/README.md). falldata's lever, not the paper's.
    actor_start_lr: float | None = None

    def distribution_cfg(self, episode_steps: int) -> dict:
        """The actor's output distribution: rsl_rl's Gaussian, or its correlated-noise variant."""
        if self.noise_correlation == 0.0:
            return {"class_name": "GaussianDistribution", "init_std": self.init_std}
        return {"class_name": "policy.exploration:CorrelatedGaussianDistribution", "init_std": self.init_std,
                "noise_correlation": self.noise_correlation, "reset_every": episode_steps}

    def train_cfg(self, num_steps_per_env: int, run_name: str = "") -> dict:
        """The rsl_rl OnPolicyRunner dict: actor reads obs group "policy", critic "critic"."""
        return {
            "num_steps_per_env": num_steps_per_env,
            "save_interval": self.save_interval,
            "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
            "logger": "tensorboard",
            "run_name": run_name,
            "algorithm": {
                "class_name": "PPO", "learning_rate": self.learning_rate, "schedule": self.schedule,
                "desired_kl": self.desired_kl, "num_learning_epochs": self.num_learning_epochs,
                "num_mini_batches": self.num_mini_batches, "clip_param": self.clip_param, "gamma": self.gamma,
                "lam": self.lam, "entropy_coef": self.entropy_coef, "value_loss_coef": self.value_loss_coef,
                "max_grad_norm": self.max_grad_norm, "use_clipped_value_loss": True,
            },
            "actor": {
                "class_name": "MLPModel", "hidden_dims": list(self.actor_hidden), "activation": self.activation,
                "obs_normalization": True,
                "distribution_cfg": self.distribution_cfg(num_steps_per_env),
            },
            "critic": {
                "class_name": "MLPModel", "hidden_dims": list(self.critic_hidden), "activation": self.activation,
                "obs_normalization": True,
            },
        }
