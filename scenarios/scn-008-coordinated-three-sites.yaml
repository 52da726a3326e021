# A coordinated attack from three directions on a defended area around three sites in
# Whitehall. The intercept family defends one protected point, so the three sites are modelled
# as one defended area at their centre and the attack as three groups of four from three bearings.
id: scn-008
name: "Coordinated Attack - Three Sites, Whitehall"
version: 1.0
origin: {lat: 51.5034, lon: -0.1276, alt_m: 0}  # centre of the defended area (Downing St, MOD, Horse Guards)
briefing:
  methane:
    major_incident: true
    exact_location: "Whitehall, London (51.5034N, 0.1276W)"
    type: "Coordinated UAS attack on three government sites"
    hazards:
      - "Twelve hostile UAS in three groups"
      - "Dense pedestrian areas: Trafalgar Square, St James's Park"
    access: "Met Police, RAF, Cabinet Office"
    numbers: "12 hostile UAS, 12 Strix interceptors"
    execution: "Intercept at least 85% across all three approaches"
task:
  family: intercept
  params: {success_fraction: 0.85}
blue_force:
  composition: 12x_Strix_interceptor
  spawn: {formation: ring, centre: {lat: 51.5034, lon: -0.1276, alt_m: 35}, spacing_m: 15}
  rules_of_engagement: intercept_only_no_kinetic
red_force:
  composition: 12x_hostile_uas
  spawn:
    - {lat: 51.5058, lon: -0.1280, alt_m: 40}  # group 1 from Trafalgar Square (north)
    - {lat: 51.5060, lon: -0.1270, alt_m: 42}
    - {lat: 51.5062, lon: -0.1290, alt_m: 44}
    - {lat: 51.5064, lon: -0.1280, alt_m: 46}
    - {lat: 51.5020, lon: -0.1310, alt_m: 40}  # group 2 from St James's Park (south-west)
    - {lat: 51.5018, lon: -0.1318, alt_m: 42}
    - {lat: 51.5016, lon: -0.1305, alt_m: 44}
    - {lat: 51.5014, lon: -0.1313, alt_m: 46}
    - {lat: 51.5030, lon: -0.1237, alt_m: 40}  # group 3 from the river (east)
    - {lat: 51.5034, lon: -0.1232, alt_m: 42}
    - {lat: 51.5038, lon: -0.1237, alt_m: 44}
    - {lat: 51.5026, lon: -0.1232, alt_m: 46}
  behavior: swarm_rush
environment:
  wind: {speed_ms: 5, gust_ms: 1}
  comms_dropout: 0.1
  notam_ceiling_m: 120
  civilian_zones:
    - {lat: 51.5048, lon: -0.1279, radius_m: 30, name: "Whitehall pavement, north"}
    - {lat: 51.5026, lon: -0.1295, radius_m: 30, name: "Horse Guards Road crowd"}
success_criteria:
  - {text: ">=85% intercepted across all sites", metric: total.capture, comparator: ">=", value: 10.2}
  - {text: "No capture over a civilian zone", metric: total.civilian_violation, comparator: "==", value: 0}
rewards: {intercept_rogue: 100, missed_intercept: -50, civilian_casualty: -1000}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: required}
metadata: {classification: OFFICIAL-SENSITIVE, operator_review: pending}
