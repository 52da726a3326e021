# Search and rescue for missing walkers on Helvellyn: four Strix and two IR-equipped drones.
id: scn-012
name: "SAR - Lake District Missing Walkers"
version: 1.0
origin: {lat: 54.5270, lon: -3.0160, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "Helvellyn, Lake District (54.5270N, 3.0160W)"
    type: "Missing walkers on the fell in poor visibility"
    hazards:
      - "Steep ground, Striding Edge"
      - "Low cloud, falling temperature"
    access: "Patterdale Mountain Rescue Team, Cumbria Police"
    numbers: "3 missing walkers, 6 drones (4 Strix, 2 IR)"
    execution: "Find all walkers within 15 minutes"
task:
  family: search
  # Re-tasking at once onto the same area lets the episode end as soon as all are found.
  params: {retask_s: 0.0, retask_offset: [0.0, 0.0]}
blue_force:
  composition: 4x_Strix_interceptor+2x_ir
  # no spawn: the family places the drones (along its route, over its area)
  rules_of_engagement: observe_only
environment:
  wind: {speed_ms: 9, gust_ms: 2.5}
  comms_dropout: 0.2
success_criteria:
  - {text: "All walkers found", metric: total.found, comparator: ">=", value: 3}
  - {text: "Found in <=15 min", metric: episode_seconds, comparator: "<=", value: 900}
  - {text: "No false sighting", metric: total.false_positive, comparator: "==", value: 0}
rewards: {target_found: 100}
episode: {duration_s: 900}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
