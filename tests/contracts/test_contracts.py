"""The ONNX contracts (falldata.contracts): one implementation each, checked on constructed inputs."""

from __future__ import annotations

import mujoco
import onnx
import numpy as np
import pytest
import torch

from falldata.contracts.attitude import projected_gravity, roll_pitch, roll_pitch_gravity
from falldata.contracts.onnx import onnx_session
from falldata.contracts.predictor import StreamingPredictor, stream_onnx
from falldata.contracts.protective import (
    FRAME_SLICES, PROTECTIVE_FRAME_DIM, PROTECTIVE_FRAME_TERMS, PROTECTIVE_HISTORY, PROTECTIVE_OBS_DIM,
    frame_from_data, frames_from_recording,
)
from falldata.errors import FalldataError

pytestmark = pytest.mark.unit


def quat_from_euler(roll, pitch, yaw) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.array([roll, pitch, yaw]), "xyz")
    return quat


def test_attitude_of_known_orientations():
    np.testing.assert_allclose(projected_gravity(np.array([1.0, 0, 0, 0])), [0, 0, -1])
    roll, pitch = roll_pitch(quat_from_euler(0.3, 0.0, 0.0))
    assert roll == pytest.approx(0.3) and pitch == pytest.approx(0.0, abs=1e-12)
    # Pitched by 90 deg: gravity lies in the pelvis' x-y plane.
    g = projected_gravity(quat_from_euler(0.0, np.pi / 2, 0.0))
    assert abs(g[2]) < 1e-9 and np.linalg.norm(g) == pytest.approx(1.0)


def test_batched_attitude_is_bit_identical_to_the_scalar_one():
    rng = np.random.default_rng(0)
    quats = np.stack([quat_from_euler(*rng.uniform(-1.5, 1.5, 3)) for _ in range(50)])
    rp, gravity = roll_pitch_gravity(quats)
    for q, rp_row, g_row in zip(quats, rp, gravity):
        assert tuple(rp_row) == roll_pitch(q)
        assert np.array_equal(g_row, projected_gravity(q))


def test_protective_frame_layout():
    assert [name for name, _ in PROTECTIVE_FRAME_TERMS] == [
        "roll_pitch", "base_ang_vel", "projected_gravity", "dof_pos", "dof_vel", "actions"]
    assert (PROTECTIVE_FRAME_DIM, PROTECTIVE_HISTORY, PROTECTIVE_OBS_DIM) == (95, 5, 475)
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/>"
        + "".join(f"<body><joint name='j{i}' axis='0 1 0'/><geom size='0.05'/>" for i in range(29))
        + "</body>" * 29 + "</body></worldbody></mujoco>")
    data = mujoco.MjData(model)
    data.qpos[3:7] = quat_from_euler(0.2, -0.1, 0.5)
    data.qpos[7:] = np.linspace(-0.5, 0.5, 29)
    data.qvel[:] = np.arange(model.nv) * 0.1
    default = np.full(29, 0.05)
    action = np.arange(29, dtype=float)
    frame = frame_from_data(data, np.arange(7, 36), np.arange(6, 35), default, action)
    assert frame.shape == (95,)
    np.testing.assert_array_equal(frame[FRAME_SLICES["roll_pitch"]], roll_pitch(data.qpos[3:7]))
    np.testing.assert_array_equal(frame[FRAME_SLICES["base_ang_vel"]], data.qvel[3:6])
    np.testing.assert_array_equal(frame[FRAME_SLICES["projected_gravity"]], projected_gravity(data.qpos[3:7]))
    np.testing.assert_array_equal(frame[FRAME_SLICES["dof_pos"]], data.qpos[7:] - default)
    np.testing.assert_array_equal(frame[FRAME_SLICES["dof_vel"]], data.qvel[6:])
    np.testing.assert_array_equal(frame[FRAME_SLICES["actions"]], action)
    assert not frame_from_data(data, np.arange(7, 36), np.arange(6, 35), default)[FRAME_SLICES["actions"]].any()


def test_frames_from_recording_pad_the_episode_start_and_zero_the_action():
    steps, joints = 8, 29
    rng = np.random.default_rng(1)
    frames = {
        "observation.pelvis_roll_pitch": rng.normal(size=(steps, 2)), "observation.base_ang_vel": rng.normal(size=(steps, 3)),
        "observation.projected_gravity": rng.normal(size=(steps, 3)), "observation.state": rng.normal(size=(steps, joints)),
        "observation.joint_vel": rng.normal(size=(steps, joints)),
    }
    order = np.arange(joints)[::-1]
    history = frames_from_recording(frames, order, np.zeros(joints), step=2)
    assert history.shape == (PROTECTIVE_HISTORY, PROTECTIVE_FRAME_DIM)
    # Steps -2, -1, 0, 1, 2: the first three are step 0.
    np.testing.assert_array_equal(history[0], history[2])
    np.testing.assert_array_equal(history[4][FRAME_SLICES["dof_pos"]], frames["observation.state"][2][order])
    assert not history[:, FRAME_SLICES["actions"]].any()


def test_onnx_session_refuses_a_bad_file_in_one_line(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(FalldataError, match=r"^thing .* is not a valid ONNX model") as info:
        onnx_session(bad, f"thing {bad}")
    assert "\n" not in str(info.value)


class _TinyGRU(torch.nn.Module):
    """The predictor contract's graph shape (features, hidden) -> (fall_prob, hidden_out)."""

    def __init__(self, n_features=3, hidden=4):
        super().__init__()
        torch.manual_seed(0)
        self.gru = torch.nn.GRU(n_features, hidden)
        self.head = torch.nn.Linear(hidden, 2)

    def forward(self, features, state):
        out, state_out = self.gru(features.unsqueeze(0), state)
        return torch.softmax(self.head(out[0]), dim=-1)[:, 1], state_out


def write_predictor_run(run_dir, columns=("a", "b")):
    import io
    import json
    import warnings

    run_dir.mkdir()
    sources = [{"name": "a0", "column": columns[0], "element": 0, "offset": 0.0},
               {"name": "a1", "column": columns[0], "element": 1, "offset": 1.0},
               {"name": "b", "column": columns[1], "element": 0, "offset": -0.5}]
    (run_dir / "config.json").write_text(json.dumps({
        "feature_sources": sources, "feature_names": [s["name"] for s in sources], "state_size": 4}))
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_TinyGRU().eval(), (torch.zeros(1, 3), torch.zeros(1, 1, 4)), buffer,
                          input_names=["features", "hidden"], output_names=["fall_prob", "hidden_out"],
                          dynamic_axes={"features": {0: "batch"}, "hidden": {1: "batch"},
                                        "fall_prob": {0: "batch"}, "hidden_out": {1: "batch"}},
                          opset_version=17, dynamo=False)
    (run_dir / "predictor.onnx").write_bytes(buffer.getvalue())


def test_streaming_predictor_features_and_batched_step_agree_with_the_offline_stream(tmp_path):
    write_predictor_run(tmp_path / "run")
    predictor = StreamingPredictor(tmp_path / "run")
    assert predictor.columns == ["a", "b"] and predictor.default_threshold() == 0.5
    rng = np.random.default_rng(2)
    frames = {"a": rng.normal(size=(20, 2)).astype(np.float32), "b": rng.normal(size=20).astype(np.float32)}
    features = predictor.features(frames)
    assert features.shape == (20, 3) and features.dtype == np.float32
    np.testing.assert_array_equal(features[:, 1], frames["a"][:, 1] + np.float32(1.0))
    np.testing.assert_array_equal(features[:, 2], frames["b"] - np.float32(0.5))
    offline = predictor.fall_prob(features)
    np.testing.assert_array_equal(offline, stream_onnx(predictor.session, features, 4))
    # One step at a time, batch 1, is the offline stream exactly; two streams batched agree closely.
    hidden, online = predictor.initial_hidden(), []
    for row in features:
        prob, hidden = predictor.step(row[None], hidden)
        online.append(prob[0])
    np.testing.assert_array_equal(np.asarray(online, np.float32), offline)
    hidden2, both = predictor.initial_hidden(2), []
    for row in features:
        prob, hidden2 = predictor.step(np.stack([row, row]), hidden2)
        both.append(prob)
    np.testing.assert_allclose(np.asarray(both)[:, 1], offline, atol=1e-6)
    assert ((offline > 0) & (offline < 1)).all()


def test_streaming_predictor_refuses_a_run_that_breaks_the_contract(tmp_path):
    with pytest.raises(FalldataError, match="is not a predictor run"):
        StreamingPredictor(tmp_path)
    write_predictor_run(tmp_path / "run")
    config = tmp_path / "run" / "config.json"
    config.write_text(config.read_text().replace('"a1"', '"zz"', 1))
    with pytest.raises(FalldataError, match="feature_sources do not match feature_names"):
        StreamingPredictor(tmp_path / "run")


@pytest.mark.unit
@pytest.mark.parametrize("name", ["ppo", "fastsac"])
def test_torch_evaluation_of_a_walking_policy_matches_onnxruntime(name):
    """Both shipped walking policies (PPO: Gemm + ELU; FastSAC: normaliser, layer norms, SiLU,
    tanh) on torch give onnxruntime's actions to float32 rounding."""
    from falldata.contracts.onnx_torch import TorchWalkingPolicy
    from falldata.contracts.walking import OBS_DIM, NominalPolicy

    policy = NominalPolicy(name)
    observations = np.random.default_rng(0).normal(0.0, 1.0, (64, OBS_DIM)).astype(np.float32)
    reference = policy.act(observations)
    actions = TorchWalkingPolicy(policy).act(observations)
    assert actions.shape == reference.shape and np.abs(reference).max() > 1.0
    np.testing.assert_allclose(actions, reference, rtol=1e-5, atol=1e-4)


@pytest.mark.unit
def test_torch_evaluation_refuses_a_graph_with_an_op_it_does_not_know(tmp_path):
    from onnx import TensorProto, helper

    from falldata.contracts.onnx_torch import TorchGraph

    node = helper.make_node("Softplus", ["x"], ["y"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])])
    path = tmp_path / "softplus.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    with pytest.raises(FalldataError, match="Softplus"):
        TorchGraph(path)
