# For the device tool: the safety shield's projection with its constraint scan rolled (as shipped) and
# unrolled (unroll=True), over the same worlds: compile time, median call time, and whether the
# setpoints agree bit for bit. Usage: python3 scripts/diag_shield_unroll.py WORLDS ID[,ID...]
import time, sys, inspect, jax, jax.numpy as jnp
from defoneos_mava.envs.registry import make
import defoneos_mava.envs.shield as sh
orig = sh.project
rolled_call = "jax.lax.scan(one, x, (normal, bound, incr))"
assert rolled_call in inspect.getsource(orig), "shield.project changed: update this script"
src = inspect.getsource(orig).replace(rolled_call, rolled_call[:-1] + ", unroll=True)")
ns = {}; exec(src, sh.__dict__, ns); unrolled = ns["project"]
for env_id in sys.argv[2].split(","):
    W = int(sys.argv[1])
    env, params = make(env_id)
    state = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(jax.random.split(jax.random.PRNGKey(0), W))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (W, env.n_agents, 4), minval=-1.0, maxval=1.0)
    cmd = jax.jit(jax.vmap(env.commands))(state, actions)
    n = env.n_agents
    res = {}
    for name, proj in [("rolled", orig), ("unrolled", unrolled)]:
        sh.project = proj
        fn = lambda s, c: jax.vmap(env.shield)(s, c[:, :n])
        t0 = time.perf_counter(); c = jax.jit(fn).lower(state, cmd).compile(); ct = time.perf_counter() - t0
        out = c(state, cmd); jax.block_until_ready(out)
        ts = []
        for _ in range(7):
            t0 = time.perf_counter(); out = c(state, cmd); jax.block_until_ready(out); ts.append(time.perf_counter() - t0)
        res[name] = out
        print(f"{env_id} W={W} {name}: compile {ct:.2f} s, median {sorted(ts)[3]*1e3:.3f} ms", flush=True)
    sh.project = orig
    print(env_id, "bit-identical:", bool(jnp.all(res["rolled"].setpoint == res["unrolled"].setpoint)), flush=True)
