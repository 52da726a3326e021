# Search and rescue over the fells: hover in strong, gusty wind, navigate without GPS in the
# valleys, then search an area for casualties with a false-positive penalty and re-tasking.
name: sar-lake-district-v1
version: 1.0
description: Mountain search and rescue in wind and GPS-denied valleys.
seed: 0
stages:
  - id: l1_hover_wind
    env: hover-v0
    episodes: 50_000
    success_threshold: 0.85
    eval_episodes: 500
    overrides:
      env: {wind_max: 10.0, gust_std: 1.5}
  - id: l2_valley_navigation
    env: waypoint-v0
    episodes: 80_000
    success_threshold: 0.85
    eval_episodes: 500
    init_from: l1_hover_wind
  - id: l3_pair
    env: formation-v0
    episodes: 120_000
    success_threshold: 0.80
    eval_episodes: 500
    init_from: l2_valley_navigation
  - id: l4_search
    env: search-v0
    episodes: 200_000
    success_threshold: 0.75
    eval_episodes: 500
    init_from: l3_pair
    overrides:
      env: {wind_max: 6.0, comms_dropout: 0.2}
