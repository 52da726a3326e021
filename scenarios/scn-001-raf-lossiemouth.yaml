# Perimeter patrol of a stretch of the RAF Lossiemouth fence line, no threat.
id: scn-001
name: "Perimeter Patrol - RAF Lossiemouth"
version: 1.0
origin: {lat: 57.7052, lon: -3.3392, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "RAF Lossiemouth, Moray (57.7052N, 3.3392W)"
    type: "Routine perimeter patrol of the airfield fence line"
    hazards:
      - "Active runway: stay below the circuit"
      - "Low cloud and sea fog from the Moray Firth"
    access: "Station security, Police Scotland"
    numbers: "4 Strix patrol drones, no threat"
    execution: "Fly the perimeter loop, visit every checkpoint, report gaps"
task:
  family: patrol
blue_force:
  composition: 4x_Strix_interceptor
  # no spawn: the family places the drones (along its route, over its area)
  rules_of_engagement: observe_only
environment:
  wind: {speed_ms: 6, gust_ms: 1}
  comms_dropout: 0.1
  notam_ceiling_m: 120
success_criteria:
  - {text: "100% route coverage", metric: final.coverage, comparator: ">=", value: 1.0}
  - {text: "No drone lost", metric: crashes, comparator: "==", value: 0}
rewards: {altitude_violation: null}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
