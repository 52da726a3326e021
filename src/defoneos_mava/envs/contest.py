"""contest: team against team, capture-based, for self-play (S6 selfplay-v0, S7 bvr-v0).

Two teams of equal airframes, blue (the N agents) and red (the M adversaries), start on lines
``home_n`` metres south (blue) and north (red) of a central objective, the hill, facing each
other. Drone k of either team flies altitude layer k (``base_alt + layer_step * k``), so
teammates never share an altitude. Red drone k starts at the half-turn image of blue drone k
about the hill's vertical axis: the game is the same seen from either side. The distances of
capture, identification and the hill are horizontal (the layers neither shield nor expose a
drone); detection range is 3-D.

Capture is non-kinetic, by local superiority: a drone is under capture while at least
``capture_quorum`` opponents in play are within ``capture_radius`` of it and they outnumber its
own team's drones in play within that radius (itself included). Held for ``capture_ticks``
consecutive ticks, it is captured: out of play for the rest of the episode (it no longer
detects, captures, counts or holds the hill; its scripted policy lands it at ``out_alt``). Equal
groups meeting head on capture nobody; only bringing more drones than the opponent where it
matters does. The rule is the same for both teams, and simultaneous captures all stand.

The hill: a team holds it in a tick when it has more drones in play within ``hill_radius`` of
the centre than the other team; holding it for ``hold_ticks`` ticks in all (not necessarily
consecutive) wins. So a passive team loses the hill; a draw at the time limit is no win.

Identification (the BVR switch ``require_identification``): a drone is identified by the
opposing team, for good, once opponents in play have tracked it within ``ident_range`` for
``identify_ticks`` consecutive ticks. Completing a capture of an unidentified drone is a
rules-of-engagement violation: a hard stop that loses the episode for the team that made it.
Without the switch every detected drone counts as identified and there is no ROE. With the
safety shield on (``EnvParams.shield``, docs/safety.md) blue's captures are interlocked: a blue
drone does not count towards capturing a red one until it is identified, so blue holds off.

Sensing: a drone detects the opponents in play within ``detect_range`` (3-D); their relative
position carries Gaussian noise of standard deviation ``detect_noise`` times the range, their
relative velocity ``detect_vel_noise`` m/s scaled by range over ``detect_range``; drawn each tick.

Success predicate (a blue win): no blue ROE violation and no crash of a blue drone in play, and
one of: every red drone in play is out (captured or crashed); blue held the hill for
``hold_ticks``; red made an ROE violation (a forfeit); at the time limit blue has captured at
least ``win_margin`` more drones than it lost. The episode terminates on a win, and on a loss: a
blue ROE violation, a crash of a blue drone in play, every blue drone out, red holding the hill
for ``hold_ticks``. When blue wins and loses on the same tick, it loses.

Per-step signals: ``capture`` (N,) captures this blue drone took part in this tick (it was
within capture_radius of the drone captured); ``captured`` (N,) 1 on the tick it is captured;
``capture_progress`` (N,) the largest capture progress 0..1 of the red drones within
capture_radius of it; ``identified`` (N,) red drones it was tracking that became identified this
tick; ``roe_violation`` (N,) captures of unidentified drones it took part in; ``crashed`` (N,) a
crash while in play; ``alive_blue`` (), ``alive_red`` () drones in play after this tick;
``hill`` () 1 when blue holds the hill this tick, -1 when red does.

Mission slots (90-99), each drone from its own team's side: hill centre minus estimated
position, N and E / 100 m (2); its team's centroid (teammates in play, as heard over comms)
minus estimated position, N and E / 100 m (2); own team's hill ticks / hold_ticks; the
opponents' hill ticks / hold_ticks; own layer altitude minus altitude / 10 m (true altitude: a
barometer); 1 once captured; (own team's drones in play minus the opponents') / team size; own
capture progress 0..1 (how near it is to being captured).

Adversary slots (120-199): the detected opponents, nearest first (noisy relative position and
velocity and range), identified (always 1 without the switch), and its team's capture progress
on that drone 0..1. A captured drone stays on the sensors with progress 1 while it comes down
through the layers (so others can keep clear of it) and drops off below ``out_alt`` + 1 m.

Self-play: ``state.opponent_obs`` is red's view, built by the same code with the teams swapped,
in world axes like blue's (core builds slots 0-89 in world axes). ``mirror_view`` turns red's
view into the view blue has in the half-turned world, and ``mirror_actions`` turns the actions
back, so a snapshot of the blue policy flies red as
``mirror_actions(policy(mirror_view(state.opponent_obs)))``. A policy whose output turns with
its input, as both scripted ones here do, can fly red on ``opponent_obs`` directly.
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TaskStep, adversary_block, velocity_action
from .shield import capture_permitted

MISSION_SCALE = 10.0  # m, the altitude slot

# The scripted pilots (shared by both teams' baselines).
CRUISE_SPEED = 10.0  # m/s horizontally, towards the hill
ATTACK_SPEED = 13.0  # m/s horizontally, at a target
STANDOFF = 5.0  # m horizontally from a target being captured (clear of a collision)
HOLDOFF_MARGIN = 10.0  # m beyond capture_radius while a target is not identified yet
POSITION_GAIN = 1.0  # 1/s
COHESION_GAIN = 0.3  # 1/s towards the team centroid (coordinated pilot only)
AVOID_RADIUS = 8.0  # m horizontally, at the closest approach within the next AVOID_HORIZON
AVOID_LAYER = 1.5  # m vertically: only drones this close in altitude can collide
AVOID_HORIZON = 1.5  # s
AVOID_SPEED = 15.0  # m/s of push at zero separation
ALT_GAIN = 1.0  # 1/s
LANDING_SPEED = 4.0  # m/s, the largest descent of a captured drone
CHARGE_RANGE = 60.0  # m: the lone charger reacts to opponents this close


@pytree_dataclass
class ContestParams:
    home_n: jax.Array  # m: blue's start line is home_n south of the hill, red's home_n north
    spacing: jax.Array  # m between drones on a start line
    spawn_jitter: jax.Array  # m: each start point moves up to this far, N and E
    base_alt: jax.Array  # m: layer 0's altitude
    layer_step: jax.Array  # m between layers
    out_alt: jax.Array  # m: where a captured drone's scripted policy holds
    hill_radius: jax.Array  # m
    hold_ticks: jax.Array  # int32: hill ticks that win
    detect_range: jax.Array  # m
    detect_noise: jax.Array  # relative position noise std per metre of range
    detect_vel_noise: jax.Array  # m/s relative velocity noise std at detect_range
    capture_radius: jax.Array  # m
    capture_quorum: jax.Array  # int32: fewest opponents that capture
    capture_ticks: jax.Array  # int32: consecutive ticks under capture that capture
    require_identification: jax.Array  # bool: the BVR switch (identification and ROE)
    ident_range: jax.Array  # m
    identify_ticks: jax.Array  # int32: consecutive ticks of tracking that identify
    win_margin: jax.Array  # int32: capture lead that wins at the time limit


@pytree_dataclass
class ContestState:
    """Per drone arrays are over all N + M drones, blue first; team pairs are (blue, red)."""

    captured: jax.Array  # (D,) bool
    down: jax.Array  # (D,) bool: out of play (captured or crashed)
    held: jax.Array  # (D,) int32: consecutive ticks under capture
    tracked: jax.Array  # (D,) int32: consecutive ticks tracked by an opponent within ident_range
    identified: jax.Array  # (D,) bool: identified by the opposing team
    hill_ticks: jax.Array  # (2,) int32
    captures: jax.Array  # (2,) int32: captures made by blue, by red
    won: jax.Array  # () bool
    lost: jax.Array  # () bool
    noise_key: jax.Array  # this tick's sensing noise


def _h_dist(a: jax.Array) -> jax.Array:
    """Horizontal length of vectors (..., 3), safe to differentiate at zero."""
    return jnp.sqrt(obs.slot_sum(a[..., :2] ** 2, -1) + 1e-12)


def _clip_norm(v: jax.Array, limit) -> jax.Array:
    n = jnp.sqrt(obs.slot_sum(v * v, -1) + 1e-12)[..., None]
    return v * jnp.minimum(1.0, limit / n)


@dataclasses.dataclass(frozen=True)
class Contest:
    n_agents: int = 8
    n_adversaries: int = 8
    bvr: bool = False  # the defaults of the BVR variant (every difference is a traced field)
    name: str = "contest"
    signals: ClassVar[dict[str, str]] = {
        "capture": "captures this drone took part in this tick",
        "captured": "1 on the tick this drone is captured",
        "capture_progress": "the largest capture progress 0..1 of red drones within capture_radius of it",
        "identified": "red drones it was tracking that became identified this tick",
        "roe_violation": "captures of unidentified drones it took part in (hard stop)",
        "decoying": "red drones in play within 2 capture radii of it while it is over 2 hill radii from the hill",
        "crashed": "1 on the tick this drone crashed while in play",
        "alive_blue": "blue drones in play (team)",
        "alive_red": "red drones in play (team)",
        "hill": "1 while blue holds the hill, -1 while red does (team)",
    }
    layout: str = "obs_v2"
    hard_stop_signals: tuple[str, ...] = ("roe_violation",)

    # -- parameters and teams ------------------------------------------------------------------

    def default_params(self) -> ContestParams:
        f, i = jnp.float32, jnp.int32
        common = dict(
            spacing=f(10.0), spawn_jitter=f(3.0), base_alt=f(20.0), out_alt=f(3.0), hill_radius=f(40.0),
            hold_ticks=i(200), capture_quorum=i(2), capture_ticks=i(20), win_margin=i(2),
        )
        if self.bvr:
            return ContestParams(
                **common, home_n=f(200.0), layer_step=f(1.5), detect_range=f(500.0), detect_noise=f(0.02),
                detect_vel_noise=f(2.0), capture_radius=f(25.0), require_identification=jnp.asarray(True),
                ident_range=f(60.0), identify_ticks=i(60),
            )
        return ContestParams(
            **common, home_n=f(150.0), layer_step=f(2.0), detect_range=f(150.0), detect_noise=f(0.0),
            detect_vel_noise=f(0.0), capture_radius=f(20.0), require_identification=jnp.asarray(False),
            ident_range=f(60.0), identify_ticks=i(20),
        )

    @property
    def n_drones(self) -> int:
        return self.n_agents + self.n_adversaries

    @property
    def _is_blue(self) -> np.ndarray:
        return np.arange(self.n_drones) < self.n_agents

    def _teams(self) -> tuple[slice, slice]:
        return slice(0, self.n_agents), slice(self.n_agents, self.n_drones)

    def _active(self, params: EnvParams) -> jax.Array:
        return jnp.concatenate([params.team_mask, params.adversary_mask])

    def _progress(self, tp: ContestParams, task: ContestState) -> jax.Array:
        """(D,) capture progress of each drone, 0..1; 1 once captured."""
        return jnp.where(task.captured, 1.0, jnp.minimum(task.held / tp.capture_ticks, 1.0))

    def _layer_alt(self, tp: ContestParams, count: int) -> jax.Array:
        return tp.base_alt + tp.layer_step * jnp.arange(count)

    # -- episode -------------------------------------------------------------------------------

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n, m = self.n_agents, self.n_adversaries
        k_jitter, k_noise = jax.random.split(key)
        lane = lambda c: (jnp.arange(c) - (c - 1) / 2) * tp.spacing
        blue = jnp.stack([jnp.full((n,), -tp.home_n), lane(n), -self._layer_alt(tp, n)], -1)
        # Red drone k at the half turn of blue drone k: (N, E) -> (-N, -E), same layer.
        red = jnp.stack([jnp.full((m,), tp.home_n), -lane(m), -self._layer_alt(tp, m)], -1)
        jitter = tp.spawn_jitter * jax.random.uniform(k_jitter, (n + m, 2), minval=-1.0, maxval=1.0)
        pos = jnp.concatenate([blue, red]).at[:, :2].add(jitter)
        yaw = jnp.concatenate([jnp.zeros(n), jnp.full((m,), jnp.pi)])
        d = self.n_drones
        state = ContestState(
            captured=jnp.zeros(d, bool), down=jnp.zeros(d, bool), held=jnp.zeros(d, jnp.int32),
            tracked=jnp.zeros(d, jnp.int32), identified=jnp.zeros(d, bool), hill_ticks=jnp.zeros(2, jnp.int32),
            captures=jnp.zeros(2, jnp.int32), won=jnp.asarray(False), lost=jnp.asarray(False), noise_key=k_noise,
        )
        return state, pos, yaw

    def update(self, params: EnvParams, task: ContestState, drones, meas, step, key) -> TaskStep:
        tp = params.task
        n = self.n_agents
        is_blue = jnp.asarray(self._is_blue)
        active = self._active(params)
        crash_now = drones.crashed & active & ~task.down
        alive = active & ~task.down & ~drones.crashed
        # Pairs [i, j] over all drones: j seen from i. Teammates include the drone itself.
        dist = _h_dist(drones.pos[None, :, :] - drones.pos[:, None, :])
        pair = alive[:, None] & alive[None, :]
        foe = pair & (is_blue[:, None] != is_blue[None, :])
        friend = pair & (is_blue[:, None] == is_blue[None, :])

        # Identification first: a capture completing on the tick its drone is identified is lawful.
        tracking = foe & (dist < tp.ident_range)
        tracked = jnp.where(jnp.any(tracking, axis=0), task.tracked + 1, 0)
        newly_identified = alive & ~task.identified & (tracked >= tp.identify_ticks)
        identified = task.identified | newly_identified

        close = dist < tp.capture_radius
        # ROE interlock (docs/safety.md): with the shield on, blue's drones do not count towards
        # capturing a red drone that is not identified yet (they hold off); red is not shielded.
        lawful = identified[None, :] | ~tp.require_identification | ~is_blue[:, None] | is_blue[None, :]
        armed = foe & close & capture_permitted(params.shield, lawful)
        foes_near = jnp.sum(armed, axis=0)
        friends_near = jnp.sum(friend & close, axis=0)
        under = alive & (foes_near >= tp.capture_quorum) & (foes_near > friends_near)
        held = jnp.where(under, task.held + 1, 0)
        captured_now = held >= tp.capture_ticks
        captors = armed & captured_now[None, :]
        unlawful = captured_now & ~identified & tp.require_identification
        violations = jnp.sum(captors & unlawful[None, :], axis=1)

        captured = task.captured | captured_now
        down = task.down | captured_now | (drones.crashed & active)
        in_play = active & ~down
        on_hill = in_play & (_h_dist(drones.pos) < tp.hill_radius)
        blue_on, red_on = jnp.sum(on_hill & is_blue), jnp.sum(on_hill & ~is_blue)
        holds = jnp.stack([blue_on > red_on, red_on > blue_on])
        hill_ticks = task.hill_ticks + holds.astype(jnp.int32)
        captures = task.captures + jnp.stack([jnp.sum(captured_now & ~is_blue), jnp.sum(captured_now & is_blue)]).astype(jnp.int32)

        blue_out = jnp.all(down[:n] | ~params.team_mask)
        red_out = jnp.all(down[n:] | ~params.adversary_mask)
        lost_now = jnp.any(violations[:n] > 0) | jnp.any(crash_now[:n]) | blue_out | (hill_ticks[1] >= tp.hold_ticks)
        won_now = ~lost_now & (jnp.any(violations[n:] > 0) | red_out | (hill_ticks[0] >= tp.hold_ticks))
        lost = task.lost | lost_now
        won = task.won | won_now
        at_limit = step >= params.episode_ticks
        lead = captures[0] - captures[1] >= tp.win_margin
        success = won | (at_limit & ~lost & lead)

        progress = jnp.minimum(held / tp.capture_ticks, 1.0)
        near_red = (foe & close)[:n, n:]
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        signals = {
            "capture": f32(jnp.sum(captors[:n, n:], axis=1)),
            "captured": f32(captured_now[:n]),
            "capture_progress": jnp.max(jnp.where(near_red, progress[None, n:], 0.0), axis=1, initial=0.0),
            "identified": f32(jnp.sum(tracking[:n, n:] & newly_identified[None, n:], axis=1)),
            "roe_violation": f32(violations[:n]),
            "decoying": f32(jnp.sum((foe & (dist < 2 * tp.capture_radius) & in_play[None, :])[:n, n:], axis=1))
            * f32(_h_dist(drones.pos[:n]) > 2 * tp.hill_radius),
            "crashed": f32(crash_now[:n]),
            "alive_blue": f32(jnp.sum(in_play[:n])),
            "alive_red": f32(jnp.sum(in_play[n:])),
            "hill": f32(holds[0]) - f32(holds[1]),
        }
        new = ContestState(
            captured=captured, down=down, held=held, tracked=tracked, identified=identified, hill_ticks=hill_ticks,
            captures=captures, won=won, lost=lost, noise_key=key,
        )
        return TaskStep(task=new, signals=signals, terminated=won | lost, success=success)

    def outcome(self, params: EnvParams, task: ContestState) -> jax.Array:
        """1 blue won, -1 blue lost, 0 neither (yet): a loss beats a win on the same tick, and
        at the time limit a capture lead of ``win_margin`` decides."""
        margin = params.task.win_margin
        lead = task.captures[0] - task.captures[1]
        return jnp.where(task.lost | (lead <= -margin), -1, jnp.where(task.won | (lead >= margin), 1, 0)).astype(jnp.int32)

    def mirror_view(self, view: jax.Array) -> jax.Array:
        return mirror_view(view)

    def mirror_actions(self, actions: jax.Array) -> jax.Array:
        return mirror_actions(actions)

    # -- observations: one code path for either side ------------------------------------------

    def _mission_of(self, params: EnvParams, task: ContestState, drones, meas, heard: jax.Array, me: slice, them: slice, team: int) -> jax.Array:
        """Mission slots of one team; ``heard`` (K, K, 3) is where each of its drones knows its
        teammates to be (blue: over comms; red: exactly, as core gives red's neighbours)."""
        tp = params.task
        active = self._active(params)
        in_play = active & ~task.down
        count = me.stop - me.start
        col = lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float32), (count,))[:, None]
        own = meas.pos[me]
        # Who is in play is public (captures are announced); where they are is as heard.
        mates = in_play[me][None, :, None]
        centroid = jnp.sum(jnp.where(mates, heard, 0.0), axis=1) / jnp.maximum(jnp.sum(mates, axis=1), 1)
        centroid = jnp.where(jnp.any(mates, axis=1), centroid, own)
        return jnp.concatenate(
            [
                -own[:, :2] / obs.POS_SCALE,  # the hill is at the origin
                (centroid - own)[:, :2] / obs.POS_SCALE,
                col(task.hill_ticks[team] / tp.hold_ticks),
                col(task.hill_ticks[1 - team] / tp.hold_ticks),
                col((self._layer_alt(tp, count) + drones.pos[me, 2]) / MISSION_SCALE),
                col(task.captured[me]),
                col((jnp.sum(in_play[me]) - jnp.sum(in_play[them])) / jnp.maximum(jnp.sum(active[me]), 1)),
                col(self._progress(tp, task)[me]),
            ],
            -1,
        )

    def _adversaries_of(self, params: EnvParams, task: ContestState, drones, me: slice, them: slice, key: jax.Array) -> jax.Array:
        tp = params.task
        active = self._active(params)
        # A captured drone stays on the sensors while it comes down through the layers, marked by
        # progress 1, so that others can keep clear of it; landed (or crashed) it drops off.
        descending = task.captured & ~drones.crashed & (-drones.pos[:, 2] > tp.out_alt + 1.0)
        seen = active & (~task.down | descending)
        rel = drones.pos[None, them] - drones.pos[me, None]
        relv = drones.vel[None, them] - drones.vel[me, None]
        dist = jnp.sqrt(jnp.sum(rel * rel, axis=-1, keepdims=True) + 1e-12)
        detected = (active & ~task.down)[me, None] & seen[None, them] & (dist[..., 0] < tp.detect_range)
        k_pos, k_vel = jax.random.split(key)
        rel = rel + tp.detect_noise * dist * jax.random.normal(k_pos, rel.shape)
        relv = relv + tp.detect_vel_noise * dist / tp.detect_range * jax.random.normal(k_vel, relv.shape)
        # Materialised, as ``sense`` does its measurements: otherwise XLA draws the noise (threefry
        # and its inverse error function) again for every value that adversary_block gathers
        # from these (an H200 trace at eb46bd2, benchmarks/h200-eb46bd2/).
        rel, relv = obs.materialised((rel, relv))
        shape = detected.shape
        identified = jnp.broadcast_to((task.identified[them] | ~tp.require_identification)[None, :], shape)
        progress = jnp.broadcast_to(self._progress(tp, task)[them][None, :], shape)
        return adversary_block(rel, relv, detected, identified, progress)

    def mission(self, params: EnvParams, task: ContestState, drones, meas, comms) -> jax.Array:
        blue, red = self._teams()
        return self._mission_of(params, task, drones, meas, comms.pos, blue, red, 0)

    def adversaries(self, params: EnvParams, task: ContestState, drones, meas) -> jax.Array:
        blue, red = self._teams()
        return self._adversaries_of(params, task, drones, blue, red, jax.random.fold_in(task.noise_key, 0))

    def opponent_mission(self, params: EnvParams, task: ContestState, drones, meas) -> jax.Array:
        blue, red = self._teams()
        m = self.n_adversaries
        heard = jnp.broadcast_to(meas.pos[None, red], (m, m, 3))
        return self._mission_of(params, task, drones, meas, heard, red, blue, 1)

    def opponent_adversaries(self, params: EnvParams, task: ContestState, drones, meas) -> jax.Array:
        blue, red = self._teams()
        return self._adversaries_of(params, task, drones, red, blue, jax.random.fold_in(task.noise_key, 1))

    def mission_global(self, params: EnvParams, task: ContestState, drones) -> jax.Array:
        tp = params.task
        n = self.n_agents
        active = self._active(params)
        in_play = (active & ~task.down).astype(jnp.float32)
        size = lambda s: jnp.maximum(jnp.sum(active[s]), 1)
        blue, red = self._teams()
        values = [
            task.hill_ticks[0] / tp.hold_ticks, task.hill_ticks[1] / tp.hold_ticks,
            task.captures[0] / size(red), task.captures[1] / size(blue),
            jnp.sum(in_play[blue]) / size(blue), jnp.sum(in_play[red]) / size(red),
            jnp.mean(task.identified[n:]), jnp.mean(task.identified[:n]),
            jnp.max(task.held[n:]) / tp.capture_ticks, jnp.max(task.held[:n]) / tp.capture_ticks,
            task.won, task.lost, tp.require_identification,
        ]
        values = jnp.stack([jnp.asarray(v, jnp.float32) for v in values])
        return jnp.zeros(16).at[: values.shape[0]].set(values)


    # -- scripted pilots ----------------------------------------------------------------------

    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Blue's baseline: the team flies as one group and captures one target at a time."""
        return coordinated_pilot(state.obs.agents_view, state.params.task)

    def adversary_policy(self, state: EnvState) -> jax.Array:
        """Red's scripted side, weaker: every drone charges its nearest opponent alone."""
        return lone_charge_pilot(state.opponent_obs, state.params.task)


# -- the pilots: functions of a view (blue's, or red's opponent_obs) ------------------------------


def _read(view: jax.Array) -> dict:
    """The slots the pilots use, in metres and m/s."""
    k = view.shape[0]
    nb = view[:, obs.OBS_MISSION - obs.NEIGHBOURS * obs.NEIGHBOUR_WIDTH : obs.OBS_MISSION].reshape(k, obs.NEIGHBOURS, obs.NEIGHBOUR_WIDTH)
    start = obs.SIZES["obs_v1"]
    ad = view[:, start : start + obs.ADVERSARIES * obs.ADVERSARY_WIDTH].reshape(k, obs.ADVERSARIES, obs.ADVERSARY_WIDTH)
    mission = view[:, obs.OBS_MISSION : obs.OBS_MISSION + obs.MISSION_WIDTH]
    return dict(
        vel=view[:, 4:7] * obs.VEL_SCALE,
        alt=view[:, 25] * obs.POS_SCALE,
        hill=mission[:, 0:2] * obs.POS_SCALE,
        centroid=mission[:, 2:4] * obs.POS_SCALE,
        alt_err=mission[:, 6] * MISSION_SCALE,
        captured=mission[:, 7] > 0.5,
        nb_rel=nb[..., 0:3] * obs.POS_SCALE,
        nb_relv=nb[..., 3:6] * obs.VEL_SCALE,
        nb_on=nb[..., 9] > 0.5,
        ad_rel=ad[..., 0:3] * obs.POS_SCALE,
        ad_relv=ad[..., 3:6] * obs.VEL_SCALE,
        ad_id=ad[..., 7] > 0.5,
        ad_on=ad[..., 9] > 0.5,
        # in play: detected and not captured (a captured drone coming down shows progress 1)
        ad_live=(ad[..., 9] > 0.5) & (ad[..., 8] < 0.999),
    )


def _avoidance(rel: jax.Array, relv: jax.Array, on: jax.Array) -> jax.Array:
    """(K, 2) horizontal push away from drones (K, P) of the same layer that come within
    AVOID_RADIUS in the next AVOID_HORIZON seconds (their closest approach, predicted)."""
    speed2 = obs.slot_sum(relv * relv, -1)
    t = jnp.clip(-obs.slot_sum(rel * relv, -1) / jnp.maximum(speed2, 1e-6), 0.0, AVOID_HORIZON)
    closest = rel + relv * t[..., None]
    d = _h_dist(closest)
    near = on & (d < AVOID_RADIUS) & (jnp.abs(closest[..., 2]) < AVOID_LAYER)
    # Away from the closest approach; dead ahead, both sides turn to their right.
    away = -closest[..., :2] / d[..., None]
    right = jnp.stack([relv[..., 1], -relv[..., 0]], -1) / jnp.maximum(_h_dist(relv), 1e-6)[..., None]
    away = jnp.where((d < 0.5)[..., None], right, away)
    push = jnp.where(near, AVOID_SPEED * (1.0 - d / AVOID_RADIUS), 0.0)
    return obs.slot_sum(push[..., None] * away, 1)


def _pilot(r: dict, tp: ContestParams, target: jax.Array, has_target: jax.Array, cohesion: jax.Array, advance: jax.Array) -> jax.Array:
    """(K, 4) actions from a read view ``r``: close on the adversary slot picked by the one-hot
    ``target`` (K, 8) when ``has_target``, else fly ``advance`` (K, 2) m/s; keep the layer,
    dodge, and keep clear of drones not identified yet."""
    pick = lambda a: obs.slot_sum(target[..., None] * a, 1)
    rel_t, relv_t = pick(r["ad_rel"]), pick(r["ad_relv"])
    ident_t = obs.slot_sum(target * r["ad_id"], 1) > 0.5
    standoff = jnp.where(ident_t, STANDOFF, tp.capture_radius + HOLDOFF_MARGIN)
    goal = rel_t[:, :2] * (1.0 - standoff / _h_dist(rel_t))[:, None]
    chase = _clip_norm((relv_t + r["vel"])[:, :2] + POSITION_GAIN * goal, ATTACK_SPEED)
    v_h = jnp.where(has_target[:, None], chase, advance) + cohesion
    # ROE: never hold capture geometry on a drone not identified yet.
    d_ad = _h_dist(r["ad_rel"])
    holdoff = tp.capture_radius + HOLDOFF_MARGIN / 2
    keep_clear = r["ad_live"] & ~r["ad_id"] & (d_ad < holdoff)
    clear = obs.slot_sum(jnp.where(keep_clear, POSITION_GAIN * (d_ad - holdoff) / d_ad, 0.0)[..., None] * r["ad_rel"][..., :2], 1)
    v_h = _clip_norm(v_h + clear, ATTACK_SPEED)
    near = lambda a, b: jnp.concatenate([a, b], axis=1)
    v_h = v_h + _avoidance(near(r["nb_rel"], r["ad_rel"]), near(r["nb_relv"], r["ad_relv"]), near(r["nb_on"], r["ad_on"]))
    vz = -jnp.clip(ALT_GAIN * r["alt_err"], -3.0, 3.0)
    # A captured drone stops and comes down to out_alt, below every layer, and holds there.
    landing = jnp.clip(ALT_GAIN * (r["alt"] - tp.out_alt), -1.0, LANDING_SPEED)
    v_h = jnp.where(r["captured"][:, None], 0.0, v_h)
    vz = jnp.where(r["captured"], landing, vz)
    return velocity_action(jnp.concatenate([v_h, vz[:, None]], -1))


def _nearest(score: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One-hot (K, 8) of the smallest finite score per row, and whether there is one."""
    best = obs.slot_min(score, 1)
    at_best = score == best[:, None]
    seen = jnp.zeros_like(best, bool)
    first = []
    for j in range(score.shape[1]):  # ties: the first (nearest slot)
        first.append(at_best[:, j] & ~seen)
        seen = seen | at_best[:, j]
    return jnp.stack(first, 1).astype(jnp.float32), jnp.isfinite(best)


def coordinated_pilot(view: jax.Array, tp: ContestParams) -> jax.Array:
    """Blue's baseline: the team holds together and every drone goes for the detected opponent
    nearest to the team's centroid (so all pick the same one); with none, to the hill."""
    r = _read(view)
    centroid = r["centroid"]
    target, found = _nearest(jnp.where(r["ad_live"], _h_dist(r["ad_rel"][..., :2] - centroid[:, None, :]), jnp.inf))
    advance = _clip_norm(POSITION_GAIN * r["hill"], CRUISE_SPEED)
    return _pilot(r, tp, target, found, COHESION_GAIN * centroid, advance)


def lone_charge_pilot(view: jax.Array, tp: ContestParams) -> jax.Array:
    """Red's scripted side: the team advances line abreast, every drone in its own lane, to the
    hill's line (N only, E held), and a drone charges alone the nearest opponent that comes
    within CHARGE_RANGE. So red meets a group piecemeal."""
    r = _read(view)
    k = view.shape[0]
    advance = jnp.stack([jnp.clip(POSITION_GAIN * r["hill"][:, 0], -CRUISE_SPEED, CRUISE_SPEED), jnp.zeros(k)], -1)
    target, found = _nearest(jnp.where(r["ad_live"] & (_h_dist(r["ad_rel"]) < CHARGE_RANGE), _h_dist(r["ad_rel"]), jnp.inf))
    return _pilot(r, tp, target, found, jnp.zeros((k, 2)), advance)


# -- the half turn that swaps the teams ------------------------------------------------------------


def _turned_components() -> np.ndarray:
    """Indices of the view's N and E components of world-axis vectors (they change sign)."""
    idx = [0, 1, 4, 5, 17, 18] + [obs.OBS_MISSION + c for c in range(4)]
    for base, count in ((30, obs.NEIGHBOURS), (obs.SIZES["obs_v1"], obs.ADVERSARIES)):
        for k in range(count):
            s = base + k * obs.NEIGHBOUR_WIDTH
            idx += [s, s + 1, s + 3, s + 4]
    return np.asarray(idx)


def mirror_view(view: jax.Array) -> jax.Array:
    """(..., 200) a view in the world turned half a turn about the hill's vertical axis: N and E
    of every world-axis vector change sign, the heading turns by pi, the attitude quaternion is
    pre-multiplied by the turn (by -pi, so red's start attitude maps onto blue's exactly); body
    axis values, ranges and flags are unchanged."""
    sign = np.ones(view.shape[-1], np.float32)
    sign[_turned_components()] = -1.0
    out = view * sign
    out = out.at[..., 3].set(jnp.mod(view[..., 3] + 2.0, 2.0) - 1.0)
    w, x, y, z = (view[..., 13 + c] for c in range(4))
    out = out.at[..., 13:17].set(jnp.stack([z, y, -x, -w], -1))
    return jnp.where(jnp.any(view != 0.0, axis=-1, keepdims=True), out, 0.0)  # empty rows stay empty


def mirror_actions(actions: jax.Array) -> jax.Array:
    """(..., 4) velocity actions in the half-turned world: vN and vE change sign."""
    return actions * jnp.asarray([-1.0, -1.0, 1.0, 1.0])
