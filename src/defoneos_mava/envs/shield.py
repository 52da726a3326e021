"""The safety shield: a filter between the policy's velocity setpoint and the controller.

Pure JAX on one world's arrays (jit and vmap friendly, no task or env objects), so the JAX env
(``SwarmEnv.step``) and the MAVLink adapter apply the same function to the same setpoint. It is
a velocity-level control-barrier filter (docs/safety.md has the math):

* every boundary the drone must not cross (the NOTAM ceiling, the ground, each geofence edge, each no-fly
  and civilian circle, the ``min_separation`` sphere round each teammate) becomes one half-space
  on the commanded velocity: the closing speed towards it, ``n . u``, may be at most the speed
  the drone can still brake from before it, ``braking_speed(room)``, where the braking curve
  accounts for the velocity loop's lag (``response_s``) and a deceleration it can surely make
  (``max_decel``); inside the margin the bound turns negative, so the filter demands recovery;
  where the drone's actual closing speed (towards a teammate: half the pair's) is already over
  the bound, the bound is lowered by the excess (``VELOCITY_FEEDBACK``), which brings the
  lagging velocity back under the curve;
* the filtered setpoint is the closest one (Euclidean, m/s) to the policy's that meets every
  half-space and PX4's offboard bounds, found by a fixed number of Dykstra sweeps;
* a setpoint that already meets every constraint passes unchanged, bit for bit;
* when the sweeps end with a constraint still broken (the constraints conflict), it fails
  closed: a braking hover (zero velocity setpoint), flagged as a fallback.

The rules of engagement sit beside it: ``capture_permitted`` is the effector interlock the
capture rules of ``intercept`` and ``contest`` consult (no capture of a hostile inside a
civilian zone, none of a drone not identified), so a shielded policy cannot complete an
unlawful capture at all.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..sim.controller import VELOCITY_BOUNDS
from ..struct import pytree_dataclass
from .signals import Airspace, inside_polygon

# Dykstra sweeps over all the constraints (static: the loop is unrolled into the step's graph).
# Two or three constraints are active at once in practice; twenty sweeps bring the residual of a
# corner of three, or a drone squeezed between two teammates, under the feasibility tolerance.
SWEEPS = 20
FEASIBLE_TOL = 0.2  # m/s: a residual above this after the sweeps counts as infeasible
INACTIVE = 1e6  # bound of a constraint that does not apply (never binds)
FALLBACKS = ("hover", "best_effort")


@pytree_dataclass
class ShieldParams:
    """The filter's settings, all traced (switching the shield on or off never recompiles)."""

    enabled: jax.Array  # () bool
    min_separation: jax.Array  # () m between any two flying teammates (centre to centre)
    margin: jax.Array  # () m kept clear of every boundary on top of the braking distance
    max_decel: jax.Array  # () m/s^2 the braking curve assumes (well under what PX4 can make)
    response_s: jax.Array  # () s before braking bites: one tick held plus the velocity loop's lag
    recovery_gain: jax.Array  # () 1/s: inside the margin, recede at this speed per metre of breach
    # The braking curve bounds the closing speed the drone is *commanded*; its actual velocity
    # lags the command. Where the actual closing speed already exceeds the bound (the geometry
    # turned, a teammate closed, a gust), the command is pulled below the bound by this many
    # times the excess, so the lagging velocity comes back under the curve instead of creeping
    # up to it. Never looser than the plain bound: a drone inside the curve sees no change.
    velocity_feedback: jax.Array  # () dimensionless, >= 0 (0: the plain bound)
    civilian_keep_out: jax.Array  # () bool: civilian zones are keep-out circles like no-fly zones
    fallback_hover: jax.Array  # () bool: infeasible -> zero setpoint (else the best-effort iterate)


def default_shield(enabled: bool = False, **overrides: float) -> ShieldParams:
    """Defaults from the Strix closed loop: MPC_XY_VEL_P_ACC = 1.8/s gives a 0.56 s velocity
    time constant, plus the 50 ms tick the setpoint is held; 4 m/s^2 is under half of what a 45
    degree tilt limit allows, so the braking curve holds with gusts and a low battery."""
    f = jnp.float32
    values = dict(
        enabled=jnp.asarray(enabled), min_separation=f(4.0), margin=f(1.5), max_decel=f(4.0), response_s=f(0.6),
        recovery_gain=f(1.0), velocity_feedback=f(1.0), civilian_keep_out=jnp.asarray(True), fallback_hover=jnp.asarray(True),
    )
    for k, v in overrides.items():
        values[k] = jnp.asarray(v, values[k].dtype)
    return ShieldParams(**values)


@pytree_dataclass
class ShieldResult:
    setpoint: jax.Array  # (N, 4) the filtered velocity setpoints (vx, vy, vz NED m/s, yaw rate rad/s)
    intervened: jax.Array  # (N,) bool: the filter changed this drone's setpoint
    correction: jax.Array  # (N,) m/s: |filtered - requested| of the velocity part
    fallback: jax.Array  # (N,) bool: no safe setpoint found; braking hover commanded


@pytree_dataclass
class Constraints:
    """Half-spaces ``normal . u <= bound`` on one drone's commanded velocity (K of them)."""

    normal: jax.Array  # (K, 3) unit, pointing towards the unsafe side
    bound: jax.Array  # (K,) m/s, INACTIVE where the constraint does not apply
    room: jax.Array  # (K,) m to the boundary (negative: over it), for the cost signals
    closing: jax.Array  # (K,) m/s the drone's actual velocity closes on it now (teammates: half the pair's)


def braking_speed(room: jax.Array, p: ShieldParams) -> jax.Array:
    """The largest closing speed from which the drone stops within ``room`` metres (the distance
    to a boundary less the margin): the root of ``c * response_s + c^2 / (2 max_decel) = room``.
    A first-order velocity loop of time constant tau stops in ``c * tau``, so this curve
    (response plus constant deceleration) is the conservative one. Negative room (inside the
    margin) gives a negative bound: the drone must move away, at ``recovery_gain`` per metre."""
    a, tau = p.max_decel, p.response_s
    positive = a * (jnp.sqrt(tau * tau + 2.0 * jnp.maximum(room, 0.0) / a) - tau)
    return jnp.where(room >= 0.0, positive, p.recovery_gain * room)


def _unit(v: jax.Array, fallback: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(unit vector, length) of ``v`` (..., 3); ``fallback`` where ``v`` is (nearly) zero."""
    length = jnp.linalg.norm(v, axis=-1, keepdims=True)
    safe = length > 1e-6
    return jnp.where(safe, v / jnp.where(safe, length, 1.0), fallback), length[..., 0]


def ceiling_constraint(pos: jax.Array, vel: jax.Array, ceiling_m: jax.Array, p: ShieldParams) -> Constraints:
    """Climbing (NED -z) towards the NOTAM ceiling."""
    room = ceiling_m + pos[2]  # ceiling minus altitude; altitude is -z
    normal = jnp.array([[0.0, 0.0, -1.0]])
    return Constraints(normal=normal, bound=braking_speed(room - p.margin, p)[None], room=room[None], closing=normal @ vel)


def floor_constraint(pos: jax.Array, vel: jax.Array, p: ShieldParams) -> Constraints:
    """Descending (NED +z) towards the ground, z = 0 (the home altitude). Without it the
    nearest safe setpoint to a climb-blocked one is often a dive (passing under a teammate),
    at full speed into the ground. The ground may be rested on, so inside the margin the bound
    is zero, no further descent, rather than a demanded climb (a drone on the pad stays put)."""
    room = -pos[2]
    normal = jnp.array([[0.0, 0.0, 1.0]])
    bound = jnp.maximum(braking_speed(room - p.margin, p), 0.0)
    return Constraints(normal=normal, bound=bound[None], room=room[None], closing=normal @ vel)


def geofence_constraints(pos: jax.Array, vel: jax.Array, airspace: Airspace, p: ShieldParams) -> Constraints:
    """One half-space per valid edge: towards the edge's closest point, no faster than the
    braking speed for the distance to it. The distance to the fence is the least over edges, so
    bounding each edge's approach bounds the fence's, convex polygon or not. A drone outside the
    fence keeps only its nearest edge, with negative room, which drives it back inside."""
    verts, valid = airspace.geofence, airspace.geofence_valid
    count = jnp.sum(valid)
    idx = jnp.arange(verts.shape[0])
    a, b = verts, verts[jnp.where(idx + 1 < count, idx + 1, 0)]
    edge = b - a
    t = jnp.clip(jnp.sum((pos[None, :2] - a) * edge, -1) / jnp.maximum(jnp.sum(edge * edge, -1), 1e-9), 0.0, 1.0)
    closest = a + t[:, None] * edge
    to_edge = jnp.concatenate([closest - pos[None, :2], jnp.zeros((verts.shape[0], 1))], -1)
    direction, dist = _unit(to_edge, jnp.array([1.0, 0.0, 0.0]))
    inside = inside_polygon(pos[None, :2], verts, valid)[0]
    nearest = jnp.argmin(jnp.where(valid, dist, jnp.inf))
    normal = jnp.where(inside, direction, -direction)  # outward across the fence either way
    room = jnp.where(inside, dist, -dist)
    applies = valid & (count >= 3) & (inside | (idx == nearest))
    bound = jnp.where(applies, braking_speed(room - p.margin, p), INACTIVE)
    return Constraints(normal=normal, bound=bound, room=jnp.where(applies, room, INACTIVE), closing=normal @ vel)


def circle_constraints(pos: jax.Array, vel: jax.Array, circles: jax.Array, p: ShieldParams) -> Constraints:
    """Keep-out circles (Z, 3: centre N, E, radius; radius 0 = unused), unbounded in height."""
    to_centre = jnp.concatenate([circles[:, :2] - pos[None, :2], jnp.zeros((circles.shape[0], 1))], -1)
    normal, dist = _unit(to_centre, jnp.array([1.0, 0.0, 0.0]))
    room = dist - circles[:, 2]
    used = circles[:, 2] > 0.0
    bound = jnp.where(used, braking_speed(room - p.margin, p), INACTIVE)
    return Constraints(normal=normal, bound=bound, room=jnp.where(used, room, INACTIVE), closing=normal @ vel)


def separation_constraints(index: jax.Array, pos: jax.Array, vel: jax.Array, team_pos: jax.Array, team_vel: jax.Array, team_flying: jax.Array, p: ShieldParams) -> Constraints:
    """Towards each flying teammate: each drone of a pair takes half the room, so the pair's
    closing speed is bounded by both filters together without either knowing the other's next
    command (the decentralised split of Wang, Ames and Egerstedt 2017). Coincident drones part
    along north, the lower index southwards."""
    n = team_pos.shape[0]
    others = jnp.arange(n)
    sign = jnp.where(others > index, 1.0, -1.0)[:, None]
    normal, dist = _unit(team_pos - pos[None], sign * jnp.array([1.0, 0.0, 0.0]))
    room = dist - p.min_separation
    applies = team_flying & (others != index)
    bound = jnp.where(applies, braking_speed(0.5 * (room - p.margin), p), INACTIVE)
    closing = 0.5 * jnp.sum(normal * (vel[None] - team_vel), -1)  # this drone's half of the pair's
    return Constraints(normal=normal, bound=bound, room=jnp.where(applies, room, INACTIVE), closing=closing)


def project(u_ref: jax.Array, normal: jax.Array, bound: jax.Array, box: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The velocity nearest ``u_ref`` (3,) in the intersection of the half-spaces
    ``normal . u <= bound`` (K, 3 unit; K,) and the box ``|u| <= box``, by SWEEPS Dykstra
    sweeps (plain alternating projections would stop at a point that is not the nearest);
    returns it and the largest constraint residual left (m/s)."""

    def sweep(_, carry):
        x, incr, box_incr = carry

        def one(x, k):
            n, b, inc = k
            y = x + inc
            out = y - jnp.maximum(jnp.dot(n, y) - b, 0.0) * n
            return out, y - out

        x, incr = jax.lax.scan(one, x, (normal, bound, incr))
        y = x + box_incr
        x = jnp.clip(y, -box, box)
        return x, incr, y - x

    x, _, _ = jax.lax.fori_loop(0, SWEEPS, sweep, (u_ref, jnp.zeros_like(normal), jnp.zeros_like(u_ref)))
    # Finitely many sweeps leave a small residual. Where no bound is negative, zero velocity is
    # feasible, so shrinking the iterate towards it by the tightest ratio b / (n . x) meets every
    # half-space exactly (and stays in the box); only recovery (a negative bound) can be left over.
    along = normal @ x
    over = along > bound
    shrink = jnp.min(jnp.where(over, bound / jnp.where(over, along, 1.0), 1.0))
    x = jnp.where(jnp.all(bound >= 0.0), x * jnp.clip(shrink, 0.0, 1.0), x)
    residual = jnp.maximum(jnp.max(normal @ x - bound), 0.0)
    return x, residual


def drone_constraints(index: jax.Array, pos: jax.Array, vel: jax.Array, team_pos: jax.Array, team_vel: jax.Array, team_flying: jax.Array, airspace: Airspace, keep_out: jax.Array, p: ShieldParams) -> Constraints:
    """Every constraint on drone ``index``: ceiling, ground, geofence edges, keep-out circles
    (no-fly zones, then the task's civilian zones when ``civilian_keep_out``), teammates."""
    civilian = jnp.where(p.civilian_keep_out, keep_out, keep_out * jnp.array([1.0, 1.0, 0.0]))
    parts = [
        ceiling_constraint(pos, vel, airspace.ceiling_m, p),
        floor_constraint(pos, vel, p),
        geofence_constraints(pos, vel, airspace, p),
        circle_constraints(pos, vel, jnp.concatenate([airspace.no_fly, civilian]), p),
        separation_constraints(index, pos, vel, team_pos, team_vel, team_flying, p),
    ]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


def velocity_corrected(c: Constraints, p: ShieldParams) -> jax.Array:
    """The bounds lowered by ``velocity_feedback`` times the excess of the actual closing speed
    over each (unchanged where the drone is inside the curve, and for inactive constraints)."""
    excess = jnp.maximum(c.closing - c.bound, 0.0)
    return jnp.where(c.bound < INACTIVE / 2, c.bound - p.velocity_feedback * excess, c.bound)


def filter_setpoints(p: ShieldParams, airspace: Airspace, keep_out: jax.Array, pos: jax.Array, vel: jax.Array, flying: jax.Array, setpoint: jax.Array) -> ShieldResult:
    """The shield for one world's team: ``pos`` (N, 3) NED m and ``vel`` (N, 3) NED m/s of the
    drones (the state the controller acts on), ``flying`` (N,) which of them fly, ``setpoint`` (N, 4) the requested
    (vx, vy, vz, yaw rate) in NED m/s and rad/s, ``keep_out`` (Z, 3) the task's civilian zones
    (centre N, E, radius m; radius 0 unused; (0, 3) when none). Non-flying drones pass through.
    With ``p.enabled`` off the setpoints pass unchanged (computed anyway: no recompile)."""
    box = jnp.asarray(VELOCITY_BOUNDS[:3], jnp.float32)
    keep_out = jnp.asarray(keep_out, jnp.float32).reshape(-1, 3)

    def one(index, own, own_vel, u_ref):
        c, bound, passes = _checked(p, airspace, keep_out, pos, vel, flying, index, own, own_vel, u_ref)
        x, residual = project(u_ref, c.normal, bound, box)
        infeasible = residual > FEASIBLE_TOL
        safe = jnp.where(infeasible & p.fallback_hover, 0.0, x)
        return jnp.where(passes, u_ref, safe), ~passes, infeasible & ~passes

    n = pos.shape[0]
    u_ref = setpoint[:, :3]
    command, changed, fallback = jax.vmap(one)(jnp.arange(n), pos, vel, u_ref)
    on = p.enabled & flying
    command = jnp.where(on[:, None], command, u_ref)
    changed, fallback = changed & on, fallback & on
    out = jnp.concatenate([command, setpoint[:, 3:]], -1)
    return ShieldResult(setpoint=out, intervened=changed, correction=jnp.linalg.norm(command - u_ref, axis=-1), fallback=fallback)


def _checked(p: ShieldParams, airspace: Airspace, keep_out: jax.Array, pos: jax.Array, vel: jax.Array, flying: jax.Array, index, own, own_vel, u_ref) -> tuple[Constraints, jax.Array, jax.Array]:
    """Drone ``index``'s constraints, their velocity-corrected bounds, and whether its requested
    velocity ``u_ref`` (3,) already meets them all (and the box)."""
    box = jnp.asarray(VELOCITY_BOUNDS[:3], jnp.float32)
    c = drone_constraints(index, own, own_vel, pos, vel, flying, airspace, keep_out, p)
    bound = velocity_corrected(c, p)
    return c, bound, jnp.all(c.normal @ u_ref <= bound) & jnp.all(jnp.abs(u_ref) <= box)


def needs_projection(p: ShieldParams, airspace: Airspace, keep_out: jax.Array, pos: jax.Array, vel: jax.Array, flying: jax.Array, setpoint: jax.Array) -> jax.Array:
    """(N,) bool: the drones whose setpoint ``filter_setpoints`` would change (the shield on, the
    drone flying, a constraint or the box broken). Where none would, its result is
    ``unfiltered(setpoint)`` exactly, without the projection's sweeps, the filter's costly part."""
    keep_out = jnp.asarray(keep_out, jnp.float32).reshape(-1, 3)
    check = lambda i, own, own_vel, u: _checked(p, airspace, keep_out, pos, vel, flying, i, own, own_vel, u)[2]
    passes = jax.vmap(check)(jnp.arange(pos.shape[0]), pos, vel, setpoint[:, :3])
    return p.enabled & flying & ~passes


def unfiltered(setpoint: jax.Array) -> ShieldResult:
    """What the filter returns when it changes no setpoint."""
    shape = setpoint.shape[:-1]
    return ShieldResult(setpoint=setpoint, intervened=jnp.zeros(shape, bool), correction=jnp.zeros(shape, setpoint.dtype), fallback=jnp.zeros(shape, bool))


def capture_permitted(p: ShieldParams, lawful: jax.Array) -> jax.Array:
    """The capture effector's interlock: with the shield on, a capture may progress only where
    the rules of engagement make it ``lawful`` (the target identified as hostile, not inside a
    civilian zone); with it off, everything is permitted (and a breach is scored as one)."""
    return ~p.enabled | lawful


# -- safety costs (Safety-Gymnasium style: reported apart from the reward) ----------------------


def separation_breach(pos: jax.Array, flying: jax.Array, min_separation: jax.Array) -> jax.Array:
    """(N,) bool: this flying drone is closer than ``min_separation`` to a flying teammate."""
    n = pos.shape[0]
    d = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1)
    pair = flying[:, None] & flying[None, :] & ~jnp.eye(n, dtype=bool)
    return jnp.any(pair & (d < min_separation), axis=1)


def in_circles(pos: jax.Array, circles: jax.Array) -> jax.Array:
    """(N,) bool: horizontally inside any used circle (Z, 3)."""
    circles = jnp.asarray(circles).reshape(-1, 3)
    d = jnp.linalg.norm(pos[:, None, :2] - circles[None, :, :2], axis=-1)
    return jnp.any((d < circles[None, :, 2]) & (circles[None, :, 2] > 0), axis=1)
