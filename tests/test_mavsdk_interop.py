"""Interop with an independent PX4 client: MAVSDK-Python (with its bundled ``mavsdk_server``)
connects to the endpoint and flies it as it would fly PX4 SITL.

MAVSDK is not in the project's lock: the test skips unless ``mavsdk`` is importable and ships
``mavsdk_server`` (``mavsdk<4``, e.g. 3.17.4; the 4.x ctypes binding does not ship it, DESIGN
§8). To run it: ``pip install 'mavsdk==3.17.4'`` into the environment (or a scratch venv whose
site-packages is put on PYTHONPATH), then ``scripts/test tests/test_mavsdk_interop.py``.
"""

from __future__ import annotations

import asyncio
import math
import socket
import threading
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install 'mavsdk==3.17.4' to run the interop test)")
if not (Path(mavsdk.__file__).parent / "bin" / "mavsdk_server").exists():
    pytest.skip("this mavsdk ships no mavsdk_server (4.x is a ctypes binding): install mavsdk<4", allow_module_level=True)

from mavsdk import System  # noqa: E402
from mavsdk.offboard import OffboardError, VelocityBodyYawspeed, VelocityNedYaw  # noqa: E402
from mavsdk.telemetry import FlightMode  # noqa: E402

from mavlink_client import free_port_block  # noqa: E402

from defoneos_mava.mavlink.endpoint import Endpoint, EndpointConfig  # noqa: E402

SPEED = 2.0  # MAVSDK's own timeouts are in wall time: keep the vehicle clock near it


def free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def first(stream, predicate, timeout: float, what: str):
    async def scan():
        async for item in stream:
            if predicate(item):
                return item
    try:
        return await asyncio.wait_for(scan(), timeout)
    except asyncio.TimeoutError:
        raise AssertionError(f"MAVSDK never saw {what} within {timeout} s") from None


async def fly_with_mavsdk(udp_port: int, endpoint: Endpoint) -> dict:
    drone = System(port=free_tcp_port())
    try:
        return await mavsdk_flight(drone, endpoint, udp_port)
    finally:
        drone._stop_mavsdk_server()  # else a failed run leaves the server (and pytest) running


async def mavsdk_flight(drone: System, endpoint: Endpoint, udp_port: int) -> dict:
    await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")
    await first(drone.core.connection_state(), lambda s: s.is_connected, 60, "the vehicle connect")
    health = await first(drone.telemetry.health(), lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable, 30, "a healthy vehicle")
    out = {"health": health}
    await drone.action.arm()
    await first(drone.telemetry.armed(), bool, 10, "armed")
    await drone.action.takeoff()
    await first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 2.0, 40, "the takeoff altitude")
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 20, "Hold after takeoff")

    # Negative: offboard without a setpoint is refused (MAVSDK checks first; PX4 would too).
    with pytest.raises(OffboardError):
        await drone.offboard.start()

    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 10, "offboard")

    # NED velocity (type mask 0x9C7: velocity + yaw).
    await drone.offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
    v = await first(drone.telemetry.velocity_ned(), lambda v: abs(v.north_m_s - 2.0) < 0.25 and abs(v.east_m_s + 1.0) < 0.25, 20, "north 2 m/s, east -1 m/s")
    out["ned"] = v

    # Body velocity with yaw rate (BODY_NED, 0x5C7): turn at 30 deg/s, then fly forward.
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))
    rate = await first(drone.telemetry.attitude_angular_velocity_body(), lambda a: abs(math.degrees(a.yaw_rad_s) - 30.0) < 5.0, 20, "a 30 deg/s yaw rate")
    out["yaw_rate_deg_s"] = math.degrees(rate.yaw_rad_s)
    heading = await first(drone.telemetry.heading(), lambda h: 80.0 < h.heading_deg < 100.0, 20, "heading east")
    await drone.offboard.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 0.0))
    v = await first(drone.telemetry.velocity_ned(), lambda v: abs(v.east_m_s - 2.0 * math.sin(math.radians(heading.heading_deg))) < 0.35 and abs(v.north_m_s) < 0.6, 20, "forward along the heading")
    out["body"] = v

    await drone.offboard.stop()
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 10, "Hold after offboard stops")

    # Negative: setpoint loss. MAVSDK keeps streaming while offboard runs, so the vehicle is
    # made deaf to setpoints (as if the link dropped them): Hold after COM_OF_LOSS_T.
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
    await drone.offboard.start()
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 10, "offboard again")
    vehicle = endpoint.vehicles[0]
    hear = vehicle.receive_setpoint
    vehicle.receive_setpoint = lambda sp, now: None
    deaf_at = endpoint.now
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 10, "the offboard-loss failsafe (Hold)")
    out["failsafe_after_s"] = endpoint.now - deaf_at
    vehicle.receive_setpoint = hear
    try:
        await drone.offboard.stop()
    except OffboardError:
        pass
    await drone.action.land()
    await first(drone.telemetry.in_air(), lambda a: not a, 60, "on the ground")
    await first(drone.telemetry.armed(), lambda a: not a, 20, "disarmed after landing")
    return out


@pytest.mark.slow
def test_mavsdk_flies_the_endpoint():
    base = free_port_block(2)
    endpoint = Endpoint(EndpointConfig(vehicles=1, speed_factor=SPEED, vehicle_port_base=base, offboard_port_base=base + 1))
    thread = threading.Thread(target=endpoint.run, daemon=True)
    thread.start()
    try:
        out = asyncio.run(asyncio.wait_for(fly_with_mavsdk(base + 1, endpoint), 300))
    finally:
        endpoint.stop()
        thread.join(timeout=10)
        endpoint.close()
    print({k: (v if isinstance(v, float) else str(v)) for k, v in out.items()})
    assert 1.0 <= out["failsafe_after_s"] <= 2.5  # COM_OF_LOSS_T, plus the heartbeat MAVSDK reads it from
    assert not endpoint.vehicles[0].armed and endpoint.vehicles[0].landed
