"""``python -m defoneos_mava.sitl``: N PX4-SITL-style vehicles on PX4's UDP ports, flown by the
project's own dynamics and controller. Vehicle i binds 14580+i and sends to 14540+i with system
id i+1 (DESIGN §8), so MAVSDK, QGroundControl or ``python -m defoneos_mava.fly`` connect to it
as they would to PX4 SITL. Ctrl-C stops it."""

from __future__ import annotations

import argparse
import math
import sys

from .errors import UserError, exit_on_user_error


def parse_origin(text: str):
    from .sim.geo import GeoOrigin

    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (2, 3):
        raise UserError(f"expected LAT,LON or LAT,LON,ALT in degrees and metres (got {text!r})", field="--origin", fix="e.g. --origin 47.397742,8.545594,488")
    return GeoOrigin(*values)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.sitl", description=__doc__)
    p.add_argument("--vehicles", type=int, default=1, help="how many vehicles (instances 0..N-1)")
    p.add_argument("--origin", default="47.397742,8.545594,488", help="LAT,LON[,ALT]: the world's NED origin, where vehicle 0 stands (default: PX4 SITL's home)")
    p.add_argument("--speed-factor", type=float, default=1.0, help="vehicle seconds per wall second (PX4_SIM_SPEED_FACTOR); 'inf' runs as fast as it can")
    p.add_argument("--spacing", type=float, default=4.0, help="m between vehicles, in a line to the east")
    p.add_argument("--airframe", default="strix", help="airframe name or file (sim/airframes)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind and to send to")
    p.add_argument("--vehicle-port-base", type=int, default=14580, help="vehicle i binds this + i")
    p.add_argument("--offboard-port-base", type=int, default=14540, help="vehicle i sends to this + i")
    p.add_argument("--duration", type=float, default=None, help="stop after this many vehicle seconds (default: run until Ctrl-C)")
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    from .mavlink.endpoint import Endpoint, EndpointConfig

    config = EndpointConfig(
        vehicles=args.vehicles, origin=parse_origin(args.origin), speed_factor=args.speed_factor if math.isfinite(args.speed_factor) else math.inf,
        host=args.host, vehicle_port_base=args.vehicle_port_base, offboard_port_base=args.offboard_port_base,
        spacing_m=args.spacing, airframe=args.airframe,
    )
    endpoint = Endpoint(config)
    ports = ", ".join(f"sysid {i + 1}: {config.host}:{config.vehicle_port_base + i} -> {config.offboard_port_base + i}" for i in range(config.vehicles))
    print(f"serving {config.vehicles} vehicle(s) at {config.speed_factor:g}x ({ports})", flush=True)
    try:
        endpoint.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        endpoint.close()
        print(f"stopped after {endpoint.now:.1f} s of vehicle time; {endpoint.received} datagrams received, {endpoint.rejected} rejected", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
