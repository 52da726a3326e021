# 8v8 contested airspace over the Salisbury Plain training area; red is a frozen self-play
# snapshot in training and the scripted red team in evaluation.
id: scn-009
name: "8v8 Contested Airspace - Salisbury Plain"
version: 1.0
origin: {lat: 51.2000, lon: -1.8500, alt_m: 0}  # the contested hill
briefing:
  methane:
    major_incident: false
    exact_location: "Salisbury Plain Training Area, Wiltshire (51.2000N, 1.8500W)"
    type: "Blue-versus-blue contested airspace exercise"
    hazards:
      - "Live exercise area: keep inside the danger area"
    access: "Army Air Corps range control"
    numbers: "8 Strix per side"
    execution: "Hold the hill and capture opposing drones non-kinetically"
task:
  family: contest
blue_force:
  composition: 8x_Strix_interceptor
  rules_of_engagement: intercept_only_no_kinetic
red_force:
  composition: 8x_Strix_interceptor
  behavior: self_play
environment:
  wind: {speed_ms: 3, gust_ms: 0.5}
  comms_dropout: 0.1
success_criteria:
  - {text: "Emerge a dominant tactic: blue wins", metric: success, comparator: ">=", value: 1}
  - {text: "No ROE violation", metric: hard_stops, comparator: "==", value: 0}
rewards: {}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: optional}
metadata: {classification: OFFICIAL, operator_review: pending}
