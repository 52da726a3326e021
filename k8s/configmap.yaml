# The curriculum every process reads (all processes must read the same file; it is
# curricula/counter-drone-v1.yaml verbatim, which tests/test_k8s.py checks). Regenerate with:
#   kubectl create configmap defoneos-curriculum --from-file=curriculum.yaml=curricula/counter-drone-v1.yaml --dry-run=client -o yaml
apiVersion: v1
kind: ConfigMap
metadata:
  name: defoneos-curriculum
  labels:
    app.kubernetes.io/name: defoneos-train
data:
  curriculum.yaml: |
    # The brochure's seven-stage counter-UAS curriculum: hover to 16v16 contested airspace.
    # Budgets are upper bounds: a stage ends as soon as its gate passes. Interception is a
    # non-kinetic capture throughout.
    name: counter-drone-v1
    version: 1.0
    description: Single-drone hover to 16v16 beyond-visual-range contested airspace.
    seed: 0
    stages:
      - id: s1_hover
        env: hover-v0
        description: Hold a point in 8 m/s wind with sensor noise and IMU drift.
        episodes: 50_000
        success_threshold: 0.85
        eval_episodes: 500
        init_from: null
      - id: s2_waypoint
        env: waypoint-v0
        description: GPS-denied waypoint navigation by landmark bearings.
        episodes: 80_000
        success_threshold: 0.85
        eval_episodes: 500
        init_from: s1_hover  # transfer the learned hover policy
      - id: s3_formation
        env: formation-v0
        description: Two-drone leader-follower, centralised training and decentralised execution, comms dropout.
        episodes: 120_000
        success_threshold: 0.80
        eval_episodes: 500
        init_from: s2_waypoint
      - id: s4_search
        env: search-v0
        description: Four-drone area search, false-positive penalty, re-tasking.
        episodes: 200_000
        success_threshold: 0.75
        eval_episodes: 500
        init_from: s3_formation
        # Measured on the CPU (README, "The curriculum on this CPU"): with the preset's 1e-3 and no
        # entropy bonus the policy peaked and then forgot; a 60 s search whose success comes at
        # the end also needs a longer horizon than 0.99 (5 s) gives.
        # From S4 on, each stage is kickstarted by its family's scripted pilot (learner teacher_coef,
        # docs/training.md): on the CPU, S5 from fresh networks went from 1 success of 500 at its
        # gate without it to 444 of 500 with it, and with it every stage of this file passes
        # (README, "Kickstarting by the scripted pilots" and "The whole curriculum on this CPU").
        overrides:
          learner: {learning_rate: 3.0e-4, ent_coef: 0.005, gamma: 0.995, teacher_coef: 1.0, teacher_updates: 400}
        # Measured on an H100 (benchmarks/curriculum-h100-c9be45a, README): after its peak the policy
        # drifted above the identification altitude in transit and declared decoys (27 of 32 of the
        # last actor's episodes), although one false positive fails the mission: the search profile
        # charged it -20 and the drift -3 a second against a return near 900.
        rewards: {false_positive: -100, identification_altitude: -20}
      - id: s5_payload
        env: payload-v0
        description: Eight-drone payload delivery against scripted red interceptors, EW jamming, GPS spoofing.
        episodes: 300_000
        success_threshold: 0.70
        eval_episodes: 500
        init_from: s4_search
        # Measured on the CPU (README, "The curriculum on this CPU"): without the safety shield the
        # drones of a sortie, flying low on one line, collided (28-48 crashed drones a chunk; one
        # crash ends the episode for the team); with it, none, and red's captures are what is left.
        overrides:
          env: {shield.enabled: true}
          learner: {teacher_coef: 1.0, teacher_updates: 400}
      - id: s6_selfplay
        env: selfplay-v0
        description: 8v8 self-play against frozen snapshots; gated against the scripted red team.
        episodes: 500_000
        success_threshold: 0.65
        eval_episodes: 500
        init_from: s5_payload
        # Measured (benchmarks/curriculum-h100-c9be45a, README): trained against its own snapshots
        # alone, blue won none of 500 gate episodes against the scripted red team, so a quarter of
        # the worlds now play that team (learner scripted_opponents, 1 of opponent_pool 4 by
        # default). The shield stays off here: it took the scripted blue team from 63 to 15 wins
        # of 64 against the same red, so no policy could reach this gate with it.
        overrides:
          learner: {teacher_coef: 1.0, teacher_updates: 400}
      - id: s7_bvr
        env: bvr-v0
        description: 16v16 beyond visual range, identification before capture, ROE hard stops.
        episodes: 800_000
        success_threshold: 0.60
        eval_episodes: 500
        init_from: s6_selfplay
        overrides:
          learner: {teacher_coef: 1.0, teacher_updates: 400}
        bft_council: required   # quorum of reviewers before export
        sigil_per_episode: 100  # the brochure's name for audit_every
