"""Versioned observation layouts, slot by slot.

``obs_v1`` (120 values) serves the cooperative stages, ``obs_v2`` (200) the contested ones: the
same 120 slots plus eight adversary slots. Neighbour and adversary slots are fixed and masked,
so one network serves every team size. ``docs/observations.md`` is generated from ``SLOTS``.

Values are scaled to be of order one; the scale of each slot is part of the layout and listed
in the table, so a policy trained here sees the same numbers from the MAVLink adapter.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from ..sim import math3d as m3
from ..sim.environment import Measurement
from ..sim.math3d import Vec

POS_SCALE = 100.0  # m
VEL_SCALE = 15.0  # m/s (the largest horizontal setpoint)
ACC_SCALE = 9.80665  # m/s^2
RATE_SCALE = 3.8  # rad/s (PX4's 220 deg/s rate limit)
NEIGHBOURS = 6
NEIGHBOUR_WIDTH = 10
ADVERSARIES = 8
ADVERSARY_WIDTH = 10
MISSION_WIDTH = 10
PAYLOAD_WIDTH = 20
OBS_MISSION = 90  # first mission slot


@dataclasses.dataclass(frozen=True)
class Slot:
    start: int
    stop: int
    name: str
    meaning: str


def _neighbour_slots(base: int, count: int, who: str, fields: list[str], width: int = NEIGHBOUR_WIDTH) -> list[Slot]:
    out = []
    for k in range(count):
        start = base + k * width
        out.append(Slot(start, start + width, f"{who}[{k}]", f"{who} {k} (nearest first): " + "; ".join(fields)))
    return out


NEIGHBOUR_FIELDS = [
    "relative position N, E, D / 100 m",
    "relative velocity N, E, D / 15 m/s",
    "distance / 100 m",
    "comms link up (1) or last value held (0)",
    "age of the last report / 1 s",
    "slot present (1) or empty (0)",
]
ADVERSARY_FIELDS = [
    "relative position N, E, D / 100 m",
    "relative velocity N, E, D / 15 m/s",
    "distance / 100 m",
    "identified hostile (1) or not yet (0)",
    "capture progress 0..1",
    "slot present (1) or empty (0)",
]

OBS_V1: tuple[Slot, ...] = (
    Slot(0, 3, "position", "own position N, E, D from the mission origin / 100 m (zero when GPS is denied)"),
    Slot(3, 4, "yaw", "heading / pi"),
    Slot(4, 7, "velocity", "velocity N, E, D / 15 m/s"),
    Slot(7, 10, "acceleration", "specific force in the body frame / g (accelerometer, bias and noise included)"),
    Slot(10, 13, "gyro", "body rates / 3.8 rad/s (gyro, bias and noise included)"),
    Slot(13, 17, "attitude", "attitude quaternion w, x, y, z (estimate)"),
    Slot(17, 20, "tilt", "body z axis in the world frame (gravity direction seen by the drone)"),
    Slot(20, 21, "battery", "state of charge 0..1"),
    Slot(21, 22, "voltage", "loaded pack voltage over full-pack voltage"),
    Slot(22, 23, "battery_low", "1 below 20 % charge"),
    Slot(23, 24, "gps_valid", "1 with a position fix, 0 when denied"),
    Slot(24, 25, "comms_health", "fraction of team neighbours heard this tick"),
    Slot(25, 26, "altitude", "height above ground / 100 m (barometer; available without GPS)"),
    Slot(26, 27, "time_left", "fraction of the episode left"),
    Slot(27, 28, "crashed", "1 once crashed"),
    Slot(28, 30, "reserved", "zero (kept so later health signals need no new layout version)"),
    *_neighbour_slots(30, NEIGHBOURS, "neighbour", NEIGHBOUR_FIELDS),
    Slot(90, 100, "mission", "task-specific mission state (each task documents its ten values)"),
    Slot(100, 120, "payload", "payload state (payload tasks; zero otherwise)"),
)
OBS_V2: tuple[Slot, ...] = OBS_V1 + tuple(_neighbour_slots(120, ADVERSARIES, "adversary", ADVERSARY_FIELDS))
LAYOUTS = {"obs_v1": OBS_V1, "obs_v2": OBS_V2}
SIZES = {"obs_v1": 120, "obs_v2": 200}


def _check(layout: tuple[Slot, ...], size: int) -> None:
    cursor = 0
    for slot in layout:
        assert slot.start == cursor, (slot, cursor)
        cursor = slot.stop
    assert cursor == size


for _name, _layout in LAYOUTS.items():
    _check(_layout, SIZES[_name])


def own_block(meas: Measurement, alt: jax.Array, time_left: jax.Array, crashed: jax.Array, comms_health: jax.Array, v_full: jax.Array) -> jax.Array:
    """(N, 30): slots 0-29 from a drone's own measurements."""
    q = Vec.of(meas.quat)
    n = meas.pos.shape[0]
    # The computed columns are materialised before the concatenation (see ``materialised``).
    yaw, bz, volts, comms_health, time_left = materialised(
        (m3.yaw_of(q) / jnp.pi, m3.body_z(q).stack(), meas.voltage / v_full, jnp.broadcast_to(comms_health, (n,)), jnp.broadcast_to(time_left, (n,)))
    )
    col = lambda a: jnp.broadcast_to(a, (n,)).astype(jnp.float32)[:, None]
    cols = [
        meas.pos / POS_SCALE,
        yaw[:, None],
        meas.vel / VEL_SCALE,
        meas.accel / ACC_SCALE,
        meas.gyro / RATE_SCALE,
        meas.quat,
        bz,
        col(meas.soc),
        col(volts),
        col(meas.soc < 0.2),
        col(meas.pos_valid),
        col(comms_health),
        col(alt / POS_SCALE),
        col(time_left),
        col(crashed),
        jnp.zeros((n, 2), jnp.float32),
    ]
    return materialised(jnp.concatenate(cols, axis=-1))


def materialised(blocks):
    """``blocks`` (an array or a tuple of them) computed into memory before anything reads them.

    A view is one concatenation of blocks, and XLA makes it one loop fusion on a GPU: a warp of
    32 output values then runs the code of every block those values come from, an ``atan2``,
    divides and norms included. ``hover-v0``'s view took 0.91 ms on an H200 that way, against
    0.1 ms for its bytes (benchmarks/h200-eb46bd2/). Blocks materialised first leave the
    concatenation only loads to do."""
    return jax.lax.optimization_barrier(blocks)


def slot_sum(x: jax.Array, axis: int) -> jax.Array:
    """``x`` summed over a short static ``axis`` (slots, neighbours, components), term by term
    in index order. On a GPU, XLA makes a reduction over a few values a kernel of its own
    (benchmarks/README.md); elementwise adds fuse with what surrounds them."""
    return _fold(jnp.add, x, axis)


def slot_min(x: jax.Array, axis: int) -> jax.Array:
    """``x``'s least value over a short static ``axis``, as ``slot_sum`` does its sum."""
    return _fold(jnp.minimum, x, axis)


def _fold(combine, x: jax.Array, axis: int) -> jax.Array:
    terms = [jax.lax.index_in_dim(x, j, axis, keepdims=False) for j in range(x.shape[axis])]
    return functools.reduce(combine, terms)


def nearest_block(rel: jax.Array, relv: jax.Array, present: jax.Array, flag_a: jax.Array, flag_b: jax.Array, k: int) -> jax.Array:
    """(N, k * 10): each drone's k nearest others, nearest first, empty slots all zero.

    ``rel``/``relv`` (N, M, 3) are the others' positions and velocities relative to each drone,
    ``present`` (N, M) which of them it may see, and ``flag_a``/``flag_b`` (N, M) the two
    per-pair values of the layout (comms link and report age for friends; identified and
    capture progress for adversaries).

    The order is ``lax.top_k``'s on the negated distance (ties to the lower index, absent ones
    last), computed as ranks: each slot's candidate is the one of that rank, and its ten values
    are gathered. ``top_k`` and six gathers were a sort and a kernel each on a GPU; a one-hot
    selection of all ten values was four reductions, two transposes and the largest part of a
    ``bvr-v0`` step's observation (benchmarks/README.md).
    """
    m = rel.shape[1]
    dist = jnp.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2 + rel[..., 2] ** 2 + 1e-12)  # not a reduction over a 3-wide axis
    # Materialised once, so that the m comparisons below read each candidate's key rather than
    # leave XLA free to recompute its distance and presence in each (measured no faster on an
    # H200 at 8d8c3cb; it keeps the work from depending on XLA's fusion choices).
    key = materialised(jnp.where(present, dist, jnp.inf))  # ascending; absent candidates after every present one
    index = jnp.arange(m)
    # The ranks and each slot's pick as sums over the candidates written out one by one: m
    # elementwise terms that fuse into one kernel, where a reduction over a 16-wide minor axis
    # was a reduction kernel of its own, the slowest of an observation on a GPU.
    rank = jnp.zeros(key.shape, jnp.int32)  # (N, M): how many candidates come before each one
    for j in range(m):
        before = (key[:, j : j + 1] < key) | ((key[:, j : j + 1] == key) & (j < index)[None, :])
        rank = rank + before.astype(jnp.int32)
    slots = jnp.arange(k)[None, :]
    pick = jnp.zeros((key.shape[0], k), jnp.int32)  # (N, k): slot s holds the candidate of rank s; past M it picks 0, emptied below
    for j in range(m):
        pick = pick + jnp.where(rank[:, j : j + 1] == slots, j, 0)
    # Materialised too: the gather below reads each slot's index for each of its ten values,
    # and XLA would otherwise be free to rank the candidates again for every one of them.
    pick = materialised(pick)
    features = jnp.concatenate(
        [rel / POS_SCALE, relv / VEL_SCALE, (dist / POS_SCALE)[..., None], flag_a[..., None], flag_b[..., None], present[..., None].astype(jnp.float32)],
        axis=-1,
    )  # (N, M, 10)
    block = jnp.take_along_axis(features, pick[..., None], axis=1)  # (N, k, 10)
    ok = (jnp.arange(k) < m)[None, :, None] & (block[..., -1:] > 0.5)
    return materialised(jnp.where(ok, block, 0.0).reshape(rel.shape[0], k * NEIGHBOUR_WIDTH))


def markdown_table() -> str:
    """The layouts as a markdown document (written to docs/observations.md)."""
    lines = [
        "# Observation layouts",
        "",
        "Generated from `src/defoneos_mava/envs/observations.py` by `python -m defoneos_mava.envs.docs`; do not edit by hand.",
        "",
        "`obs_v1` has 120 values (cooperative stages); `obs_v2` has 200: the same 120 plus eight adversary slots.",
        "Empty neighbour and adversary slots are all zero, with their `present` value 0.",
        "",
        "| slots | name | meaning |",
        "| --- | --- | --- |",
    ]
    for slot in OBS_V2:
        span = f"{slot.start}" if slot.stop - slot.start == 1 else f"{slot.start}-{slot.stop - 1}"
        lines.append(f"| {span} | `{slot.name}` | {slot.meaning} |")
    return "\n".join(lines) + "\n"
