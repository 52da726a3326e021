"""Cursor-on-Target (CoT): the drones of a ``Track`` (or of a live flight) as TAK events, streamed
to a TAK server with pytak.

One CoT event per drone per tick: ``a-f-A-M-F-Q`` (friendly, air, military, fixed... the
MIL-STD-2525 UAV branch TAK clients draw as a drone) for blue, ``a-h-A-M-F-Q`` for red; ``how``
``m-g`` (machine, GPS-like: the positions are measured, not typed in); ``time``/``start`` the
moment it is sent and ``stale`` a few seconds later, so a drone that stops reporting fades out on
the map; ``point`` WGS-84 lat/lon/height above the ellipsoid with ``ce``/``le`` errors;
``detail`` with ``track`` (course deg true, speed m/s over ground), ``contact`` callsign and,
on the tick something happened to that drone (or to the episode), ``remarks`` with the events.
The uid is stable per drone and episode, so a TAK client moves one icon rather than adding one.

The transport is pytak's: ``protocol_factory`` opens the ``COT_URL`` (``tcp://``, ``udp://``,
``tls://`` with ``PYTAK_TLS_*`` settings from the environment), a ``TXWorker`` writes what is put
on the ``CLITool``'s queue. It runs on an asyncio loop of its own thread so the synchronous
callers (the replay's pacing loop, the MAVLink adapter's tick loop) just ``send``.
"""

from __future__ import annotations

import asyncio
import configparser
import dataclasses
import datetime as dt
import logging
import math
import os
import re
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..errors import UserError

if TYPE_CHECKING:
    from .track import Track

COT_TYPES = {"blue": "a-f-A-M-F-Q", "red": "a-h-A-M-F-Q"}
STREAMER_TYPE = "a-f-G-U-C"  # the streaming client itself, as TAK clients announce themselves
DEFAULT_STALE_S = 10.0  # wall seconds a position stays current on a TAK map
POSITION_ERROR_M = 1.0  # ce and le: simulated or GNSS-fused positions, about a metre
SCHEMES = ("tcp", "udp", "tls", "ssl")
URL_FIX = "give the TAK server as tcp://HOST:PORT, udp://HOST:PORT or tls://HOST:PORT (FreeTAKServer's CoT port is 8087)"


def iso_z(when: dt.datetime) -> str:
    """ISO-8601 UTC with a Z, the form CoT's time attributes take."""
    return when.astimezone(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def slug(text: str) -> str:
    """Text made safe for a CoT uid (letters, digits, dots and dashes)."""
    return re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-") or "x"


def course_speed(vel_ned: np.ndarray) -> tuple[float, float]:
    """Course over ground (degrees true, 0..360) and ground speed (m/s) of an NED velocity."""
    vn, ve = float(vel_ned[0]), float(vel_ned[1])
    return math.degrees(math.atan2(ve, vn)) % 360.0, math.hypot(vn, ve)


def drone_event(*, uid: str, team: str, callsign: str, lat: float, lon: float, hae: float, vel_ned: np.ndarray,
                when: dt.datetime, stale_s: float = DEFAULT_STALE_S, remarks: Sequence[str] = ()) -> bytes:
    """One CoT event (serialised XML) for one drone at one moment."""
    import pytak

    if team not in COT_TYPES:
        raise ValueError(f"team {team!r} is not one of {sorted(COT_TYPES)}")
    course, speed = course_speed(vel_ned)
    track = ET.Element("track", course=f"{course:.1f}", speed=f"{speed:.2f}")
    # No flow tags: they stamp pytak's own clock into the detail, and the event already says when.
    detail = pytak.cot_detail(track, flow_tag=False)
    if remarks:
        pytak.add_remarks(detail, remarks, separator="; ")
    point = pytak.cot_point(lat=lat, lon=lon, hae=f"{hae:.2f}", ce=POSITION_ERROR_M, le=POSITION_ERROR_M, precision=7)
    event = pytak.cot_event(uid=uid, cot_type=COT_TYPES[team], how="m-g", point=point, detail=detail, callsign=callsign)
    # pytak stamps the wall clock of the call; the caller's clock is the one that paces the stream.
    event.set("time", iso_z(when))
    event.set("start", iso_z(when))
    event.set("stale", iso_z(when + dt.timedelta(seconds=stale_s)))
    return pytak.serialize_cot(event)


def streamer_event(uid: str, callsign: str, lat: float, lon: float, when: dt.datetime, stale_s: float = 60.0) -> bytes:
    """The stream's first event: the client announcing itself. FreeTAKServer takes a client's
    first event as its identity and does not pass it on, so it must not be a drone's."""
    import pytak

    detail = pytak.cot_detail(ET.Element("takv", platform="defoneos-mava", version="1"), flow_tag=False)
    point = pytak.cot_point(lat=lat, lon=lon, hae=pytak.DEFAULT_COT_VAL, precision=7)
    event = pytak.cot_event(uid=uid, cot_type=STREAMER_TYPE, how="h-e", point=point, detail=detail, callsign=callsign)
    event.set("time", iso_z(when))
    event.set("start", iso_z(when))
    event.set("stale", iso_z(when + dt.timedelta(seconds=stale_s)))
    return pytak.serialize_cot(event)


# -- a Track as events ----------------------------------------------------------------------------


def track_uids(track: Track, tag: str) -> tuple[str, ...]:
    """One uid per drone, the same for every tick of this episode: ``defoneos-mava.<tag>.<name>``."""
    return tuple(f"defoneos-mava.{slug(tag)}.{slug(name)}" for name in track.names)


def reported(track: Track) -> np.ndarray:
    """(T, D) bool: which drone is sent at which tick. A drone is sent while it flies and once
    more on the tick it stops (a crash), so its last position and what happened reach the map."""
    flying = np.asarray(track.flying, bool)
    stopped = np.zeros_like(flying)
    stopped[1:] = flying[:-1] & ~flying[1:]
    return flying | stopped


def sent_ticks(track: Track, every: int = 1) -> list[int]:
    """The ticks a stream sends: every ``every``-th from the first, the last, and any tick on
    which a drone stops flying (so a crash is never skipped over)."""
    flying = np.asarray(track.flying, bool)
    stops = np.zeros(track.ticks, bool)
    stops[1:] = (flying[:-1] & ~flying[1:]).any(-1)
    keep = (np.arange(track.ticks) % every == 0) | stops
    keep[-1] = True
    return [int(i) for i in np.nonzero(keep)[0]]


def tick_remarks(track: Track, tick: int, since: int | None = None) -> list[list[str]]:
    """Per drone, the texts of the events that begin in (t[since], t[tick]] (``since`` defaults
    to the tick before; none: from the start); an episode-wide event (drone -1) goes to every drone."""
    since = tick - 1 if since is None else since
    lo = track.t[since] if since >= 0 else -math.inf
    hi = track.t[tick]
    out: list[list[str]] = [[] for _ in range(track.drones)]
    for e in track.events:
        if lo < e.t <= hi:
            for d in (range(track.drones) if e.drone < 0 else (e.drone,)):
                out[d].append(e.text)
    return out


def tick_events(track: Track, tick: int, uids: Sequence[str], when: dt.datetime, geodetic: np.ndarray,
                stale_s: float = DEFAULT_STALE_S, since: int | None = None) -> list[bytes]:
    """The events of one tick, one per reported drone (``geodetic``: ``track.geodetic()``;
    ``since``: the tick sent before this one, whose later events this one's remarks carry)."""
    sent = reported(track)[tick]
    remarks = tick_remarks(track, tick, since)
    return [
        drone_event(uid=uids[d], team=track.team[d], callsign=track.names[d], lat=float(geodetic[tick, d, 0]),
                    lon=float(geodetic[tick, d, 1]), hae=float(geodetic[tick, d, 2]), vel_ned=track.vel[tick, d],
                    when=when, stale_s=stale_s, remarks=remarks[d])
        for d in range(track.drones) if sent[d]
    ]


def schedule(track: Track, rate: float, every: int = 1) -> Iterator[tuple[float, int, int]]:
    """(wall seconds after the start, tick, the tick sent before it or -1) for a replay at
    ``rate`` times real time sending ``sent_ticks(track, every)``."""
    t0 = float(track.t[0])
    before = -1
    for i in sent_ticks(track, every):
        yield (float(track.t[i]) - t0) / rate, i, before
        before = i


# -- the transport -------------------------------------------------------------------------------


def check_url(url: str) -> str:
    scheme, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or scheme.lower().replace("+wo", "") not in SCHEMES or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"{url!r} is not a TAK server address", field="--tak", fix=URL_FIX)
    return url


def write_only(url: str) -> str:
    """The URL with pytak's ``+wo`` modifier: we only send. For UDP it keeps pytak from also
    binding a receiving socket on the server's port (taken, if the server runs on this host)."""
    scheme, _, rest = url.partition("://")
    return url if "+wo" in scheme.lower() else f"{scheme}+wo://{rest}"


class _EndOfStream(Exception):
    """Raised inside the loop to end pytak's CLITool run once everything queued is written."""


def _drain_worker_class():
    import pytak

    class DrainRX(pytak.DiscardRXWorker):
        """Reads and drops what the server sends (a TAK server talks back: welcome, other
        clients' positions); the end of the stream from the server is a lost connection."""

        async def run_once(self) -> None:
            await self.readcot()
            if getattr(self.reader, "at_eof", lambda: False)():
                raise ConnectionError("the TAK server closed the connection")

    return DrainRX


class CotStream:
    """A connection to a TAK server that ``send``s CoT events from any thread.

    ``open`` connects (a refused or unreachable server is a ``UserError`` before anything is
    sent); ``close`` waits until every queued event is written, then disconnects. UDP has no
    connection, so an unreachable UDP server cannot be told from a silent one.
    """

    def __init__(self, url: str, *, connect_timeout_s: float = 5.0, max_queue: int = 100_000) -> None:
        self.url = check_url(url)
        self.connect_timeout_s = connect_timeout_s
        self.max_queue = max_queue
        self.sent = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._queue: asyncio.Queue | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._done: asyncio.Event | None = None
        self._writer = None

    def _config(self) -> configparser.SectionProxy:
        parser = configparser.ConfigParser(interpolation=None)
        parser.optionxform = str  # pytak's keys are upper case
        settings = {k: v for k, v in os.environ.items() if k.startswith("PYTAK_TLS_")}
        settings.update(COT_URL=write_only(self.url), PYTAK_NO_HELLO="1", MAX_OUT_QUEUE=str(self.max_queue), TAK_PROTO="0")
        parser["defoneos-mava"] = settings
        return parser["defoneos-mava"]

    def open(self) -> CotStream:
        self._thread = threading.Thread(target=self._run, name="cot-stream", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.connect_timeout_s + 5.0) or self._error is not None:
            self._thread.join(timeout=1.0)
            raise self._user_error(self._error or TimeoutError())
        return self

    def _user_error(self, err: BaseException) -> UserError:
        if isinstance(err, UserError):
            return err
        why = {ConnectionRefusedError: "connection refused (is the TAK server running, and is this its CoT port?)",
               TimeoutError: f"no answer within {self.connect_timeout_s:g} s"}.get(type(err))
        if why is None:
            why = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        return UserError(f"cannot stream CoT to TAK server {self.url}: {why}", field="--tak",
                         fix="start the TAK server (docs/views.md shows FreeTAKServer on loopback) or fix the address")

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except _EndOfStream:
            pass
        except BaseException as err:  # reported to the caller's thread
            self._error = err
        finally:
            self._ready.set()

    async def _main(self) -> None:
        import pytak

        # pytak's workers log each start at INFO on their own stderr handler: noise in a CLI.
        logging.getLogger("pytak.classes").setLevel(logging.WARNING)
        config = self._config()
        self._loop = asyncio.get_running_loop()
        tool = pytak.CLITool(config)
        self._queue = tool.tx_queue
        self._done = asyncio.Event()
        try:
            reader, writer = await asyncio.wait_for(pytak.protocol_factory(config), self.connect_timeout_s)
        except asyncio.TimeoutError:
            raise TimeoutError() from None
        self._writer = writer
        tool.add_task(pytak.TXWorker(tool.tx_queue, config, writer))
        if reader is not None and hasattr(reader, "readuntil"):
            tool.add_task(_drain_worker_class()(tool.rx_queue, config, reader))
        finisher = _Finisher(self)
        tool.add_task(finisher)
        self._ready.set()
        try:
            await tool.run()
        finally:
            if hasattr(writer, "close"):
                writer.close()
            if hasattr(writer, "wait_closed"):
                try:
                    await asyncio.wait_for(writer.wait_closed(), 5.0)
                except (OSError, asyncio.TimeoutError):
                    pass

    def send(self, events: Sequence[bytes]) -> None:
        """Queue events to be written in order; raises a ``UserError`` once the connection is lost."""
        try:
            if self._error is None and self._loop is not None and self._thread.is_alive():
                for data in events:
                    self._loop.call_soon_threadsafe(self._queue.put_nowait, data)
                self.sent += len(events)
                return
        except RuntimeError:  # the loop closed under us: the connection ended; its error says why
            self._thread.join(timeout=5.0)
        if self._error is not None:
            raise self._user_error(self._error)
        raise UserError(f"the CoT stream to {self.url} is not open", field="--tak")

    def close(self) -> None:
        """Write everything queued, then disconnect; raise if the connection was lost."""
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._done.set)
            self._thread.join(timeout=30.0)
        if self._error is not None:
            raise self._user_error(self._error)


class _Finisher:
    """A CLITool task that ends the run once ``close`` was asked for and the queue is empty and
    written: it raises ``_EndOfStream``, which CLITool.run turns into cancelling the others."""

    def __init__(self, stream: CotStream) -> None:
        self.stream = stream

    async def run(self) -> None:
        s = self.stream
        await s._done.wait()
        while not s._queue.empty():
            await asyncio.sleep(0.01)
        await asyncio.sleep(0)  # the TX worker writes the last item it took
        if hasattr(s._writer, "drain"):
            await s._writer.drain()
        raise _EndOfStream()

    async def close(self) -> None:
        return


# -- replaying a Track ---------------------------------------------------------------------------


def stream_track(track: Track, stream: CotStream, *, tag: str, rate: float = 1.0, every: int = 1, stale_s: float = DEFAULT_STALE_S,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 now: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.timezone.utc)) -> int:
    """Send a whole Track at ``rate`` times real time (each tick when its time comes; with
    ``every`` > 1 only every that many ticks, see ``sent_ticks``); return the number of drone
    events sent. The streamer announces itself first."""
    if not rate > 0:
        raise UserError(f"must be positive, not {rate:g}", field="--tak-rate")
    if every < 1:
        raise UserError(f"must be at least 1, not {every}", field="--tak-every")
    geodetic = track.geodetic()
    uids = track_uids(track, tag)
    lat0, lon0, _ = track.origin
    stream.send([streamer_event(f"defoneos-mava.{slug(tag)}.streamer", f"defoneos-mava {track.title}", lat0, lon0, now())])
    start = clock()
    count = 0
    for offset, tick, before in schedule(track, rate, every):
        wait = start + offset - clock()
        if wait > 0:
            sleep(wait)
        events = tick_events(track, tick, uids, now(), geodetic, stale_s, since=before)
        stream.send(events)
        count += len(events)
    return count


# -- a live flight --------------------------------------------------------------------------------


class LiveTicks:
    """The MAVLink adapter's per-tick observer (``fly(..., on_tick=)``): each tick's telemetry,
    converted to geodetic about the flight's origin, goes out as one event per vehicle.

    A view must not bring vehicles down: once the TAK connection is lost mid-flight, this says
    so once on stderr and stops streaming, and the flight goes on (``lost`` holds the error)."""

    def __init__(self, stream: CotStream, *, tag: str, names: Sequence[str], team: Sequence[str],
                 stale_s: float = DEFAULT_STALE_S, now: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.timezone.utc)) -> None:
        self.stream = stream
        self.names = tuple(names)
        self.team = tuple(team)
        self.uids = tuple(f"defoneos-mava.{slug(tag)}.{slug(n)}" for n in names)
        self.stale_s = stale_s
        self.now = now
        self.announced = False
        self.ticks = 0
        self.lost: UserError | None = None

    def __call__(self, vehicle_time_s: float, origin, drones) -> None:
        if self.lost is not None:
            return
        try:
            self._send(origin, drones)
        except UserError as err:
            self.lost = err
            print(f"warning: {err} The flight goes on without the TAK view.", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Flush and disconnect; a loss already reported is not reported again."""
        try:
            self.stream.close()
        except UserError as err:
            if self.lost is None:
                self.lost = err
                print(f"warning: {err}", file=sys.stderr, flush=True)

    def _send(self, origin, drones) -> None:
        from ..sim import geo

        when = self.now()
        if not self.announced:
            self.stream.send([streamer_event(f"{self.uids[0].rsplit('.', 1)[0]}.streamer", "defoneos-mava fly", origin.lat, origin.lon, when)])
            self.announced = True
        pos = np.asarray(drones.pos, np.float64)
        lat, lon, alt = geo.ned_to_geodetic(pos[:, 0], pos[:, 1], pos[:, 2], origin.lat, origin.lon, origin.alt)
        self.stream.send([
            drone_event(uid=self.uids[i], team=self.team[i], callsign=self.names[i], lat=float(lat[i]), lon=float(lon[i]),
                        hae=float(alt[i]), vel_ned=np.asarray(drones.vel[i]), when=when, stale_s=self.stale_s)
            for i in range(len(self.names))
        ])
        self.ticks += 1
