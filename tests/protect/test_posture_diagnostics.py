"""The issue-15 diagnostics' own parts (scripts/posture_oracle.py, scripts/posture_reflex.py):
the velocity jitter of the winner's-curse check and the nearest-neighbour posture reflex."""

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

from falldata.sim.columns import PHYSICS_STATE_SPEC  # noqa: E402
from posture_oracle import jitter_state  # noqa: E402
from posture_reflex import NearestPostureReflex, state_features  # noqa: E402

pytestmark = pytest.mark.unit


def _state(model, data) -> np.ndarray:
    state = np.zeros(mujoco.mj_stateSize(model, PHYSICS_STATE_SPEC))
    mujoco.mj_getState(model, data, state, PHYSICS_STATE_SPEC)
    return state


def test_jitter_moves_velocities_only_and_is_seeded(robot, default_q, helpers):
    model, data = helpers.standing(robot, default_q)
    qpos, qvel = data.qpos.copy(), data.qvel.copy()
    jitter_state(robot, model, data, 7, 0.1, 0.02)
    assert np.array_equal(data.qpos, qpos)                             # positions, contacts untouched
    joint_change, root_change = data.qvel[robot.dof_adr] - qvel[robot.dof_adr], data.qvel[:3] - qvel[:3]
    assert 0.05 < np.abs(joint_change).max() <= 0.1 and np.abs(root_change).max() <= 0.02
    assert np.array_equal(data.qvel[3:6], qvel[3:6])                   # the root's angular velocity stays
    again_model, again = helpers.standing(robot, default_q)
    jitter_state(robot, again_model, again, 7, 0.1, 0.02)
    assert np.array_equal(again.qvel, data.qvel)


def test_state_features_are_what_the_actor_sees(robot, default_q, helpers):
    model, data = helpers.standing(robot, default_q)
    data.qvel[robot.dof_adr] = 2.0
    features = state_features(robot, _state(model, data)[None])
    assert features.shape == (1, 64)
    np.testing.assert_allclose(features[0, :3], [0.0, 0.0, -1.0], atol=1e-12)   # upright: gravity down
    np.testing.assert_allclose(features[0, 6:35], default_q)
    np.testing.assert_allclose(features[0, 35:], 0.2)                  # 2 rad/s at a tenth's weight


def test_reflex_picks_the_posture_best_near_the_state():
    rng = np.random.default_rng(0)
    # Two kinds of state (feature 0 near -1 or +1); posture 0 is best for the first, 2 for the second.
    features = np.concatenate([rng.normal(-1, 0.1, (20, 3)), rng.normal(1, 0.1, (20, 3))])
    ratio = np.ones((40, 3))
    ratio[:20, 0], ratio[20:, 2], ratio[:, 1] = 0.5, 0.4, 0.65        # posture 1: best on average alone
    reflex = NearestPostureReflex(features, ratio, neighbours=5)
    assert reflex.choose(np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])).tolist() == [0, 2]
    assert NearestPostureReflex(features, ratio, neighbours=40).choose(np.zeros((1, 3))).tolist() == [1]
