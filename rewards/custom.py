"""Code-backed reward signals for defoneos-mava (docs/rewards.md, "Adding a signal").

Each function marked with ``@signal`` becomes a signal that terms in ``registry.yaml`` can read
by name. It receives a ``SignalContext`` (every drone's true state, blue first; blue's
measurements; the task state; the stage parameters) and returns one float per blue drone or
one for the team. It runs inside the jitted env step: use ``jax.numpy`` only, no Python side
effects. This file is code and runs with your permissions: keep it under review.
"""

import jax.numpy as jnp

from defoneos_mava.rewards.custom_api import SignalContext, signal


@signal("horizontal_speed", "m/s, the drone's true ground speed")
def horizontal_speed(ctx: SignalContext):
    return jnp.linalg.norm(ctx.drones.vel[: ctx.n_agents, :2], axis=-1)


@signal("altitude_m", "m, the drone's true height above the ground")
def altitude_m(ctx: SignalContext):
    return -ctx.drones.pos[: ctx.n_agents, 2]
