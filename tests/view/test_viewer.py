"""`falldata view` (falldata.view.viewer): what the Rerun recording holds, read back with the Rerun SDK.

One small real dataset per module (seed 3, shards of 2, until one episode fell); its fall
is exported as MCAP once and viewed into an .rrd, which the tests read back chunk by
chunk (rerun.chunk.RrdReader). Nothing is mocked: the meshes are the Menagerie G1's, the
predictor is a real ONNX graph run by onnxruntime, `--connect` streams to a real
`rerun --save` server.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.labels import DEFAULT_T1, DEFAULT_T2, frame_labels, label_dataset, open_labels, parse_boundary
from falldata.mcap.export import export_episode_mcap
from falldata.view.meshes import _mujoco_robot, load_robot_view
from falldata.view.viewer import view_episode

STEP_NS = 20_000_000


# -- reading a recording back ------------------------------------------------------------------
def read_rrd(path: Path) -> dict:
    """{entity: {"static": {component: arrow}, "times_ns": int64 [rows], "rows": {component: arrow}}}."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert reader.recordings(), f"{path} holds no recording"
    entities: dict[str, dict] = {}
    for chunk in reader.stream():
        entry = entities.setdefault(chunk.entity_path.lstrip("/"), {"static": {}, "times": [], "rows": {}})
        batch = chunk.to_record_batch()
        components = [n for n in batch.schema.names if ":" in n]
        if chunk.is_static:
            entry["static"].update({n: batch.column(n) for n in components})
            continue
        entry["times"].append(batch.column("sim_time").cast(pa.int64()).to_numpy())
        for name in components:
            entry["rows"].setdefault(name, []).append(batch.column(name))
    for entry in entities.values():
        times = np.concatenate(entry.pop("times")) if entry["times"] else np.zeros(0, np.int64)
        order = np.argsort(times, kind="stable")
        entry["times_ns"] = times[order]
        entry["rows"] = {n: pa.concat_arrays(parts).take(pa.array(order)) for n, parts in entry["rows"].items()}
    return {"entities": entities, "blueprints": reader.blueprints()}


def vectors(column, width: int) -> np.ndarray:
    """A list<fixed_size_list<float, width>> column (one instance per row) as [n, width]."""
    return np.asarray(column.flatten().flatten(), dtype=np.float64).reshape(-1, width)


def scalars(entity: dict) -> np.ndarray:
    column = entity["rows"]["Scalars:scalars"]
    return np.asarray(column.flatten(), dtype=np.float64).reshape(len(column), -1)


def one_line_error(excinfo) -> str:
    message = str(excinfo.value)
    assert message and "\n" not in message
    return message


# -- fixtures ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    root = tmp / "ds"
    generate_dataset(root, falls=1, seed=3, episodes_per_shard=2, workers=1, progress=False)
    dataset = open_dataset(root)
    row = next(r for r in dataset.episodes().to_dicts() if r["fell"])
    index = row["episode_index"]
    frames = dataset.episode_frames(index, ["frame_index", "physics_state"])
    order = np.argsort(frames["frame_index"])
    return {"tmp": tmp, "root": root, "dataset": dataset, "row": row, "index": index,
            "frame_index": frames["frame_index"][order], "states": frames["physics_state"][order],
            "factors": json.loads(row["factors_json"]),
            "mcap": export_episode_mcap(root, index, tmp / "fall.mcap")}


@pytest.fixture(scope="module")
def saved(episode):
    out = episode["tmp"] / "fall.rrd"
    info = view_episode(episode["mcap"], save=out)
    return {"info": info, "path": out, "rrd": read_rrd(out)}


# -- the recording -----------------------------------------------------------------------------
def test_mcap_episode_recording_holds_robot_scene_and_panels(episode, saved):
    info, entities = saved["info"], saved["rrd"]["entities"]
    bodies = episode["dataset"].manifest["robot"]["body_names"]
    steps = len(episode["frame_index"])
    expected_ns = episode["frame_index"].astype(np.int64) * STEP_NS
    assert info["kind"] == "mcap" and info["steps"] == steps == info["time_points"]
    assert not list(episode["tmp"].glob("fall.rrd.*.tmp"))
    # One Transform3D row per step for every body, at the steps' sim times.
    for body in bodies:
        entity = entities[f"world/robot/{body}"]
        np.testing.assert_array_equal(entity["times_ns"], expected_ns)
        assert len(entity["rows"]["Transform3D:translation"]) == steps
    # Each G1 visual mesh once, static, under its body.
    meshes = {path: e for path, e in entities.items() if "Mesh3D:vertex_positions" in e["static"]}
    robot_meshes = [p for p in meshes if p.startswith("world/robot/")]
    assert len(robot_meshes) == info["meshes"] == 35
    assert {p.split("/")[2] for p in robot_meshes} <= set(bodies)
    assert all(not meshes[p]["rows"] for p in robot_meshes)
    # Floor (static) and the trip's heightfield from the trip's onset.
    assert "Boxes3D:half_sizes" in entities["world/scene/floor"]["static"]
    trip = next(f for f in episode["factors"] if f["name"] == "foot_trip")
    terrain = entities["world/scene/foot_trip/terrain"]
    assert terrain["times_ns"].tolist() == [round(trip["onset_s"] * 1e9)]
    # Time series: pelvis, contact forces, torques vs limits, event markers, label band, event log.
    for name in ("plots/pelvis/height_m", "plots/pelvis/roll_rad", "plots/pelvis/pitch_rad",
                 "plots/joint_torque/fraction_of_limit"):
        assert len(entities[name]["times_ns"]) == steps, name
    assert scalars(entities["plots/joint_torque/fraction_of_limit"]).shape == (steps, 29)
    assert len([p for p in entities if p.startswith("plots/joint_torque_nm/")]) == 29
    contact = [p for p in entities if p.startswith("plots/contact_force_n/")]
    assert f"plots/contact_force_n/{episode['row']['impact_body']}" in contact
    impact_ns = round(episode["row"]["impact_time_s"] * 1e9)
    assert entities["plots/events/impact"]["times_ns"].tolist() == [impact_ns]
    assert entities["world/impact"]["times_ns"].tolist() == [impact_ns]
    for factor in episode["factors"]:
        assert entities[f"plots/events/{factor['name']}"]["times_ns"].tolist() == [round(factor["onset_s"] * 1e9)]
    texts = entities["events"]["rows"]["TextLog:text"].flatten().to_pylist()
    assert any(t.startswith("impact: ") for t in texts) and texts[-1].startswith("episode end (fell)")
    assert saved["rrd"]["blueprints"], "the recording should carry its blueprint"
    assert set(info["entities"]) == {p for p in entities if not p.startswith("__")}


def test_rerun_cli_verifies_the_recording(saved):
    rerun = Path(sys.executable).parent / "rerun"
    if not rerun.exists():
        pytest.skip("rerun CLI not installed next to the interpreter")
    result = subprocess.run([str(rerun), "rrd", "verify", str(saved["path"])], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]


def test_logging_is_columnar_and_fast(saved):
    info = saved["info"]
    # A few calls per entity whatever the episode length (no per-step logging) ...
    assert info["log_calls"] < 3 * len(info["entities"])
    # ... so logging takes a small fraction of a second (10 s episodes: ~0.05 s, see report).
    assert info["timings_s"]["log_s"] < 1.0, info["timings_s"]


def _quat_matrix(quat_wxyz) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat_wxyz, dtype=np.float64))
    return matrix.reshape(3, 3)


def test_posed_meshes_match_mujoco_world_geometry(episode, saved):
    """Mesh (body frame) x logged transform = MuJoCo's own compiled mesh at that step, world frame."""
    entities = saved["rrd"]["entities"]
    xml = episode["dataset"].manifest["robot"]["xml"]
    model = mujoco.MjModel.from_xml_path(xml)
    data = mujoco.MjData(model)
    k = int(np.argmin(np.abs(episode["frame_index"] * 0.02 - episode["row"]["impact_time_s"])))  # mid-fall
    data.qpos[:] = episode["states"][k, 1:1 + model.nq]
    mujoco.mj_kinematics(model, data)
    checked = 0
    for gid in range(model.ngeom):
        if model.geom_group[gid] != 2 or model.geom_type[gid] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        body = model.body(model.geom_bodyid[gid]).name
        mesh = model.geom_dataid[gid]
        local = model.mesh_vert[model.mesh_vertadr[mesh]:model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        expected = data.geom_xpos[gid] + local @ data.geom_xmat[gid].reshape(3, 3).T
        pose = entities[f"world/robot/{body}"]["rows"]
        t = vectors(pose["Transform3D:translation"], 3)[k]
        x, y, z, w = vectors(pose["Transform3D:quaternion"], 4)[k]
        name = model.geom(gid).name or model.mesh(mesh).name
        vertices = vectors(entities[f"world/robot/{body}/{name}"]["static"]["Mesh3D:vertex_positions"], 3)
        world = t + vertices @ _quat_matrix([w, x, y, z]).T
        np.testing.assert_allclose(world.min(0), expected.min(0), atol=2e-4, err_msg=name)
        np.testing.assert_allclose(world.max(0), expected.max(0), atol=2e-4, err_msg=name)
        checked += 1
    assert checked == 35


def test_dataset_source_gives_the_same_recording(episode, saved, tmp_path):
    out = tmp_path / "from_dataset.rrd"
    info = view_episode(episode["root"], episode=episode["index"], save=out)
    assert info["kind"] == "dataset" and info["entities"] == saved["info"]["entities"]
    ours, theirs = read_rrd(out)["entities"], saved["rrd"]["entities"]
    for body in episode["dataset"].manifest["robot"]["body_names"]:
        a, b = ours[f"world/robot/{body}"], theirs[f"world/robot/{body}"]
        np.testing.assert_array_equal(a["times_ns"], b["times_ns"])
        np.testing.assert_allclose(vectors(a["rows"]["Transform3D:translation"], 3),
                                   vectors(b["rows"]["Transform3D:translation"], 3), atol=1e-5)
        qa, qb = vectors(a["rows"]["Transform3D:quaternion"], 4), vectors(b["rows"]["Transform3D:quaternion"], 4)
        np.testing.assert_allclose(np.abs(np.sum(qa * qb, axis=1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(scalars(ours["plots/pelvis/roll_rad"]), scalars(theirs["plots/pelvis/roll_rad"]),
                               atol=1e-6)


def test_default_label_band_computed_from_the_impact_time(episode, saved):
    """No label set in the dataset: the band is the default max(2T/3, onset), T-0.1 s one, up to the impact."""
    assert "computed" in saved["info"]["labels"]
    label = saved["rrd"]["entities"]["plots/prediction/label"]
    impact, steps = episode["row"]["impact_time_s"], len(episode["frame_index"])
    expected = frame_labels(steps, 50.0, "fall", impact, parse_boundary(DEFAULT_T1), parse_boundary(DEFAULT_T2),
                            onset_s=episode["row"]["onset_s"])
    kept = expected >= 0                                         # post-impact steps carry no label
    np.testing.assert_array_equal(label["times_ns"], episode["frame_index"][kept] * STEP_NS)
    np.testing.assert_allclose(scalars(label)[:, 0], np.array([0.0, 0.5, 1.0])[expected[kept]])
    assert set(scalars(label)[:, 0]) == {0.0, 0.5, 1.0}


def test_named_label_set_is_used_and_a_missing_one_refused(episode, tmp_path):
    label_dataset(episode["root"], t1="0.5T", t2="T-0.2", name="half")
    out = tmp_path / "half.rrd"
    info = view_episode(episode["root"], episode=episode["index"], save=out, labels="half")
    assert info["labels"] == "label set 'half'"
    expected = open_labels(episode["dataset"], "half").of_episode()[episode["index"]]
    label = read_rrd(out)["entities"]["plots/prediction/label"]
    np.testing.assert_allclose(scalars(label)[:, 0], np.array([0.0, 0.5, 1.0])[expected[expected >= 0]])
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["root"], episode=episode["index"], spawn=False, labels="nope")
    assert "half" in one_line_error(excinfo)                    # names the label sets there are


# -- predictor ---------------------------------------------------------------------------------
def write_predictor(run_dir: Path, joints: list[str]) -> dict:
    """A real streaming ONNX graph with the predictor contract, simple enough to check by hand:
    hidden_out = hidden + 1, fall_prob = sigmoid(features . w + 0.05 * mean(hidden_out) - 2)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    sources = ([{"name": "pelvis_roll", "column": "observation.pelvis_roll_pitch", "element": 0, "offset": 0.0},
                {"name": "pelvis_pitch", "column": "observation.pelvis_roll_pitch", "element": 1, "offset": 0.0}]
               + [{"name": f"base_ang_vel_{a}", "column": "observation.base_ang_vel", "element": i, "offset": 0.0}
                  for i, a in enumerate("xyz")]
               + [{"name": f"q_rel.{j}", "column": "observation.state", "element": i, "offset": -0.01 * i}
                  for i, j in enumerate(joints)]
               + [{"name": f"dq.{j}", "column": "observation.joint_vel", "element": i, "offset": 0.0}
                  for i, j in enumerate(joints)])
    n, state = len(sources), 64
    weights = np.linspace(-0.3, 0.3, n, dtype=np.float32).reshape(n, 1)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["features", "w"], ["fw"]),
         helper.make_node("Squeeze", ["fw", "axis1"], ["fs"]),
         helper.make_node("Add", ["hidden", "one"], ["hidden_out"]),
         helper.make_node("ReduceMean", ["hidden_out"], ["hm"], axes=[0, 2], keepdims=0),
         helper.make_node("Mul", ["hm", "scale"], ["hs"]),
         helper.make_node("Add", ["fs", "hs"], ["z"]),
         helper.make_node("Sub", ["z", "bias"], ["logit"]),
         helper.make_node("Sigmoid", ["logit"], ["fall_prob"])],
        "toy_predictor",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", n]),
         helper.make_tensor_value_info("hidden", TensorProto.FLOAT, [1, "batch", state])],
        [helper.make_tensor_value_info("fall_prob", TensorProto.FLOAT, ["batch"]),
         helper.make_tensor_value_info("hidden_out", TensorProto.FLOAT, [1, "batch", state])],
        [numpy_helper.from_array(weights, "w"), numpy_helper.from_array(np.array([1], np.int64), "axis1"),
         numpy_helper.from_array(np.array(1.0, np.float32), "one"),
         numpy_helper.from_array(np.array(0.05, np.float32), "scale"),
         numpy_helper.from_array(np.array(2.0, np.float32), "bias")],
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), run_dir / "predictor.onnx")
    config = {"format": "falldata-predictor-run", "n_features": n, "state_size": state,
              "feature_names": [s["name"] for s in sources], "feature_sources": sources}
    (run_dir / "config.json").write_text(json.dumps(config))
    return {"sources": sources, "weights": weights[:, 0].astype(np.float64)}


def test_predictor_fall_probability_streamed_over_the_episode(episode, tmp_path):
    joints = episode["dataset"].manifest["robot"]["joint_names"]
    run = write_predictor(tmp_path / "run", joints)
    columns = episode["dataset"].episode_frames(episode["index"], [
        "frame_index", "observation.pelvis_roll_pitch", "observation.base_ang_vel", "observation.state",
        "observation.joint_vel"])
    order = np.argsort(columns["frame_index"])
    features = np.stack([columns[s["column"]][order, s["element"]].astype(np.float64) + s["offset"]
                         for s in run["sources"]], axis=1)
    steps = len(order)
    expected = 1 / (1 + np.exp(-(features @ run["weights"] + 0.05 * np.arange(1, steps + 1) - 2.0)))

    for source, index in ((episode["root"], episode["index"]), (episode["mcap"], None)):
        out = tmp_path / f"pred_{Path(source).stem}.rrd"
        info = view_episode(source, episode=index, save=out, predictor=tmp_path / "run")
        prob = read_rrd(out)["entities"]["plots/prediction/fall_prob"]
        np.testing.assert_array_equal(prob["times_ns"], episode["frame_index"] * STEP_NS)
        np.testing.assert_allclose(scalars(prob)[:, 0], expected, atol=1e-5)   # zero state at t=0, fed back
        assert info["fall_prob"]["max"] == pytest.approx(expected.max(), abs=1e-5)


def test_predictor_errors_are_one_line(episode, tmp_path):
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["mcap"], spawn=False, predictor=tmp_path / "no_run")
    assert "not a predictor run" in one_line_error(excinfo)
    write_predictor(tmp_path / "run", episode["dataset"].manifest["robot"]["joint_names"])
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    config["feature_names"], config["feature_sources"] = config["feature_names"][:-1], config["feature_sources"][:-1]
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["mcap"], spawn=False, predictor=tmp_path / "run")
    assert "takes 63 features" in one_line_error(excinfo)


# -- outputs -----------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")     # `rerun --save` streams without a footer
def test_connect_streams_to_a_running_viewer_and_saves_at_once(episode, saved, tmp_path):
    rerun = Path(sys.executable).parent / "rerun"
    if not rerun.exists():
        pytest.skip("rerun CLI not installed next to the interpreter")
    port, received = _free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([str(rerun), "--port", str(port), "--save", str(received)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "rerun --save server did not start"
                time.sleep(0.1)
        info = view_episode(episode["mcap"], connect=f"127.0.0.1:{port}", save=tmp_path / "also.rrd")
        assert info["connect"] == f"rerun+http://127.0.0.1:{port}/proxy" and not info["spawned"]
        assert set(read_rrd(tmp_path / "also.rrd")["entities"]) == set(saved["rrd"]["entities"])
        time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGINT)        # the server finishes its file on Ctrl-C
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    entities = read_rrd(received)["entities"]
    assert set(saved["info"]["entities"]) <= set(entities)
    assert len(entities["world/robot/pelvis"]["times_ns"]) == saved["info"]["steps"]


def test_connect_without_a_viewer_is_one_line_error(episode):
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["mcap"], connect=f"127.0.0.1:{_free_port()}")
    assert "no Rerun viewer listening" in one_line_error(excinfo)


def test_spawn_without_a_display_is_one_line_error(episode, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["mcap"])
    assert "--save" in one_line_error(excinfo)


def test_recording_built_in_memory_without_an_output(episode):
    info = view_episode(episode["mcap"], spawn=False)
    assert info["save"] is None and not info["spawned"] and "world/robot/pelvis" in info["entities"]


# -- bad inputs --------------------------------------------------------------------------------
def test_truncated_mcap(episode, tmp_path):
    payload = episode["mcap"].read_bytes()
    bad = tmp_path / "truncated.mcap"
    bad.write_bytes(payload[: len(payload) // 2])
    with pytest.raises(FalldataError) as excinfo:
        view_episode(bad, save=tmp_path / "out.rrd")
    assert "truncated" in one_line_error(excinfo)
    assert not list(tmp_path.glob("*.rrd*"))


@pytest.mark.unit
def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording\n")
    with pytest.raises(FalldataError) as excinfo:
        view_episode(bad, spawn=False)
    assert "not an MCAP file" in one_line_error(excinfo)


@pytest.mark.unit
def test_mcap_that_is_not_a_falldata_episode(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        channel = writer.register_channel(topic="/x", message_encoding="json", schema_id=0)
        writer.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        writer.finish()
    with pytest.raises(FalldataError) as excinfo:
        view_episode(path, spawn=False)
    assert "not a falldata episode" in one_line_error(excinfo)


@pytest.mark.parametrize("case", ["unknown episode", "no episode given", "wrong episode for mcap", "missing path"])
def test_bad_episode_arguments(episode, tmp_path, case):
    args = {
        "unknown episode": (episode["root"], 99, "has no episode 99"),
        "no episode given": (episode["root"], None, "--episode"),
        "wrong episode for mcap": (episode["mcap"], episode["index"] + 1, f"holds episode {episode['index']}"),
        "missing path": (tmp_path / "nowhere.mcap", None, "not found"),
    }[case]
    with pytest.raises(FalldataError) as excinfo:
        view_episode(args[0], episode=args[1], spawn=False)
    assert args[2] in one_line_error(excinfo)


def test_missing_robot_model(episode, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(episode["root"], copy, ignore=shutil.ignore_patterns("labels", "mcap"))
    manifest_path = copy / "meta" / "falldata.json"
    if not manifest_path.is_file():
        manifest_path = next(p for p in (copy / "meta").rglob("*.json") if '"shards"' in p.read_text())
    manifest = json.loads(manifest_path.read_text())
    manifest["robot"]["xml"] = str(tmp_path / "gone" / "scene.xml")
    manifest["robot"]["sha256"] = "0" * 64          # and the default G1 scene is another model
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(FalldataError) as excinfo:
        view_episode(copy, episode=episode["index"], save=tmp_path / "out.rrd")
    message = one_line_error(excinfo)
    assert "robot model not found" in message and "gone" in message
    assert not list(tmp_path.glob("*.rrd*"))


def test_save_into_a_missing_folder(episode, tmp_path):
    with pytest.raises(FalldataError) as excinfo:
        view_episode(episode["mcap"], save=tmp_path / "no" / "such" / "out.rrd")
    assert "does not exist" in one_line_error(excinfo)


# -- robot geometry ----------------------------------------------------------------------------
def _write_binary_stl(path: Path, vertices: np.ndarray, faces: list[tuple[int, int, int]]) -> None:
    record = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
    rows = np.zeros(len(faces), dtype=record)
    rows["vertices"] = vertices[np.array(faces)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\0" * 80 + np.uint32(len(faces)).tobytes() + rows.tobytes())


MODEL = """<mujoco><compiler meshdir="m" angle="degree"/>
<asset><mesh name="part" file="{file}" scale="0.1 0.2 0.3" refpos="0.05 0 0.1"
             refquat="0.9238795 0 0.3826834 0"/></asset>
<worldbody><body name="pelvis" pos="0 0 1"><freejoint/>
  <geom type="mesh" mesh="part" group="2" pos="0.1 0.2 0.3" euler="10 20 30" contype="0" conaffinity="0"/>
  <geom type="capsule" size="0.05 0.1" group="2" pos="0 0 -0.2" contype="0" conaffinity="0"/>
  <geom type="mesh" mesh="part" group="3"/>
  <body name="leg" pos="0 0.1 -0.5"><joint type="hinge"/>
    <geom type="mesh" mesh="part" group="2"/>
    <frame pos="0.3 0 0" euler="0 90 0"><geom type="box" size="0.1 0.2 0.3" group="2"/></frame>
  </body>
</body></worldbody></mujoco>"""
#: an irregular closed hexahedron (a box with one corner moved), outward-facing triangles
_VERTICES = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [1, 2, 3], [1, 0, 3], [0, 2, 3], [1, 2, 0.5]], float)
_FACES = [(0, 2, 1), (1, 2, 7), (0, 1, 5), (0, 5, 3), (0, 3, 6), (0, 6, 2), (3, 5, 4), (3, 4, 6), (1, 7, 4),
          (1, 4, 5), (2, 6, 4), (2, 4, 7)]


@pytest.mark.unit
def test_stl_meshes_match_mujocos_compiled_meshes(tmp_path):
    """The numpy STL path places vertices exactly where MuJoCo's compile does (scale, refpos, refquat, frames)."""
    _write_binary_stl(tmp_path / "m" / "part.stl", _VERTICES, _FACES)
    xml = tmp_path / "robot.xml"
    xml.write_text(MODEL.format(file="part.stl"))
    fast = load_robot_view(xml, ["pelvis", "leg"])
    full = _mujoco_robot(xml, mujoco.MjSpec.from_file(str(xml)), ["pelvis", "leg"])
    assert fast.mesh_source == "stl" and full.mesh_source == "mujoco"
    assert [(g.body, g.name, g.kind) for g in fast.geoms] == [(g.body, g.name, g.kind) for g in full.geoms] == [
        ("pelvis", "part", "mesh"), ("pelvis", "geom_1", "capsule"), ("leg", "part", "mesh"), ("leg", "geom_4", "box")]
    for a, b in zip(fast.geoms, full.geoms):
        if a.kind == "mesh":
            np.testing.assert_allclose(np.unique(np.round(a.vertices, 5), axis=0),
                                       np.unique(np.round(b.vertices, 5), axis=0), atol=2e-5)
        else:
            np.testing.assert_allclose(a.pos, b.pos)
            np.testing.assert_allclose(a.quat_wxyz, b.quat_wxyz)


@pytest.mark.unit
def test_other_mesh_formats_use_mujocos_compile(tmp_path):
    lines = [f"v {x} {y} {z}" for x, y, z in _VERTICES] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in _FACES]
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "part.obj").write_text("\n".join(lines) + "\n")
    xml = tmp_path / "robot.xml"
    xml.write_text(MODEL.format(file="part.obj"))
    view = load_robot_view(xml, ["pelvis", "leg"])
    assert view.mesh_source == "mujoco" and [g.kind for g in view.geoms] == ["mesh", "capsule", "mesh", "box"]
