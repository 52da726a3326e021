"""escort: convoy escort on a road, scouting for ground threats and IEDs (brochure: convoy escort).

A convoy of ``n_vehicles`` ground vehicles, ``vehicle_gap`` metres apart, drives a road (a
polyline of ``road_vertices`` points from the mission origin, a random heading and random bends)
at ``convoy_speed``, from ``lead_start`` metres along it to its end, ``road_length`` metres.
Beside the road lie ``n_threats`` hidden threat zones (ambush teams: circles of ``threat_radius``
whose centres are ``threat_offset`` off the road's centre line, always less than the radius, so
the road crosses every zone); on it lie ``n_ieds`` hidden IEDs. All are spread over the stretch
from ``hazard_from`` to ``hazard_margin`` before the end, so the convoy meets each of them.

A threat zone is detected (reported; the convoy then avoids it safely) as soon as a drone flies
within ``detect_range`` metres of its centre, horizontally, below ``detect_alt``. An IED is
spotted by a drone within ``ied_spot_range`` below ``ied_spot_alt``, and marked once a drone has
dwelt ``mark_ticks`` consecutive ticks within ``mark_radius`` of it below ``mark_alt``. Nothing
models weapons: the convoy is hit when a vehicle enters a threat zone not detected yet, or comes
within ``ied_standoff`` of an IED not marked yet.

Success predicate: the lead vehicle reaches the end of the road, the convoy was never hit, every
IED is marked, and no drone crashed. The episode terminates on arrival, on a hit or on a crash.

Per-step signals: ``threat_detected`` (N,) threat zones this drone detected first this tick;
``ied_marked`` (N,) IEDs it marked this tick; ``convoy_hit`` () 1 on the tick the convoy is hit;
``escort_distance`` (N,) m from the drone to its escort slot; ``progress`` () fraction of the
road the lead vehicle has driven; ``crashed`` (N,).

Escort slots: drone k's slot is ``slot_ahead[k]`` metres along the road from the lead vehicle,
``slot_side[k]`` metres to the right of the road (left when negative), ``slot_alt[k]`` metres up.
By default drones 0 and 1 scout 60 and 30 m ahead over the road, low; the others flank the lead.

Mission slots (90-99): the drone's escort slot minus its estimated position / 100 m (3); the
known, unmarked IED it should mark (the nearest one for which it is the nearest teammate, as
heard over comms, else the nearest one at all) minus its estimated position, N and E / 100 m
(2; zero when none is known); 1 when that IED is this drone's to mark; the convoy's velocity,
N and E / 15 m/s (2); the fraction of the road driven; the fraction of hazards cleared (threat
zones detected and IEDs marked).
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TICK_S, TaskStep, velocity_action
from .patrol import along_polyline

MAX_ESCORT_SPEED = 12.0  # m/s horizontally, the scripted escort's limit


def right_of(tangent: jax.Array) -> jax.Array:
    """Unit vectors (..., 2) to the right of road tangents (..., 2), N-E seen from above."""
    return jnp.stack([-tangent[..., 1], tangent[..., 0]], -1)


@pytree_dataclass
class EscortParams:
    road_length: jax.Array  # m
    road_bend: jax.Array  # rad, largest turn at each inner road vertex
    convoy_speed: jax.Array  # m/s
    vehicle_gap: jax.Array  # m between consecutive vehicles
    lead_start: jax.Array  # m along the road where the lead vehicle starts
    hazard_from: jax.Array  # m along the road where hazards may begin
    hazard_margin: jax.Array  # m before the road's end where hazards stop
    threat_radius: jax.Array  # (2,) m, range of the zones' radii
    threat_offset: jax.Array  # (2,) m, range of the zone centres' distance from the road
    detect_range: jax.Array  # m
    detect_alt: jax.Array  # m
    ied_spot_range: jax.Array  # m
    ied_spot_alt: jax.Array  # m
    mark_radius: jax.Array  # m
    mark_alt: jax.Array  # m
    mark_ticks: jax.Array  # int32 consecutive ticks of dwell that mark an IED
    ied_standoff: jax.Array  # m: an unmarked IED hits the convoy this close
    slot_ahead: jax.Array  # (N,) m along the road from the lead vehicle
    slot_side: jax.Array  # (N,) m to the right of the road
    slot_alt: jax.Array  # (N,) m, also the spawn altitude
    launch_side: jax.Array  # m to the right of the road where the drones spawn


@pytree_dataclass
class EscortState:
    road: jax.Array  # (R, 2) N, E vertices
    hazards: jax.Array  # (H, 2) centres: threat zones first, then IEDs
    danger_radius: jax.Array  # (H,) m: the convoy is hit inside it unless the hazard is cleared
    is_ied: jax.Array  # (H,) bool
    spotted: jax.Array  # (H,) bool
    cleared: jax.Array  # (H,) bool: threat zone detected, IED marked
    dwell: jax.Array  # (N, H) int32 consecutive ticks over each IED
    lead_s: jax.Array  # () m along the road
    hit: jax.Array  # () bool
    crashed_any: jax.Array  # () bool


@dataclasses.dataclass(frozen=True)
class Escort:
    n_agents: int = 4
    n_threats: int = 1
    n_ieds: int = 0
    n_vehicles: int = 3
    road_vertices: int = 5
    name: str = "escort"
    signals: ClassVar[dict[str, str]] = {
        "threat_detected": "threat zones this drone detected first this tick",
        "ied_marked": "IEDs this drone marked this tick",
        "convoy_hit": "1 on the tick the convoy is hit (team)",
        "convoy_intact": "1 while the convoy has not been hit (team)",
        "escort_distance": "m from this drone to its escort slot",
        "progress": "fraction of the road the lead vehicle has driven (team)",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()  # nothing here breaches rules of engagement

    @property
    def n_hazards(self) -> int:
        return self.n_threats + self.n_ieds

    def default_params(self) -> EscortParams:
        f = jnp.float32
        flank = jnp.arange(max(self.n_agents - 2, 0))
        ahead = jnp.concatenate([jnp.array([60.0, 30.0]), -10.0 * (flank // 2)])[: self.n_agents]
        side = jnp.concatenate([jnp.zeros(2), 15.0 * (1 - 2 * (flank % 2))])[: self.n_agents]
        # Distinct altitudes keep drones crossing each other's paths apart; the scouts fly lowest.
        alt = jnp.concatenate([jnp.array([9.0, 12.0]), 15.0 + 3.0 * (flank // 2)])[: self.n_agents]
        return EscortParams(
            road_length=f(270.0), road_bend=f(0.5), convoy_speed=f(5.0), vehicle_gap=f(10.0), lead_start=f(20.0),
            hazard_from=f(120.0), hazard_margin=f(30.0),
            threat_radius=jnp.array([18.0, 25.0], jnp.float32), threat_offset=jnp.array([6.0, 15.0], jnp.float32),
            detect_range=f(25.0), detect_alt=f(25.0), ied_spot_range=f(12.0), ied_spot_alt=f(15.0),
            mark_radius=f(3.0), mark_alt=f(8.0), mark_ticks=jnp.int32(10), ied_standoff=f(15.0),
            slot_ahead=ahead.astype(jnp.float32), slot_side=side.astype(jnp.float32), slot_alt=alt.astype(jnp.float32), launch_side=f(10.0),
        )

    def _road(self, key, tp: EscortParams) -> jax.Array:
        """(R, 2): equal segments from the origin, a random heading, a random turn at each vertex."""
        k_heading, k_bend = jax.random.split(key)
        segments = self.road_vertices - 1
        turns = jax.random.uniform(k_bend, (segments,), minval=-tp.road_bend, maxval=tp.road_bend).at[0].set(0.0)
        heading = jax.random.uniform(k_heading, (), maxval=2 * jnp.pi) + jnp.cumsum(turns)
        steps = tp.road_length / segments * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        return jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(steps, axis=0)])

    def _hazards(self, key, tp: EscortParams, road: jax.Array):
        """Centres (H, 2) and danger radii (H,): one hazard per stretch of road, in random order."""
        h = self.n_hazards
        k_order, k_arc, k_radius, k_offset, k_side = jax.random.split(key, 5)
        stretch = (tp.road_length - tp.hazard_margin - tp.hazard_from) / h
        bins = jax.random.permutation(k_order, h)
        arc = tp.hazard_from + (bins + jax.random.uniform(k_arc, (h,))) * stretch
        on_road, tangent = along_polyline(road, arc)
        side = jnp.where(jax.random.bernoulli(k_side, 0.5, (h,)), 1.0, -1.0)
        offset = jax.random.uniform(k_offset, (h,), minval=tp.threat_offset[0], maxval=tp.threat_offset[1])
        radius = jax.random.uniform(k_radius, (h,), minval=tp.threat_radius[0], maxval=tp.threat_radius[1])
        is_ied = jnp.arange(h) >= self.n_threats
        centres = on_road + jnp.where(is_ied, 0.0, side * offset)[:, None] * right_of(tangent)
        return centres, jnp.where(is_ied, tp.ied_standoff, radius), is_ied

    def _slots(self, tp: EscortParams, road: jax.Array, lead_s: jax.Array) -> jax.Array:
        """(N, 3) NED escort slots for the lead vehicle at ``lead_s``."""
        point, tangent = along_polyline(road, lead_s + tp.slot_ahead)
        ne = point + tp.slot_side[:, None] * right_of(tangent)
        return jnp.concatenate([ne, -tp.slot_alt[:, None]], -1)

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n, h = self.n_agents, self.n_hazards
        k_road, k_hazards = jax.random.split(key)
        road = self._road(k_road, tp)
        hazards, danger, is_ied = self._hazards(k_hazards, tp, road)
        # A launch line beside the road at the convoy's head, ordered like the slots (scouts first).
        point, tangent = along_polyline(road, tp.lead_start + 10.0 - 5.0 * jnp.arange(n))
        ne = point + tp.launch_side * right_of(tangent)
        start = jnp.concatenate([ne, -tp.slot_alt[:, None]], -1)
        state = EscortState(
            road=road, hazards=hazards, danger_radius=danger, is_ied=is_ied,
            spotted=jnp.zeros(h, bool), cleared=jnp.zeros(h, bool), dwell=jnp.zeros((n, h), jnp.int32),
            lead_s=tp.lead_start, hit=jnp.asarray(False), crashed_any=jnp.asarray(False),
        )
        return state, start, jnp.zeros(n)

    def update(self, params: EnvParams, task: EscortState, drones, meas, step, key) -> TaskStep:
        tp = params.task
        # The convoy's place from the step counter, not accumulated: reset runs one update at step 0 too.
        lead_s = jnp.minimum(tp.lead_start + tp.convoy_speed * step * TICK_S, tp.road_length)
        vehicles, _ = along_polyline(task.road, lead_s - tp.vehicle_gap * jnp.arange(self.n_vehicles))
        flying = params.team_mask & ~drones.crashed
        alt = -drones.pos[:, 2:3]
        ied = task.is_ied[None, :]
        dist = jnp.linalg.norm(drones.pos[:, None, :2] - task.hazards[None], axis=-1)  # (N, H)
        sense_range = jnp.where(ied, tp.ied_spot_range, tp.detect_range)
        sense_alt = jnp.where(ied, tp.ied_spot_alt, tp.detect_alt)
        senses = flying[:, None] & (dist < sense_range) & (alt < sense_alt)
        over = flying[:, None] & ied & (dist < tp.mark_radius) & (alt < tp.mark_alt)
        dwell = jnp.where(over, task.dwell + 1, 0)
        # A threat zone is cleared by being seen, an IED by being dwelt over long enough.
        detects = senses & ~ied & ~task.cleared[None, :]
        marks = (dwell >= tp.mark_ticks) & ~task.cleared[None, :]
        cleared = task.cleared | jnp.any(detects | marks, axis=0)
        spotted = task.spotted | jnp.any(senses, axis=0)
        convoy_dist = jnp.linalg.norm(vehicles[:, None] - task.hazards[None], axis=-1)  # (V, H)
        in_danger = jnp.any(convoy_dist < task.danger_radius[None], axis=0)
        hit_now = ~task.hit & jnp.any(in_danger & ~cleared)
        hit = task.hit | hit_now
        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        arrived = lead_s >= tp.road_length
        ieds_marked = jnp.all(jnp.where(task.is_ied, cleared, True))
        new = EscortState(
            road=task.road, hazards=task.hazards, danger_radius=task.danger_radius, is_ied=task.is_ied,
            spotted=spotted, cleared=cleared, dwell=dwell, lead_s=lead_s, hit=hit, crashed_any=crashed_any,
        )
        slots = self._slots(tp, task.road, lead_s)
        signals = {
            "threat_detected": jnp.sum(detects, axis=1).astype(jnp.float32),
            "ied_marked": jnp.sum(marks, axis=1).astype(jnp.float32),
            "convoy_hit": hit_now.astype(jnp.float32),
            "convoy_intact": (~hit).astype(jnp.float32),
            "escort_distance": jnp.linalg.norm(drones.pos - slots, axis=-1),
            "progress": (lead_s / tp.road_length).astype(jnp.float32),
            "crashed": crashed.astype(jnp.float32),
        }
        success = arrived & ~hit & ieds_marked & ~crashed_any
        return TaskStep(task=new, signals=signals, terminated=arrived | hit | crashed_any, success=success)

    def _ied_to_mark(self, params: EnvParams, task: EscortState, meas, comms) -> tuple[jax.Array, jax.Array]:
        """(N, 2) offset N, E to the IED each drone should mark and (N,) whether it is its own."""
        n = self.n_agents
        known = task.is_ied & task.spotted & ~task.cleared  # (H,)
        # Who is nearest to each IED, as each drone heard its teammates (itself as measured).
        heard = jnp.linalg.norm(comms.pos[:, :, None, :2] - task.hazards[None, None], axis=-1)  # (N, N, H)
        heard = jnp.where(params.team_mask[None, :, None], heard, jnp.inf)
        mine = known[None] & (jnp.argmin(heard, axis=1) == jnp.arange(n)[:, None])  # (N, H)
        offset = task.hazards[None] - meas.pos[:, None, :2]  # (N, H, 2)
        own = jnp.linalg.norm(offset, axis=-1)
        score = jnp.where(known[None], own + jnp.where(mine, 0.0, 1e4), jnp.inf)
        pick = jnp.argmin(score, axis=1)
        chosen = jnp.take_along_axis(offset, pick[:, None, None], axis=1)[:, 0]
        return jnp.where(jnp.any(known), chosen, 0.0), jnp.take_along_axis(mine, pick[:, None], axis=1)[:, 0]

    def _convoy_velocity(self, tp: EscortParams, task: EscortState) -> jax.Array:
        _, tangent = along_polyline(task.road, task.lead_s)
        return jnp.where(task.lead_s < tp.road_length, tp.convoy_speed, 0.0) * tangent

    def mission(self, params: EnvParams, task: EscortState, drones, meas, comms) -> jax.Array:
        tp = params.task
        n = self.n_agents
        ied_offset, ied_mine = self._ied_to_mark(params, task, meas, comms)
        col = lambda v: jnp.broadcast_to(v, (n,))[:, None].astype(jnp.float32)
        velocity = jnp.broadcast_to(self._convoy_velocity(tp, task), (n, 2))
        return jnp.concatenate(
            [
                (self._slots(tp, task.road, task.lead_s) - meas.pos) / obs.POS_SCALE,
                ied_offset / obs.POS_SCALE,
                ied_mine[:, None].astype(jnp.float32),
                velocity / obs.VEL_SCALE,
                col(task.lead_s / tp.road_length),
                col(jnp.mean(task.cleared.astype(jnp.float32))),
            ],
            -1,
        )

    def mission_global(self, params: EnvParams, task: EscortState, drones) -> jax.Array:
        tp = params.task
        lead, _ = along_polyline(task.road, task.lead_s)
        summary = jnp.concatenate(
            [jnp.stack([task.lead_s / tp.road_length, task.hit.astype(jnp.float32)]), self._convoy_velocity(tp, task) / obs.VEL_SCALE]
        )
        # The first three hazards: offset from the lead vehicle, cleared, kind.
        h = min(3, self.n_hazards)
        hazards = jnp.concatenate(
            [(task.hazards[:h] - lead) / obs.POS_SCALE, task.cleared[:h, None].astype(jnp.float32), task.is_ied[:h, None].astype(jnp.float32)], -1
        )
        return jnp.zeros(16).at[:4].set(summary).at[4 : 4 + 4 * h].set(hazards.reshape(-1))


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Hold the escort slot (the convoy's velocity plus a proportional correction); a drone
        whose IED it is flies over it, low, until it is marked."""
        tp = state.params.task
        m = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 10]
        altitude = state.obs.agents_view[:, 25:26] * obs.POS_SCALE  # barometer
        slot = m[:, 0:3] * obs.POS_SCALE
        convoy = jnp.concatenate([m[:, 6:8] * obs.VEL_SCALE, jnp.zeros_like(altitude)], -1)
        escort = convoy + 0.8 * slot
        ied = m[:, 3:5] * obs.POS_SCALE
        mark = jnp.concatenate([jnp.clip(1.0 * ied, -6.0, 6.0), jnp.clip(altitude - 0.5 * tp.mark_alt, -3.0, 3.0)], -1)
        vel = jnp.where(m[:, 5:6] > 0.5, mark, escort)
        speed = jnp.linalg.norm(vel[:, :2], axis=-1, keepdims=True)
        horizontal = vel[:, :2] * jnp.minimum(1.0, MAX_ESCORT_SPEED / jnp.maximum(speed, 1e-6))
        return velocity_action(jnp.concatenate([horizontal, jnp.clip(vel[:, 2:3], -3.0, 3.0)], -1))
