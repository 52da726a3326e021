"""TAK Cursor-on-Target: a recorded Track streamed through pytak to a real CoT listener on
loopback (a TCP server in the test), every event parsed with xml.etree and checked against the
Track; the replay command streams a gate episode; the live observer of ``fly``; one clear error
for an unreachable server or a bad address."""

from __future__ import annotations

import datetime as dt
import math
import re
import socket
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import ROOT

from defoneos_mava.errors import UserError
from defoneos_mava.views.cot import CotStream, LiveTicks, course_speed, stream_track, track_uids

ISO_Z = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z$")


class CotListener:
    """A CoT receiver on loopback: accepts TCP clients and keeps every byte with its arrival time."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.chunks: list[tuple[float, bytes]] = []
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    def _serve(self) -> None:
        self.conn, _ = self.server.accept()
        try:
            while data := self.conn.recv(65536):
                self.chunks.append((time.monotonic(), data))
        except OSError:
            pass
        finally:
            self.conn.close()
            self.closed.set()

    def drop(self) -> None:
        """Hang up on the client, as a server that goes away does."""
        self.conn.shutdown(socket.SHUT_RDWR)
        self.server.close()

    def events(self, timeout: float = 10.0) -> list[ET.Element]:
        assert self.closed.wait(timeout), "the client never closed its connection"
        self.server.close()
        data = b"".join(c for _, c in self.chunks).decode("utf-8")
        # A CoT stream is XML documents back to back; each ends with </event>.
        docs = [d + "</event>" for d in data.split("</event>") if d.strip()]
        return [ET.fromstring(re.sub(r"^\s*<\?xml[^>]*\?>", "", d)) for d in docs]


def when(e: ET.Element, name: str) -> dt.datetime:
    value = e.get(name)
    assert ISO_Z.match(value), value
    return dt.datetime.strptime(value, "%Y-%m-%dT%H:%M:%S.%fZ")


@pytest.fixture(scope="module")
def track():
    from defoneos_mava.scenario.build import build_env, load_scenario
    from defoneos_mava.views import record_episode

    loaded = load_scenario(ROOT / "scenarios" / "scn-006-heathrow-swarm.yaml")
    env, params = build_env(loaded)
    o = loaded.scenario.origin
    return record_episode(env, params, lambda s, k: env.task.scripted_policy(s), jax.random.fold_in(jax.random.PRNGKey(0), 3),
                          title="scn-006 episode 3", origin=(o.lat, o.lon, o.alt_m))


def check_stream(track, events: list[ET.Element], tag: str, every: int = 1, remarks_attribute: bool = False) -> None:
    """Every event against the Track: the announcement first, then the drones tick by tick
    (every ``every``-th tick, the last, and each tick a drone stops flying on)."""
    assert events[0].get("type") == "a-f-G-U-C" and events[0].get("uid").endswith(".streamer")
    drones = events[1:]
    uids = track_uids(track, tag)
    assert len(set(uids)) == track.drones
    index = {u: d for d, u in enumerate(uids)}
    geo = track.geodetic()
    flying = np.asarray(track.flying, bool)
    stops = np.zeros_like(flying)
    stops[1:] = flying[:-1] & ~flying[1:]
    last = track.ticks - 1
    sent = [i for i in range(track.ticks) if i % every == 0 or i == last or stops[i].any()]
    # Expected per drone: the sent ticks it flies on, or stops flying on.
    ticks_of = {d: [i for i in sent if flying[i, d] or stops[i, d]] for d in range(track.drones)}
    seen = {u: [] for u in uids}
    last_time = None
    for e in drones:
        assert e.tag == "event" and e.get("version") == "2.0" and e.get("how") == "m-g"
        d = index[e.get("uid")]
        assert e.get("type") == {"blue": "a-f-A-M-F-Q", "red": "a-h-A-M-F-Q"}[track.team[d]]
        t, start, stale = when(e, "time"), when(e, "start"), when(e, "stale")
        assert start == t and stale > t
        assert last_time is None or t >= last_time
        last_time = t
        seen[e.get("uid")].append(e)
        assert e.find("detail/contact").get("callsign") == track.names[d]
    for u, got in seen.items():
        d = index[u]
        assert len(got) == len(ticks_of[d]) > 0, (u, len(got), len(ticks_of[d]))
        for i, e in zip(ticks_of[d], got):
            p = e.find("point")
            assert float(p.get("lat")) == pytest.approx(geo[i, d, 0], abs=1e-7)
            assert float(p.get("lon")) == pytest.approx(geo[i, d, 1], abs=1e-7)
            assert float(p.get("hae")) == pytest.approx(geo[i, d, 2], abs=0.01)
            assert float(p.get("ce")) > 0 and float(p.get("le")) > 0
            tr = e.find("detail/track")
            course, speed = course_speed(track.vel[i, d])
            assert float(tr.get("speed")) == pytest.approx(speed, abs=0.01)
            if speed > 0.1:
                assert abs((float(tr.get("course")) - course + 180) % 360 - 180) < 0.1
    if remarks_attribute:  # FreeTAKServer 2.2.1 passes <remarks>text</remarks> on as <detail remarks="text">
        remarks = " | ".join(e.find("detail").get("remarks") or "" for e in drones)
    else:
        remarks = " | ".join(r.text for r in (e.find("detail/remarks") for e in drones) if r is not None)
    for ev in track.events:
        assert ev.text in remarks, ev


@pytest.mark.parametrize("every", [1, 7])
def test_a_track_streams_to_a_cot_listener_in_scaled_real_time(track, every):
    listener = CotListener()
    rate = 40.0
    stream = CotStream(listener.url).open()
    started = time.monotonic()
    sent = stream_track(track, stream, tag="test.scn-006-e3", rate=rate, every=every)
    stream.close()
    elapsed = time.monotonic() - started
    events = listener.events()
    assert sent == len(events) - 1 == stream.sent - 1
    check_stream(track, events, "test.scn-006-e3", every)
    duration = (track.t[-1] - track.t[0]) / rate
    assert duration * 0.95 <= elapsed < duration + 5.0  # paced, not dumped
    arrivals = [t for t, _ in listener.chunks]
    assert arrivals[-1] - arrivals[0] >= duration * 0.8


def test_unreachable_server_and_bad_addresses_fail_in_one_line(tmp_path):
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens here now
    with pytest.raises(UserError, match=rf"tcp://127.0.0.1:{port}: connection refused"):
        CotStream(f"tcp://127.0.0.1:{port}").open()
    for bad in ("127.0.0.1:8087", "http://x:1", "tcp://host", "tcp://h:99999"):
        with pytest.raises(UserError, match="not a TAK server address"):
            CotStream(bad)
    # As a process: exit 2, one line, no traceback, before any replay work.
    cmd = [sys.executable, "-m", "defoneos_mava.replay", str(tmp_path), "--episode", "0", "--tak", f"tcp://127.0.0.1:{port}"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={"PYTHONPATH": str(ROOT / "src"), "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "connection refused" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_the_replay_command_streams_a_gate_episode(tiny_run, capsys):
    from defoneos_mava.curriculum.replay import replay_track
    from defoneos_mava.replay import main

    listener = CotListener()
    with pytest.raises(SystemExit) as done:
        main([str(tiny_run), "--episode", "2", "--tak", listener.url, "--tak-rate", "50", "--tak-every", "3"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    events = listener.events()
    assert f"sent {len(events) - 1} CoT events" in out
    track = replay_track(tiny_run, 2)
    check_stream(track, events, f"{tiny_run.name}.{track.title}", every=3)


def test_the_live_observer_sends_each_tick_and_survives_a_lost_server(capsys):
    from defoneos_mava.mavlink.mirror import TelemetryDrones
    from defoneos_mava.sim import geo
    from defoneos_mava.sim.geo import GeoOrigin

    listener = CotListener()
    origin = GeoOrigin(51.47, -0.45, 30.0)
    live = LiveTicks(CotStream(listener.url).open(), tag="fly.test", names=["blue-0", "blue-1"], team=["blue", "blue"])
    positions = []
    for k in range(5):
        pos = np.array([[k * 1.0, 0.0, -10.0], [0.0, k * 2.0, -12.0]])
        positions.append(pos)
        z = np.zeros((2, 3))
        live(0.05 * k, origin, TelemetryDrones(pos, np.array([[20.0, 0, 0], [0, 40.0, 0]]), np.tile([1.0, 0, 0, 0], (2, 1)), z, np.ones(2), np.ones(2)))
    live.close()
    events = listener.events()
    assert len(events) == 1 + 5 * 2 and live.lost is None
    for k in range(5):
        for i in range(2):
            e = events[1 + 2 * k + i]
            lat, lon, alt = geo.ned_to_geodetic(*positions[k][i], origin.lat, origin.lon, origin.alt)
            assert e.get("uid") == f"defoneos-mava.fly.test.blue-{i}" and e.get("type") == "a-f-A-M-F-Q"
            p = e.find("point")
            assert float(p.get("lat")) == pytest.approx(float(lat), abs=1e-7) and float(p.get("hae")) == pytest.approx(float(alt), abs=0.01)
            assert float(e.find("detail/track").get("course")) == pytest.approx(0.0 if i == 0 else 90.0)
    # A server that goes away mid-flight: one warning, the flight's loop is not interrupted.
    gone = CotListener()
    live = LiveTicks(CotStream(gone.url).open(), tag="fly.test", names=["blue-0"], team=["blue"])
    time.sleep(0.2)
    gone.drop()
    deadline = time.monotonic() + 10
    while live.lost is None and time.monotonic() < deadline:
        live(0.0, origin, TelemetryDrones(np.zeros((1, 3)), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), np.ones(1), np.ones(1)))
        time.sleep(0.05)
    live.close()
    err = capsys.readouterr().err
    assert live.lost is not None and err.count("warning:") == 1 and "The flight goes on" in err


# -- a real FreeTAKServer (slow: builds its venv on first use, starts in about 30 s) --------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tak_client(port: int, uid: str) -> socket.socket:
    """A second TAK client, as ATAK would be: it announces itself, then receives the broadcast."""
    now = dt.datetime.now(dt.timezone.utc)
    iso = lambda t: t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    sa = (f'<?xml version="1.0"?><event version="2.0" uid="{uid}" type="a-f-G-U-C" how="h-e" time="{iso(now)}" start="{iso(now)}" '
          f'stale="{iso(now + dt.timedelta(minutes=5))}"><point lat="51.47" lon="-0.45" hae="0" ce="9999999" le="9999999"/>'
          f'<detail><contact callsign="{uid}" endpoint="*:-1:stcp"/><__group name="Cyan" role="Team Member"/></detail></event>')
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(sa.encode())
    return s


@pytest.mark.slow
def test_a_real_freetakserver_passes_our_cot_on_to_another_client(track, tmp_path):
    import os
    import signal

    cot_port = _free_port()
    # FTS reads each client 1 KiB per 100 ms main-loop turn by default (about 20 events/s);
    # a 64 KiB read keeps up with a swarm.
    env = {**os.environ, "FTS_COT_PORT": str(cot_port), "FTS_SSLCOT_PORT": str(_free_port()), "FTS_API_PORT": str(_free_port()),
           "FTS_DATA_RECEPTION_BUFFER": "65536"}
    log = open(tmp_path / "fts.log", "wb")
    server = subprocess.Popen([str(ROOT / "scripts" / "freetakserver"), "run"], stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 900  # a first run builds FTS's venv
        while True:
            assert server.poll() is None, (tmp_path / "fts.log").read_text()[-3000:]
            try:
                socket.create_connection(("127.0.0.1", cot_port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "FreeTAKServer did not open its CoT port"
                time.sleep(1)
        time.sleep(5)  # the routing workers start after the port opens
        receiver = _tak_client(cot_port, "defoneos-mava-test-receiver")
        time.sleep(2)
        stream = CotStream(f"tcp://127.0.0.1:{cot_port}").open()
        sent = stream_track(track, stream, tag="fts.scn-006-e3", rate=2.0, every=10)  # 2 Hz a drone, twice real time
        stream.close()
        receiver.settimeout(5)
        data = b""
        try:
            while chunk := receiver.recv(1 << 16):
                data += chunk
        except TimeoutError:
            pass
        receiver.close()
        events = [ET.fromstring(d + "</event>") for d in data.decode("utf-8").split("</event>") if d.strip()]
        ours = [e for e in events if e.get("uid", "").startswith("defoneos-mava.fts.")]
        drones = [e for e in ours if not e.get("uid").endswith(".streamer")]
        # FTS rewrites each event (its own attribute order, extra marti/usericon detail) but keeps
        # the values; every drone event we sent comes through to the other client. Its routing
        # workers may pass events on out of order: put them back in time order (each drone's
        # times are distinct) before checking them against the track.
        assert len(drones) == sent, (len(drones), sent)
        drones.sort(key=lambda e: e.get("time"))
        check_stream(track, [ET.Element("event", type="a-f-G-U-C", uid="x.streamer")] + drones, "fts.scn-006-e3", every=10, remarks_attribute=True)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
        log.close()


def test_fly_with_an_unreachable_tak_server_stops_before_any_vehicle_is_contacted(tmp_path, capsys):
    from defoneos_mava.fly import main

    port = _free_port()
    log = tmp_path / "flight.mcap"
    with pytest.raises(SystemExit) as done:
        main(["--policy", "scripted", "--scenario", str(ROOT / "scenarios" / "scn-001-raf-lossiemouth.yaml"), "--vehicles", "1",
              "--endpoints", f"udpin:127.0.0.1:{_free_port()}", "--log", str(log), "--tak", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert done.value.code == 2 and err.startswith("error: ") and f"tcp://127.0.0.1:{port}: connection refused" in err
    assert len(err.strip().splitlines()) == 1 and not log.exists()


@pytest.mark.slow
def test_fly_streams_each_tick_of_a_live_flight(tmp_path):
    """fly --tak on two endpoint vehicles (the adapter test's formation pair): one event per
    vehicle per episode tick, at the positions the flight log recorded for that tick."""
    from test_mavlink import FORMATION_EPISODE, FORMATION_PAIR, Running

    from defoneos_mava import fly
    from defoneos_mava.mavlink.flight_log import read_log

    listener = CotListener()
    w = Running(2, speed=2.0)
    try:
        endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
        for c in w.clients:
            c.close()
        log = tmp_path / "flight.mcap"
        summary = fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints,
                            "--episode", str(FORMATION_EPISODE), "--log", str(log), "--connect-timeout", "90", "--tak", listener.url])
    finally:
        w.close()
    events = listener.events()
    steps = summary["mission"]["steps"]
    assert events[0].get("type") == "a-f-G-U-C" and len(events) == 1 + 2 * steps
    uids = {e.get("uid") for e in events[1:]}
    assert len(uids) == 2 and all(u.endswith((".blue-0", ".blue-1")) for u in uids)
    assert all(e.get("type") == "a-f-A-M-F-Q" and e.get("how") == "m-g" for e in events[1:])
    times = [when(e, "time") for e in events[1:]]
    assert times == sorted(times)
    telemetry = [m for t, m in read_log(log) if t == "/telemetry"]
    assert len(telemetry) == 2 * steps
    # The flight's origin is the scenario's at the vehicles' home altitude (unknown here); the
    # horizontal position hardly depends on it (centimetres at most over this flight).
    from defoneos_mava.scenario.build import load_scenario
    from defoneos_mava.sim import geo

    o = load_scenario(FORMATION_PAIR).scenario.origin
    for e, m in zip(events[1:], telemetry):
        assert e.get("uid").endswith(f".blue-{m['vehicle']}")
        n, east, d = (float(v) for v in m["pos"])
        lat, lon, _ = geo.ned_to_geodetic(n, east, d, o.lat, o.lon, 0.0)
        p = e.find("point")
        assert float(p.get("lat")) == pytest.approx(float(lat), abs=3e-7) and float(p.get("lon")) == pytest.approx(float(lon), abs=3e-7)


def test_udp_sends_one_event_per_datagram(track):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5)
    port = receiver.getsockname()[1]
    stream = CotStream(f"udp://127.0.0.1:{port}").open()
    first = [int(i) for i in np.nonzero(np.asarray(track.flying)[0])[0]]
    sent = stream_track(track, stream, tag="udp", rate=1000.0, every=track.ticks)  # the first and the last tick
    stream.close()
    datagrams = []
    try:
        while len(datagrams) < sent + 1:
            datagrams.append(receiver.recv(65536))
    finally:
        receiver.close()
    events = [ET.fromstring(re.sub(rb"^\s*<\?xml[^>]*\?>", b"", d)) for d in datagrams]
    assert events[0].get("type") == "a-f-G-U-C"
    assert [e.get("uid") for e in events[1:1 + len(first)]] == [track_uids(track, "udp")[d] for d in first]
