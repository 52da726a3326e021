"""How much of an env step auto-reset costs: per-step time of the bare step, of the step under
AutoReset (vmapped, which computes the reset for every world on every tick, and
``AutoReset.step_batch``, which computes it only on ticks where an episode ended), and of the
vmapped reset alone (zero actions, 20 steps per jitted call, median of 3).

    PYTHONPATH=src JAX_PLATFORMS=cpu .venv/bin/python scripts/profile_autoreset.py hover-v0,formation-v0,bvr-v0 8192

The second argument is drones in flight; worlds = drones // drones per world.
"""

import sys

import jax
import jax.numpy as jnp

from defoneos_mava.bench.common import time_call
from defoneos_mava.envs.core import AutoReset
from defoneos_mava.envs.registry import make

STEPS = 20


def per_step_s(fn, state) -> float:
    compiled = jax.jit(lambda s: jax.lax.scan(lambda c, _: (fn(c), None), s, None, length=STEPS)[0]).lower(state).compile()
    return time_call(lambda: compiled(state), 3)[0] / STEPS


def main(ids: str, drones: int) -> None:
    for env_id in ids.split(","):
        env, params = make(env_id)
        worlds = max(1, drones // env.n_drones)
        state = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(jax.random.split(jax.random.PRNGKey(0), worlds))
        actions = jnp.zeros((worlds, env.n_agents, 4))
        bare = per_step_s(lambda s: jax.vmap(env.step)(s, actions), state)
        auto = per_step_s(lambda s: jax.vmap(AutoReset(env).step)(s, actions), state)
        batched = per_step_s(lambda s: AutoReset(env).step_batch(s, actions), state)
        reset = per_step_s(lambda s: jax.vmap(lambda st: env.reset(st.key, st.params))(s), state)
        print(f"{env_id}: {worlds} worlds, ms per step: step {bare * 1e3:.2f}, step with auto-reset {auto * 1e3:.2f} (vmapped), {batched * 1e3:.2f} (step_batch), reset alone {reset * 1e3:.2f} ({reset / bare:.0%} of a step)")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
