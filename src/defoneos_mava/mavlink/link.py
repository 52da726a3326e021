"""The adapter's side of one vehicle link: a UDP socket where the vehicle sends (PX4's
offboard API port, 14540 + i), pymavlink's MAVLink 2 encoder and robust parser, the latest
message of each kind, and commands that wait for their COMMAND_ACK.

Endpoints are written as MAVSDK and pymavlink write them: ``udpin:HOST:PORT`` or
``udp://HOST:PORT`` (listen there; talk back to whoever sends the vehicle's heartbeats) or
``udpout:HOST:PORT`` (send to the vehicle there first, for links that wait to be spoken to).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time

from ..errors import UserError
from . import px4
from .px4 import mavlink

GCS_SYSTEM_ID = 245  # an onboard computer's id, as MAVSDK uses by default
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in progress",
}


@dataclasses.dataclass(frozen=True)
class EndpointAddress:
    listen: tuple[str, int] | None  # bind here and wait for the vehicle
    send: tuple[str, int] | None  # or send here first

    @property
    def text(self) -> str:
        return f"udpin:{self.listen[0]}:{self.listen[1]}" if self.listen else f"udpout:{self.send[0]}:{self.send[1]}"


def parse_endpoint(text: str, field: str = "--endpoints") -> EndpointAddress:
    t = text.strip()
    for prefix, mode in (("udpin:", "in"), ("udp://", "in"), ("udpout:", "out"), ("udpout://", "out")):
        if t.startswith(prefix):
            host, _, port = t[len(prefix):].rpartition(":")
            try:
                number = int(port)
            except ValueError:
                number = -1
            if not 0 < number < 65536:
                break
            host = host or "0.0.0.0"
            return EndpointAddress((host, number), None) if mode == "in" else EndpointAddress(None, (host, number))
    raise UserError(f"cannot read endpoint {text!r}", field=field, fix="write udpin:HOST:PORT (listen, as for PX4 SITL's 14540+i) or udpout:HOST:PORT")


def default_endpoints(vehicles: int, host: str = "127.0.0.1", base: int = px4.OFFBOARD_PORT_BASE) -> list[EndpointAddress]:
    return [EndpointAddress((host, base + i), None) for i in range(vehicles)]


class VehicleLink:
    """One vehicle. ``poll()`` reads what has arrived; the rest wait on it."""

    def __init__(self, address: EndpointAddress, instance: int) -> None:
        self.address, self.instance = address, instance
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if address.listen:
                self.sock.bind(address.listen)
        except OSError as err:
            self.sock.close()
            raise UserError(f"cannot listen on {address.text}: {err.strerror}", field="--endpoints", fix="is another adapter or MAVSDK on that port? stop it or pick other ports") from None
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = address.send
        self.encoder = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self.sysid: int | None = None
        self.latest: dict[str, object] = {}
        self.last_heard = -math.inf  # wall clock
        self.acks: list = []
        self.texts: list[str] = []
        self.received = 0

    def close(self) -> None:
        self.sock.close()

    # -- receiving ----------------------------------------------------------------------------

    def poll(self) -> int:
        """Read every waiting datagram; keep the vehicle's messages (component 1 of its system,
        the first system heard from). Returns how many messages were kept."""
        kept = 0
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return kept
            except OSError:
                continue
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:
                continue
            for m in msgs:
                if isinstance(m, mavlink.MAVLink_bad_data) or m.get_srcComponent() != px4.AUTOPILOT_COMPONENT:
                    continue
                kind = m.get_type()
                if self.sysid is None:
                    if kind != "HEARTBEAT":
                        continue
                    self.sysid = m.get_srcSystem()
                if m.get_srcSystem() != self.sysid:
                    continue
                if self.address.listen:
                    self.peer = addr  # answer where the vehicle speaks from
                self.latest[kind] = m
                self.last_heard = time.monotonic()
                self.received += 1
                kept += 1
                if kind == "COMMAND_ACK":
                    self.acks.append(m)
                elif kind == "STATUSTEXT":
                    text = m.text if isinstance(m.text, str) else bytes(m.text).decode("ascii", "replace")
                    self.texts.append(text.rstrip("\x00"))

    # -- sending ------------------------------------------------------------------------------

    def send(self, msg) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(msg.pack(self.encoder), self.peer)
        except OSError:
            pass

    def send_velocity(self, vel_ned, yaw_rate: float) -> None:
        """A LOCAL_NED velocity + yaw-rate setpoint (type mask 0x5C7), the policy's action."""
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, self.sysid or 0, px4.AUTOPILOT_COMPONENT, px4.FRAME_LOCAL_NED, px4.MASK_VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2]), 0.0, 0.0, 0.0, 0.0, float(yaw_rate),
        ))

    def send_command(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.sysid or 0, px4.AUTOPILOT_COMPONENT, command, 0, *p))

    # -- state the adapter reads --------------------------------------------------------------

    @property
    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> tuple[int, int] | None:
        hb = self.latest.get("HEARTBEAT")
        return px4.decode_custom_mode(hb.custom_mode) if hb else None

    @property
    def landed_state(self) -> int | None:
        ess = self.latest.get("EXTENDED_SYS_STATE")
        return ess.landed_state if ess else None

    def describe(self) -> str:
        who = f"vehicle {self.instance}" + (f" (sysid {self.sysid})" if self.sysid else "")
        return f"{who} on {self.address.text}"
