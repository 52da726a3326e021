"""An episode as an operator sees it, and its recording from a simulated episode.

A ``Track`` is host-side numpy: per tick, every drone's position, velocity, attitude, battery
and whether it flies; the events (every tick an ``event`` term of the reward registry fired, and
crashes), each where it begins; the zones (geofence, no-fly and civilian circles, the NOTAM ceiling); and the geodetic
origin the local NED frame hangs from. Views (Foxglove MCAP, CZML, TAK, the HUD) read Tracks
only, so a live MAVLink flight and a replayed episode draw the same way.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..envs.core import TICK_S

# Stage envs of a curriculum have no geodetic anchor; their tracks hang from this one, and say
# so (``Track.origin_is_default``). Scenario tracks use the scenario's own origin.
DEFAULT_ORIGIN = (0.0, 0.0, 0.0)  # lat deg, lon deg, alt m


@dataclasses.dataclass(frozen=True)
class Event:
    t: float  # s from the start of the episode
    kind: str  # a registry event term's name, or "crash", "success", "failure", "time_limit"
    drone: int  # index into the track's drones, -1 for the team or the episode
    text: str


@dataclasses.dataclass(frozen=True)
class Zone:
    kind: Literal["geofence", "no_fly", "civilian"]
    polygon_ne: np.ndarray | None = None  # (P, 2) N, E metres (geofence)
    circle_ner: tuple[float, float, float] | None = None  # centre N, E and radius, metres
    ceiling_m: float | None = None  # top of the zone (the NOTAM ceiling), None = unbounded


@dataclasses.dataclass(frozen=True)
class Track:
    title: str
    origin: tuple[float, float, float]  # lat deg, lon deg, alt m of the NED frame's origin
    origin_is_default: bool
    t: np.ndarray  # (T,) s
    pos: np.ndarray  # (T, D, 3) NED m
    vel: np.ndarray  # (T, D, 3) NED m/s
    quat: np.ndarray  # (T, D, 4) body FRD -> NED, (w, x, y, z)
    soc: np.ndarray  # (T, D) battery state of charge
    flying: np.ndarray  # (T, D) bool: takes part and has not crashed
    team: tuple[str, ...]  # (D,) "blue" or "red"
    names: tuple[str, ...]  # (D,) "blue-0", "red-3", ...
    events: tuple[Event, ...]
    zones: tuple[Zone, ...]
    ceiling_m: float | None

    @property
    def ticks(self) -> int:
        return int(self.t.shape[0])

    @property
    def drones(self) -> int:
        return int(self.pos.shape[1])

    def geodetic(self) -> np.ndarray:
        """(T, D, 3) latitude deg, longitude deg, altitude m (WGS-84) of every drone."""
        from ..sim import geo

        lat0, lon0, alt0 = self.origin
        n, e, d = (self.pos[..., i].astype(np.float64) for i in range(3))
        lat, lon, alt = geo.ned_to_geodetic(n, e, d, lat0, lon0, alt0)
        return np.stack([lat, lon, alt], axis=-1)


# Registry terms filed as events whose signal is a running quantity (energy spent, progress,
# distance), not a happening: a view shows them as curves, never as event markers.
CONTINUOUS_TERMS = frozenset({
    "energy_efficient", "waypoint_progress", "coverage_progress", "patrol_refresh", "hostile_approach",
    "drop_approach", "capture_progress", "hill_control",
})


def _event_terms(env) -> list[tuple[str, object]]:
    program = env.reward_program
    return [(name, expr) for name, expr, when in zip(program.names, program.expressions, program.whens) if when == "event" and name not in CONTINUOUS_TERMS]


def record_episode(env, params, policy, key: jax.Array, *, title: str, origin: tuple[float, float, float] | None = None) -> Track:
    """Fly one episode through ``envs.rollout.run_episode_traced`` (the evaluation's own loop
    and key scheme: an evaluation's episode i is ``fold_in(root, i)``) and keep every tick, from
    the reset state to the last."""
    ticks = int(params.episode_ticks)
    terms = _event_terms(env)
    frame = lambda s: _frame(env, terms, s)

    @jax.jit
    def run(key):
        # The rollout the evaluation flies, folding each state's frame into buffers at its tick.
        from ..envs.rollout import run_episode_traced

        def fold(buffers, s):
            return jax.tree_util.tree_map(lambda buf, x: buf.at[s.step].set(x), buffers, frame(s))

        proto = jax.eval_shape(lambda: frame(env.reset(key, params)))
        empty = jax.tree_util.tree_map(lambda x: jnp.zeros((ticks + 1, *x.shape), x.dtype), proto)
        last, frames = run_episode_traced(env, params, policy, key, ticks, fold, empty)
        return frames, last.step, env.keep_out(last.params, last.task), last.params.airspace

    frames, last_step, keep_out, airspace = jax.device_get(run(key))
    length = int(last_step) + 1
    f = {k: np.asarray(v)[:length] for k, v in frames.items()}
    team, names = _names(env)
    return _track(title, origin, f, [name for name, _ in terms], names, team, keep_out, airspace)


def _frame(env, terms, s) -> dict:
    """What a track keeps of one state (traceable: ``record_episode`` folds it into buffers
    inside the rollout, ``TrackRecorder`` jits it for states it is handed one by one)."""
    n = env.n_agents
    fly = jnp.concatenate([s.params.team_mask, s.params.adversary_mask]) & ~s.sim.crashed
    ended = s.done | s.truncated
    # The state keeps the tick's signals less the built-ins; they follow from the state.
    signals = {**s.signals, "elapsed_seconds": s.step.astype(jnp.float32) * TICK_S, "max_seconds": s.params.episode_ticks.astype(jnp.float32) * TICK_S,
               "episode_end": ended.astype(jnp.float32), "success": s.success.astype(jnp.float32)}
    fired = jnp.stack([jnp.where(s.params.team_mask, jnp.broadcast_to(expr(signals), (n,)), 0.0) for _, expr in terms], -1) if terms else jnp.zeros((n, 0))
    return dict(pos=s.sim.pos, vel=s.sim.vel, quat=s.sim.quat, soc=s.sim.soc, flying=fly, crashed=s.sim.crashed,
                fired=fired, ended=ended, done=s.done, success=s.success, step=s.step)


def _names(env) -> tuple[tuple[str, ...], tuple[str, ...]]:
    team = tuple(["blue"] * env.n_agents + ["red"] * env.n_adversaries)
    return team, tuple(f"{side}-{i}" for side, i in zip(team, list(range(env.n_agents)) + list(range(env.n_adversaries))))


def _track(title, origin, frames: dict, terms: list[str], names, team, keep_out, airspace, *, ended: bool = True) -> Track:
    t = frames["step"].astype(np.float64) * TICK_S
    zones, ceiling = _zones(airspace, np.asarray(keep_out))
    return Track(
        title=title, origin=tuple(origin) if origin else DEFAULT_ORIGIN, origin_is_default=origin is None,
        t=t, pos=frames["pos"], vel=frames["vel"], quat=frames["quat"], soc=frames["soc"], flying=frames["flying"], team=team, names=names,
        events=tuple(_events(t, frames, terms, names, ended=ended)), zones=tuple(zones), ceiling_m=ceiling,
    )


class TrackRecorder:
    """A Track built from states handed over one at a time, for an episode that is not one
    jitted rollout: a Gymnasium/PettingZoo env stepped from Python (its ``render``), a live
    MAVLink flight (``fly --record``). ``add(state)`` keeps the state's frame on the host;
    ``track()`` is the episode so far (its end event only once the last state is done)."""

    def __init__(self, env, *, title: str, origin: tuple[float, float, float] | None = None) -> None:
        self.env, self.title, self.origin = env, title, origin
        self._terms = _event_terms(env)
        self._frame = jax.jit(lambda s: _frame(env, self._terms, s))
        self._zones_of = jax.jit(lambda s: (env.keep_out(s.params, s.task), s.params.airspace))
        self._frames: list[dict] = []
        self._last = None
        self.started_wall_ns: int | None = None  # wall clock (Unix ns) at the first state: a live episode's epoch

    def __len__(self) -> int:
        return len(self._frames)

    def clear(self) -> None:
        self._frames, self._last, self.started_wall_ns = [], None, None

    def warm(self, state) -> None:
        """Compile the frame for ``state``'s shapes now, keeping nothing (a live flight warms
        up on the ground, where a compile stalls no setpoint stream)."""
        jax.block_until_ready(self._frame(state))
        jax.block_until_ready(self._zones_of(state))

    def add(self, state) -> None:
        if not self._frames:
            self.started_wall_ns = time.time_ns()
        self._frames.append({k: np.asarray(v) for k, v in jax.device_get(self._frame(state)).items()})
        self._last = state

    def track(self, *, origin: tuple[float, float, float] | None = None) -> Track:
        if not self._frames:
            raise ValueError("no states recorded yet: call reset() (or add a state) first")
        frames = {k: np.stack([f[k] for f in self._frames]) for k in self._frames[0]}
        keep_out, airspace = jax.device_get(self._zones_of(self._last))
        team, names = _names(self.env)
        return _track(self.title, origin or self.origin, frames, [name for name, _ in self._terms], names, team, keep_out, airspace, ended=bool(frames["ended"][-1]))


def _events(t, f, terms: list[str], names, *, ended: bool = True) -> list[Event]:
    events: list[Event] = []
    fired = f["fired"]  # (T, N, E)
    on = fired != 0
    rising = on & ~np.concatenate([np.zeros_like(on[:1]), on[:-1]])  # a term that holds for ticks is one event
    for ti, di, ei in zip(*np.nonzero(rising)):
        term = terms[ei]
        events.append(Event(float(t[ti]), term, int(di), f"{names[di]}: {term} ({float(fired[ti, di, ei]):g})"))
    crashed = f["crashed"]
    for ti, di in zip(*np.nonzero(crashed[1:] & ~crashed[:-1])):
        events.append(Event(float(t[ti + 1]), "crash", int(di), f"{names[di]} crashed"))
    end = t[-1]
    if ended:  # an episode still under way (a live flight, a stepped env) has no end event yet
        if f["success"][-1]:
            events.append(Event(float(end), "success", -1, "mission success"))
        elif f["done"][-1]:
            events.append(Event(float(end), "failure", -1, "episode terminated without success"))
        else:
            events.append(Event(float(end), "time_limit", -1, "time limit reached"))
    return sorted(events, key=lambda e: (e.t, e.drone, e.kind))


def _zones(airspace, keep_out: np.ndarray) -> tuple[list[Zone], float | None]:
    ceiling = float(airspace.ceiling_m)
    ceiling = ceiling if ceiling < 9e3 else None  # open_airspace's 1e4 means no ceiling
    zones: list[Zone] = []
    valid = np.asarray(airspace.geofence_valid)
    if valid.sum() >= 3:
        zones.append(Zone("geofence", polygon_ne=np.asarray(airspace.geofence)[valid], ceiling_m=ceiling))
    for n, e, r in np.asarray(airspace.no_fly):
        if r > 0:
            zones.append(Zone("no_fly", circle_ner=(float(n), float(e), float(r))))
    for n, e, r in keep_out.reshape(-1, 3):
        if r > 0:
            zones.append(Zone("civilian", circle_ner=(float(n), float(e), float(r))))
    return zones, ceiling
