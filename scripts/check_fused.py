"""Fused backend against the XLA path on whatever device JAX finds: 40 ticks of a manoeuvring
batch, then the largest position, velocity and attitude differences. Exit 1 if they exceed
the parity bounds (1 cm, 1 cm/s, 0.5 degree, as for MJX)."""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from defoneos_mava.sim import simulator as sim

W, D = 512, 16
out = {}
for backend in ("jax", "fused"):
    config = sim.SimConfig(n_drones=D, backend=backend)
    params = sim.make_params(config, "strix")
    pos = jnp.stack([jnp.arange(D) * 5.0, jnp.zeros(D), jnp.full((D,), -20.0)], -1)
    state = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(W))
    step = jax.jit(sim.make_batched_step(config))
    for t in range(40):
        cmd = jax.random.uniform(jax.random.PRNGKey(t // 10), (W, D, 4), minval=-3.0, maxval=3.0)
        state = step(params, state, cmd, jax.random.split(jax.random.PRNGKey(100 + t), W))
    out[backend] = jax.device_get(state)
a, b = out["jax"], out["fused"]
dpos = float(np.abs(a.pos - b.pos).max())
dvel = float(np.abs(a.vel - b.vel).max())
dq = float(np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(a.quat * b.quat, -1)), 0, 1))).max())
moved = float(np.abs(a.pos - np.asarray(pos)).max())
print(f"device={jax.devices()[0].device_kind} fused vs jax after 40 ticks: pos {dpos:.2e} m, vel {dvel:.2e} m/s, attitude {dq:.2e} deg (moved {moved:.1f} m)")
sys.exit(0 if (dpos < 0.01 and dvel < 0.01 and dq < 0.5 and moved > 1.0) else 1)
