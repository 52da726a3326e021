# Convoy escort: from hover to a four-drone escort that scouts ground threat zones and marks
# IEDs ahead of a convoy. Stages use registered env ids until the scenario files (SCN-003/004)
# exist; then `env` names the scenario.
name: convoy-escort-v1
version: 1.0
description: Hover, GPS-denied navigation, formation flight, then convoy escort with route scouting.
seed: 0
stages:
  - id: e1_hover
    env: hover-v0
    episodes: 50_000
    success_threshold: 0.85
    eval_episodes: 500
  - id: e2_waypoint
    env: waypoint-v0
    episodes: 80_000
    success_threshold: 0.85
    eval_episodes: 500
    init_from: e1_hover
  - id: e3_formation
    env: formation-v0
    episodes: 120_000
    success_threshold: 0.80
    eval_episodes: 500
    init_from: e2_waypoint
  - id: e4_patrol
    env: patrol-v0
    episodes: 150_000
    success_threshold: 0.80
    eval_episodes: 500
    init_from: e3_formation
  - id: e5_escort
    env: escort-v0
    episodes: 300_000
    success_threshold: 0.75
    eval_episodes: 500
    init_from: e4_patrol
    bft_council: required
