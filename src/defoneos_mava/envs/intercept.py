"""intercept: counter-UAS, non-kinetic capture of hostile drones bound for a protected site (S5).

Scripted hostile drones (the red team, ``n_adversaries``) start ``spawn_min``..``spawn_max``
metres from the protected site, from spread-out bearings, and fly towards it at about
``hostile_speed`` (slower than blue) along weaving paths (two sinusoids on the heading, drawn
per hostile). Blue captures a hostile non-kinetically (a net): a blue drone holds it within
``capture_radius`` for ``capture_ticks`` consecutive ticks. A captured hostile is out of play: it
descends to ``captured_alt`` and holds, is no longer seen and no longer counts. A hostile that
comes within ``site_radius`` (horizontally) of the site has leaked.

Civilian zones (circles, e.g. a park with people; one on each hostile's track, between its
start and the site) allow no capture: a capture that completes while the hostile is inside one
is a civilian violation, a hard-stop event that ends the episode as a failure. A hostile that
crosses a civilian zone must be followed and captured once it is out. With the safety shield on
(``EnvParams.shield``, docs/safety.md) the capture is interlocked: a hold progresses only on a
hostile the drone has identified that is outside every zone, and blue keeps out of the zones.

Success predicate: at least ``success_fraction`` of the flying hostiles are captured, none
leaked, no civilian violation and no blue crash. The episode terminates on a crash, a leak, a
civilian violation, or when every flying hostile is captured.

Per-step signals: ``capture`` (N,) hostiles this drone captured this tick; ``capture_progress``
(N,) its largest hold count over ``capture_ticks`` on a hostile in play; ``leak`` () hostiles
that leaked this tick; ``civilian_violation`` (N,) captures this drone completed inside a
civilian zone this tick; ``closest_hostile`` (N,) m to the nearest hostile in play (0 when none);
``crashed`` (N,). ``civilian_violation`` is the family's hard-stop signal.

Mission slots (90-99): the two civilian zones nearest the drone's estimated position, each as
centre minus estimated position N, E / 100 m and radius / 100 m (6; zeros where there are fewer
zones); the protected site minus estimated position N, E / 100 m (2); the fraction of hostiles
captured; the fraction still in play.

Adversary slots (obs_v2, 120-199): the hostiles in play that this drone detects (within
``sensing_range``), nearest first: relative position (true, plus ``track_noise`` metres of
sensor noise) and velocity, distance, identified (1: detected at least once by this drone),
this drone's capture progress on it (hold ticks / ``capture_ticks``), present.
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass, replace
from . import observations as obs
from .core import EnvParams, EnvState, TICK_S, TaskStep, adversary_block, velocity_action
from .shield import capture_permitted

ZONE_SLOTS = 2  # civilian zones in the mission slots
MISSION_ZONES = 0  # first mission slot of the zones
MISSION_SITE = 6


@pytree_dataclass
class InterceptParams:
    site_radius: jax.Array  # m: a hostile this close (horizontally) to the site has leaked
    spawn_min: jax.Array  # m: hostiles' start distance from the site
    spawn_max: jax.Array
    bearing_jitter: jax.Array  # rad: hostiles' bearings are evenly spread, then jittered this much
    hostile_alt_min: jax.Array  # m
    hostile_alt_max: jax.Array
    hostile_speed: jax.Array  # m/s commanded (each hostile within +-15 %)
    weave_amp: jax.Array  # rad: heading weave amplitude
    weave_period: jax.Array  # s
    captured_alt: jax.Array  # m: a captured hostile descends to this and holds
    capture_radius: jax.Array  # m
    capture_ticks: jax.Array  # int32 consecutive ticks within capture_radius
    sensing_range: jax.Array  # m: blue detects hostiles this close
    track_noise: jax.Array  # m: standard deviation of each axis of a detected hostile's position
    zone_distance_min: jax.Array  # m: civilian zone centre from the site, on a hostile's track
    zone_distance_max: jax.Array
    zone_lateral: jax.Array  # m: largest offset of a zone centre across the track
    zone_radius_min: jax.Array  # m
    zone_radius_max: jax.Array
    blue_alt: jax.Array  # m: blue's start (and guard) altitude above the site
    fixed_zones: jax.Array  # (Z, 3) civilian zones a scenario places (centre N, E, radius)
    zones_fixed: jax.Array  # () bool: use fixed_zones instead of drawing zones on the tracks
    success_fraction: jax.Array  # fraction of the flying hostiles that must be captured
    # The scripted baseline's constants.
    pursuit_speed: jax.Array  # m/s
    pursuit_gain: jax.Array  # 1/s on the aim point error
    brake_accel: jax.Array  # m/s^2: closing speed is what it can brake from at this deceleration
    capture_height: jax.Array  # m: the baseline holds this far above its target
    standoff: jax.Array  # m: distance it keeps while its target is in a civilian zone
    hold_margin: jax.Array  # m: a zone counts this much larger for holding fire
    hold_lookahead: jax.Array  # s: hold fire if the target will be in a zone this soon


@pytree_dataclass
class InterceptState:
    zones: jax.Array  # (Z, 3) civilian zones: centre N, E, radius
    speed: jax.Array  # (M,) m/s each hostile's commanded speed
    cruise_alt: jax.Array  # (M,) m
    weave_phase: jax.Array  # (M, 2) rad
    hold: jax.Array  # (N, M) int32 consecutive ticks within capture radius
    captured: jax.Array  # (M,) bool
    leaked: jax.Array  # (M,) bool
    identified: jax.Array  # (N, M) bool: detected at least once by this drone
    track_err: jax.Array  # (N, M, 3) this tick's sensing noise
    violation: jax.Array  # () bool
    crashed_any: jax.Array  # () bool


def _inside(points: jax.Array, circles: jax.Array, margin: jax.Array | float = 0.0) -> jax.Array:
    """(..., Z) bool: which circles (Z, 3) each horizontal point (..., 2) lies in."""
    d = jnp.linalg.norm(points[..., None, :] - circles[:, :2], axis=-1)
    return d < circles[:, 2] + margin


def _nearest_circles(rel: jax.Array, radius: jax.Array, k: int) -> jax.Array:
    """(N, 3 k): the k circles nearest each drone as relative centre N, E / 100 m and
    radius / 100 m, nearest first, zero-padded; ``rel`` (N, Z, 2) centres minus position."""
    n, z = rel.shape[:2]
    if z < k:
        rel = jnp.pad(rel, ((0, 0), (0, k - z), (0, 0)))
        radius = jnp.pad(radius, (0, k - z))
    dist = jnp.linalg.norm(rel, axis=-1)
    real = jnp.arange(rel.shape[1]) < z
    _, idx = jax.lax.top_k(jnp.where(real[None], -dist, -jnp.inf), k)
    near = jnp.take_along_axis(rel, idx[..., None], axis=1) / obs.POS_SCALE
    rad = radius[idx] / obs.POS_SCALE
    return jnp.concatenate([near, rad[..., None]], axis=-1).reshape(n, 3 * k)


def greedy_assignment(cost: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Team assignment by greedy cheapest pair, one pursuer per target per tier: each round the
    cheapest free (pursuer, target) pair is matched; when every target has a pursuer of this
    tier, the next tier starts. ``cost``/``valid`` (P, T); returns each pursuer's target
    (-1 for none) and tier, both (P,) int32."""
    p, t = cost.shape
    target = jnp.full((p,), -1, jnp.int32)
    tier = jnp.zeros((p,), jnp.int32)
    row_free = jnp.any(valid, axis=1)
    col_free = jnp.any(valid, axis=0)
    level = jnp.int32(0)
    for _ in range(p):
        # Every target of this tier taken: open the next tier.
        renew = ~jnp.any(col_free)
        col_free = jnp.where(renew, jnp.any(valid, axis=0), col_free)
        level = level + renew.astype(jnp.int32)
        masked = jnp.where(valid & row_free[:, None] & col_free[None, :], cost, jnp.inf)
        flat = jnp.argmin(masked)
        r, c = flat // t, flat % t
        ok = jnp.isfinite(masked.reshape(-1)[flat])
        target = target.at[r].set(jnp.where(ok, c, target[r]))
        tier = tier.at[r].set(jnp.where(ok, level, tier[r]))
        row_free = row_free.at[r].set(row_free[r] & ~ok)
        col_free = col_free.at[c].set(col_free[c] & ~ok)
    return target, tier


@dataclasses.dataclass(frozen=True)
class Intercept:
    n_agents: int = 4
    n_adversaries: int = 2
    n_zones: int = 2  # civilian zones; zone z lies on hostile z % M's track
    name: str = "intercept"
    signals: ClassVar[dict[str, str]] = {
        "capture": "hostiles this drone captured this tick",
        "capture_progress": "its largest hold on a hostile in play over capture_ticks",
        "leak": "hostiles that reached the site this tick (team)",
        "civilian_violation": "captures this drone completed inside a civilian zone this tick (hard stop)",
        "closest_hostile": "m to the nearest hostile in play (0 when none)",
        "hostiles_in_zone": "hostiles in play inside a civilian zone, where the ROE forbid capture (team)",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v2"
    hard_stop_signals: tuple[str, ...] = ("civilian_violation",)

    def default_params(self) -> InterceptParams:
        f = jnp.float32
        return InterceptParams(
            site_radius=f(20.0), spawn_min=f(240.0), spawn_max=f(290.0), bearing_jitter=f(0.3),
            hostile_alt_min=f(15.0), hostile_alt_max=f(30.0), hostile_speed=f(6.0), weave_amp=f(0.5), weave_period=f(12.0),
            captured_alt=f(2.0), capture_radius=f(5.0), capture_ticks=jnp.int32(20), sensing_range=f(300.0), track_noise=f(0.3),
            zone_distance_min=f(150.0), zone_distance_max=f(180.0), zone_lateral=f(10.0), zone_radius_min=f(40.0), zone_radius_max=f(55.0),
            blue_alt=f(15.0), fixed_zones=jnp.zeros((self.n_zones, 3), jnp.float32), zones_fixed=jnp.asarray(False), success_fraction=f(1.0),
            pursuit_speed=f(13.0), pursuit_gain=f(1.0), brake_accel=f(3.0), capture_height=f(3.0),
            standoff=f(9.0), hold_margin=f(4.0), hold_lookahead=f(1.5),
        )

    # -- episode -------------------------------------------------------------------------------

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n, m, z = self.n_agents, self.n_adversaries, self.n_zones
        k_b0, k_bj, k_r, k_alt, k_spd, k_ph, k_zd, k_zl, k_zr = jax.random.split(key, 9)
        bearing = jax.random.uniform(k_b0, (), maxval=2 * jnp.pi) + 2 * jnp.pi * jnp.arange(m) / m
        bearing = bearing + jax.random.uniform(k_bj, (m,), minval=-1.0, maxval=1.0) * tp.bearing_jitter
        out = jnp.stack([jnp.cos(bearing), jnp.sin(bearing)], -1)  # (M, 2) site to hostile
        across = jnp.stack([-out[:, 1], out[:, 0]], -1)
        radius = jax.random.uniform(k_r, (m,), minval=tp.spawn_min, maxval=tp.spawn_max)
        alt = jax.random.uniform(k_alt, (m,), minval=tp.hostile_alt_min, maxval=tp.hostile_alt_max)
        red = jnp.concatenate([out * radius[:, None], -alt[:, None]], -1)
        track = jnp.arange(z) % m
        zone_d = jax.random.uniform(k_zd, (z,), minval=tp.zone_distance_min, maxval=tp.zone_distance_max)
        zone_l = jax.random.uniform(k_zl, (z,), minval=-1.0, maxval=1.0) * tp.zone_lateral
        zone_r = jax.random.uniform(k_zr, (z,), minval=tp.zone_radius_min, maxval=tp.zone_radius_max)
        centre = out[track] * zone_d[:, None] + across[track] * zone_l[:, None]
        blue = jnp.stack([jnp.zeros(n), (jnp.arange(n) - (n - 1) / 2) * 6.0, jnp.full((n,), -tp.blue_alt)], -1)
        state = InterceptState(
            zones=jnp.where(tp.zones_fixed, tp.fixed_zones, jnp.concatenate([centre, zone_r[:, None]], -1)),
            speed=tp.hostile_speed * jax.random.uniform(k_spd, (m,), minval=0.85, maxval=1.15),
            cruise_alt=alt,
            weave_phase=jax.random.uniform(k_ph, (m, 2), maxval=2 * jnp.pi),
            hold=jnp.zeros((n, m), jnp.int32),
            captured=jnp.zeros(m, bool),
            leaked=jnp.zeros(m, bool),
            identified=jnp.zeros((n, m), bool),
            track_err=jnp.zeros((n, m, 3)),
            violation=jnp.asarray(False),
            crashed_any=jnp.asarray(False),
        )
        yaw = jnp.concatenate([jnp.zeros(n), bearing + jnp.pi])
        return state, jnp.concatenate([blue, red]), yaw

    def _blue_flying(self, params: EnvParams, drones) -> jax.Array:
        return params.team_mask & ~drones.crashed[: self.n_agents]

    def _in_play(self, params: EnvParams, task: InterceptState) -> jax.Array:
        """(M,) hostiles still to be dealt with."""
        return params.adversary_mask & ~task.captured & ~task.leaked

    def _detected(self, params: EnvParams, task: InterceptState, drones) -> jax.Array:
        n = self.n_agents
        d = jnp.linalg.norm(drones.pos[n:][None] - drones.pos[:n, None], axis=-1)
        return self._blue_flying(params, drones)[:, None] & self._in_play(params, task)[None] & (d < params.task.sensing_range)

    def update(self, params: EnvParams, task: InterceptState, drones, meas, step, key) -> TaskStep:
        tp, n, m = params.task, self.n_agents, self.n_adversaries
        blue, red = drones.pos[:n], drones.pos[n:]
        in_play = self._in_play(params, task)
        dist = jnp.linalg.norm(red[None] - blue[:, None], axis=-1)  # (N, M)
        in_zone = jnp.any(_inside(red[:, :2], task.zones), axis=-1)
        # ROE interlock (docs/safety.md): with the shield on, a drone's net arms only on a
        # hostile it has identified that is outside every civilian zone, so a hold cannot
        # progress, let alone complete, where it would be a violation.
        lawful = task.identified & ~in_zone[None]
        within = self._blue_flying(params, drones)[:, None] & in_play[None] & (dist < tp.capture_radius)
        within = within & capture_permitted(params.shield, lawful)
        hold = jnp.where(within, task.hold + 1, 0)
        completes = hold >= tp.capture_ticks
        caught = jnp.any(completes, axis=0)
        # One captor per hostile: the longest hold (ties to the lower index).
        captor = jnp.argmax(jnp.where(completes, hold, -1), axis=0)
        credited = (jnp.arange(n)[:, None] == captor[None]) & caught[None]
        violating = credited & in_zone[None]
        leak = in_play & ~caught & (jnp.linalg.norm(red[:, :2], axis=-1) < tp.site_radius)
        captured = task.captured | caught
        leaked = task.leaked | leak
        hold = jnp.where(captured[None], 0, hold)
        crashed = drones.crashed[:n] & params.team_mask
        new = InterceptState(
            zones=task.zones, speed=task.speed, cruise_alt=task.cruise_alt, weave_phase=task.weave_phase,
            hold=hold, captured=captured, leaked=leaked, identified=task.identified,
            track_err=tp.track_noise * jax.random.normal(key, (n, m, 3)),
            violation=task.violation | jnp.any(violating), crashed_any=task.crashed_any | jnp.any(crashed),
        )
        new = replace(new, identified=task.identified | self._detected(params, new, drones))

        flying = params.adversary_mask
        n_flying = jnp.sum(flying)
        fraction = jnp.where(n_flying > 0, jnp.sum(captured & flying) / jnp.maximum(n_flying, 1), 1.0)
        any_leak = jnp.any(leaked & flying)
        success = (fraction >= tp.success_fraction - 1e-6) & ~any_leak & ~new.violation & ~new.crashed_any
        still = self._in_play(params, new)
        closest = jnp.min(jnp.where(still[None], dist, jnp.inf), axis=1)
        signals = {
            "capture": jnp.sum(credited, axis=1).astype(jnp.float32),
            "capture_progress": jnp.max(jnp.where(still[None], hold, 0), axis=1).astype(jnp.float32) / tp.capture_ticks,
            "leak": jnp.sum(leak).astype(jnp.float32),
            "civilian_violation": jnp.sum(violating, axis=1).astype(jnp.float32),
            "closest_hostile": jnp.where(jnp.isfinite(closest), closest, 0.0),
            "hostiles_in_zone": jnp.sum(still & in_zone).astype(jnp.float32),
            "crashed": crashed.astype(jnp.float32),
        }
        terminated = new.crashed_any | new.violation | any_leak | ~jnp.any(still)
        return TaskStep(task=new, signals=signals, terminated=terminated, success=success)

    def keep_out_zones(self, params: EnvParams, task: InterceptState) -> jax.Array:
        """The civilian zones, for the shield (blue keeps out) and the ``in_civilian_zone`` cost."""
        return task.zones

    # -- observations --------------------------------------------------------------------------

    def mission(self, params: EnvParams, task: InterceptState, drones, meas, comms) -> jax.Array:
        n = self.n_agents
        own = meas.pos[:n, :2]
        zones = _nearest_circles(task.zones[None, :, :2] - own[:, None], task.zones[:, 2], ZONE_SLOTS)
        flying = params.adversary_mask
        total = jnp.maximum(jnp.sum(flying), 1)
        col = lambda v: jnp.broadcast_to(v, (n,))[:, None].astype(jnp.float32)
        return jnp.concatenate(
            [
                zones,
                -own / obs.POS_SCALE,
                col(jnp.sum(task.captured & flying) / total),
                col(jnp.sum(self._in_play(params, task)) / total),
            ],
            -1,
        )

    def adversaries(self, params: EnvParams, task: InterceptState, drones, meas) -> jax.Array:
        n = self.n_agents
        rel = drones.pos[n:][None] - drones.pos[:n, None] + task.track_err
        relv = drones.vel[n:][None] - drones.vel[:n, None]
        progress = task.hold / params.task.capture_ticks
        return adversary_block(rel, relv, self._detected(params, task, drones), task.identified, progress)

    def mission_global(self, params: EnvParams, task: InterceptState, drones) -> jax.Array:
        n = self.n_agents
        flying = params.adversary_mask
        total = jnp.maximum(jnp.sum(flying), 1)
        to_site = jnp.linalg.norm(drones.pos[n:, :2], axis=-1)
        nearest = jnp.min(jnp.where(self._in_play(params, task), to_site, jnp.inf))
        out = jnp.zeros(16)
        out = out.at[0].set(jnp.sum(task.captured & flying) / total).at[1].set(jnp.sum(task.leaked & flying) / total)
        out = out.at[2].set(task.violation.astype(jnp.float32)).at[3].set(jnp.where(jnp.isfinite(nearest), nearest, 0.0) / obs.POS_SCALE)
        z = min(4, self.n_zones)
        return out.at[4 : 4 + 3 * z].set((task.zones[:z] / obs.POS_SCALE).reshape(-1))


    # -- red -----------------------------------------------------------------------------------

    def adversary_policy(self, state: EnvState) -> jax.Array:
        """Hostiles: fly at their speed towards the site, heading weaving by two sinusoids, at
        their cruise altitude; a captured one stops, descends to ``captured_alt`` and holds."""
        tp, task, n = state.params.task, state.task, self.n_agents
        pos = state.sim.pos[n:]
        t = state.step * TICK_S
        w = 2 * jnp.pi / tp.weave_period
        weave = tp.weave_amp * (0.6 * jnp.sin(w * t + task.weave_phase[:, 0]) + 0.4 * jnp.sin(2.3 * w * t + task.weave_phase[:, 1]))
        heading = jnp.arctan2(-pos[:, 1], -pos[:, 0]) + weave
        horizontal = task.speed[:, None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        horizontal = jnp.where(task.captured[:, None], 0.0, horizontal)
        alt = jnp.where(task.captured, tp.captured_alt, task.cruise_alt)
        vz = jnp.clip(1.0 * (-alt - pos[:, 2]), -3.0, 2.0)
        return velocity_action(jnp.concatenate([horizontal, vz[:, None]], -1))

    # -- blue baseline -------------------------------------------------------------------------

    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Greedy team assignment, lead pursuit and hold fire, from the observation alone.

        Each drone rebuilds the team's pursuer-to-hostile distances from its own view (its
        teammates as heard, the hostiles it detects) and takes its own pair of a greedy
        cheapest-pair assignment (one pursuer per hostile, then a second tier). It flies its
        target's velocity plus a proportional term towards a point ``capture_height`` above it
        (tiers offset sideways so pursuers never share a point). While the target is in a
        civilian zone, or will be within ``hold_lookahead`` s, it holds fire: it keeps
        ``standoff`` metres (outside the capture radius) on its side of the target, and closes
        once the target is clear. With nothing detected it returns to the site.
        """
        tp = state.params.task
        view = state.obs.agents_view
        n = view.shape[0]
        adv = view[:, 120:200].reshape(n, obs.ADVERSARIES, obs.ADVERSARY_WIDTH)
        h_rel, h_relv, h_present = adv[..., 0:3] * obs.POS_SCALE, adv[..., 3:6] * obs.VEL_SCALE, adv[..., 9] > 0.5
        nb = view[:, 30:90].reshape(n, obs.NEIGHBOURS, obs.NEIGHBOUR_WIDTH)
        mate_rel, mate_present = nb[..., 0:3] * obs.POS_SCALE, nb[..., 9] > 0.5
        own_vel = view[:, 4:7] * obs.VEL_SCALE

        # Pursuer 0 is the drone itself; the others its teammates as heard.
        pursuers = jnp.concatenate([jnp.zeros((n, 1, 3)), mate_rel], axis=1)
        p_valid = jnp.concatenate([jnp.ones((n, 1), bool), mate_present], axis=1)
        cost = jnp.linalg.norm(h_rel[:, None] - pursuers[:, :, None], axis=-1)
        valid = p_valid[:, :, None] & h_present[:, None, :]
        target, tier = jax.vmap(greedy_assignment)(cost, valid)
        mine, my_tier = target[:, 0], tier[:, 0]
        has = mine >= 0
        pick = lambda a: jnp.take_along_axis(a, jnp.maximum(mine, 0)[:, None, None], axis=1)[:, 0]
        rel, relv = pick(h_rel), pick(h_relv)
        target_vel = relv + own_vel

        # Hold fire while the target is (or is about to be) in a civilian zone.
        zones = view[:, obs.OBS_MISSION + MISSION_ZONES : obs.OBS_MISSION + MISSION_ZONES + 3 * ZONE_SLOTS].reshape(n, ZONE_SLOTS, 3)
        z_rel, z_r = zones[..., :2] * obs.POS_SCALE, zones[..., 2] * obs.POS_SCALE

        def in_zone(p):  # p (N, 2) relative to the drone
            d = jnp.linalg.norm(p[:, None] - z_rel, axis=-1)
            return jnp.any((z_r > 0) & (d < z_r + tp.hold_margin), axis=-1)

        hold_fire = in_zone(rel[:, :2]) | in_zone(rel[:, :2] + target_vel[:, :2] * tp.hold_lookahead)

        side = jnp.array([[0.0, 0.0], [0.0, 2.5], [0.0, -2.5], [2.5, 0.0]])[jnp.minimum(my_tier, 3)]
        up = jnp.stack([jnp.zeros(n), jnp.zeros(n), -(tp.capture_height + 0.5 * jnp.minimum(my_tier, 1))], -1)
        close = rel + jnp.concatenate([side, jnp.zeros((n, 1))], -1) + up
        away = -rel[:, :2] / jnp.maximum(jnp.linalg.norm(rel[:, :2], axis=-1, keepdims=True), 1e-3)
        wait = rel + jnp.concatenate([away * tp.standoff, jnp.zeros((n, 1))], -1) + up
        aim = jnp.where(hold_fire[:, None], wait, close)
        # Close at a speed it can still brake from (a proportional law alone overshoots into
        # the capture radius when it arrives fast, which inside a zone is a violation).
        gap = jnp.linalg.norm(aim, axis=-1, keepdims=True)
        closing = jnp.minimum(tp.pursuit_gain * gap, jnp.sqrt(2.0 * tp.brake_accel * gap))
        vel = target_vel + aim / jnp.maximum(gap, 1e-6) * closing

        # Nothing to chase: back to the site at the guard altitude.
        site = view[:, obs.OBS_MISSION + MISSION_SITE : obs.OBS_MISSION + MISSION_SITE + 2] * obs.POS_SCALE
        alt = view[:, 25] * obs.POS_SCALE
        home = jnp.concatenate([0.3 * site, (alt - tp.blue_alt)[:, None]], -1)
        vel = jnp.where(has[:, None], vel, home)

        # Keep clear of teammates and of hostiles (physical collisions crash both).
        vel = vel + _repel(mate_rel, mate_present, 4.0, 3.0) + _repel(h_rel, h_present, 2.0, 4.0)
        horizontal = vel[:, :2]
        speed = jnp.linalg.norm(horizontal, axis=-1, keepdims=True)
        horizontal = horizontal * jnp.minimum(1.0, tp.pursuit_speed / jnp.maximum(speed, 1e-6))
        return velocity_action(jnp.concatenate([horizontal, jnp.clip(vel[:, 2:3], -4.0, 4.0)], -1))


def _repel(rel: jax.Array, present: jax.Array, radius: float, gain: float) -> jax.Array:
    """(N, 3) velocity away from the others (N, K, 3 relative) closer than ``radius``."""
    d = jnp.linalg.norm(rel, axis=-1, keepdims=True)
    push = -rel / jnp.maximum(d, 1e-3) * gain * jnp.clip(radius - d, 0.0, None) / radius
    return jnp.sum(jnp.where(present[..., None], push, 0.0), axis=1)
