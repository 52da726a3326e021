# What XLA's CPU code could reach on the physics at best, from two measurements (benchmarks/README.md,
# "What XLA's CPU code could reach"):
#   1. the elementwise operations one substep asks of each drone, counted in its jaxpr (no fusion,
#      nothing duplicated: the unique work);
#   2. XLA's fastest elementwise rate on this machine: eight independent multiply-add chains over
#      whole arrays, each chain one fused kernel: nothing duplicated, 32 operations for every
#      element read and written.
# Their ratio bounds drone-ticks/s from above for code that did only the unique work, every
# operation as cheap as a multiply-add (divides, square roots and transcendentals cost more).
# Usage: .venv/bin/python scripts/diag_xla_cpu_ceiling.py [ARRAY_ELEMENTS ...] (65536 262144 by default)
import collections
import sys

import jax
import jax.numpy as jnp

from defoneos_mava.bench.common import time_call
from defoneos_mava.sim import simulator as sim

FREE = {"jit", "pjit", "convert_element_type", "broadcast_in_dim", "reshape", "squeeze", "optimization_barrier", "copy", "copy_p"}


def substep_ops() -> collections.Counter:
    config = sim.SimConfig(n_drones=1, stage_barriers=False)
    params = sim.make_params(config, "strix", dt=0.05)
    state = sim.init_state(params, jnp.array([[0.0, 0.0, -20.0]]))
    _, inputs = sim.tick_inputs(config, params, state, jnp.zeros((1, 4)), jax.random.PRNGKey(0))
    jaxpr = jax.make_jaxpr(lambda q, s: sim.substep(config, sim.jax_integrator(config), q, s))(inputs, sim.state_to_soa(state))
    counts: collections.Counter = collections.Counter()

    def walk(j):
        for eqn in j.eqns:
            if eqn.primitive.name not in FREE:
                counts[eqn.primitive.name] += 1
            for value in eqn.params.values():
                inner = getattr(value, "jaxpr", None)
                if inner is not None:
                    walk(getattr(inner, "jaxpr", inner))

    walk(jaxpr.jaxpr)
    return counts


def fused_rate(n: int, rounds: int = 16, loops: int = 20) -> float:
    xs = tuple(jnp.full((n,), 1.0 + 1e-3 * i, jnp.float32) for i in range(8))
    bs = tuple(jnp.full((n,), 0.999 + 1e-4 * i, jnp.float32) for i in range(8))

    def run(xs, bs):
        def body(_, c):
            c = list(c)
            for _ in range(rounds):
                c = [a * b + 1e-3 for a, b in zip(c, bs)]
            return tuple(c)

        return jax.lax.fori_loop(0, loops, body, xs)

    compiled = jax.jit(run).lower(xs, bs).compile()
    median, _ = time_call(lambda: compiled(xs, bs), 7)
    return loops * rounds * 8 * 2 * n / median  # multiplies and adds per second


if __name__ == "__main__":
    ops = substep_ops()
    per_substep = sum(ops.values())
    print(f"elementwise operations per drone per substep (jaxpr): {per_substep}  {dict(ops.most_common())}")
    for n in [int(a) for a in sys.argv[1:]] or [65536, 262144]:
        rate = fused_rate(n)
        print(f"{n} elements: fused multiply-add rate {rate / 1e9:.1f} G op/s; at {10 * per_substep} operations a tick "
              f"(10 substeps, the tick's inputs left out) at most {rate / (10 * per_substep):.2e} drone-ticks/s")
