"""A Track as an MCAP file in Foxglove's well-known schemas (protobuf encoding), ready for
Foxglove's Map, 3D, Log and Plot panels.

Channels (one message per tick unless said otherwise):

- ``/drones/<name>/fix``  ``foxglove.LocationFix``: WGS-84 latitude, longitude, altitude
  (``Track.geodetic()``), heading, ENU velocity, team colour; battery and flying state as
  metadata. A drone that never flies in the episode gets no channel.
- ``/tf``  ``foxglove.FrameTransforms``: ``enu`` -> ``ned`` (the episode's local frame,
  a fixed rotation) and ``ned`` -> ``<name>`` (each drone's FRD body frame: position and
  attitude), so Foxglove's 3D panel can follow any drone.
- ``/scene``  ``foxglove.SceneUpdate``: every drone as a body-locked box with a heading arrow
  and a label, its recent trail, and the zones (geofence and NOTAM ceiling as line loops,
  no-fly and civilian circles as cylinders).
- ``/events``  ``foxglove.Log``: the Track's events (one message per event).

The schemas are the official ones (``foxglove-schemas-protobuf``), carried in the file as
FileDescriptorSets, so any MCAP reader can decode them without this package.

Time: message ``log_time``/``publish_time`` and every message's ``timestamp`` are
``epoch_ns + t`` on the episode's own clock. A simulated episode has no wall time, so it hangs
from ``SIM_EPOCH_NS`` (2000-01-01T00:00:00Z): the same episode always gives the same bytes. A
live flight passes the wall time its episode began.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from ..fileio import atomic_write
from .track import Event, Track

SIM_EPOCH_NS = 946_684_800 * 10**9  # 2000-01-01T00:00:00Z: the clock simulated episodes hang from
WORLD_FRAME = "enu"  # Foxglove's 3D panel is z-up; the episode's NED frame hangs below it
LOCAL_FRAME = "ned"
TRAIL_S = 10.0  # how much of each drone's path /scene draws behind it
TRAIL_POINTS = 40
DEFAULT_ZONE_HEIGHT_M = 120.0  # cylinders' height when the airspace has no ceiling

TEAM_RGBA = {"blue": (0.15, 0.45, 1.0, 1.0), "red": (1.0, 0.2, 0.2, 1.0)}
DOWN_RGBA = (0.5, 0.5, 0.5, 1.0)  # a drone that crashed or left the episode
ZONE_RGBA = {"geofence": (1.0, 0.85, 0.1, 1.0), "no_fly": (1.0, 0.1, 0.1, 0.25), "civilian": (1.0, 0.55, 0.0, 0.25), "ceiling": (0.6, 0.3, 1.0, 1.0)}
EVENT_LEVEL = {"crash": Log.WARNING, "failure": Log.WARNING, "success": Log.INFO, "time_limit": Log.INFO}

# ENU -> NED: the NED axes in ENU are (north = y, east = x, down = -z), a half turn about (1, 1, 0).
_ENU_TO_NED = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)


def drone_topic(name: str) -> str:
    return f"/drones/{name}/fix"


def track_mcap(track: Track, *, epoch_ns: int = SIM_EPOCH_NS) -> bytes:
    """The whole MCAP file of ``track``, as bytes (deterministic for a given track and epoch)."""
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.add_metadata("episode", {
        "title": track.title, "origin_lat_deg": repr(track.origin[0]), "origin_lon_deg": repr(track.origin[1]), "origin_alt_m": repr(track.origin[2]),
        "origin_is_default": str(track.origin_is_default).lower(), "epoch_ns": str(epoch_ns), "ticks": str(track.ticks),
        "local_frame": "NED metres from the origin; body frames FRD",
    })
    geo = track.geodetic()
    shown = [d for d in range(track.drones) if track.flying[:, d].any()]
    zones = _zone_entities(track)
    # Message by message in time order, so a reader streaming the file sees the episode unfold.
    events = sorted(track.events, key=lambda e: e.t)
    next_event = 0
    for i in range(track.ticks):
        t_ns = _ns(epoch_ns, track.t[i])
        while next_event < len(events) and events[next_event].t <= track.t[i]:
            _write(writer, "/events", _log(events[next_event], track, epoch_ns), _ns(epoch_ns, events[next_event].t))
            next_event += 1
        stamp = _stamp(t_ns)
        for d in shown:
            _write(writer, drone_topic(track.names[d]), _fix(track, i, d, geo[i, d], stamp), t_ns)
        _write(writer, "/tf", _transforms(track, i, shown, stamp), t_ns)
        _write(writer, "/scene", SceneUpdate(entities=[*_drone_entities(track, i, shown, stamp), *_with_stamp(zones, stamp)]), t_ns)
    for e in events[next_event:]:  # none in a well-formed track: events happen at ticks
        _write(writer, "/events", _log(e, track, epoch_ns), _ns(epoch_ns, e.t))
    writer.finish()
    return buffer.getvalue()


def write_mcap(track: Track, path: str | Path, *, epoch_ns: int = SIM_EPOCH_NS) -> Path:
    """Write ``track``'s MCAP file atomically (a reader sees no file or all of it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, track_mcap(track, epoch_ns=epoch_ns))
    return path


# -- messages -------------------------------------------------------------------------------------


def _ns(epoch_ns: int, t: float) -> int:
    return int(epoch_ns + round(float(t) * 1e9))


def _stamp(t_ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(t_ns)
    return stamp


def _write(writer: Writer, topic: str, message, t_ns: int) -> None:
    writer.write_message(topic, message, log_time=t_ns, publish_time=t_ns)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _drone_rgba(track: Track, i: int, d: int) -> tuple[float, float, float, float]:
    return TEAM_RGBA.get(track.team[d], DOWN_RGBA) if track.flying[i, d] else DOWN_RGBA


def heading_rad(quat_wxyz: np.ndarray) -> float:
    """Yaw of an FRD -> NED attitude, clockwise from north in [0, 2 pi) (LocationFix's heading)."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)) % (2.0 * math.pi)


def _fix(track: Track, i: int, d: int, lla: np.ndarray, stamp: Timestamp) -> LocationFix:
    vn, ve, vd = (float(v) for v in track.vel[i, d])
    return LocationFix(
        timestamp=stamp, frame_id=track.names[d], latitude=float(lla[0]), longitude=float(lla[1]), altitude=float(lla[2]),
        position_covariance=[0.0] * 9, position_covariance_type=LocationFix.UNKNOWN,  # a simulated or GPS-fused fix, covariance not modelled
        heading=heading_rad(track.quat[i, d]), velocity=Vector3(x=ve, y=vn, z=-vd), color=_color(_drone_rgba(track, i, d)),
        metadata=[KeyValuePair(key="team", value=track.team[d]), KeyValuePair(key="battery_soc", value=f"{float(track.soc[i, d]):.4f}"),
                  KeyValuePair(key="flying", value=str(bool(track.flying[i, d])).lower())],
    )


def _transforms(track: Track, i: int, shown: list[int], stamp: Timestamp) -> FrameTransforms:
    out = [FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=LOCAL_FRAME, translation=Vector3(), rotation=_ENU_TO_NED)]
    for d in shown:
        n, e, down = (float(v) for v in track.pos[i, d])
        w, x, y, z = (float(v) for v in track.quat[i, d])
        out.append(FrameTransform(timestamp=stamp, parent_frame_id=LOCAL_FRAME, child_frame_id=track.names[d],
                                  translation=Vector3(x=n, y=e, z=down), rotation=Quaternion(x=x, y=y, z=z, w=w)))
    return FrameTransforms(transforms=out)


def _drone_entities(track: Track, i: int, shown: list[int], stamp: Timestamp) -> list[SceneEntity]:
    dt = float(track.t[1] - track.t[0]) if track.ticks > 1 else 0.05
    stride = max(1, round(TRAIL_S / dt / TRAIL_POINTS))
    first = max(0, i - round(TRAIL_S / dt))
    entities = []
    for d in shown:
        rgba = _drone_rgba(track, i, d)
        label = f"{track.names[d]} {float(track.soc[i, d]):.0%}" + ("" if track.flying[i, d] else " (down)")
        entities.append(SceneEntity(
            timestamp=stamp, frame_id=track.names[d], id=f"drone/{track.names[d]}", frame_locked=True,
            cubes=[CubePrimitive(pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)), size=Vector3(x=0.6, y=0.6, z=0.15), color=_color(rgba))],
            arrows=[ArrowPrimitive(pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)), shaft_length=0.6, shaft_diameter=0.06, head_length=0.2, head_diameter=0.15, color=_color(rgba))],
            texts=[TextPrimitive(pose=Pose(position=Vector3(z=-0.8), orientation=Quaternion(w=1.0)), billboard=True, font_size=14.0, scale_invariant=True, text=label, color=_color(rgba))],
        ))
        trail = track.pos[first:i + 1:stride, d]
        if i > first and len(trail) and (i - first) % stride:
            trail = np.concatenate([trail, track.pos[i:i + 1, d]])  # the trail ends at the drone
        entities.append(SceneEntity(
            timestamp=stamp, frame_id=LOCAL_FRAME, id=f"trail/{track.names[d]}",
            lines=[LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)), thickness=2.0, scale_invariant=True,
                                 points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in trail], color=_color((*rgba[:3], 0.6)))],
        ))
    return entities


def _zone_entities(track: Track) -> list[SceneEntity]:
    """The zones in the NED frame (timestamps filled per message)."""
    identity = Pose(position=Vector3(), orientation=Quaternion(w=1.0))
    height = track.ceiling_m or DEFAULT_ZONE_HEIGHT_M
    entities = []
    for k, zone in enumerate(track.zones):
        top = zone.ceiling_m or height
        if zone.polygon_ne is not None:
            loop = lambda down: [Point3(x=float(n), y=float(e), z=down) for n, e in zone.polygon_ne]
            lines = [LinePrimitive(type=LinePrimitive.LINE_LOOP, pose=identity, thickness=3.0, scale_invariant=True, points=loop(0.0), color=_color(ZONE_RGBA[zone.kind]))]
            if zone.ceiling_m is not None:
                lines.append(LinePrimitive(type=LinePrimitive.LINE_LOOP, pose=identity, thickness=3.0, scale_invariant=True, points=loop(-zone.ceiling_m), color=_color(ZONE_RGBA["ceiling"])))
            entities.append(SceneEntity(frame_id=LOCAL_FRAME, id=f"zone/{k}/{zone.kind}", lines=lines))
        elif zone.circle_ner is not None:
            n, e, r = zone.circle_ner
            entities.append(SceneEntity(frame_id=LOCAL_FRAME, id=f"zone/{k}/{zone.kind}", cylinders=[CylinderPrimitive(
                pose=Pose(position=Vector3(x=n, y=e, z=-top / 2.0), orientation=Quaternion(w=1.0)), size=Vector3(x=2 * r, y=2 * r, z=top),
                bottom_scale=1.0, top_scale=1.0, color=_color(ZONE_RGBA[zone.kind]))]))
    if track.ceiling_m is not None and not any(z.polygon_ne is not None for z in track.zones):
        # No geofence to draw the ceiling on: a square over the ground the episode used.
        lo, hi = track.pos[..., :2].reshape(-1, 2).min(0) - 20.0, track.pos[..., :2].reshape(-1, 2).max(0) + 20.0
        corners = [(lo[0], lo[1]), (lo[0], hi[1]), (hi[0], hi[1]), (hi[0], lo[1])]
        entities.append(SceneEntity(frame_id=LOCAL_FRAME, id="zone/ceiling", lines=[LinePrimitive(
            type=LinePrimitive.LINE_LOOP, pose=identity, thickness=3.0, scale_invariant=True,
            points=[Point3(x=float(n), y=float(e), z=-track.ceiling_m) for n, e in corners], color=_color(ZONE_RGBA["ceiling"]))]))
    return entities


def _with_stamp(entities: list[SceneEntity], stamp: Timestamp) -> list[SceneEntity]:
    out = []
    for entity in entities:
        copy = SceneEntity()
        copy.CopyFrom(entity)
        copy.timestamp.CopyFrom(stamp)
        out.append(copy)
    return out


def _log(event: Event, track: Track, epoch_ns: int) -> Log:
    who = track.names[event.drone] if 0 <= event.drone < track.drones else "episode"
    return Log(timestamp=_stamp(_ns(epoch_ns, event.t)), level=EVENT_LEVEL.get(event.kind, Log.INFO), message=event.text,
               name=f"{who}/{event.kind}", file=track.title, line=0)


__all__ = ["SIM_EPOCH_NS", "drone_topic", "heading_rad", "track_mcap", "write_mcap"]
