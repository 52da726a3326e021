"""search: area coverage with hidden targets, decoys and re-tasking (S4, SAR payload).

The team searches a square area for hidden targets. A target is found when a drone dwells
``confirm_ticks`` over it (within ``footprint`` metres horizontally, below ``sensing_alt``).
Decoys look like targets from above ``identify_alt``: dwelling over one up there declares it,
a false positive; below ``identify_alt`` the sensor tells it apart. At ``retask_s`` the team is
re-tasked to a new area (``retask_offset`` away): new targets, new decoys, coverage reset.

Success predicate: every target of the area in force at the end is found, and the episode had
no false positive. The episode terminates on a crash, or when, after the re-tasking, every
target of the new area is found.

Per-step signals: ``found`` (N,) targets this drone confirmed this tick; ``false_positive``
(N,) decoys it declared this tick; ``new_coverage`` (N,) cells it covered first this tick;
``progress`` (N,) m it closed on its next sweep point this tick, in N and E (0 on the tick it
reaches one, and on the re-tasking tick, when the point changes); ``reached`` (N,) 1 on the
tick it reaches a sweep point and moves on to the next (the last point of its plan holds it and
never counts); ``misidentifying`` (N,) 1 while it senses from above ``identify_alt``, where a
decoy can pass for a target; ``crashed`` (N,); ``retasked`` () 1 on the tick of the re-tasking.

Mission slots (90-99): the drone's next sweep point (from a lawnmower plan over its strip of the
area) minus its estimated position / 100 m (3); area centre minus estimated position, N and E /
100 m (2); coverage fraction; fraction of targets found; 1 after the re-tasking; false positives
so far over the number of decoys; the search altitude minus the altitude / 10 m (positive below
it; true altitude: a barometer).
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TICK_S, TaskStep, velocity_action


@pytree_dataclass
class SearchParams:
    area: jax.Array  # m, side of the square area
    footprint: jax.Array  # m, sensor footprint radius
    sensing_alt: jax.Array  # m, highest altitude at which the sensor sees anything
    identify_alt: jax.Array  # m, below this a decoy is recognised
    search_alt: jax.Array  # m, the planner's sweep altitude
    confirm_ticks: jax.Array  # ticks of dwell that confirm a detection
    retask_s: jax.Array  # s
    retask_offset: jax.Array  # (2,) m, N and E shift of the new area's centre
    reach_radius: jax.Array  # m, sweep point reached (horizontally)


@pytree_dataclass
class SearchState:
    centre: jax.Array  # (2,) area centre N, E
    targets: jax.Array  # (T, 2)
    decoys: jax.Array  # (C, 2)
    found: jax.Array  # (T,) bool
    declared: jax.Array  # (C,) bool: decoy declared as a target (a false positive)
    dwell: jax.Array  # (N, T) int32
    decoy_dwell: jax.Array  # (N, C) int32
    covered: jax.Array  # (G, G) bool
    sweep: jax.Array  # (N, L, 3) lawnmower points
    sweep_index: jax.Array  # (N,) int32
    sweep_distance: jax.Array  # (N,) m from the drone to its next sweep point, horizontally
    false_positives: jax.Array  # () int32
    retasked: jax.Array  # () bool
    key: jax.Array  # for the re-tasking draw
    crashed_any: jax.Array


@dataclasses.dataclass(frozen=True)
class Search:
    n_agents: int = 4
    n_targets: int = 3
    n_decoys: int = 2
    grid: int = 12  # coverage cells per side
    lanes: int = 2  # lawnmower lanes per drone strip
    name: str = "search"
    signals: ClassVar[dict[str, str]] = {
        "found": "targets this drone confirmed this tick",
        "false_positive": "decoys this drone declared as targets this tick",
        "new_coverage": "cells this drone covered first this tick",
        "new_area_km2": "km^2 this drone covered first this tick",
        "revisit": "1 while this drone sweeps a cell already covered",
        "progress": "m this drone closed on its next sweep point this tick, in N and E",
        "reached": "1 on the tick this drone reached a sweep point and moved on to its next",
        "misidentifying": "1 while this drone senses from above identify_alt, where a decoy can pass for a target",
        "crashed": "1 on the tick this drone crashed",
        "retasked": "1 on the tick of the re-tasking (team)",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()

    def default_params(self) -> SearchParams:
        f = jnp.float32
        return SearchParams(
            area=f(60.0), footprint=f(6.0), sensing_alt=f(25.0), identify_alt=f(12.0), search_alt=f(10.0),
            confirm_ticks=jnp.int32(4), retask_s=f(30.0), retask_offset=jnp.array([0.0, 80.0], jnp.float32), reach_radius=f(3.0),
        )

    def _plan(self, tp: SearchParams, centre: jax.Array) -> jax.Array:
        """(N, 2 * lanes, 3): each drone sweeps its own north-south strip, lane by lane."""
        n, lanes = self.n_agents, self.lanes
        strip = tp.area / n
        lane_e = (jnp.arange(n)[:, None] * strip + (jnp.arange(lanes)[None, :] + 0.5) * strip / lanes) - tp.area / 2
        south, north = centre[0] - tp.area / 2, centre[0] + tp.area / 2
        # Each lane runs south to north or back, alternately: its two end points' north values.
        northbound = (jnp.arange(lanes) % 2 == 0)[None, :, None]
        lane_n = jnp.where(northbound, jnp.array([south, north]), jnp.array([north, south]))  # (1, lanes, 2)
        pts_n = jnp.broadcast_to(lane_n, (n, lanes, 2)).reshape(n, 2 * lanes)
        pts_e = jnp.repeat(lane_e + centre[1], 2, axis=1)
        return jnp.stack([pts_n, pts_e, jnp.full_like(pts_n, -tp.search_alt)], -1)

    def _draw_area(self, key, tp: SearchParams, centre: jax.Array):
        k_t, k_d = jax.random.split(key)
        half = tp.area / 2 - 2.0
        targets = centre + jax.random.uniform(k_t, (self.n_targets, 2), minval=-half, maxval=half)
        decoys = centre + jax.random.uniform(k_d, (self.n_decoys, 2), minval=-half, maxval=half)
        return targets, decoys

    def spawn(self, key, params: EnvParams):
        tp = params.task
        k_area, k_next = jax.random.split(key)
        centre = jnp.zeros(2)
        targets, decoys = self._draw_area(k_area, tp, centre)
        n = self.n_agents
        start = jnp.stack([jnp.full((n,), -tp.area / 2 - 5.0), (jnp.arange(n) - (n - 1) / 2) * 6.0, jnp.full((n,), -tp.search_alt)], -1)
        sweep = self._plan(tp, centre)
        state = SearchState(
            centre=centre, targets=targets, decoys=decoys,
            found=jnp.zeros(self.n_targets, bool), declared=jnp.zeros(self.n_decoys, bool),
            dwell=jnp.zeros((n, self.n_targets), jnp.int32), decoy_dwell=jnp.zeros((n, self.n_decoys), jnp.int32),
            covered=jnp.zeros((self.grid, self.grid), bool), sweep=sweep, sweep_index=jnp.zeros(n, jnp.int32),
            sweep_distance=jnp.linalg.norm(start[:, :2] - sweep[:, 0, :2], axis=-1), false_positives=jnp.int32(0), retasked=jnp.asarray(False), key=k_next, crashed_any=jnp.asarray(False),
        )
        return state, start, jnp.zeros(n)

    def update(self, params: EnvParams, task: SearchState, drones, meas, step, key) -> TaskStep:
        tp = params.task
        flying = params.team_mask & ~drones.crashed
        alt = -drones.pos[:, 2]
        sees = flying & (alt < tp.sensing_alt)
        ne = drones.pos[:, :2]

        def over(points):  # (N, P): within the footprint of each point
            d = jnp.linalg.norm(ne[:, None, :] - points[None, :, :], axis=-1)
            return sees[:, None] & (d < tp.footprint)

        dwell = jnp.where(over(task.targets), task.dwell + 1, 0)
        confirmed = (dwell >= tp.confirm_ticks) & ~task.found[None, :]
        found = task.found | jnp.any(confirmed, axis=0)
        high = (alt >= tp.identify_alt)[:, None]
        decoy_dwell = jnp.where(over(task.decoys) & high, task.decoy_dwell + 1, 0)
        declares = (decoy_dwell >= tp.confirm_ticks) & ~task.declared[None, :]
        declared = task.declared | jnp.any(declares, axis=0)
        new_fp = jnp.sum(jnp.any(declares, axis=0).astype(jnp.int32))

        cell = jnp.floor((ne - (task.centre - tp.area / 2)) / tp.area * self.grid).astype(jnp.int32)
        inside = sees & jnp.all((cell >= 0) & (cell < self.grid), axis=-1)
        cell = jnp.clip(cell, 0, self.grid - 1)
        first = inside & ~task.covered[cell[:, 0], cell[:, 1]]
        covered = task.covered.at[cell[:, 0], cell[:, 1]].max(inside)

        sweep_index, sweep_distance, progress, reached = self._follow_plan(tp, task.sweep, task.sweep_index, task.sweep_distance, drones.pos, flying)

        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        new = SearchState(
            centre=task.centre, targets=task.targets, decoys=task.decoys, found=found, declared=declared,
            dwell=dwell, decoy_dwell=decoy_dwell, covered=covered, sweep=task.sweep, sweep_index=sweep_index, sweep_distance=sweep_distance,
            false_positives=task.false_positives + new_fp, retasked=task.retasked, key=task.key, crashed_any=crashed_any,
        )
        # Re-tasking: a new area, new targets and decoys, a new plan, coverage reset.
        retask_now = ~task.retasked & (step * TICK_S >= tp.retask_s)
        centre_b = task.centre + tp.retask_offset
        targets_b, decoys_b = self._draw_area(task.key, tp, centre_b)
        n = self.n_agents
        sweep_b = self._plan(tp, centre_b)
        moved = SearchState(
            centre=centre_b, targets=targets_b, decoys=decoys_b,
            found=jnp.zeros(self.n_targets, bool), declared=jnp.zeros(self.n_decoys, bool),
            dwell=jnp.zeros((n, self.n_targets), jnp.int32), decoy_dwell=jnp.zeros((n, self.n_decoys), jnp.int32),
            covered=jnp.zeros((self.grid, self.grid), bool), sweep=sweep_b, sweep_index=jnp.zeros(n, jnp.int32),
            sweep_distance=jnp.linalg.norm(drones.pos[:, :2] - sweep_b[:, 0, :2], axis=-1), false_positives=new.false_positives, retasked=jnp.asarray(True), key=task.key, crashed_any=crashed_any,
        )
        new = jax.tree_util.tree_map(lambda b, a: jnp.where(retask_now, b, a), moved, new)
        all_found = jnp.all(new.found)
        success = all_found & (new.false_positives == 0) & ~crashed_any
        signals = {
            "found": jnp.sum(confirmed, axis=1).astype(jnp.float32),
            "false_positive": jnp.sum(declares, axis=1).astype(jnp.float32),
            "new_coverage": first.astype(jnp.float32),
            "new_area_km2": first.astype(jnp.float32) * (tp.area / self.grid) ** 2 / 1e6,
            "revisit": (inside & ~first).astype(jnp.float32),
            "progress": jnp.where(retask_now, 0.0, progress),
            "reached": jnp.where(retask_now, 0.0, reached),
            "misidentifying": (sees & high[:, 0]).astype(jnp.float32),
            "crashed": crashed.astype(jnp.float32),
            "retasked": retask_now.astype(jnp.float32),
        }
        return TaskStep(task=new, signals=signals, terminated=crashed_any | (new.retasked & all_found), success=success)

    @staticmethod
    def _follow_plan(tp: SearchParams, sweep, index, distance, pos, flying):
        """Advance each drone's sweep point once it is reached: (index, distance to the point, m
        closed, 1 where the drone reached a point and moved on this tick)."""
        # The plan is a ground track: reaching a point and closing on it are judged in N and E,
        # so a drone flying below the sweep altitude (decoys are told apart lower down) still
        # follows it.
        last = sweep.shape[1] - 1
        point = jnp.take_along_axis(sweep, index[:, None, None], axis=1)[:, 0]
        dist = jnp.linalg.norm(pos[:, :2] - point[:, :2], axis=-1)
        reached = dist < tp.reach_radius
        new_index = jnp.minimum(index + reached.astype(jnp.int32), last)
        new_point = jnp.take_along_axis(sweep, new_index[:, None, None], axis=1)[:, 0]
        # Closing on the point counts; the jump to the next point on arrival does not.
        progress = jnp.where(reached | ~flying, 0.0, distance - dist)
        # The last point holds the drone: arriving there again and again must not pay again.
        moved_on = reached & flying & (index < last)
        return new_index, jnp.linalg.norm(pos[:, :2] - new_point[:, :2], axis=-1), progress, moved_on.astype(jnp.float32)

    def mission(self, params: EnvParams, task: SearchState, drones, meas, comms) -> jax.Array:
        tp = params.task
        n = self.n_agents
        pt = jnp.take_along_axis(task.sweep, task.sweep_index[:, None, None], axis=1)[:, 0]
        rel = (pt - meas.pos) / obs.POS_SCALE
        centre = (task.centre[None, :] - meas.pos[:, :2]) / obs.POS_SCALE
        col = lambda v: jnp.broadcast_to(v, (n,))[:, None].astype(jnp.float32)
        return jnp.concatenate(
            [
                rel,
                centre,
                col(jnp.mean(task.covered)),
                col(jnp.mean(task.found)),
                col(task.retasked),
                col(task.false_positives / max(self.n_decoys, 1)),
                (tp.search_alt + drones.pos[:, 2:3]) / 10.0,
            ],
            -1,
        )

    def mission_global(self, params: EnvParams, task: SearchState, drones) -> jax.Array:
        out = jnp.zeros(16)
        out = out.at[:2].set(task.centre / obs.POS_SCALE).at[2].set(jnp.mean(task.covered)).at[3].set(jnp.mean(task.found))
        out = out.at[4].set(task.retasked.astype(jnp.float32)).at[5].set(task.false_positives.astype(jnp.float32))
        t = min(3, self.n_targets)
        return out.at[6 : 6 + 2 * t].set(((task.targets[:t] - task.centre) / obs.POS_SCALE).reshape(-1))


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Lawnmower: fly the planner's next sweep point at up to 8 m/s."""
        m = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 3] * obs.POS_SCALE
        dist = jnp.linalg.norm(m, axis=-1, keepdims=True)
        vel = m / jnp.maximum(dist, 1e-6) * jnp.clip(1.5 * dist, 0.0, 8.0)
        return velocity_action(vel)
