"""Reading a Foxglove MCAP file back the way any reader would: the ``mcap`` reader, messages
decoded with the schema the file carries (not this project's classes), each schema compared
with the official definition (``foxglove-schemas-protobuf``) and each message's required
fields checked."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

OFFICIAL = {cls.DESCRIPTOR.full_name: cls for cls in (LocationFix, FrameTransforms, SceneUpdate, Log)}


def _ns(stamp) -> int:
    return stamp.seconds * 10**9 + stamp.nanos


def _files(data: bytes) -> dict[str, bytes]:
    return {f.name: f.SerializeToString(deterministic=True) for f in FileDescriptorSet.FromString(data).file}


def _check(name: str, msg, log_time: int) -> None:
    if name == "foxglove.LocationFix":
        assert msg.HasField("timestamp") and _ns(msg.timestamp) == log_time and msg.frame_id
        assert -90 <= msg.latitude <= 90 and -180 <= msg.longitude <= 180 and math.isfinite(msg.altitude)
        assert len(msg.position_covariance) == 9 and 0 <= msg.heading < 2 * math.pi
    elif name == "foxglove.FrameTransforms":
        assert msg.transforms
        for tf in msg.transforms:
            assert tf.HasField("timestamp") and _ns(tf.timestamp) == log_time and tf.parent_frame_id and tf.child_frame_id
            assert tf.HasField("translation") and tf.HasField("rotation")
            q = tf.rotation
            assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1.0) < 1e-4
    elif name == "foxglove.SceneUpdate":
        assert msg.entities
        for e in msg.entities:
            assert e.HasField("timestamp") and _ns(e.timestamp) == log_time and e.id and e.frame_id
            assert len(e.cubes) + len(e.lines) + len(e.cylinders) + len(e.arrows) + len(e.texts) > 0
    elif name == "foxglove.Log":
        assert msg.HasField("timestamp") and _ns(msg.timestamp) == log_time
        assert msg.level in (Log.DEBUG, Log.INFO, Log.WARNING, Log.ERROR, Log.FATAL) and msg.message and msg.name
    else:
        raise AssertionError(f"unexpected schema {name}")


def read_foxglove(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time ns, decoded message)], every message validated."""
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema in summary.schemas.values():
            assert schema.encoding == "protobuf" and schema.name in OFFICIAL, schema.name
            # The file carries the official definition (and its dependencies), byte for byte.
            assert _files(schema.data) == _files(build_file_descriptor_set(OFFICIAL[schema.name]).SerializeToString())
        for channel in summary.channels.values():
            assert channel.message_encoding == "protobuf"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert message.log_time == message.publish_time
            assert type(decoded).__name__ == schema.name.split(".")[-1]
            _check(schema.name, decoded, message.log_time)
            out[channel.topic].append((message.log_time, decoded))
    return dict(out)
