# Convoy escort along the A31 near Ringwood against one hidden ambush team.
id: scn-003
name: "Convoy Escort - A31 Hampshire"
version: 1.0
origin: {lat: 50.8455, lon: -1.7889, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "A31 eastbound, Ringwood, Hampshire (50.8455N, 1.7889W)"
    type: "Escort of a logistics convoy through a reported ambush area"
    hazards:
      - "One suspected RPG team near the carriageway"
      - "Civilian traffic on the A31"
    access: "Hampshire Constabulary road closure, convoy commander"
    numbers: "4 Strix escorts, 1 ground threat"
    execution: "Scout ahead, detect the threat zone before the convoy reaches it"
task:
  family: escort
blue_force:
  composition: 4x_Strix_interceptor
  rules_of_engagement: observe_only
red_force:
  composition: 1x_rpg_team
  behavior: ground_threat
environment:
  wind: {speed_ms: 5, gust_ms: 1}
  comms_dropout: 0.1
success_criteria:
  - {text: "Convoy intact 100%", metric: final.convoy_intact, comparator: ">=", value: 1.0}
  - {text: "No drone lost", metric: crashes, comparator: "==", value: 0}
rewards: {convoy_intact: 200}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
