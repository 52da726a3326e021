# An experiment, not a curriculum to train from: does the kickstarted S7 actor keep its level
# when PPO trains on without the teacher? It starts from counter-drone-v1's s7_bvr networks
# (--from-run a run that finished s7_bvr), with s7_bvr's settings but teacher_coef 0 and the
# exploration noise kept as it was. Its threshold is out of reach on purpose, so the stage
# never stops at a passing gate: it trains to its time limit, and its gate attempts along the
# way (each on 500 fresh seeded episodes) are the measurement.
name: after-the-teacher
version: 1.0
description: S7's kickstarted actor trained on by PPO alone, gated along the way.
seed: 0
stages:
  - id: s7_bvr  # as in counter-drone-v1; not run here (--stages s7_untaught), its networks come from --from-run
    env: bvr-v0
    episodes: 800_000
    success_threshold: 0.60
    eval_episodes: 500
    init_from: null
    overrides:
      learner: {teacher_coef: 1.0, teacher_updates: 400}
  - id: s7_untaught
    env: bvr-v0
    description: 16v16 beyond visual range, from s7_bvr's networks, no teacher.
    episodes: 800_000
    success_threshold: 0.995
    eval_episodes: 500
    init_from: s7_bvr
    overrides:
      learner: {teacher_coef: 0.0, restart_exploration: false}
