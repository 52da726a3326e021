# Flood response: hold station over water in wind, patrol a flood defence line for gaps, then
# search the flooded area with comms dropout as masts go down.
name: flood-yorkshire-v1
version: 1.0
description: Flood-line patrol and area search with degraded comms.
seed: 0
stages:
  - id: f1_hover
    env: hover-v0
    episodes: 50_000
    success_threshold: 0.85
    eval_episodes: 500
  - id: f2_formation
    env: formation-v0
    episodes: 120_000
    success_threshold: 0.80
    eval_episodes: 500
    init_from: f1_hover
    overrides:
      env: {comms_dropout: 0.4}
  - id: f3_patrol
    env: patrol-v0
    episodes: 150_000
    success_threshold: 0.80
    eval_episodes: 500
    init_from: f2_formation
  - id: f4_search
    env: search-v0
    episodes: 200_000
    success_threshold: 0.75
    eval_episodes: 500
    init_from: f3_patrol
    overrides:
      env: {comms_dropout: 0.3}
