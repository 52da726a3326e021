# For the device tool: how long the full preset's training chunk and a 500-episode gate take to
# compile (first call) and to run (second call) under several XLA_FLAGS, each in a fresh process
# without the compilation cache. Usage: python3 scripts/diag_compile_flags.py ID[,ID...] TIMEOUT_S [WORLDS [GATE_EPISODES]]
# (2048 and 500 by default; writes $OUT/compile_flags.json).
import json, os, subprocess, sys, time
CHILD = r'''
import json, sys, time, jax, jax.numpy as jnp
from defoneos_mava.envs.registry import make
from defoneos_mava.learn.mappo import PPOConfig, make_learner, make_evaluator
env_id = sys.argv[1]
env, params = make(env_id)
cfg = PPOConfig(num_worlds=int(sys.argv[2]), rollout_len=64, updates_per_chunk=4, epochs=4, minibatches=16, learning_rate=1e-3)
learner = make_learner(cfg, env, params)
state = learner.init(jax.random.PRNGKey(0))
t0 = time.perf_counter(); state, m = learner.update_chunk(state); jax.block_until_ready(m); first = time.perf_counter() - t0
t0 = time.perf_counter(); state, m = learner.update_chunk(state); jax.block_until_ready(m); second = time.perf_counter() - t0
ev = make_evaluator(env, params, int(sys.argv[3]), digests=True)
t0 = time.perf_counter(); out = ev(state.actor, jax.random.PRNGKey(3)); jax.block_until_ready(out); gate1 = time.perf_counter() - t0
t0 = time.perf_counter(); out = ev(state.actor, jax.random.PRNGKey(4)); jax.block_until_ready(out); gate2 = time.perf_counter() - t0
print(json.dumps(dict(env=env_id, first_chunk_s=first, chunk_s=second, first_gate_s=gate1, gate_s=gate2)))
'''
flags = {
    "default": "",
    "autotune0": "--xla_gpu_autotune_level=0",
    "autotune0+cheap_llvm": "--xla_gpu_autotune_level=0 --xla_llvm_disable_expensive_passes=true",
}
rows = []
worlds = sys.argv[3] if len(sys.argv) > 3 else "2048"
episodes = sys.argv[4] if len(sys.argv) > 4 else "500"
for env_id in sys.argv[1].split(","):
    for name, f in flags.items():
        env = {**os.environ, "XLA_FLAGS": f}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", CHILD, env_id, worlds, episodes], env=env, capture_output=True, text=True, timeout=int(sys.argv[2]))
        line = [l for l in p.stdout.splitlines() if l.startswith("{")]
        row = {"flags": name, "process_s": time.perf_counter() - t0, **(json.loads(line[-1]) if line else {"error": p.stderr[-800:]})}
        print(json.dumps(row), flush=True); rows.append(row)
json.dump(rows, open(os.path.join(os.environ.get("OUT", "/tmp"), "compile_flags.json"), "w"), indent=1)
