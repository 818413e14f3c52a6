"""The simulator's action hook (falldata.sim.simulator.ActionHook), on the real G1 and policy.

What the closed loop relies on: a hook that takes over an env from step k leaves steps
0..k identical to the unhooked run, its actions (in their own float64 precision) become the
recorded action and PD target from k on, its PD gain edits act, and its per-step frames are
attached to the episode; envs it does not take over are untouched by their batch mates.
"""

from __future__ import annotations

import numpy as np

from falldata.contracts.walking import ACTION_CLIP
from falldata.sim.config import EpisodeConfig, GenerateConfig
from falldata.sim.episode import EpisodeSpec, FactorDraw
from falldata.sim.pd import actuator_ids
from falldata.sim.simulator import FallSimulator

SWITCH_STEP = 30


def _spec(index, push_m_s):
    push = FactorDraw("external_force", {"delta_vx_m_s": push_m_s, "delta_vy_m_s": 0.0}, 0.5)
    return EpisodeSpec(index, 3, np.array([[0.3, 0.0, 0.0]]), float("inf"), 0.0, 0.5, [push])


class FreezeAfter:
    """From SWITCH_STEP on, env 0's episode holds the joints at their switch-step pose, with stiff gains."""

    def __init__(self, robot, default_q, scale):
        self.robot, self.default_q, self.scale = robot, default_q, scale
        self.seen, self.hold = {}, None

    def start(self, env):
        self.seen[env.slot] = []

    def override(self, envs, actions):
        replaced = {}
        for row, env in enumerate(envs):
            self.seen[env.slot].append(env.step)
            if env.spec.episode_index == 0 and env.step >= SWITCH_STEP:
                ids = actuator_ids(self.robot, env.model)
                env.model.actuator_gainprm[ids, 0] = 500.0
                env.model.actuator_biasprm[ids, 1] = -500.0
                if self.hold is None:
                    self.hold = env.data.qpos[self.robot.qpos_adr].copy()
                replaced[row] = (self.hold - self.default_q) / self.scale          # float64
        return replaced

    def finish(self, env, result):
        result.frames["hook.steps"] = np.asarray(self.seen.pop(env.slot))


def test_a_hook_takes_over_one_env_from_its_switch_step(robot, policy):
    config = GenerateConfig(episode=EpisodeConfig(recovery_window_s=1.0, post_impact_s=0.3))
    specs = [_spec(0, 0.0), _spec(1, 1.0)]
    plain = FallSimulator(robot, policy, config, n_envs=2).run(specs)
    contract = policy.contract
    hook = FreezeAfter(robot, contract.default_joint_pos, contract.action_scale)
    hooked = FallSimulator(robot, policy, config, n_envs=2, hook=hook).run(specs)

    # The env the hook never takes over is bit-identical, frames and length.
    assert hooked[1].length == plain[1].length
    for name, values in plain[1].frames.items():
        np.testing.assert_array_equal(hooked[1].frames[name], values, err_msg=name)
    # The taken-over env: identical up to and including the switch step's recorded state ...
    a, b = plain[0].frames, hooked[0].frames
    np.testing.assert_array_equal(b["physics_state"][: SWITCH_STEP + 1], a["physics_state"][: SWITCH_STEP + 1])
    np.testing.assert_array_equal(b["action"][:SWITCH_STEP], a["action"][:SWITCH_STEP])
    # ... then the hook's actions: recorded, and the PD target computed from them in float64.
    hold = (hook.hold - contract.default_joint_pos) / contract.action_scale
    np.testing.assert_array_equal(b["action"][SWITCH_STEP:], np.broadcast_to(
        np.clip(hold, -ACTION_CLIP, ACTION_CLIP).astype(np.float32), b["action"][SWITCH_STEP:].shape))
    np.testing.assert_array_equal(b["pd_target"][SWITCH_STEP + 1:], np.broadcast_to(
        (contract.default_joint_pos + contract.action_scale * hold).astype(np.float32), b["pd_target"][SWITCH_STEP + 1:].shape))
    assert not np.array_equal(b["physics_state"][SWITCH_STEP + 2:], a["physics_state"][SWITCH_STEP + 2: len(b["physics_state"])])
    # Stiff hold (the gain edits act): the joints stay near the held pose, which the walking
    # policy leaves (measured: 0.010 vs 0.067 rad mean deviation).
    held = np.abs(b["observation.state"][SWITCH_STEP + 1:] - hook.hold).mean()
    walking = np.abs(a["observation.state"][SWITCH_STEP + 1:] - hook.hold).mean()
    assert held < 0.3 * walking
    # The hook saw every step of both episodes, in order, and its frames came back.
    for result in hooked:
        np.testing.assert_array_equal(result.frames["hook.steps"], np.arange(result.length))
