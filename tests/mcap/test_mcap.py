"""MCAP episode export (falldata.mcap.export): validity, content, and what Rerun's loader makes of it.

One small real dataset is generated per module (seed 3, shards of 2 episodes, until one
episode fell) and every episode is exported once; the tests read those files.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest

from falldata.dataset.reader import open_dataset
from falldata.errors import FalldataError
from falldata.generate import generate_dataset
from falldata.mcap.export import export_episode_mcap, export_episodes_mcap
from falldata.mcap.read import read_episode_mcap
from falldata.mcap.scene import heightfield_mesh, trip_entity
from falldata.mcap.schema import METADATA_NAME, TOPIC_EVENTS, TOPIC_SCENE, TOPIC_TF, default_mcap_path

STEP_NS = 20_000_000
JSON_TOPICS = ("/joint_states", "/contact_forces", "/pelvis", "/events", "/episode")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("mcap") / "ds"
    generate_dataset(root, falls=1, seed=3, episodes_per_shard=2, workers=1, progress=False)
    dataset = open_dataset(root)
    rows = dataset.episodes().to_dicts()
    paths = export_episodes_mcap(root, len(rows))
    return {"root": root, "dataset": dataset, "rows": rows, "paths": paths}


@pytest.fixture(scope="module")
def falling(exported):
    row = next(r for r in exported["rows"] if r["fell"])
    path = exported["paths"][[r["episode_index"] for r in exported["rows"]].index(row["episode_index"])]
    frames = exported["dataset"].episode_frames(row["episode_index"])
    return {"row": row, "path": path, "frames": frames, "decoded": read_episode_mcap(path, json_topics=True)}


def test_every_episode_written_to_dataset_mcap_folder(exported):
    assert any(r["fell"] for r in exported["rows"]), "the test dataset should hold a fall (generate --falls 1)"
    assert exported["paths"] == [default_mcap_path(exported["root"], r["episode_index"]) for r in exported["rows"]]
    assert all(p.is_file() for p in exported["paths"])
    assert not list((exported["root"] / "mcap").glob("*.tmp"))


def test_passes_mcap_reader_with_crc_validation(exported):
    from mcap.reader import NonSeekingReader, make_reader

    for path in exported["paths"]:
        with open(path, "rb") as handle:
            reader = make_reader(handle, validate_crcs=True)
            summary = reader.get_summary()
            count = sum(1 for _ in reader.iter_messages())
        assert summary is not None and summary.statistics.message_count == count > 0
        by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert (by_topic[TOPIC_TF].name, by_topic[TOPIC_TF].encoding) == ("foxglove.FrameTransforms", "protobuf")
        assert (by_topic[TOPIC_SCENE].name, by_topic[TOPIC_SCENE].encoding) == ("foxglove.SceneUpdate", "protobuf")
        for topic in JSON_TOPICS:
            assert by_topic[topic].encoding == "jsonschema"
        with open(path, "rb") as handle:          # streaming pass also checks the data-section CRC
            assert sum(1 for _ in NonSeekingReader(handle, validate_crcs=True).iter_messages()) == count


def test_tf_one_message_per_step_with_every_body(exported, falling):
    dataset = exported["dataset"]
    bodies = dataset.manifest["robot"]["body_names"]
    for row, path in zip(exported["rows"], exported["paths"]):
        decoded = read_episode_mcap(path)
        assert decoded["topics"][TOPIC_TF] == row["length"]
        assert decoded["tf_poses"].shape == (row["length"], len(bodies), 7)
        assert decoded["frames"] == bodies
        np.testing.assert_array_equal(decoded["tf_times_ns"], np.arange(row["length"]) * STEP_NS)
        for topic in ("/joint_states", "/contact_forces", "/pelvis"):
            assert decoded["topics"][topic] == row["length"]
    decoded = falling["decoded"]
    assert decoded["parents"][0] == "world" and decoded["frames"][0] == "pelvis"
    assert set(decoded["parents"][1:]) <= set(bodies)


def test_pelvis_pose_equals_recorded_root_pose(falling):
    poses, frames = falling["decoded"]["tf_poses"], falling["frames"]
    np.testing.assert_allclose(poses[:, 0, :3], frames["privileged.root_pos"], atol=1e-5, rtol=0)
    # same rotation (w, x, y, z) up to the quaternion sign
    dots = np.abs(np.sum(poses[:, 0, 3:] * frames["privileged.root_quat"], axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)
    world = falling["decoded"]["world_poses"]
    np.testing.assert_allclose(world[:, 0], poses[:, 0], atol=1e-12)


def test_world_poses_equal_mujoco_kinematics(exported, falling):
    """Chained /tf transforms give every body's MuJoCo world pose (foot, hand, head...)."""
    from falldata.sim.columns import PHYSICS_STATE_SPEC
    from falldata.contracts.walking import NominalPolicy
    from falldata.sim.robot import build_robot

    manifest = exported["dataset"].manifest
    robot = build_robot(NominalPolicy(manifest["policy"]["name"]).contract, Path(manifest["robot"]["xml"]))
    data = mujoco.MjData(robot.model)
    world = falling["decoded"]["world_poses"]
    states = falling["frames"]["physics_state"]
    for k in (0, len(states) // 2, len(states) - 1):
        mujoco.mj_setState(robot.model, data, states[k], PHYSICS_STATE_SPEC)
        mujoco.mj_kinematics(robot.model, data)
        np.testing.assert_allclose(world[k, :, :3], data.xpos[robot.body_ids], atol=1e-9)
        dots = np.abs(np.sum(world[k, :, 3:] * data.xquat[robot.body_ids], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-9)


def test_impact_and_factor_events_at_their_times(falling):
    row, events = falling["row"], falling["decoded"]["events"]
    impacts = [(t, e) for t, e in events if e["kind"] == "impact"]
    assert len(impacts) == 1
    t, impact = impacts[0]
    assert t == round(row["impact_time_s"] * 1e9)
    assert impact["time_s"] == pytest.approx(row["impact_time_s"], abs=1e-9)
    assert (impact["body"], impact["geom"], impact["sim_step"]) == (row["impact_body"], row["impact_geom"],
                                                                   row["impact_sim_step"])
    factors = json.loads(row["factors_json"])
    onsets = {e["factor"]: (t, e) for t, e in events if e["kind"] == "factor_onset"}
    assert set(onsets) == {f["name"] for f in factors if f["onset_s"] is not None}
    for factor in factors:
        if factor["onset_s"] is not None:
            t, event = onsets[factor["name"]]
            assert t == round(factor["onset_s"] * 1e9)
            assert event["params"] == factor["params"]
    assert [e["kind"] for _, e in events][-1] == "episode_end"
    assert [t for t, _ in events] == sorted(t for t, _ in events)


def test_episode_metadata_is_self_describing(exported, falling):
    manifest, row = exported["dataset"].manifest, falling["row"]
    decoded = falling["decoded"]
    meta = decoded["episode"]
    assert meta["episode_index"] == row["episode_index"]
    assert meta["episode"]["factors_json"] == row["factors_json"]
    assert meta["episode"]["impact_time_s"] == row["impact_time_s"]
    assert meta["episode"]["impact_body"] == row["impact_body"]
    assert meta["factors"] == json.loads(row["factors_json"])
    assert meta["robot"]["xml"] == manifest["robot"]["xml"]
    assert meta["robot"]["sha256"] == manifest["robot"]["sha256"]
    assert meta["robot"]["body_names"] == manifest["robot"]["body_names"]
    assert meta["robot"]["joint_names"] == manifest["robot"]["joint_names"]
    assert len(meta["robot"]["body_parents"]) == len(meta["robot"]["body_names"])
    assert meta["policy"]["name"] == manifest["policy"]["name"]
    # the same document as the MCAP metadata record and as the one /episode message
    assert json.loads(decoded["metadata"][METADATA_NAME]["episode_json"]) == meta
    assert decoded["messages"]["/episode"] == [(0, meta)]


def test_json_messages_follow_their_schemas_and_the_dataset(falling):
    import jsonschema
    from mcap.reader import make_reader

    with open(falling["path"], "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()
                   if c.message_encoding == "json"}
    messages = falling["decoded"]["messages"]
    assert set(schemas) == set(JSON_TOPICS)
    for topic, schema in schemas.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        validator = jsonschema.Draft202012Validator(schema)
        for _, message in messages[topic][:5] + messages[topic][-5:]:
            validator.validate(message)
    frames = falling["frames"]
    joints = messages["/joint_states"]
    np.testing.assert_allclose([m["position"] for _, m in joints], frames["observation.state"], atol=1e-6)
    np.testing.assert_allclose([m["peak_torque_nm"] for _, m in joints], frames["peak.joint_torque_nm"], atol=1e-4)
    contacts = messages["/contact_forces"]
    np.testing.assert_allclose([m["peak_force_n"] for _, m in contacts], frames["peak.contact_force_n"], rtol=1e-6)
    pelvis = messages["/pelvis"]
    np.testing.assert_allclose([m["height_m"] for _, m in pelvis], frames["privileged.root_pos"][:, 2], atol=1e-6)
    np.testing.assert_allclose([[m["roll_rad"], m["pitch_rad"]] for _, m in pelvis],
                               frames["observation.pelvis_roll_pitch"], atol=1e-6)
    impact_step = int(falling["row"]["impact_time_s"] // 0.02)
    after = [set(m["in_contact"]) for _, m in contacts[impact_step:]]
    assert any(falling["row"]["impact_body"] in bodies for bodies in after)


def test_scene_has_floor_and_trip_geometry(exported):
    for row, path in zip(exported["rows"], exported["paths"]):
        scene = read_episode_mcap(path)["scene"]
        t0, first = scene[0]
        assert t0 == 0 and [e["id"] for e in first["entities"]] == ["floor"]
        floor = first["entities"][0]["cubes"][0]
        assert floor["pose"]["position"]["z"] + floor["size"]["z"] / 2 == pytest.approx(0.0)
        trip = next((f for f in json.loads(row["factors_json"]) if f["name"] == "foot_trip"), None)
        if trip is None or trip["onset_s"] is None:
            assert len(scene) == 1
            continue
        geometry = trip["realized"]["geometry"]
        t, update = scene[1]
        assert t == round(trip["onset_s"] * 1e9)
        entity = update["entities"][0]
        assert entity["id"] == "foot_trip" and entity["frame_id"] == "world"
        assert len(entity["cubes"]) == len(geometry["boxes"])
        assert len(entity["triangles"]) == (1 if geometry["heightfield"] else 0)


@pytest.mark.unit
def test_trip_boxes_become_cubes():
    import foxglove.messages as fm

    box = {"pos": [1.0, 0.2, 0.05], "half_size": [0.1, 0.4, 0.05], "quat": [0.9238795, 0.0, 0.0, 0.3826834]}
    entity = trip_entity(fm, fm.Timestamp(sec=1, nsec=0), {"boxes": [box, box], "heightfield": None})
    update = fm.SceneUpdate(entities=[entity])
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schema = fm.SceneUpdate.get_schema()
    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(proto)
    message = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(update.encode())
    cubes = message.entities[0].cubes
    assert len(cubes) == 2 and not message.entities[0].triangles
    assert (cubes[0].size.x, cubes[0].size.y, cubes[0].size.z) == pytest.approx((0.2, 0.8, 0.1))
    assert (cubes[0].pose.position.x, cubes[0].pose.position.z) == pytest.approx((1.0, 0.05))
    assert (cubes[0].pose.orientation.w, cubes[0].pose.orientation.z) == pytest.approx((0.9238795, 0.3826834))


@pytest.mark.unit
def test_heightfield_mesh_matches_mujoco_heightfield(robot):
    """Vertices of the triangle mesh lie on MuJoCo's heightfield surface (ray cast from above)."""
    from falldata.sim.factors.foot_trip import _smooth_bumps, apply_trip_geometry

    rng = np.random.default_rng(7)
    yaw = 0.7
    field = {"pos": [2.5, -1.0, 0.0], "quat": [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))],
             "max_height_m": 0.12, "bumps": np.round(_smooth_bumps(rng), 4).ravel().tolist()}
    model = copy.deepcopy(robot.model)
    data = mujoco.MjData(model)
    apply_trip_geometry(robot, model, {"boxes": [], "heightfield": field})
    mujoco.mj_forward(model, data)
    points, indices = heightfield_mesh(field)
    assert points.shape == (48 * 48, 3) and indices.shape == (47 * 47 * 6,) and indices.max() == len(points) - 1
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(field["quat"]))
    world = points @ rotation.reshape(3, 3).T + np.asarray(field["pos"])
    tall = np.flatnonzero(points[:, 2] > 0.02)
    geom = np.array([-1], dtype=np.int32)
    checked = 0
    for k in rng.choice(tall, size=25, replace=False):
        start = world[k] + np.array([0.0, 0.0, 1.0])
        distance = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
        if geom[0] != robot.hfield_geom_id:
            continue
        assert start[2] - distance == pytest.approx(world[k, 2], abs=2e-3)
        checked += 1
    assert checked >= 20


def test_export_one_episode_to_a_chosen_path(exported, tmp_path):
    row = exported["rows"][0]
    out = export_episode_mcap(exported["root"], row["episode_index"], tmp_path / "sub" / "one.mcap")
    assert out == tmp_path / "sub" / "one.mcap"
    assert read_episode_mcap(out)["topics"][TOPIC_TF] == row["length"]
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["one.mcap"]


def test_missing_episode_or_dataset_is_one_line_error(exported, tmp_path):
    with pytest.raises(FalldataError, match="no episode 9999") as info:
        export_episode_mcap(exported["root"], 9999, tmp_path / "x.mcap")
    assert "\n" not in str(info.value)
    with pytest.raises(FalldataError, match="dataset not found"):
        export_episode_mcap(tmp_path / "nope", 0, tmp_path / "x.mcap")
    (tmp_path / "notads").mkdir()
    with pytest.raises(FalldataError):
        export_episode_mcap(tmp_path / "notads", 0, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


def test_failed_write_leaves_no_file_and_keeps_the_old_one(exported, tmp_path, monkeypatch):
    import falldata.mcap.export as mcap_export

    out = tmp_path / "ep.mcap"
    out.write_bytes(b"previous")

    def fail(path):
        raise FalldataError("simulated failure after writing")

    monkeypatch.setattr(mcap_export, "_validate", fail)
    with pytest.raises(FalldataError, match="simulated failure"):
        export_episode_mcap(exported["root"], exported["rows"][0]["episode_index"], out)
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]


@pytest.mark.parametrize("cut", ["half", "no_footer", "one_byte"])
def test_truncated_file_is_rejected(falling, tmp_path, cut):
    payload = falling["path"].read_bytes()
    keep = {"half": len(payload) // 2, "no_footer": len(payload) - 8, "one_byte": len(payload) - 1}[cut]
    bad = tmp_path / "truncated.mcap"
    bad.write_bytes(payload[:keep])
    with pytest.raises(FalldataError, match="truncated") as info:
        read_episode_mcap(bad)
    assert "\n" not in str(info.value)


def test_corrupted_byte_fails_crc(falling, tmp_path):
    from mcap.reader import make_reader

    payload = bytearray(falling["path"].read_bytes())
    with open(falling["path"], "rb") as handle:
        summary = make_reader(handle).get_summary()
    chunk = summary.chunk_indexes[0]
    # flip a byte inside the first chunk's compressed records: its CRC (or decompression) fails
    position = chunk.chunk_start_offset + chunk.chunk_length - 10
    payload[position] ^= 0xFF
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(payload))
    with pytest.raises(FalldataError, match="corrupted"):
        read_episode_mcap(bad)


@pytest.mark.unit
def test_text_file_and_missing_file_are_rejected(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an MCAP file\n" * 10)
    with pytest.raises(FalldataError, match="not an MCAP file"):
        read_episode_mcap(text)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(FalldataError, match="not an MCAP file"):
        read_episode_mcap(tmp_path / "empty.mcap")
    with pytest.raises(FalldataError, match="not found"):
        read_episode_mcap(tmp_path / "missing.mcap")


def test_rerun_mcap_loader_reads_transforms(falling, exported):
    """Rerun's own MCAP importer (the one behind `rerun file.mcap` / `rerun mcap convert`)."""
    from rerun.chunk import McapReader

    row, frames = falling["row"], falling["frames"]
    bodies = exported["dataset"].manifest["robot"]["body_names"]
    reader = McapReader(falling["path"], timeline_type="duration_ns")
    info = reader.info()
    assert {c.topic: c.message_count for c in info.channels} == falling["decoded"]["topics"]
    transforms, entities, metadata, scene_rows = [], set(), None, 0
    for chunk in reader.stream():
        entities.add(chunk.entity_path)
        batch = chunk.to_record_batch().to_pydict()
        if chunk.entity_path == TOPIC_TF and "Transform3D:translation" in batch:
            assert {"timestamp", "message_log_time"} <= set(chunk.timeline_names)
            for t, parent, child, xyz, xyzw in zip(batch["timestamp"], batch["Transform3D:parent_frame"],
                                                   batch["Transform3D:child_frame"], batch["Transform3D:translation"],
                                                   batch["Transform3D:quaternion"]):
                transforms.append((int(t.total_seconds() * 1e9 + 0.5), parent[0], child[0], xyz[0], xyzw[0]))
        if chunk.entity_path == "/__mcap_metadata" and METADATA_NAME in batch:
            metadata = batch[METADATA_NAME][0]
        if chunk.entity_path == TOPIC_SCENE and "foxglove.SceneUpdate:message" in batch:
            scene_rows += chunk.num_rows
    assert {TOPIC_TF, TOPIC_SCENE, TOPIC_EVENTS, "/joint_states", "/contact_forces", "/pelvis", "/episode",
            "/__mcap_metadata"} <= entities
    # one Transform3D row per body per step, with our frame names
    assert len(transforms) == row["length"] * len(bodies)
    assert {child for _, _, child, _, _ in transforms} == set(bodies)
    pelvis = sorted((t, xyz, xyzw) for t, parent, child, xyz, xyzw in transforms if child == "pelvis")
    assert [t for t, _, _ in pelvis] == [k * STEP_NS for k in range(row["length"])]
    np.testing.assert_allclose([xyz for _, xyz, _ in pelvis], frames["privileged.root_pos"], atol=1e-5, rtol=0)
    wxyz = np.array([[q[3], q[0], q[1], q[2]] for _, _, q in pelvis])
    np.testing.assert_allclose(np.abs(np.sum(wxyz * frames["privileged.root_quat"], axis=1)), 1.0, atol=1e-5)
    # /scene is kept as the reflected protobuf message (Rerun has no SceneUpdate lens); the
    # metadata record arrives as key/value pairs on /__mcap_metadata
    assert scene_rows == falling["decoded"]["topics"][TOPIC_SCENE]
    pairs = {kv["first"]: kv["second"] for kv in metadata[0]}
    assert json.loads(pairs["episode_json"]) == falling["decoded"]["episode"]
    assert float(pairs["impact_time_s"]) == row["impact_time_s"]


def test_moved_robot_xml_falls_back_to_default_and_hash_is_checked(exported, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(exported["root"], root, ignore=shutil.ignore_patterns("mcap"))
    manifest_path = root / "meta" / "falldata.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["robot"]["xml"] = "/elsewhere/g1/scene.xml"          # dataset generated on another machine
    manifest_path.write_text(json.dumps(manifest))
    index = exported["rows"][0]["episode_index"]
    out = export_episode_mcap(root, index, tmp_path / "moved.mcap")
    robot_meta = read_episode_mcap(out)["episode"]["robot"]
    assert robot_meta["xml"] == "/elsewhere/g1/scene.xml" and Path(robot_meta["xml_used"]).is_file()
    manifest["robot"]["sha256"] = "0" * 64                         # another model: poses would be wrong
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(FalldataError, match="not the one it was generated with"):
        export_episode_mcap(root, index, tmp_path / "other.mcap")
    assert not (tmp_path / "other.mcap").exists()
