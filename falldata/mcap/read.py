"""Reading an episode MCAP back: `validate_mcap` (magics, chunk / data-section / summary CRCs)
and `read_episode_mcap` (the /tf poses, scene, events, metadata and JSON topics, decoded).
"""

from __future__ import annotations

import io
import json
import zlib
from pathlib import Path

import numpy as np

from falldata.errors import FalldataError
from falldata.mcap.poses import compose_world_poses
from falldata.mcap.schema import MCAP_MAGIC, METADATA_NAME, TOPIC_EPISODE, TOPIC_EVENTS, TOPIC_SCENE, TOPIC_TF


def validate_mcap(path: Path) -> list:
    """All records of an MCAP file, after checking both magics and every CRC; FalldataError otherwise."""
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader

    path = Path(path)
    try:
        payload = path.read_bytes()
    except FileNotFoundError:
        raise FalldataError(f"MCAP file not found: {path}") from None
    except OSError as exc:
        raise FalldataError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not payload.startswith(MCAP_MAGIC):
        raise FalldataError(f"{path} is not an MCAP file (bad magic)")
    if len(payload) < 2 * len(MCAP_MAGIC) or not payload.endswith(MCAP_MAGIC):
        raise FalldataError(f"{path} is a truncated MCAP file (no closing magic)")
    try:
        records = list(StreamReader(io.BytesIO(payload), validate_crcs=True).records)
    except Exception as exc:   # McapError, CRCValidationError, struct.error, zstd/lz4 errors...
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise FalldataError(
            f"{path} is a corrupted or truncated MCAP file ({type(exc).__name__}{': ' + detail if detail else ''})"
        ) from None
    footer = next((r for r in reversed(records) if isinstance(r, Footer)), None)
    if footer is None:
        raise FalldataError(f"{path} is a truncated MCAP file (no footer)")
    if footer.summary_start and footer.summary_crc:
        # Footer = opcode(1) length(8) summary_start(8) summary_offset_start(8) summary_crc(4), then magic.
        end = len(payload) - len(MCAP_MAGIC) - 4
        if footer.summary_start > end or zlib.crc32(payload[footer.summary_start:end]) != footer.summary_crc:
            raise FalldataError(f"{path} is a corrupted MCAP file (summary CRC mismatch)")
    return records


def _protobuf_class(schema):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    pending = list(files.file)
    while pending:                         # add files after their dependencies
        progressed = False
        for proto in list(pending):
            try:
                pool.Add(proto)
            except TypeError:
                continue
            pending.remove(proto)
            progressed = True
        if not progressed:
            for proto in pending:
                pool.Add(proto)            # raise the real error
            break
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))



def read_episode_mcap(path: Path, json_topics: bool = False) -> dict:
    """Validate an episode MCAP and decode it.

    Returns a dict with
      topics        {topic: message count}      schemas  {topic: schema name}
      metadata      {record name: {key: value}} (raw MCAP metadata records)
      episode       the episode metadata (dict, see export_episode_mcap)
      frames, parents       child / parent frame ids of the /tf transforms (message order)
      tf_times_ns   int64 [T] log times of /tf;  tf_times_s  float64 [T]
      tf_poses      float64 [T, n_frames, 7] parent-relative x, y, z, qw, qx, qy, qz as stored
      world_poses   float64 [T, n_frames, 7] the same chained to the world frame
      events        [(log_time_ns, event dict)] from /events
      scene         [(log_time_ns, SceneUpdate as a dict)] from /scene (protobuf field names)
      messages      {topic: [(log_time_ns, dict)]} for every JSON topic (only if json_topics)
    Raises FalldataError (one line) for a non-MCAP, truncated or corrupted file.
    """
    from mcap.records import Channel, Message, Metadata, Schema

    path = Path(path)
    records = validate_mcap(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict] = {}
    counts: dict[str, int] = {}
    tf_messages: list[tuple[int, bytes]] = []
    scene_messages: list[tuple[int, bytes]] = []
    decoded: dict[str, list] = {}
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise FalldataError(f"{path} is a corrupted MCAP file (message on unknown channel {record.channel_id})")
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == TOPIC_TF:
                tf_messages.append((record.log_time, record.data))
            elif channel.topic == TOPIC_SCENE:
                scene_messages.append((record.log_time, record.data))
            elif channel.message_encoding == "json" and (json_topics or channel.topic in (TOPIC_EVENTS, TOPIC_EPISODE)):
                try:
                    decoded.setdefault(channel.topic, []).append((record.log_time, json.loads(record.data)))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise FalldataError(f"{path}: a {channel.topic} message is not valid JSON") from None
    topic_schemas = {c.topic: (schemas[c.schema_id].name if c.schema_id in schemas else "") for c in channels.values()}
    for channel in channels.values():
        counts.setdefault(channel.topic, 0)

    episode = None
    if METADATA_NAME in metadata and "episode_json" in metadata[METADATA_NAME]:
        try:
            episode = json.loads(metadata[METADATA_NAME]["episode_json"])
        except json.JSONDecodeError:
            raise FalldataError(f"{path}: metadata record {METADATA_NAME} holds invalid JSON") from None
    elif decoded.get(TOPIC_EPISODE):
        episode = decoded[TOPIC_EPISODE][0][1]

    frames: list[str] = []
    parents: list[str] = []
    poses = np.zeros((0, 0, 7))
    if tf_messages:
        tf_channel = next(c for c in channels.values() if c.topic == TOPIC_TF)
        schema = schemas.get(tf_channel.schema_id)
        if schema is None or schema.encoding != "protobuf" or schema.name != "foxglove.FrameTransforms":
            raise FalldataError(f"{path}: {TOPIC_TF} is not foxglove.FrameTransforms in Protobuf")
        try:
            message_class = _protobuf_class(schema)
        except Exception as exc:
            raise FalldataError(f"{path}: unusable {TOPIC_TF} schema ({str(exc).splitlines()[0]})") from None
        tf_messages.sort(key=lambda item: item[0])
        rows = []
        for _, data in tf_messages:
            try:
                message = message_class.FromString(data)
            except Exception:
                raise FalldataError(f"{path}: a {TOPIC_TF} message does not decode") from None
            if not frames:
                frames = [t.child_frame_id for t in message.transforms]
                parents = [t.parent_frame_id for t in message.transforms]
            elif [t.child_frame_id for t in message.transforms] != frames:
                raise FalldataError(f"{path}: {TOPIC_TF} messages do not all carry the same frames")
            rows.append([(t.translation.x, t.translation.y, t.translation.z,
                          t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z) for t in message.transforms])
        poses = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(frames), 7)
    times = np.asarray(sorted(t for t, _ in tf_messages), dtype=np.int64)
    scene = []
    if scene_messages:
        from google.protobuf.json_format import MessageToDict

        scene_channel = next(c for c in channels.values() if c.topic == TOPIC_SCENE)
        schema = schemas.get(scene_channel.schema_id)
        if schema is None or schema.encoding != "protobuf" or schema.name != "foxglove.SceneUpdate":
            raise FalldataError(f"{path}: {TOPIC_SCENE} is not foxglove.SceneUpdate in Protobuf")
        scene_class = _protobuf_class(schema)
        for t, data in sorted(scene_messages, key=lambda item: item[0]):
            try:
                message = scene_class.FromString(data)
            except Exception:
                raise FalldataError(f"{path}: a {TOPIC_SCENE} message does not decode") from None
            scene.append((t, MessageToDict(message, preserving_proto_field_name=True,
                                           always_print_fields_with_no_presence=True)))
    result = {
        "path": path,
        "topics": counts,
        "schemas": topic_schemas,
        "metadata": metadata,
        "episode": episode,
        "frames": frames,
        "parents": parents,
        "tf_times_ns": times,
        "tf_times_s": times / 1e9,
        "tf_poses": poses,
        "world_poses": compose_world_poses(poses, frames, parents) if frames else poses.copy(),
        "events": decoded.get(TOPIC_EVENTS, []),
        "scene": scene,
    }
    if json_topics:
        result["messages"] = decoded
    return result
