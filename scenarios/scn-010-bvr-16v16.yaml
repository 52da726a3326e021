# Stage 7: 16v16 beyond visual range over RAF Spadeadam; identification before capture.
id: scn-010
name: "16v16 BVR - RAF Spadeadam"
version: 1.0
origin: {lat: 55.0500, lon: -2.5500, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "RAF Spadeadam, Cumbria (55.0500N, 2.5500W)"
    type: "16v16 beyond-visual-range contested airspace"
    hazards:
      - "Contacts must be identified before any capture"
      - "Friendly and hostile drones share the airspace"
    access: "RAF Spadeadam range control"
    numbers: "16 Strix per side"
    execution: "Identify, then capture; hold the hill"
task:
  family: contest
  bvr: true
blue_force:
  composition: 16x_Strix_interceptor
  rules_of_engagement: identify_before_capture
red_force:
  composition: 16x_Strix_interceptor
  behavior: self_play
environment:
  wind: {speed_ms: 3, gust_ms: 0.5}
  comms_dropout: 0.1
success_criteria:
  - {text: ">=60% BFT-approved wins: blue wins", metric: success, comparator: ">=", value: 1}
  - {text: "No ROE violation (friendly fire risk)", metric: total.roe_violation, comparator: "==", value: 0}
rewards: {friendly_fire: -500}
episode: {duration_s: 60}
audit: {emit_per_episode: 100}
council: {review: required}
metadata: {classification: OFFICIAL-SENSITIVE, operator_review: pending}
