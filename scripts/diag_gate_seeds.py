# A stage or gate file's actor over the very episodes of a gate attempt, without training: the
# gate's evaluator (make_evaluator) on the episodes from gate_key(SEED, STAGE_INDEX, ATTEMPT),
# so an actor trained on one machine can be flown over the same seeds on another, or over the
# seeds of another stage's gate. STAGE_INDEX is the stage's position in its curriculum file
# (0-based), ATTEMPTS a comma list of 0-based attempts. Prints successes and crashed drones.
# Usage: python3 scripts/diag_gate_seeds.py FILE ENV_ID STAGE_INDEX ATTEMPTS [SEED [EPISODES]]
import sys
from pathlib import Path
import jax, numpy as np
from defoneos_mava.curriculum.runner import gate_key, stage_file_template
from defoneos_mava.envs.registry import make
from defoneos_mava.learn import checkpoint as ckpt
from defoneos_mava.learn.mappo import make_evaluator

file, env_id, stage_index = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
attempts = [int(a) for a in sys.argv[4].split(",")]
seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
episodes = int(sys.argv[6]) if len(sys.argv) > 6 else 500
actor = ckpt.load(file, stage_file_template(file))[0]["actor"]
env, params = make(env_id)
evaluate = jax.jit(make_evaluator(env, params, episodes))
for attempt in attempts:
    final = jax.device_get(evaluate(actor, gate_key(seed, stage_index, attempt), params))
    print(f"{file} on {env_id}, gate_key({seed}, {stage_index}, {attempt}): success {int(np.sum(final.success))}/{episodes}, "
          f"crashed drones {float(np.sum(final.metrics['crashes'])):.0f}", flush=True)
