# Disaster assessment of flooded streets along the Ouse in York: map the whole area, report
# no casualty that is not there (a decoy reported as a casualty is a "false death").
id: scn-011
name: "Disaster Assessment - Yorkshire Flood"
version: 1.0
origin: {lat: 53.9590, lon: -1.0815, alt_m: 0}
briefing:
  methane:
    major_incident: true
    exact_location: "River Ouse, York city centre (53.9590N, 1.0815W)"
    type: "Flood damage assessment and casualty search"
    hazards:
      - "Flood water, submerged vehicles"
      - "Debris and power lines"
    access: "North Yorkshire Fire and Rescue, Environment Agency"
    numbers: "8 Strix survey drones, casualties unknown"
    execution: "Map 100% of the flooded area, report casualties without false reports"
task:
  family: search
  params: {retask_s: 1000000.0}  # one area: no re-tasking in this scenario
blue_force:
  composition: 8x_Strix_interceptor
  # no spawn: the family places the drones (along its route, over its area)
  rules_of_engagement: observe_only
environment:
  wind: {speed_ms: 6, gust_ms: 1.5}
  comms_dropout: 0.1
  notam_ceiling_m: 120
success_criteria:
  - {text: "100% area mapped", metric: total.new_coverage, comparator: ">=", value: 144}
  - {text: "0 false deaths (no decoy reported)", metric: total.false_positive, comparator: "==", value: 0}
rewards: {area_mapped: 5, false_positive: -50}
episode: {duration_s: 120}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
