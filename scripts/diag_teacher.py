# How a kickstarted actor flies without its teacher: EPISODES seeded episodes of a stage or gate
# file's actor on a registered env id, flown deterministically (what the gate flies), with its own
# exploration noise (what training flies), and by the family's scripted pilot; for each, the
# success rate, blue drones crashed per episode, and (contest families) captures by each side;
# then, at a few ticks, the mean squared distance of the actor's deterministic action from the
# pilot's on the states each mode reaches (where imitation holds and where it drifts).
# Usage: python3 scripts/diag_teacher.py FILE ENV_ID [EPISODES]   (FILE: RUN/stages/<id>.npz or
# RUN/gates/<id>/attempt-<k>.npz)
import sys
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.curriculum.runner import stage_file_template
from defoneos_mava.envs.registry import make
from defoneos_mava.envs.rollout import run_batch_traced
from defoneos_mava.learn import checkpoint as ckpt, distribution as dist, networks as nets
from defoneos_mava.learn.mappo import actor_inputs, policy_mode

file, env_id = Path(sys.argv[1]), sys.argv[2]
episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 64
actor = jax.tree_util.tree_map(jnp.asarray, ckpt.load(file, stage_file_template(file))[0]["actor"])
env, params = make(env_id)
ticks, n = int(params.episode_ticks), env.n_agents
keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(123), i))(jnp.arange(episodes))
AT = (0, 25, 50, 100, 200, 400, 800)


def noisy(state, key):
    mean = nets.actor_mean(actor, actor_inputs(state.obs.agents_view, 0))
    return dist.sample(key, mean, actor["log_std"])[1]


policies = {
    "deterministic": lambda state, key: policy_mode(actor, state.obs.agents_view),
    "with its noise": noisy,
    "scripted pilot": lambda state, key: env.task.scripted_policy(state),
}


def fold(acc, state):  # (ticks, 2): the distance of the deterministic action from the pilot's, and 1, at each tick flown
    gap = jnp.sum((policy_mode(actor, state.obs.agents_view) - jnp.clip(env.task.scripted_policy(state), -1.0, 1.0)) ** 2, axis=-1)
    mask = state.obs.action_mask.astype(jnp.float32)
    return acc.at[jnp.minimum(state.step, ticks - 1)].set(jnp.stack([jnp.sum(gap * mask) / jnp.maximum(jnp.sum(mask), 1.0), 1.0]))


for name, policy in policies.items():
    final, gaps = jax.jit(lambda k: run_batch_traced(env, params, policy, k, ticks, fold, jnp.zeros((ticks, 2))))(keys)
    line = f"{name}: success {float(jnp.mean(final.success)):.3f}, blue crashed per episode {float(jnp.mean(jnp.sum(final.sim.crashed[:, :n], 1))):.2f}"
    if hasattr(final.task, "captures"):
        caps = np.asarray(final.task.captures).mean(0)
        line += f", captures by blue {caps[0]:.2f} and red {caps[1]:.2f}"
    print(line)
    total = np.asarray(gaps).sum(0)  # over the episodes still flying at each tick
    flying = [t for t in AT if t < ticks and total[t, 1] > 0]
    print("  distance from the pilot's action: " + ", ".join(f"tick {t} {total[t, 0] / total[t, 1]:.3f} ({int(total[t, 1])} flying)" for t in flying))
