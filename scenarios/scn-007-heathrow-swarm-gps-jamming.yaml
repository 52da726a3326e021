# A hostile swarm on the Heathrow western approach, under GPS jamming.
id: scn-007
name: "Drone Swarm with GPS Jamming - Heathrow Approach"
version: 1.0
origin: {lat: 51.4700, lon: -0.4543, alt_m: 0}  # the protected site: the airfield
briefing:
  methane:
    major_incident: true
    exact_location: "Heathrow Airport western approach (51.4700N, 0.4543W)"
    type: "Hostile UAS swarm on the final approach"
    hazards:
      - "Arriving airliners on the approach path"
      - "Eight hostile UAS inbound from the west"
      - "GPS jamming across the approach: no satellite fix"
    access: "NATS, Met Police, RAF"
    numbers: "8 hostile UAS, 8 Strix interceptors"
    execution: "Intercept at least 70% before they reach the airfield"
task:
  family: intercept
  params: {success_fraction: 0.7}
blue_force:
  composition: 8x_Strix_interceptor
  spawn: {formation: line, centre: {lat: 51.4700, lon: -0.4555, alt_m: 30}, spacing_m: 12, heading_deg: 0}
  rules_of_engagement: intercept_only_no_kinetic
red_force:
  composition: 8x_hostile_uas
  spawn: {formation: wedge, centre: {lat: 51.4700, lon: -0.4580, alt_m: 40}, spacing_m: 20, heading_deg: 90}
  behavior: evasive
environment:
  wind: {speed_ms: 6, gust_ms: 1.5}
  gps_denied: true
  ew_jamming: true
  comms_dropout: 0.1
  notam_ceiling_m: 150
  civilian_zones:
    - {lat: 51.4690, lon: -0.4570, radius_m: 30, name: "Perimeter road traffic"}
success_criteria:
  - {text: ">=70% intercepted (vision-only)", metric: total.capture, comparator: ">=", value: 5.6}
  - {text: "No capture over a civilian zone", metric: total.civilian_violation, comparator: "==", value: 0}
  - {text: "No hostile reaches the airfield", metric: total.leak, comparator: "==", value: 0}
rewards: {intercept_rogue: 100, missed_intercept: -50, civilian_casualty: -1000}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: required}
metadata: {classification: OFFICIAL, operator_review: pending}
