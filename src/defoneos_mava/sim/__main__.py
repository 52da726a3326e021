"""``python -m defoneos_mava.sim airframe NAME_OR_FILE``: validate an airframe and print what
follows from it (hover thrust and rotor speed, thrust-to-weight, hover power, endurance)."""

from __future__ import annotations

import argparse
import math
import sys

from ..errors import exit_on_user_error
from .airframe import GRAVITY, load_airframe


def describe(name_or_path: str) -> str:
    spec = load_airframe(name_or_path)
    f_max = spec.max_rotor_thrust
    weight = spec.mass * GRAVITY
    hover_f = weight / 4
    rho = 1.225
    induced = 4 * hover_f**1.5 / math.sqrt(2 * rho * math.pi * spec.rotor_radius**2)
    power = induced / spec.propulsion_efficiency + spec.battery.avionics_power_w
    endurance_min = spec.battery.capacity_wh * 3600 / power / 60
    lines = [
        f"airframe {spec.name}: {spec.description}",
        f"  mass {spec.mass:g} kg, inertia {spec.inertia} kg m^2",
        f"  max thrust {4 * f_max:.3f} N (thrust/weight {4 * f_max / weight:.2f}), hover thrust {hover_f / f_max:.3f} of max",
        f"  hover rotor speed {math.sqrt(hover_f / spec.thrust_coefficient):.0f} rad/s of {spec.max_rotor_speed:g}",
        f"  hover power {power:.1f} W, endurance at hover {endurance_min:.1f} min ({spec.battery.cells}S, {spec.battery.capacity_wh:g} Wh)",
        f"  PX4 parameter overrides: {spec.controller or 'none'}",
    ]
    return "\n".join(lines)


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.sim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("airframe", help="validate and describe an airframe")
    a.add_argument("airframe", help="crazyflie, strix, or a path to an airframe YAML file")
    args = p.parse_args(argv)
    print(describe(args.airframe))


if __name__ == "__main__":
    main(sys.argv[1:])
