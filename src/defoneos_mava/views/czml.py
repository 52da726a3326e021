"""An episode as CZML, the time-dynamic scene format CesiumJS plays (``viewer/`` is an offline
page that loads one).

``track_to_czml(track)`` builds the document with ``czml3``, whose pydantic models check every
packet as it is made, so a malformed document fails here rather than in the browser:

- the document packet: the episode's clock (its interval, a loop, the playback multiplier);
- one packet per drone that takes part in the episode: its position sampled at every tick
  (``cartographicDegrees``, seconds since the episode's epoch), a trail, a point and a label in
  its team's colour, available from its first to its last tick in flight, so a crashed drone
  disappears where it crashed;
- one packet per event (captures, crashes, the episode's end): a marker and a label at the
  drone (or the team's centre) for a few seconds around the event, its text as the description;
- one packet per zone: the geofence as a polygon extruded up to the ceiling, no-fly and
  civilian circles as extruded ellipses, each kind in its own colour.

Heights are WGS-84 ellipsoid heights (what ``Track.geodetic`` gives); the viewer uses the bare
ellipsoid as its ground, so the NED origin's altitude is where the ground is drawn.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import html
from pathlib import Path

import numpy as np
from czml3 import CZML_VERSION, Document, Packet
from czml3.enums import ClockRanges, ClockSteps, HorizontalOrigins, InterpolationAlgorithms, LabelStyles, VerticalOrigins
from czml3.properties import (
    Clock,
    Color,
    Ellipse,
    Label,
    Material,
    Path as Trail,  # czml3's path graphic, not a file path
    Point,
    Polygon,
    PolylineMaterial,
    Position,
    PositionList,
    SolidColorMaterial,
)
from czml3.types import Cartesian2Value, TimeInterval

from ..errors import UserError
from ..fileio import atomic_write, unwritable_file_reason
from .track import Event, Track, Zone

# A track has no wall-clock time (a simulated episode begins at t = 0), so the scene is pinned
# to a fixed instant: the same track always gives the same document. Callers that know when an
# episode flew (a live flight) pass their own.
DEFAULT_EPOCH = dt.datetime(2026, 1, 1, 12, 0, 0, tzinfo=dt.timezone.utc)

# RGBA 0-255. Teams in the usual operator convention; zones in colours no team uses.
TEAM_RGBA = {"blue": (30, 144, 255, 255), "red": (230, 40, 40, 255)}
ZONE_RGBA = {"geofence": (255, 215, 0, 50), "no_fly": (255, 120, 0, 70), "civilian": (190, 60, 255, 70)}
ZONE_OUTLINE_RGBA = {"geofence": (255, 215, 0, 255), "no_fly": (255, 120, 0, 255), "civilian": (190, 60, 255, 255)}
EVENT_RGBA = {"crash": (255, 255, 255, 255), "success": (0, 230, 118, 255), "failure": (255, 82, 82, 255), "time_limit": (200, 200, 200, 255)}
EVENT_DEFAULT_RGBA = (255, 235, 59, 255)  # registry event terms: captures, bonuses, violations

EVENT_BEFORE_S = 1.0  # an event marker shows this long before its time ...
EVENT_AFTER_S = 4.0  # ... and this long after, clipped to the episode
TRAIL_S = 20.0  # the trail behind each drone
# Zones with no ceiling of their own or of the airspace are drawn up to the highest drone and
# this much more, so they are visible walls rather than flat discs.
OPEN_ZONE_MARGIN_M = 20.0
NO_DEPTH_TEST_M = 5.0e6


@dataclasses.dataclass(frozen=True)
class CzmlOptions:
    epoch: dt.datetime = DEFAULT_EPOCH
    multiplier: float = 1.0  # playback speed, simulated seconds per wall second
    trail_s: float = TRAIL_S


def track_to_czml(track: Track, options: CzmlOptions = CzmlOptions()) -> str:
    """The CZML document (JSON text) of one episode."""
    return build_document(track, options).dumps()


def build_document(track: Track, options: CzmlOptions = CzmlOptions()) -> Document:
    if track.ticks < 1:
        raise ValueError("a track with no ticks has nothing to draw")
    epoch = options.epoch.astimezone(dt.timezone.utc)
    geo = track.geodetic()  # (T, D, 3) lat, lon, alt
    packets = [_document_packet(track, epoch, options.multiplier)]
    packets += [_drone_packet(track, geo, d, epoch, options.trail_s) for d in range(track.drones) if track.flying[:, d].any()]
    packets += [_event_packet(track, geo, i, event, epoch) for i, event in enumerate(track.events)]
    top = _zone_top_m(track, geo)
    packets += [_zone_packet(track, i, zone, top) for i, zone in enumerate(track.zones)]
    return Document(packets=packets)


def _iso(epoch: dt.datetime, seconds: float) -> dt.datetime:
    return epoch + dt.timedelta(seconds=float(seconds))


def _interval(epoch: dt.datetime, start_s: float, end_s: float) -> TimeInterval:
    return TimeInterval(start=_iso(epoch, start_s), end=_iso(epoch, end_s))


def _color(rgba: tuple[int, int, int, int]) -> Color:
    return Color(rgba=list(rgba))


def _document_packet(track: Track, epoch: dt.datetime, multiplier: float) -> Packet:
    where = "no geodetic anchor: drawn about lat 0, lon 0" if track.origin_is_default else f"origin lat {track.origin[0]:.6f}, lon {track.origin[1]:.6f}, alt {track.origin[2]:.1f} m"
    return Packet(
        id="document", name=track.title, version=CZML_VERSION,
        description=html.escape(f"{track.title}: {track.drones} drones, {track.ticks} ticks, {where}"),
        clock=Clock(interval=_interval(epoch, track.t[0], track.t[-1]), currentTime=_iso(epoch, track.t[0]), multiplier=multiplier,
                    range=ClockRanges.LOOP_STOP, step=ClockSteps.SYSTEM_CLOCK_MULTIPLIER),
    )


def drone_id(track: Track, d: int) -> str:
    return f"drone/{track.names[d]}"


def _drone_packet(track: Track, geo: np.ndarray, d: int, epoch: dt.datetime, trail_s: float) -> Packet:
    flying = np.nonzero(track.flying[:, d])[0]
    first, last = int(flying[0]), int(flying[-1])
    lat, lon, alt = geo[:, d, 0], geo[:, d, 1], geo[:, d, 2]
    # [t, lon, lat, h, t, lon, lat, h, ...]: CZML's order is longitude first.
    # Rounded to about a millimetre (1e-8 degrees) and a millisecond: the file stays small and
    # the numbers stay far finer than anything the scene can show.
    samples = np.stack([np.round(track.t - track.t[0], 3), np.round(lon, 8), np.round(lat, 8), np.round(alt, 3)], axis=-1).reshape(-1)
    rgba = TEAM_RGBA.get(track.team[d], (255, 255, 255, 255))
    ended = "crashed" if last < track.ticks - 1 else "in flight at the end"
    description = (f"<b>{html.escape(track.names[d])}</b> ({html.escape(track.team[d])} team)<br>"
                   f"flying {track.t[first]:.2f} s to {track.t[last]:.2f} s ({ended})<br>"
                   f"battery {100 * float(track.soc[first, d]):.1f} % to {100 * float(track.soc[last, d]):.1f} %")
    return Packet(
        id=drone_id(track, d), name=track.names[d], description=description,
        availability=_interval(epoch, track.t[first], track.t[last]),
        position=Position(epoch=_iso(epoch, track.t[0]), cartographicDegrees=samples.tolist(), interpolationAlgorithm=InterpolationAlgorithms.LINEAR),
        # Markers are never hidden by the ground or a zone's walls within NO_DEPTH_TEST_M of the
        # camera (JSON has no Infinity, which Cesium's own default would need).
        point=Point(pixelSize=10, color=_color(rgba), outlineColor=_color((255, 255, 255, 255)), outlineWidth=1.5, disableDepthTestDistance=NO_DEPTH_TEST_M),
        label=Label(text=track.names[d], font="12px sans-serif", fillColor=_color(rgba), outlineColor=_color((0, 0, 0, 255)), outlineWidth=2,
                    style=LabelStyles.FILL_AND_OUTLINE, pixelOffset=Cartesian2Value(values=[10, -10]), horizontalOrigin=HorizontalOrigins.LEFT, verticalOrigin=VerticalOrigins.BOTTOM),
        path=Trail(leadTime=0, trailTime=trail_s, width=2, resolution=1, material=PolylineMaterial(solidColor=SolidColorMaterial(color=_color(rgba)))),
    )


def _tick_at(track: Track, t: float) -> int:
    return int(np.clip(np.searchsorted(track.t, t - 1e-9), 0, track.ticks - 1))


def _event_where(track: Track, geo: np.ndarray, event: Event) -> tuple[float, float, float]:
    """Lat, lon, alt of an event: its drone's position at the tick, or for a team or episode
    event the centre of the drones in flight then."""
    k = _tick_at(track, event.t)
    if 0 <= event.drone < track.drones:
        return tuple(float(x) for x in geo[k, event.drone])
    flying = track.flying[k]
    pts = geo[k, flying] if flying.any() else geo[k]
    return tuple(float(x) for x in pts.mean(axis=0))


def _event_packet(track: Track, geo: np.ndarray, i: int, event: Event, epoch: dt.datetime) -> Packet:
    lat, lon, alt = _event_where(track, geo, event)
    start, end = float(track.t[0]), float(track.t[-1])
    shown = (max(start, event.t - EVENT_BEFORE_S), min(end, event.t + EVENT_AFTER_S))
    rgba = EVENT_RGBA.get(event.kind, EVENT_DEFAULT_RGBA)
    who = track.names[event.drone] if 0 <= event.drone < track.drones else "episode"
    return Packet(
        id=f"event/{i:04d}/{event.kind}", name=f"{event.kind} ({who}, t={event.t:.2f} s)",
        description=html.escape(event.text), availability=_interval(epoch, *shown),
        position=Position(cartographicDegrees=[lon, lat, alt]),
        point=Point(pixelSize=14, color=_color(rgba[:3] + (160,)), outlineColor=_color(rgba), outlineWidth=2),
        label=Label(text=event.text, font="13px sans-serif", fillColor=_color(rgba), outlineColor=_color((0, 0, 0, 255)), outlineWidth=2,
                    style=LabelStyles.FILL_AND_OUTLINE, pixelOffset=Cartesian2Value(values=[0, -18]), verticalOrigin=VerticalOrigins.BOTTOM),
    )


def _zone_top_m(track: Track, geo: np.ndarray) -> float:
    """Height above the origin that open zones (no ceiling) reach."""
    if track.ceiling_m is not None:
        return float(track.ceiling_m)
    return max(float(np.max(geo[..., 2])) - track.origin[2], 0.0) + OPEN_ZONE_MARGIN_M


def _ne_to_lonlat(track: Track, north: np.ndarray, east: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from ..sim import geo

    lat0, lon0, alt0 = track.origin
    lat, lon, _ = geo.ned_to_geodetic(np.asarray(north, np.float64), np.asarray(east, np.float64), np.zeros_like(north, np.float64), lat0, lon0, alt0)
    return np.atleast_1d(lon), np.atleast_1d(lat)


def _zone_packet(track: Track, i: int, zone: Zone, open_top_m: float) -> Packet:
    ground = float(track.origin[2])
    top = ground + (zone.ceiling_m if zone.ceiling_m is not None else open_top_m)
    fill, line = _color(ZONE_RGBA[zone.kind]), _color(ZONE_OUTLINE_RGBA[zone.kind])
    label = {"geofence": "geofence", "no_fly": "no-fly zone", "civilian": "civilian zone"}[zone.kind]
    common = dict(id=f"zone/{i:02d}/{zone.kind}", name=label)
    if zone.polygon_ne is not None:
        ne = np.asarray(zone.polygon_ne, np.float64)
        lon, lat = _ne_to_lonlat(track, ne[:, 0], ne[:, 1])
        ring = np.stack([lon, lat, np.full_like(lon, ground)], -1).reshape(-1).tolist()
        # The fence is drawn as its edges only: a filled box would tint every drone inside it.
        return Packet(**common, description=html.escape(f"{label}: {len(ne)} vertices, {ground:.0f} m to {top:.0f} m"),
                      polygon=Polygon(positions=PositionList(cartographicDegrees=ring), height=ground, extrudedHeight=top, fill=False,
                                      material=Material(solidColor=SolidColorMaterial(color=fill)), outline=True, outlineColor=line, outlineWidth=2))
    if zone.circle_ner is None:
        raise ValueError(f"zone {i} ({zone.kind}) has neither a polygon nor a circle")
    n, e, r = zone.circle_ner
    lon, lat = _ne_to_lonlat(track, np.array([n]), np.array([e]))
    return Packet(**common, description=html.escape(f"{label}: radius {r:.0f} m, {ground:.0f} m to {top:.0f} m"),
                  position=Position(cartographicDegrees=[float(lon[0]), float(lat[0]), ground]),
                  ellipse=Ellipse(semiMajorAxis=float(r), semiMinorAxis=float(r), height=ground, extrudedHeight=top,
                                  material=Material(solidColor=SolidColorMaterial(color=fill)), outline=True, outlineColor=line, outlineWidth=2))


def check_output_file(path: Path, what: str = "CZML output") -> Path:
    """Refuse, before any work is done, a path that cannot take a new file (a folder, or a
    folder that cannot be created or written)."""
    path = Path(path)
    reason = unwritable_file_reason(path)
    if reason:
        raise UserError(f"{what}: {reason}", file=path, fix="name a file in a folder you can write to, e.g. episode.czml")
    return path


def write_czml(path: Path, track: Track, options: CzmlOptions = CzmlOptions()) -> str:
    """Write the track's CZML to ``path`` atomically (all of it or nothing); return the text."""
    path = check_output_file(path)
    text = track_to_czml(track, options)
    try:
        atomic_write(path, text.encode("utf-8"))
    except OSError as err:
        raise UserError(f"could not write the CZML: {err.strerror or err}", file=path) from err
    return text
