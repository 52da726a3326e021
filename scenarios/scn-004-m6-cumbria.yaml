# Convoy escort on the M6 through the Lune Gorge: two ambush teams and one IED.
id: scn-004
name: "Convoy Escort - M6 Cumbria"
version: 1.0
origin: {lat: 54.4420, lon: -2.5910, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "M6 northbound, Lune Gorge near Tebay, Cumbria (54.4420N, 2.5910W)"
    type: "Escort through a gorge with reported ambush teams and an IED"
    hazards:
      - "Two suspected RPG teams on the fellsides"
      - "One suspected IED on the carriageway"
      - "Gusting wind in the gorge"
    access: "Cumbria Constabulary, EOD team on standby"
    numbers: "6 Strix escorts, 2 ground threats, 1 IED"
    execution: "Detect both threat zones and mark the IED for EOD before the convoy arrives"
task:
  family: escort
blue_force:
  composition: 6x_Strix_interceptor
  rules_of_engagement: observe_only
red_force:
  composition: 2x_rpg_team+1x_ied
  behavior: ground_threat
environment:
  wind: {speed_ms: 8, gust_ms: 2}
  comms_dropout: 0.15
success_criteria:
  - {text: "Convoy intact", metric: final.convoy_intact, comparator: ">=", value: 1.0}
  - {text: "IED marked", metric: total.ied_marked, comparator: ">=", value: 1}
  - {text: "No drone lost", metric: crashes, comparator: "==", value: 0}
rewards: {ied_marked: 50, convoy_intact: 200}
episode: {duration_s: 60}
audit: {emit_per_episode: 1}
council: {review: none}
metadata: {classification: OFFICIAL, operator_review: pending}
