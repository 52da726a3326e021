# Perimeter patrol of the Portsmouth naval base waterfront, no threat, no gaps allowed.
id: scn-002
name: "Perimeter Patrol - Portsmouth Naval Base"
version: 1.0
origin: {lat: 50.7990, lon: -1.1090, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "HMNB Portsmouth, Hampshire (50.7990N, 1.1090W)"
    type: "Perimeter patrol of the naval base waterfront"
    hazards:
      - "Harbour traffic and ferries"
      - "Restricted airspace over the dockyard"
    access: "MOD Police, Hampshire Constabulary"
    numbers: "6 Strix patrol drones, no threat"
    execution: "Keep every checkpoint fresh: no gap longer than the allowed revisit time"
task:
  family: patrol
blue_force:
  composition: 6x_Strix_interceptor
  # no spawn: the family places the drones (along its route, over its area)
  rules_of_engagement: observe_only
environment:
  wind: {speed_ms: 7, gust_ms: 1.5}
  comms_dropout: 0.1
  notam_ceiling_m: 90
success_criteria:
  - {text: "100% route coverage", metric: final.coverage, comparator: ">=", value: 1.0}
  - {text: "Zero gaps", metric: total.gap_opened, comparator: "==", value: 0}
  - {text: "No drone lost", metric: crashes, comparator: "==", value: 0}
rewards: {patrol_gap: -20}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
