"""payload: contested payload delivery under electronic warfare (S5).

Blue drones take off from a base at the origin, lined up by sortie (the drones bound for one
zone), each carrying a payload to its drop zone (drone i to zone i % D; ``n_drop_zones`` zones
``dz_distance_min``..``dz_distance_max`` metres away, spread ``dz_spread`` rad apart in bearing).
The drones of a sortie have planned cruise layers ``layer_spacing`` apart. A drop happens when a
carrying drone is within ``dz_radius`` of its zone's centre (horizontally), below ``drop_alt``
and slower than ``drop_speed``: the payload is delivered. The physics does not model the
payload's mass.

Scripted red interceptors (``n_adversaries``) guard the drop zones: red k patrols an orbit of
``guard_radius`` around zone k % D (the guards of one zone evenly spaced on it). A red drone sees
a blue drone within ``red_detect`` if it flies above ``radar_floor`` (radar), and any blue drone
within ``red_visual``. It chases the carrying blue drones it sees within ``red_leash`` of its
zone (greedy: nearest pairs first, one red per blue while there are enough) at ``red_speed``
(slower than blue), aiming at a point above its target. A red drone that holds a carrying blue
drone within ``capture_radius`` for ``capture_ticks`` consecutive ticks (non-kinetic capture, a
net) takes it out of play: the blue drone is lost with its payload, no longer counts and is no
longer chased.

Electronic warfare (the ``interference`` hook, blue only): inside a jamming zone a drone's
radio fails (its comms links are cut) and its GPS is denied (no fix, position reported as
zero); inside a spoofing zone (one around each of the first ``n_spoof_zones`` drop zones) its
GPS reports a false position: the true one plus an offset in the zone's direction that jumps
to ``spoof_jump`` metres on entry and drifts by ``spoof_drift`` m/s while it stays; the offset
vanishes when it leaves. Each blue drone runs a navigation filter (its own avionics, from what
it senses): it dead-reckons on its velocity estimate and accepts a GPS fix only when it agrees
with the dead-reckoned position within ``nav_gate`` (plus ``nav_gate_growth`` per second
without a fix), blending accepted fixes in with gain ``nav_gain``; so a spoofing jump is
rejected and the drone dead-reckons until the fix is good again.

Success predicate: at least ``success_fraction`` of the flying blue drones delivered their
payload, and no blue drone crashed. The episode terminates on a crash, when every flying blue
drone has delivered or been lost, or when too few payloads are left to meet the predicate.

Per-step signals: ``delivered`` (N,) 1 on the tick this drone drops its payload; ``lost`` (N,)
1 on the tick red captures it; ``distance_to_drop`` (N,) m, true horizontal distance to its drop
zone while it carries (0 otherwise); ``progress`` (N,) m this carrying drone closed this tick on
its drop gap (the horizontal distance to its zone plus its height above the drop altitude, so
the descent counts too); ``jammed`` (N,) inside a jamming zone; ``spoofed`` (N,)
its GPS is spoofed this tick; ``crashed`` (N,).

Mission slots (90-99): base minus the navigation estimate N, E / 100 m (2); the nearest jamming
zone's centre minus the navigation estimate N, E / 100 m and its radius / 100 m (3); the same
for the nearest spoofing zone (3; zeros when there is none); the team's delivered fraction;
the team's lost fraction.

Payload slots (100-119): 0 carrying (1 while the payload is aboard and the drone in play);
1 payload mass / nominal mass (1 while carrying, else 0); 2-3 drop zone centre minus the
navigation estimate N, E / 100 m; 4 that horizontal distance / 100 m; 5 drop zone radius /
100 m; 6 altitude minus the drop altitude / 10 m (barometer); 7 speed / the drop speed limit;
8 delivered; 9 lost; 10 GPS rejected (1 without a fix or while the filter rejects it);
11-13 GPS position minus the navigation estimate N, E, D / 10 m (the filter's innovation; zero
without a fix); 14 time since the last accepted fix / 10 s (at most 6); 15 radio down (jammed);
16-17 drop zone centre minus the GPS position N, E / 100 m (zero without a fix); 18 the largest
red capture progress on this drone (hold ticks / ``capture_ticks``); 19 the drone's planned
cruise altitude / 100 m (``cruise_alt`` plus ``layer_spacing`` per earlier drone of its sortie).

Adversary slots (obs_v2, 120-199): the red interceptors this drone detects (within
``sensing_range``), nearest first: relative position (true plus ``track_noise`` metres of
sensor noise) and velocity, distance, identified (1: detected at least once by this drone),
that red drone's capture progress on this drone, present. Drones out of play detect nothing.
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass, replace
from . import observations as obs
from .core import EnvParams, EnvState, TICK_S, TaskStep, adversary_block, velocity_action

INNOVATION_SCALE = 10.0  # m
FIX_AGE_SCALE = 10.0  # s
# Payload slot indices (100 + k in the observation).
P_CARRYING, P_DZ, P_DISTANCE, P_DELIVERED, P_LOST, P_DZ_GPS, P_CRUISE = 0, 2, 4, 8, 9, 16, 19
MISSION_BASE = 0
DROP_POINT_ANGLE = 1.3  # rad between a sortie's drop points around the zone centre


@pytree_dataclass
class PayloadParams:
    dz_distance_min: jax.Array  # m from the base
    dz_distance_max: jax.Array
    dz_spread: jax.Array  # rad between neighbouring drop zones' bearings
    dz_radius: jax.Array  # m
    drop_alt: jax.Array  # m: a drop needs the drone below this
    drop_speed: jax.Array  # m/s: and slower than this
    cruise_alt: jax.Array  # m: the lowest cruise altitude (the first drone of each sortie)
    layer_spacing: jax.Array  # m: each further drone of a sortie cruises this much higher
    red_speed: jax.Array  # m/s
    red_alt: jax.Array  # m: patrol altitude
    red_detect: jax.Array  # m: red's radar range, for blue drones above the radar floor
    radar_floor: jax.Array  # m: red's radar does not see blue drones below this altitude
    red_visual: jax.Array  # m: red sees any blue drone this close
    red_leash: jax.Array  # m: red chases only blue drones this close to the zone it guards
    guard_radius: jax.Array  # m: red's patrol orbit around its zone
    capture_radius: jax.Array  # m
    capture_ticks: jax.Array  # int32
    sensing_range: jax.Array  # m: blue detects red this close
    track_noise: jax.Array  # m
    jam_radius_min: jax.Array  # m
    jam_radius_max: jax.Array
    jam_along_min: jax.Array  # fraction of the way from base to its drop zone
    jam_along_max: jax.Array
    spoof_radius_min: jax.Array  # m
    spoof_radius_max: jax.Array
    spoof_jitter: jax.Array  # m: spoofing zone centre offset from its drop zone
    spoof_jump: jax.Array  # m: GPS offset on entering a spoofing zone
    spoof_drift: jax.Array  # m/s: its growth while inside
    nav_gate: jax.Array  # m: largest accepted GPS innovation
    nav_gate_growth: jax.Array  # m/s without a fix
    nav_gain: jax.Array  # blend of an accepted fix
    success_fraction: jax.Array
    # The scripted baseline's constants.
    cruise_speed: jax.Array  # m/s
    brake_accel: jax.Array  # m/s^2: approach speed is what it can brake from
    ingress_radius: jax.Array  # m from the zone where it drops to its low layer
    low_alt: jax.Array  # m: the lowest low-level layer (under the red radar floor)
    low_spacing: jax.Array  # m between a sortie's low-level layers
    descent_radius: jax.Array  # m from the zone where it descends below the drop altitude
    evade_radius: jax.Array  # m: red drones closer than this push it away
    evade_gain: jax.Array  # weight of the flight away from them against the pull to the zone
    close_radius: jax.Array  # m: a red drone this close is a threat even when not closing
    commit_radius: jax.Array  # m: over its drop point it ignores red drones farther than this


@pytree_dataclass
class PayloadState:
    dz: jax.Array  # (D, 2) drop zone centres N, E
    jam: jax.Array  # (J, 3) jamming zones: centre N, E, radius
    spoof: jax.Array  # (S, 3) spoofing zones
    spoof_dir: jax.Array  # (S, 3) unit horizontal direction of each zone's false offset
    red_phase: jax.Array  # (M,) rad: patrol orbit phase at t = 0
    carrying: jax.Array  # (N,) bool
    delivered: jax.Array  # (N,) bool
    lost: jax.Array  # (N,) bool
    hold: jax.Array  # (M, N) int32 red's consecutive ticks within capture radius
    identified: jax.Array  # (N, M) bool
    track_err: jax.Array  # (N, M, 3)
    jammed: jax.Array  # (N,) bool this tick
    spoofed: jax.Array  # (N,) bool this tick
    spoof_ticks: jax.Array  # (N,) int32 ticks inside the current spoofing zone
    jam_exposed: jax.Array  # (N,) bool: jammed at some tick of this episode
    gps: jax.Array  # (N, 3) the GPS position as received (after EW; zero without a fix)
    gps_ok: jax.Array  # (N,) bool: a fix this tick
    nav: jax.Array  # (N, 3) the navigation filter's position estimate
    nav_reject: jax.Array  # (N,) bool: no fix accepted this tick
    fix_age: jax.Array  # (N,) s since the last accepted fix
    drop_gap: jax.Array  # (N,) m: horizontal distance to the drop zone plus height above the drop altitude
    crashed_any: jax.Array


def _inside(points: jax.Array, circles: jax.Array) -> jax.Array:
    """(..., Z) bool: which circles (Z, 3) each horizontal point (..., 2) lies in."""
    return jnp.linalg.norm(points[..., None, :] - circles[:, :2], axis=-1) < circles[:, 2]


def _nearest_circle(rel: jax.Array, radius: jax.Array) -> jax.Array:
    """(N, 3): the nearest circle as relative centre N, E / 100 m, radius / 100 m; ``rel``
    (N, Z, 2) centres minus position (zeros when Z = 0)."""
    if rel.shape[1] == 0:
        return jnp.zeros((rel.shape[0], 3))
    i = jnp.argmin(jnp.linalg.norm(rel, axis=-1), axis=1)
    near = jnp.take_along_axis(rel, i[:, None, None], axis=1)[:, 0]
    return jnp.concatenate([near, radius[i][:, None]], -1) / obs.POS_SCALE


def _drop_gap(tp, pos: jax.Array, zone: jax.Array) -> jax.Array:
    """(N,) m a drone at ``pos`` (N, 3 NED) still has to close to drop at ``zone`` (N, 2): the
    horizontal distance plus the height above the drop altitude."""
    return jnp.linalg.norm(pos[:, :2] - zone, axis=-1) + jnp.maximum(-pos[:, 2] - tp.drop_alt, 0.0)


def _rotate(v: jax.Array, angle: jax.Array) -> jax.Array:
    """(N, 2) horizontal vectors turned by ``angle`` (N,) rad."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], -1)


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def _approach(rel: jax.Array, gain: jax.Array, brake: jax.Array, cap: jax.Array) -> jax.Array:
    """Velocity towards ``rel`` at a speed it can still brake from, at most ``cap``."""
    gap = jnp.linalg.norm(rel, axis=-1, keepdims=True)
    return _unit(rel) * jnp.minimum(jnp.minimum(gain * gap, jnp.sqrt(2.0 * brake * gap)), cap)


def _greedy_pairs(cost: jax.Array, valid: jax.Array) -> jax.Array:
    """(R,) int32: for each row its column in a greedy cheapest-pair matching (-1: none)."""
    r, c = cost.shape
    match = jnp.full((r,), -1, jnp.int32)
    row_free, col_free = jnp.ones(r, bool), jnp.ones(c, bool)
    for _ in range(min(r, c)):
        masked = jnp.where(valid & row_free[:, None] & col_free[None, :], cost, jnp.inf)
        flat = jnp.argmin(masked)
        i, j = flat // c, flat % c
        ok = jnp.isfinite(masked.reshape(-1)[flat])
        match = match.at[i].set(jnp.where(ok, j, match[i]))
        row_free = row_free.at[i].set(row_free[i] & ~ok)
        col_free = col_free.at[j].set(col_free[j] & ~ok)
    return match


def _repel(rel: jax.Array, present: jax.Array, radius, gain) -> jax.Array:
    """(N, D) velocity away from the others (N, K, D relative) closer than ``radius``, scaled
    by how far inside it they are."""
    d = jnp.linalg.norm(rel, axis=-1, keepdims=True)
    push = -rel / jnp.maximum(d, 1e-3) * gain * jnp.clip(radius - d, 0.0, None) / jnp.maximum(radius, 1e-6)
    return jnp.sum(jnp.where(present[..., None], push, 0.0), axis=1)


@dataclasses.dataclass(frozen=True)
class Payload:
    n_agents: int = 8
    n_adversaries: int = 4
    n_drop_zones: int = 3
    n_jam_zones: int = 1  # jamming zone j lies on the route to the last drop zones
    n_spoof_zones: int = 2  # spoofing zone s surrounds drop zone s % D
    name: str = "payload"
    signals: ClassVar[dict[str, str]] = {
        "delivered": "1 on the tick this drone drops its payload",
        "delivered_after_jamming": "1 on the tick this drone delivers, having been jammed earlier in the episode",
        "lost": "1 on the tick red captures this drone",
        "distance_to_drop": "m, true horizontal distance to its drop zone while it carries (0 otherwise)",
        "progress": "m this carrying drone closed on its drop gap this tick (horizontal distance to its zone plus height above the drop altitude)",
        "jammed": "1 while inside a jamming zone",
        "spoofed": "1 while its GPS is spoofed",
        "spoof_rejected": "1 on the tick a spoofing jump begins and its navigation filter rejects the fix",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v2"
    hard_stop_signals: tuple[str, ...] = ()

    def default_params(self) -> PayloadParams:
        f = jnp.float32
        return PayloadParams(
            dz_distance_min=f(180.0), dz_distance_max=f(240.0), dz_spread=f(0.7), dz_radius=f(8.0), drop_alt=f(5.0), drop_speed=f(2.0),
            cruise_alt=f(12.0), layer_spacing=f(4.0),
            red_speed=f(9.0), red_alt=f(15.0), red_detect=f(100.0), radar_floor=f(10.0), red_visual=f(25.0),
            red_leash=f(110.0), guard_radius=f(30.0),
            capture_radius=f(4.0), capture_ticks=jnp.int32(20), sensing_range=f(150.0), track_noise=f(0.3),
            jam_radius_min=f(35.0), jam_radius_max=f(50.0), jam_along_min=f(0.45), jam_along_max=f(0.65),
            spoof_radius_min=f(60.0), spoof_radius_max=f(80.0), spoof_jitter=f(15.0), spoof_jump=f(20.0), spoof_drift=f(1.0),
            nav_gate=f(3.0), nav_gate_growth=f(0.1), nav_gain=f(0.3), success_fraction=f(0.75),
            cruise_speed=f(12.0), brake_accel=f(4.0), ingress_radius=f(150.0), low_alt=f(4.0), low_spacing=f(2.5), descent_radius=f(15.0),
            evade_radius=f(40.0), evade_gain=f(3.0), close_radius=f(25.0), commit_radius=f(15.0),
        )

    # -- episode -------------------------------------------------------------------------------

    def _cruise_alt(self, tp: PayloadParams) -> jax.Array:
        """(N,) each drone's planned cruise altitude: the drones of a sortie fly in layers, so
        they never share a height on the way or while they wait."""
        return tp.cruise_alt + tp.layer_spacing * (jnp.arange(self.n_agents) // self.n_drop_zones)

    def _base_layout(self, tp: PayloadParams, dz: jax.Array) -> jax.Array:
        """(N, 3) start positions at the cruise altitudes: each sortie (the drones bound for one
        zone) lined up from the base towards its zone, 7 m apart, so no two routes cross."""
        n, d = self.n_agents, self.n_drop_zones
        i = jnp.arange(n)
        ne = _unit(dz[i % d]) * (10.0 + 7.0 * (i // d))[:, None]
        return jnp.concatenate([ne, -self._cruise_alt(tp)[:, None]], -1)

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n, m, d, nj, ns = self.n_agents, self.n_adversaries, self.n_drop_zones, self.n_jam_zones, self.n_spoof_zones
        k_b, k_dd, k_jr, k_ja, k_sr, k_sj, k_sd, k_ph = jax.random.split(key, 8)
        bearing = jax.random.uniform(k_b, (), maxval=2 * jnp.pi) + (jnp.arange(d) - (d - 1) / 2) * tp.dz_spread
        dist = jax.random.uniform(k_dd, (d,), minval=tp.dz_distance_min, maxval=tp.dz_distance_max)
        dz = jnp.stack([jnp.cos(bearing), jnp.sin(bearing)], -1) * dist[:, None]
        jam_dz = dz[(d - 1 - jnp.arange(nj)) % d]
        along = jax.random.uniform(k_ja, (nj,), minval=tp.jam_along_min, maxval=tp.jam_along_max)
        jam_r = jax.random.uniform(k_jr, (nj,), minval=tp.jam_radius_min, maxval=tp.jam_radius_max)
        jam = jnp.concatenate([jam_dz * along[:, None], jam_r[:, None]], -1)
        spoof_r = jax.random.uniform(k_sr, (ns,), minval=tp.spoof_radius_min, maxval=tp.spoof_radius_max)
        spoof_c = dz[jnp.arange(ns) % d] + jax.random.uniform(k_sj, (ns, 2), minval=-1.0, maxval=1.0) * tp.spoof_jitter
        spoof = jnp.concatenate([spoof_c, spoof_r[:, None]], -1)
        spoof_angle = jax.random.uniform(k_sd, (ns,), maxval=2 * jnp.pi)
        spoof_dir = jnp.stack([jnp.cos(spoof_angle), jnp.sin(spoof_angle), jnp.zeros(ns)], -1)
        # Guards of the same zone patrol its orbit evenly spaced (they would collide otherwise).
        guards_per_zone = -(-m // d)
        phase = jax.random.uniform(k_ph, (d,), maxval=2 * jnp.pi)[jnp.arange(m) % d] + 2 * jnp.pi * (jnp.arange(m) // d) / guards_per_zone
        red = self._patrol_point(tp, dz, phase, jnp.float32(0.0))
        blue = self._base_layout(tp, dz)
        state = PayloadState(
            dz=dz, jam=jam, spoof=spoof, spoof_dir=spoof_dir, red_phase=phase,
            carrying=jnp.ones(n, bool), delivered=jnp.zeros(n, bool), lost=jnp.zeros(n, bool),
            hold=jnp.zeros((m, n), jnp.int32), identified=jnp.zeros((n, m), bool), track_err=jnp.zeros((n, m, 3)),
            jammed=jnp.zeros(n, bool), spoofed=jnp.zeros(n, bool), spoof_ticks=jnp.zeros(n, jnp.int32), jam_exposed=jnp.zeros(n, bool),
            gps=blue, gps_ok=jnp.ones(n, bool), nav=blue, nav_reject=jnp.zeros(n, bool), fix_age=jnp.zeros(n),
            drop_gap=_drop_gap(tp, blue, dz[jnp.arange(n) % d]), crashed_any=jnp.asarray(False),
        )
        return state, jnp.concatenate([blue, red]), jnp.zeros(n + m)

    def _patrol_point(self, tp: PayloadParams, dz: jax.Array, phase: jax.Array, t: jax.Array) -> jax.Array:
        """(M, 3) where each red drone's patrol orbit puts it at time ``t`` (half its speed)."""
        m = phase.shape[0]
        guard = dz[jnp.arange(m) % dz.shape[0]]
        angle = phase + 0.5 * tp.red_speed / tp.guard_radius * t
        ne = guard + tp.guard_radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)
        return jnp.concatenate([ne, jnp.full((m, 1), -tp.red_alt)], -1)

    def _assigned(self, task: PayloadState) -> jax.Array:
        """(N, 2) each drone's drop zone centre."""
        return task.dz[jnp.arange(self.n_agents) % self.n_drop_zones]

    def _electronic_warfare(self, tp: PayloadParams, task: PayloadState, drones, meas):
        """This tick's jamming and spoofing of blue, from where the drones truly are, and the
        GPS fix each drone receives."""
        n = self.n_agents
        ne = drones.pos[:n, :2]
        jammed = jnp.any(_inside(ne, task.jam), axis=-1) if self.n_jam_zones else jnp.zeros(n, bool)
        if self.n_spoof_zones:
            in_spoof = _inside(ne, task.spoof)
            spoofed = jnp.any(in_spoof, axis=-1) & ~jammed
            direction = task.spoof_dir[jnp.argmax(in_spoof, axis=-1)]
        else:
            spoofed, direction = jnp.zeros(n, bool), jnp.zeros((n, 3))
        spoof_ticks = jnp.where(spoofed, task.spoof_ticks + 1, 0)
        offset = direction * (tp.spoof_jump + tp.spoof_drift * spoof_ticks * TICK_S)[:, None]
        gps_ok = meas.pos_valid[:n] & ~jammed
        gps = jnp.where(gps_ok[:, None], meas.pos[:n] + jnp.where(spoofed[:, None], offset, 0.0), 0.0)
        return jammed, spoofed, spoof_ticks, gps, gps_ok

    def _navigate(self, tp: PayloadParams, task: PayloadState, gps, gps_ok, vel):
        """The drone's navigation filter: dead-reckon, accept a fix that agrees with it."""
        predicted = task.nav + vel * TICK_S
        innovation = gps - predicted
        gate = tp.nav_gate + tp.nav_gate_growth * task.fix_age
        accept = gps_ok & (jnp.linalg.norm(innovation, axis=-1) < gate)
        nav = jnp.where(accept[:, None], predicted + tp.nav_gain * innovation, predicted)
        fix_age = jnp.where(accept, 0.0, task.fix_age + TICK_S)
        return nav, ~accept, fix_age

    def _blue_flying(self, params: EnvParams, drones) -> jax.Array:
        return params.team_mask & ~drones.crashed[: self.n_agents]

    def _red_flying(self, params: EnvParams, drones) -> jax.Array:
        return params.adversary_mask & ~drones.crashed[self.n_agents :]

    def _detected(self, params: EnvParams, task: PayloadState, drones) -> jax.Array:
        n = self.n_agents
        d = jnp.linalg.norm(drones.pos[n:][None] - drones.pos[:n, None], axis=-1)
        seeing = self._blue_flying(params, drones) & ~task.lost
        return seeing[:, None] & self._red_flying(params, drones)[None] & (d < params.task.sensing_range)

    def update(self, params: EnvParams, task: PayloadState, drones, meas, step, key) -> TaskStep:
        tp, n, m = params.task, self.n_agents, self.n_adversaries
        jammed, spoofed, spoof_ticks, gps, gps_ok = self._electronic_warfare(tp, task, drones, meas)
        nav, nav_reject, fix_age = self._navigate(tp, task, gps, gps_ok, meas.vel[:n])

        blue = drones.pos[:n]
        carrying = task.carrying & self._blue_flying(params, drones)
        to_drop = jnp.linalg.norm(blue[:, :2] - self._assigned(task), axis=-1)
        drop_gap = _drop_gap(tp, blue, self._assigned(task))
        progress = jnp.where(carrying, task.drop_gap - drop_gap, 0.0)
        speed = jnp.linalg.norm(drones.vel[:n], axis=-1)
        drop = carrying & (to_drop < tp.dz_radius) & (-blue[:, 2] < tp.drop_alt) & (speed < tp.drop_speed)
        carrying = carrying & ~drop
        dist = jnp.linalg.norm(blue[None] - drones.pos[n:][:, None], axis=-1)  # (M, N)
        within = self._red_flying(params, drones)[:, None] & carrying[None] & (dist < tp.capture_radius)
        hold = jnp.where(within, task.hold + 1, 0)
        caught = jnp.any(hold >= tp.capture_ticks, axis=0) & carrying
        carrying = carrying & ~caught
        lost = task.lost | caught
        hold = jnp.where(carrying[None], hold, 0)
        crashed = drones.crashed[:n] & params.team_mask
        new = PayloadState(
            dz=task.dz, jam=task.jam, spoof=task.spoof, spoof_dir=task.spoof_dir, red_phase=task.red_phase,
            carrying=carrying, delivered=task.delivered | drop, lost=lost, hold=hold, identified=task.identified,
            track_err=tp.track_noise * jax.random.normal(key, (n, m, 3)),
            jammed=jammed, spoofed=spoofed, spoof_ticks=spoof_ticks, jam_exposed=task.jam_exposed | jammed,
            gps=gps, gps_ok=gps_ok, nav=nav, nav_reject=nav_reject, fix_age=fix_age, drop_gap=drop_gap,
            crashed_any=task.crashed_any | jnp.any(crashed),
        )
        new = replace(new, identified=task.identified | self._detected(params, new, drones))

        team = params.team_mask
        n_team = jnp.maximum(jnp.sum(team), 1)
        delivered = jnp.sum(new.delivered & team)
        success = (delivered >= tp.success_fraction * n_team - 1e-3) & ~new.crashed_any
        hopeless = delivered + jnp.sum(carrying & team) < tp.success_fraction * n_team - 1e-3
        resolved = jnp.all(~team | new.delivered | new.lost)
        signals = {
            "delivered": drop.astype(jnp.float32),
            "delivered_after_jamming": (drop & task.jam_exposed).astype(jnp.float32),
            "spoof_rejected": (spoofed & nav_reject & (spoof_ticks == 1) & team).astype(jnp.float32),
            "lost": caught.astype(jnp.float32),
            "distance_to_drop": jnp.where(carrying, to_drop, 0.0),
            "progress": progress,
            "jammed": (jammed & team).astype(jnp.float32),
            "spoofed": (spoofed & team).astype(jnp.float32),
            "crashed": crashed.astype(jnp.float32),
        }
        return TaskStep(task=new, signals=signals, terminated=new.crashed_any | resolved | hopeless, success=success)

    def interference(self, params: EnvParams, task: PayloadState, drones, meas, key):
        """Blue's GPS as ``update`` computed it (spoofed or denied), and its radios."""
        n = self.n_agents
        meas = replace(meas, pos=meas.pos.at[:n].set(task.gps), pos_valid=meas.pos_valid.at[:n].set(task.gps_ok))
        return meas, ~task.jammed

    # -- observations --------------------------------------------------------------------------

    def mission(self, params: EnvParams, task: PayloadState, drones, meas, comms) -> jax.Array:
        n = self.n_agents
        own = task.nav[:, :2]
        jam = _nearest_circle(task.jam[None, :, :2] - own[:, None], task.jam[:, 2])
        spoof = _nearest_circle(task.spoof[None, :, :2] - own[:, None], task.spoof[:, 2])
        team = params.team_mask
        n_team = jnp.maximum(jnp.sum(team), 1)
        col = lambda v: jnp.broadcast_to(v, (n,))[:, None].astype(jnp.float32)
        return jnp.concatenate(
            [-own / obs.POS_SCALE, jam, spoof, col(jnp.sum(task.delivered & team) / n_team), col(jnp.sum(task.lost & team) / n_team)],
            -1,
        )

    def payload(self, params: EnvParams, task: PayloadState, drones) -> jax.Array:
        tp, n = params.task, self.n_agents
        dz = self._assigned(task)
        f = lambda b: b.astype(jnp.float32)[:, None]
        to_dz = dz - task.nav[:, :2]
        to_dz_gps = jnp.where(task.gps_ok[:, None], dz - task.gps[:, :2], 0.0)
        innovation = jnp.where(task.gps_ok[:, None], task.gps - task.nav, 0.0)
        speed = jnp.linalg.norm(drones.vel[:n], axis=-1)
        progress = jnp.max(task.hold, axis=0) / tp.capture_ticks
        return jnp.concatenate(
            [
                f(task.carrying),
                f(task.carrying),  # payload mass / nominal: one payload of the nominal mass
                to_dz / obs.POS_SCALE,
                jnp.linalg.norm(to_dz, axis=-1, keepdims=True) / obs.POS_SCALE,
                jnp.broadcast_to(tp.dz_radius / obs.POS_SCALE, (n, 1)),
                (-drones.pos[:n, 2:3] - tp.drop_alt) / 10.0,
                (speed / tp.drop_speed)[:, None],
                f(task.delivered),
                f(task.lost),
                f(task.nav_reject),
                innovation / INNOVATION_SCALE,
                jnp.minimum(task.fix_age / FIX_AGE_SCALE, 6.0)[:, None],
                f(task.jammed),
                to_dz_gps / obs.POS_SCALE,
                progress[:, None],
                self._cruise_alt(tp)[:, None] / obs.POS_SCALE,
            ],
            -1,
        )

    def adversaries(self, params: EnvParams, task: PayloadState, drones, meas) -> jax.Array:
        n = self.n_agents
        rel = drones.pos[n:][None] - drones.pos[:n, None] + task.track_err
        relv = drones.vel[n:][None] - drones.vel[:n, None]
        progress = task.hold.T / params.task.capture_ticks
        return adversary_block(rel, relv, self._detected(params, task, drones), task.identified, progress)

    def mission_global(self, params: EnvParams, task: PayloadState, drones) -> jax.Array:
        team = params.team_mask
        n_team = jnp.maximum(jnp.sum(team), 1)
        out = jnp.zeros(16)
        out = out.at[0].set(jnp.sum(task.delivered & team) / n_team).at[1].set(jnp.sum(task.lost & team) / n_team)
        out = out.at[2].set(jnp.sum(task.carrying & team) / n_team).at[3].set(jnp.sum(task.jammed & team) / n_team)
        d = min(3, self.n_drop_zones)
        out = out.at[4 : 4 + 2 * d].set((task.dz[:d] / obs.POS_SCALE).reshape(-1))
        if self.n_jam_zones:
            out = out.at[10:13].set(task.jam[0] / obs.POS_SCALE)
        if self.n_spoof_zones:
            out = out.at[13:16].set(task.spoof[0] / obs.POS_SCALE)
        return out


    # -- red -----------------------------------------------------------------------------------

    def adversary_policy(self, state: EnvState) -> jax.Array:
        """Interceptors: each patrols its orbit over the zone it guards and chases the carrying
        blue drones it sees (by radar above ``radar_floor`` within ``red_detect``, by eye within
        ``red_visual``) within ``red_leash`` of its zone (greedy: the nearest pairs first, one red
        drone per blue drone while there are enough), aiming at a point above its target (each
        red drone its own, so two never meet) at up to ``red_speed``."""
        tp, task, n, m = state.params.task, state.task, self.n_agents, self.n_adversaries
        pos, vel = state.sim.pos, state.sim.vel
        red, blue, blue_vel = pos[n:], pos[:n], vel[:n]
        patrol = self._patrol_point(tp, task.dz, task.red_phase, state.step * TICK_S)
        guard = task.dz[jnp.arange(m) % self.n_drop_zones]
        d = jnp.linalg.norm(blue[None] - red[:, None], axis=-1)  # (M, N)
        leash = jnp.linalg.norm(blue[None, :, :2] - guard[:, None], axis=-1) < tp.red_leash
        prey = task.carrying & state.params.team_mask & ~state.sim.crashed[:n]
        seen = (d < tp.red_visual) | ((d < tp.red_detect) & (-blue[None, :, 2] > tp.radar_floor))
        chasing = prey[None] & leash & seen
        target = _greedy_pairs(d, chasing)
        # A red drone left without a blue drone of its own doubles up on its nearest.
        target = jnp.where(target >= 0, target, jnp.argmin(jnp.where(chasing, d, jnp.inf), axis=1))
        has = jnp.any(chasing, axis=1)
        angle = 2 * jnp.pi * jnp.arange(m) / m
        offset = jnp.stack([1.5 * jnp.cos(angle), 1.5 * jnp.sin(angle), jnp.full((m,), -2.5)], -1)
        aim = blue[target] + offset
        aim = aim.at[:, 2].set(jnp.minimum(aim[:, 2], -3.0))
        chase = blue_vel[target] + _approach(aim - red, 1.0, 4.0, 2.0 * tp.red_speed)
        go_patrol = _approach(patrol - red, 1.0, 4.0, tp.red_speed)
        v = jnp.where(has[:, None], chase, go_patrol)
        horizontal = v[:, :2] * jnp.minimum(1.0, tp.red_speed / jnp.maximum(jnp.linalg.norm(v[:, :2], axis=-1, keepdims=True), 1e-6))
        return velocity_action(jnp.concatenate([horizontal, jnp.clip(v[:, 2:3], -3.0, 3.0)], -1))

    # -- blue baseline -------------------------------------------------------------------------

    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Fly to the drop zone, ingress low, descend, drop; evade interceptors.

        A carrying drone navigates on payload slots 2-3 (the navigation filter's estimate, which
        rejects spoofed fixes and dead-reckons through jamming) and flies at up to
        ``cruise_speed`` towards a point a few metres inside the zone edge on its side, braking
        so that it arrives slow enough to drop. It cruises at its planned layer; from
        ``ingress_radius`` on it flies its low layer (``low_alt`` plus ``low_spacing`` per
        place in its sortie, under the red radar floor), and below the drop altitude from
        ``descent_radius``. Red drones within ``evade_radius`` that close in on it, or are within
        ``close_radius``, drive it away at full speed (a repulsive vector, weighted ``evade_gain``
        against the pull to the zone); over its drop point it ignores red drones farther than
        ``commit_radius``. Each drone of a sortie has its own drop point (``DROP_POINT_ANGLE``
        apart around the centre). Once delivered it climbs and flies on past the zone; once
        lost it descends and holds.
        """
        tp = state.params.task
        view = state.obs.agents_view
        pay = view[:, 100:120]
        carrying, delivered = pay[:, P_CARRYING] > 0.5, pay[:, P_DELIVERED] > 0.5
        to_dz = pay[:, P_DZ : P_DZ + 2] * obs.POS_SCALE
        return self._fly(tp, view, carrying, delivered, to_dz)

    def _fly(self, tp: PayloadParams, view: jax.Array, carrying, delivered, to_dz) -> jax.Array:
        """The baseline's flight law given its belief of the drop zone (``to_dz`` (N, 2))."""
        n = view.shape[0]
        alt = view[:, 25] * obs.POS_SCALE
        cruise = view[:, 100 + P_CRUISE] * obs.POS_SCALE
        adv = view[:, 120:200].reshape(n, obs.ADVERSARIES, obs.ADVERSARY_WIDTH)
        red_rel, red_present = adv[..., 0:3] * obs.POS_SCALE, adv[..., 9] > 0.5
        nb = view[:, 30:90].reshape(n, obs.NEIGHBOURS, obs.NEIGHBOUR_WIDTH)
        mate_rel, mate_present = nb[..., 0:3] * obs.POS_SCALE, nb[..., 9] > 0.5

        hd = jnp.linalg.norm(to_dz, axis=-1)
        # Its place in the sortie (from its planned cruise layer) gives its low layer and its
        # own drop point, a few metres inside the zone edge (teammates' reported positions are
        # GPS, spoofed near the zone, so it cannot rely on them to keep apart there).
        rank = jnp.round((cruise - tp.cruise_alt) / jnp.maximum(tp.layer_spacing, 1e-6))
        low_layer = tp.low_alt + tp.low_spacing * rank
        base = view[:, obs.OBS_MISSION + MISSION_BASE : obs.OBS_MISSION + MISSION_BASE + 2] * obs.POS_SCALE
        outward = _unit(to_dz - base)  # base to zone
        drop_point = to_dz + _rotate(-outward, (rank - 1.0) * DROP_POINT_ANGLE) * jnp.maximum(tp.dz_radius - 3.0, 0.0)
        pull = _approach(drop_point, 1.0, tp.brake_accel, tp.cruise_speed)
        # Evade the red drones that threaten: closing in, or already close. A guard farther off
        # on its patrol is ignored, and so is every red drone beyond commit_radius once it is
        # over its drop point (the drop is a moment away).
        red_d = jnp.linalg.norm(red_rel, axis=-1)
        closing = -jnp.sum(red_rel * adv[..., 3:6] * obs.VEL_SCALE, axis=-1) / jnp.maximum(red_d, 1e-6)
        threat = red_present & ((closing > 0.5) | (red_d < tp.close_radius))
        push = _repel(red_rel[..., :2], threat, tp.evade_radius, 1.0)
        evading = jnp.any(threat & (red_d < tp.evade_radius), axis=-1)
        dropping = (hd < tp.dz_radius) & jnp.all(~red_present | (red_d > tp.commit_radius), axis=-1)
        # Evading, it runs at full speed, mostly away: a weaker push would settle into a circle
        # with the (slower) chaser on its tail.
        flee = tp.cruise_speed * _unit(tp.evade_gain * _unit(push) + _unit(pull))
        horizontal = jnp.where((evading & ~dropping)[:, None], flee, pull)
        target_alt = jnp.where(hd < tp.ingress_radius, low_layer, cruise)
        # Below the drop altitude only for the drop itself: evading, it keeps its own layer.
        descend = (hd < tp.descent_radius) & (dropping | ~evading)
        target_alt = jnp.where(descend, jnp.minimum(target_alt, tp.drop_alt - 1.5), target_alt)
        carry = jnp.concatenate([horizontal, jnp.clip(0.8 * (alt - target_alt), -3.0, 4.0)[:, None]], -1)

        # Delivered: climb and fly on past the zone, away from the traffic still coming in.
        away = outward * jnp.clip(0.5 * (30.0 - hd), 0.0, 5.0)[:, None]
        done = jnp.concatenate([away, jnp.clip(0.8 * (alt - cruise - 8.0), -3.0, 3.0)[:, None]], -1)
        # Lost (or otherwise out of play): descend to 2 m and hold.
        out = jnp.concatenate([jnp.zeros((n, 2)), jnp.clip(0.8 * (alt - 2.0), -2.0, 2.0)[:, None]], -1)
        vel = jnp.where(carrying[:, None], carry, jnp.where(delivered[:, None], done, out))
        vel = vel + _repel(mate_rel, mate_present, 6.0, 8.0)
        h = vel[:, :2] * jnp.minimum(1.0, tp.cruise_speed / jnp.maximum(jnp.linalg.norm(vel[:, :2], axis=-1, keepdims=True), 1e-6))
        return velocity_action(jnp.concatenate([h, vel[:, 2:3]], -1))
