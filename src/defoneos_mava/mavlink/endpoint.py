"""The PX4-SITL-style endpoint: N vehicles in one simulated world, each on PX4 SITL's UDP
ports, stepped by the project's own dynamics and PX4-style controller.

One thread does everything, tick by tick (``EndpointConfig.tick_s`` of vehicle time): drain
every vehicle's socket and answer what arrived; run each autopilot's rules; step the whole
world once with the jitted one-world tick (N drones); send the telemetry that is due. Vehicle
time runs ``speed_factor`` times faster than the wall clock (or as fast as the host allows);
every rate and timeout the vehicles honour (heartbeat, COM_OF_LOSS_T, proof of life) is in
vehicle time, as PX4 SITL's lockstep does.

Nothing a client sends can stop it: every datagram is parsed on its own with pymavlink's
robust parser and handled inside a guard, and a bad one only counts in ``Endpoint.rejected``.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import socket
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UserError
from ..sim import simulator as sim
from ..sim.geo import GeoOrigin
from ..sim.state import DroneState
from ..struct import replace
from . import px4
from . import telemetry as tm
from .px4 import mavlink
from .vehicle import Ack, Kinematics, Vehicle, parse_setpoint

MAX_DATAGRAM = 65535
MAX_LAG_S = 0.1  # wall seconds behind schedule before the pacing starts again from now
MAX_DATAGRAMS_PER_TICK = 256  # per vehicle: a flood cannot starve the simulation


@dataclasses.dataclass(frozen=True)
class EndpointConfig:
    vehicles: int
    origin: GeoOrigin = GeoOrigin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
    speed_factor: float = 1.0  # vehicle seconds per wall second; math.inf: as fast as possible
    host: str = "127.0.0.1"
    vehicle_port_base: int = px4.VEHICLE_PORT_BASE
    offboard_port_base: int = px4.OFFBOARD_PORT_BASE
    spacing_m: float = 4.0  # vehicle i starts on the ground at NED (0, spacing * i, 0)
    airframe: str = "strix"
    # 10 ms control ticks of two 5 ms physics substeps: the env's 200 Hz physics, with telemetry
    # fresh enough for 50 Hz streams.
    tick_s: float = 0.01
    substeps: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.vehicles < 1:
            raise UserError("must be at least 1", field="--vehicles")
        if not self.speed_factor > 0:
            raise UserError(f"must be positive (got {self.speed_factor})", field="--speed-factor")
        for name in ("vehicle_port_base", "offboard_port_base"):
            base = getattr(self, name)
            if not (1 <= base and base + self.vehicles - 1 <= 65535):
                raise UserError(f"ports {base}..{base + self.vehicles - 1} are not valid UDP ports", field=name)

    def spawn(self, i: int) -> np.ndarray:
        return np.array([0.0, self.spacing_m * i, 0.0])


def make_world_tick(config: EndpointConfig):
    """The jitted tick of the endpoint's world and its initial state: ``tick(state, command
    (N, 4), held (N,), key) -> (state, snapshot (N, 18))``.

    A vehicle ``held`` (on the ground, disarmed or idling) keeps its position with rotors
    stopped, which is what the ground and landing gear would do."""
    sim_config = sim.SimConfig(n_drones=config.vehicles, substeps=config.substeps)
    params = sim.make_params(sim_config, config.airframe, dt=config.tick_s)
    step = sim.make_step(sim_config)

    @jax.jit
    def tick(state: DroneState, command: jax.Array, held: jax.Array, key: jax.Array):
        new = step(params, state, command, key)
        idle = replace(state, vel=jnp.zeros_like(state.vel), omega=jnp.zeros_like(state.omega), accel=jnp.zeros_like(state.accel),
                       rotor_speed=jnp.zeros_like(state.rotor_speed), ctrl=jax.tree_util.tree_map(jnp.zeros_like, state.ctrl))
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(held.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), new, idle)
        snapshot = jnp.concatenate([new.pos, new.vel, new.quat, new.omega, new.accel, new.voltage[:, None], new.soc[:, None]], axis=-1)
        return new, snapshot

    pos = jnp.asarray(np.stack([config.spawn(i) for i in range(config.vehicles)]), jnp.float32)
    return tick, sim.init_state(params, pos, airborne=False)


def bind_socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise UserError(f"UDP port {port} on {host} is in use (another SITL or endpoint?)", field="--vehicle-port-base", fix="stop the other one, or pick another port base") from None
        raise UserError(f"cannot bind UDP {host}:{port}: {err.strerror}", field="--host") from None
    sock.setblocking(False)
    return sock


@dataclasses.dataclass
class Link:
    """One vehicle's socket, encoder and telemetry schedule."""

    sock: socket.socket
    target: tuple[str, int]  # the offboard API's address (14540 + i)
    encoder: mavlink.MAVLink
    rates_hz: dict[str, float]
    next_due: dict[str, float]
    pending: list[str]  # messages requested once (REQUEST_MESSAGE)


class Endpoint:
    """N PX4-like vehicles. ``run()`` serves until ``stop()`` (or for ``duration`` vehicle s)."""

    def __init__(self, config: EndpointConfig) -> None:
        self.config = config
        self._tick, self._state = make_world_tick(config)
        self._key = jax.random.PRNGKey(config.seed)
        origin_alt = config.origin.alt
        self.vehicles = [Vehicle(i, config.spawn(i), home_alt_amsl=origin_alt - config.spawn(i)[2]) for i in range(config.vehicles)]
        self.links: list[Link] = []
        try:
            for i in range(config.vehicles):
                sock = bind_socket(config.host, config.vehicle_port_base + i)
                encoder = mavlink.MAVLink(None, srcSystem=px4.system_id(i), srcComponent=px4.AUTOPILOT_COMPONENT)
                rates = dict(px4.TELEMETRY_RATES_HZ)
                self.links.append(Link(sock, (config.host, config.offboard_port_base + i), encoder, rates, {k: 0.0 for k in rates}, []))
        except UserError:
            self.close()
            raise
        self.now = 0.0
        self.ticks = 0
        self.received = 0
        self.rejected = 0  # datagrams or messages that could not be used (malformed, hostile)
        self._snapshot = np.asarray(self._first_snapshot())
        self._stop = threading.Event()

    def _first_snapshot(self) -> np.ndarray:
        s = self._state
        return np.concatenate([s.pos, s.vel, s.quat, s.omega, s.accel, s.voltage[:, None], s.soc[:, None]], axis=-1)

    # -- the loop -------------------------------------------------------------------------------

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for link in self.links:
            link.sock.close()

    def run(self, duration: float | None = None) -> None:
        """Serve until ``stop()`` is called (from another thread) or ``duration`` vehicle
        seconds have passed. Paces vehicle time at ``speed_factor`` x wall time."""
        end = math.inf if duration is None else self.now + duration
        paced_wall, paced_now = time.monotonic(), self.now
        while not self._stop.is_set() and self.now < end:
            self.tick()
            if math.isfinite(self.config.speed_factor):
                ahead = (self.now - paced_now) / self.config.speed_factor - (time.monotonic() - paced_wall)
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -MAX_LAG_S:
                    # Fell behind (the first tick compiles; a busy host): carry on from here at
                    # the set speed rather than racing to catch up, as PX4's lockstep would.
                    paced_wall, paced_now = time.monotonic(), self.now

    def tick(self) -> None:
        kins = [self.kinematics(i) for i in range(len(self.vehicles))]
        for i, link in enumerate(self.links):
            self._receive(i, link, kins[i])
        commands = np.zeros((len(self.vehicles), 4), np.float32)
        held = np.zeros((len(self.vehicles),), bool)
        for i, v in enumerate(self.vehicles):
            v.update(kins[i], self.now)
            commands[i] = v.velocity_command(kins[i], self.now)
            held[i] = v.held_still()
        key = jax.random.fold_in(self._key, self.ticks)
        self._state, snapshot = self._tick(self._state, jnp.asarray(commands), jnp.asarray(held), key)
        self._snapshot = np.asarray(snapshot)
        self.ticks += 1
        self.now = self.ticks * self.config.tick_s
        for i, link in enumerate(self.links):
            self._send_telemetry(i, link)

    def kinematics(self, i: int) -> Kinematics:
        row = self._snapshot[i]
        return Kinematics(pos=row[tm.POS].astype(np.float64), vel=row[tm.VEL].astype(np.float64), yaw=tm.euler_from_quat(row[tm.QUAT])[2])

    def snapshot(self, i: int) -> tm.Snapshot:
        return tm.Snapshot.from_row(self.now, self._snapshot[i].astype(np.float64))

    # -- receiving --------------------------------------------------------------------------------

    def _receive(self, i: int, link: Link, kin: Kinematics) -> None:
        for _ in range(MAX_DATAGRAMS_PER_TICK):
            try:
                data, addr = link.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a later recv
                continue
            self.received += 1
            for msg in self._parse(data):
                try:
                    self._handle(i, link, msg, addr, kin)
                except Exception:  # a well-formed packet with hostile contents; never fatal
                    self.rejected += 1

    def _parse(self, data: bytes) -> list:
        """The messages in one datagram; a fresh parser each time so a torn packet cannot
        poison the next one."""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:
            self.rejected += 1
            return []
        good = [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
        self.rejected += len(msgs) - len(good)
        return good

    def _for_me(self, i: int, target_system: int, target_component: int | None = None) -> bool:
        ok_sys = target_system in (0, px4.system_id(i))
        return ok_sys and (target_component is None or target_component in (0, px4.AUTOPILOT_COMPONENT))

    def _handle(self, i: int, link: Link, msg, addr, kin: Kinematics) -> None:
        v = self.vehicles[i]
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_me(i, msg.target_system):
                return
            sp = parse_setpoint(msg.coordinate_frame, msg.type_mask, msg.vx, msg.vy, msg.vz, msg.yaw, msg.yaw_rate, kin.yaw)
            if sp is None:
                self.rejected += 1
                return
            v.receive_setpoint(sp, self.now)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_me(i, msg.target_system, msg.target_component):
                return
            self._send(link, self._command(i, link, msg, kin), addr)

    def _command(self, i: int, link: Link, msg, kin: Kinematics) -> Ack:
        v = self.vehicles[i]
        cmd = int(msg.command)
        ack = lambda result: Ack(cmd, result, int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if cmd in (px4.CMD_REQUEST_MESSAGE, px4.CMD_GET_HOME_POSITION, px4.CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = {px4.CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION, px4.CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION}.get(cmd, msg.param1)
            name = tm.MESSAGE_IDS.get(int(wanted)) if math.isfinite(wanted) else None
            if name is None:
                return ack(mavlink.MAV_RESULT_UNSUPPORTED)
            link.pending.append(name)  # sent after the ACK, as PX4 does
            return ack(mavlink.MAV_RESULT_ACCEPTED)
        if cmd == px4.CMD_SET_MESSAGE_INTERVAL:
            name = tm.MESSAGE_IDS.get(int(msg.param1)) if math.isfinite(msg.param1) else None
            if name is None or name == "AUTOPILOT_VERSION" or not math.isfinite(msg.param2):
                return ack(mavlink.MAV_RESULT_UNSUPPORTED)
            interval_us = msg.param2
            if interval_us == 0:  # the default rate
                link.rates_hz[name] = px4.TELEMETRY_RATES_HZ[name]
            elif interval_us < 0:  # stop the stream
                link.rates_hz[name] = 0.0
            else:  # no faster than the simulation ticks
                link.rates_hz[name] = min(1e6 / interval_us, 1.0 / self.config.tick_s)
            link.next_due[name] = self.now
            return ack(mavlink.MAV_RESULT_ACCEPTED)
        return v.command(msg, kin, self.now)

    # -- sending ----------------------------------------------------------------------------------

    def _send(self, link: Link, ack: Ack, addr) -> None:
        msg = mavlink.MAVLink_command_ack_message(ack.command, ack.result, 0, 0, ack.target_system, ack.target_component)
        self._transmit(link, msg, addr)
        if ack.text:
            self._statustext(link, ack.text, addr)

    def _statustext(self, link: Link, text: str, addr) -> None:
        msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, text.encode()[:50], 0, 0)
        self._transmit(link, msg, addr)

    def _transmit(self, link: Link, msg, addr) -> None:
        try:
            link.sock.sendto(msg.pack(link.encoder), addr)
        except OSError:  # nobody listening (yet), or a full buffer: telemetry is best effort
            pass

    def _send_telemetry(self, i: int, link: Link) -> None:
        v, snap = self.vehicles[i], self.snapshot(i)
        if v.failsafe_text:
            self._statustext(link, v.failsafe_text, link.target)
            v.failsafe_text = ""
        for name in link.pending:
            self._transmit(link, tm.message_for(name, snap, v, self.config.origin), link.target)
        link.pending.clear()
        for name, rate in link.rates_hz.items():
            if rate <= 0 or self.now + 1e-9 < link.next_due[name]:
                continue
            # Keep the phase (no drift), but never queue a burst after a stall.
            link.next_due[name] = max(link.next_due[name] + 1.0 / rate, self.now)
            self._transmit(link, tm.message_for(name, snap, v, self.config.origin), link.target)
