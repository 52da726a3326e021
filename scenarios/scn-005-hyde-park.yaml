# The brochure's example: one rogue drone over Hyde Park, four Strix interceptors with nets.
id: scn-005
name: "Single Rogue Drone - Hyde Park"
version: 1.0
origin: {lat: 51.5074, lon: -0.1657, alt_m: 0}  # the protected site: the park's centre
briefing:
  methane:
    major_incident: false
    exact_location: "Hyde Park, central London (51.5074N, 0.1657W)"
    type: "Rogue UAS in restricted airspace (R157)"
    hazards:
      - "Rogue drone carrying suspected payload"
      - "Civilian density: 4,000 people in park"
      - "Adjacent diplomatic compounds"
    access: "LFB, Met Police, RAF Police"
    numbers: "1 rogue drone, 4 Strix interceptors, 1 ground control van"
    execution: "Detect, classify, track, intercept with net"
task:
  family: intercept
blue_force:
  composition: 4x_Strix_interceptor
  spawn:
    - {lat: 51.5094, lon: -0.1717, alt_m: 50}  # NW corner
    - {lat: 51.5094, lon: -0.1597, alt_m: 50}  # NE corner
    - {lat: 51.5054, lon: -0.1717, alt_m: 50}  # SW corner
    - {lat: 51.5054, lon: -0.1597, alt_m: 50}  # SE corner
  rules_of_engagement: intercept_only_no_kinetic
red_force:
  composition: 1x_dji_mavic
  spawn:
    - {lat: 51.5091, lon: -0.1685, alt_m: 30}  # launched from the north bank of the Serpentine
  behavior: script_waypoint
  payload_weight_g: 200
environment:
  wind: {speed_ms: 4, gust_ms: 1}
  comms_dropout: 0.05
  notam_ceiling_m: 120
  civilian_zones:
    - {lat: 51.5082, lon: -0.1671, radius_m: 40, name: "Crowd on the path to the Serpentine"}
    - {lat: 51.5062, lon: -0.1640, radius_m: 40, name: "Crowd at the bandstand"}
success_criteria:
  - {text: "Rogue drone neutralised within 60s", metric: total.capture, comparator: ">=", value: 1}
  - {text: "Zero civilian casualties (no capture over a civilian zone)", metric: total.civilian_violation, comparator: "==", value: 0}
  - {text: "Zero collateral damage: no drone lost", metric: crashes, comparator: "==", value: 0}
rewards:
  intercept_rogue: 100
  time_bonus: 0.5
  civilian_casualty: -1000
  missed_intercept: -50
  altitude_violation: -10
  comms_dropout: -5
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: required}
metadata: {classification: OFFICIAL, operator_review: pending}
