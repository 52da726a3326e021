"""A small pymavlink client for the MAVLink tests: an offboard API on 14540+i (or any port),
with helpers that wait for what PX4 would send back."""

from __future__ import annotations

import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402


def free_port_block(count: int) -> int:
    """A base port with ``count`` consecutive free UDP ports (checked by binding them)."""
    for _ in range(200):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
        probe.close()
        if base + count > 65000:
            continue
        socks = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free block of UDP ports")


class Client:
    """Listens where the vehicle sends (its offboard port) and talks back to the vehicle port."""

    def __init__(self, listen_port: int, vehicle_port: int, *, sysid: int = 255, compid: int = 190, target_system: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen_port))
        self.sock.settimeout(0.05)
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.target_system = target_system
        self.latest: dict[str, object] = {}
        self.inbox: list = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.vehicle)

    def poll(self, seconds: float = 0.0) -> None:
        end = time.monotonic() + seconds
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                if time.monotonic() >= end:
                    return
                continue
            for m in self.mav.parse_buffer(data) or []:
                if isinstance(m, mavlink.MAVLink_bad_data):
                    continue
                self.latest[m.get_type()] = m
                self.inbox.append(m)
            if time.monotonic() >= end:
                return

    def wait_for(self, kind: str, timeout: float = 10.0, predicate=lambda m: True, *, keep: bool = False):
        """The first ``kind`` matching ``predicate`` among what arrives from now on (with
        ``keep``, also among what is already in the inbox: what came after the last match)."""
        end = time.monotonic() + timeout
        if not keep:
            self.inbox.clear()
        while time.monotonic() < end:
            self.poll(0.02)
            while self.inbox:
                m = self.inbox.pop(0)
                if m.get_type() == kind and predicate(m):
                    return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def command(self, command: int, *params: float, timeout: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.inbox.clear()
        self.send(mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p))
        return self.wait_for("COMMAND_ACK", timeout, lambda m: m.command == command, keep=True)

    def setpoint(self, vx: float, vy: float, vz: float, *, frame: int = 1, type_mask: int = 0x5C7, yaw: float = 0.0, yaw_rate: float = 0.0) -> None:
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(0, self.target_system, 1, frame, type_mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, yaw_rate))


class Streamer:
    """Sends one setpoint at ``rate_hz`` (wall) in a background thread; change it with ``set``."""

    def __init__(self, client: Client, rate_hz: float, **setpoint) -> None:
        self.client, self.period = client, 1.0 / rate_hz
        self.args = dict(vx=0.0, vy=0.0, vz=0.0, **setpoint) if "vx" not in setpoint else setpoint
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def set(self, **setpoint) -> None:
        self.args = {**self.args, **setpoint}

    def _run(self) -> None:
        while not self._stop.is_set():
            a = dict(self.args)
            self.client.setpoint(a.pop("vx"), a.pop("vy"), a.pop("vz"), **a)
            time.sleep(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
