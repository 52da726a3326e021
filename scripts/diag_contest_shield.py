# How much the safety shield costs a contest team: the scripted blue team against the scripted
# red, EPISODES seeded episodes (key fold_in(PRNGKey(7), i)) of selfplay-v0 and bvr-v0 with the
# shield off and on, and for selfplay-v0 on with smaller separations. Prints wins, captures and
# crashes per case. The figures in docs/safety.md are from EPISODES=64 on the 2-core CPU.
# Usage: python3 scripts/diag_contest_shield.py [EPISODES]
import sys
from dataclasses import replace
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.envs.registry import make
from defoneos_mava.envs.rollout import run_batch

episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 64
keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(episodes))
cases = [("selfplay-v0", None), ("selfplay-v0", {}), ("selfplay-v0", {"min_separation": 1.0, "margin": 0.5}),
         ("selfplay-v0", {"min_separation": 2.0, "margin": 1.0}), ("bvr-v0", None), ("bvr-v0", {})]
for env_id, shield in cases:  # shield None: off; a dict: on, with those ShieldParams fields changed
    env, params = make(env_id)
    fields = {"enabled": jnp.asarray(shield is not None), **{k: jnp.float32(v) for k, v in (shield or {}).items()}}
    p = replace(params, shield=replace(params.shield, **fields))
    ticks = int(p.episode_ticks)
    final = jax.jit(lambda p, ks: run_batch(env, p, lambda s, k: env.task.scripted_policy(s), ks, ticks))(p, keys)
    caps = np.asarray(final.task.captures).mean(0)
    print(f"{env_id} shield {'off' if shield is None else 'on ' + str(shield)}: blue won {int(np.asarray(final.success).sum())} of {episodes}, "
          f"captures a game blue {caps[0]:.3f} red {caps[1]:.3f}, crashes {int(np.asarray(final.metrics['crashes']).sum())}", flush=True)
