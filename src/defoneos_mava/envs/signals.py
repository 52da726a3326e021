"""Signals every family provides besides its own: airspace, collisions, battery, comms, GPS and
energy, for the blue team, per drone (N,). The reward registry's expressions read these by name
next to the family's own signals (``Task.signals``) and the built-ins (elapsed and maximum
seconds, episode end, success); ``docs/rewards.md`` lists them all.

Also the airspace an env flies in (``Airspace``, part of ``EnvParams``): a NOTAM ceiling, a
geofence polygon and circular no-fly zones, in the scenario's local NED frame.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from ..sim.collision import pairwise_distance
from ..sim.state import DroneState, battery_dead
from ..struct import pytree_dataclass

GEOFENCE_VERTICES = 16
NO_FLY_ZONES = 8

COMMON_SIGNALS = {
    "friendly_collision": "1 on the tick this drone crashed into a teammate",
    "terrain_collision": "1 on the tick this drone crashed within 0.5 m of the ground",
    "above_ceiling": "1 while above the NOTAM ceiling",
    "outside_geofence": "1 while outside the geofence polygon (0 when the airspace has none)",
    "in_no_fly": "1 while inside a no-fly zone",
    "entered_no_fly": "1 on the tick this drone entered a no-fly zone",
    "battery_dead": "1 on the tick this drone's battery died (empty or below cut-off voltage)",
    "comms_lost": "1 while this drone hears no teammate (0 for a team of one)",
    "comms_recovered": "1 on the tick it hears a teammate again after 1 to 10 s of silence",
    "gps_available": "1 while its GPS fix is valid (not denied, not jammed)",
    "sensor_degraded": "1 while its GPS fix is missing (denied, jammed)",
    "energy_used_j": "J drawn from its battery this tick",
    "kinetic_effect": "always 0: no action in this simulator has a kinetic effect",
    # Safety costs and the shield's own record (envs/shield.py, docs/safety.md).
    "separation_breach": "1 while closer than the shield's min_separation to a flying teammate",
    "in_civilian_zone": "1 while inside one of the family's civilian zones (0 for families without)",
    "cost": "safety cost: constraints this drone breaks this tick (ceiling, geofence, no-fly, civilian zone, separation, friendly or terrain collision, the family's hard-stop events)",
    "shield_intervened": "1 on the tick the shield changed this drone's velocity setpoint",
    "shield_correction": "m/s the shield moved this drone's velocity setpoint this tick",
    "shield_fallback": "1 on the tick the shield found no safe setpoint and commanded a braking hover",
}
# Filled by the core after the step (they need the shield's result), not by common_signals.
SAFETY_SIGNALS = ("separation_breach", "in_civilian_zone", "cost", "shield_intervened", "shield_correction", "shield_fallback")


@pytree_dataclass
class Airspace:
    ceiling_m: jax.Array  # () m above ground (the NOTAM ceiling); large when none
    geofence: jax.Array  # (GEOFENCE_VERTICES, 2) polygon vertices N, E in order
    geofence_valid: jax.Array  # (GEOFENCE_VERTICES,) bool; fewer than 3 valid = no geofence
    no_fly: jax.Array  # (NO_FLY_ZONES, 3) circles N, E, radius (radius 0 = unused)


def open_airspace() -> Airspace:
    return Airspace(
        ceiling_m=jnp.float32(1e4),
        geofence=jnp.zeros((GEOFENCE_VERTICES, 2), jnp.float32),
        geofence_valid=jnp.zeros((GEOFENCE_VERTICES,), bool),
        no_fly=jnp.zeros((NO_FLY_ZONES, 3), jnp.float32),
    )


def inside_polygon(points: jax.Array, vertices: jax.Array, valid: jax.Array) -> jax.Array:
    """(P,) bool: each N, E point inside the polygon of the valid vertices (even-odd rule).
    The valid vertices must come first; the edge from the last valid one closes the ring."""
    count = jnp.sum(valid)
    idx = jnp.arange(vertices.shape[0])
    nxt = jnp.where(idx + 1 < count, idx + 1, 0)
    a, b = vertices, vertices[nxt]
    px, py = points[:, None, 0], points[:, None, 1]
    crosses = ((a[None, :, 1] > py) != (b[None, :, 1] > py)) & (
        px < (b[None, :, 0] - a[None, :, 0]) * (py - a[None, :, 1]) / (b[None, :, 1] - a[None, :, 1] + 1e-12) + a[None, :, 0]
    )
    odd = jnp.sum(crosses & valid[None, :], axis=1) % 2 == 1
    return jnp.where(count >= 3, odd, True)


def in_no_fly(points: jax.Array, zones: jax.Array) -> jax.Array:
    d = jnp.linalg.norm(points[:, None, :2] - zones[None, :, :2], axis=-1)
    return jnp.any((d < zones[None, :, 2]) & (zones[None, :, 2] > 0), axis=1)


def zero_signals(n: int) -> dict[str, jax.Array]:
    return {name: jnp.zeros((n,), jnp.float32) for name in COMMON_SIGNALS}


def common_signals(
    before: DroneState, after: DroneState, af: Any, airspace: Airspace, pos_valid: jax.Array,
    prev_age: jax.Array, link: jax.Array, team_mask: jax.Array, prev: dict[str, jax.Array],
) -> dict[str, jax.Array]:
    """The blue team's common signals after a tick (``before`` and ``after`` hold every drone;
    ``af`` the airframe parameters; ``pos_valid``, ``prev_age`` and ``link`` blue's own)."""
    n = team_mask.shape[0]
    f32 = lambda x: jnp.where(team_mask, x, False).astype(jnp.float32)
    pos = after.pos[:n]
    altitude = -pos[:, 2]
    new_crash = after.crashed[:n] & ~before.crashed[:n]
    radius = af.collision_radius[:n]
    touching = jnp.any((pairwise_distance(pos) < radius[:, None] + radius[None, :] + 0.05) & team_mask[None, :], axis=1)
    no_fly = in_no_fly(pos, airspace.no_fly)
    dead_before = battery_dead(before.soc[:n], before.voltage[:n], af.cells[:n], af.cell_v_cutoff[:n])
    dead_after = battery_dead(after.soc[:n], after.voltage[:n], af.cells[:n], af.cell_v_cutoff[:n])
    others = team_mask[None, :] & ~jnp.eye(n, dtype=bool)
    has_team = jnp.any(others, axis=1)
    hears = jnp.any(link & others, axis=1)
    silence = jnp.min(jnp.where(others, prev_age, jnp.inf), axis=1)
    return {
        "friendly_collision": f32(new_crash & touching),
        "terrain_collision": f32(new_crash & (altitude < 0.5)),
        "above_ceiling": f32(altitude > airspace.ceiling_m),
        "outside_geofence": f32(~inside_polygon(pos[:, :2], airspace.geofence, airspace.geofence_valid)),
        "in_no_fly": f32(no_fly),
        "entered_no_fly": f32(no_fly & (prev["in_no_fly"] == 0)),
        "battery_dead": f32(dead_after & ~dead_before),
        "comms_lost": f32(has_team & ~hears),
        "comms_recovered": f32(has_team & hears & (silence >= 1.0) & (silence <= 10.0)),
        "gps_available": f32(pos_valid),
        "sensor_degraded": f32(~pos_valid),
        "energy_used_j": jnp.where(team_mask, (before.soc[:n] - after.soc[:n]) * af.capacity_j[:n], 0.0).astype(jnp.float32),
        "kinetic_effect": jnp.zeros((n,), jnp.float32),
    }
