# A leader and a follower: the MAVLink adapter test flies this on two endpoint vehicles (GPS
# available, no wind, short route: a quick episode that stays close to the JAX one).
id: scn-901
name: "Formation pair (MAVLink adapter test)"
version: 1
origin: {lat: 47.397742, lon: 8.545594, alt_m: 0}
briefing:
  methane:
    major_incident: false
    exact_location: "test field"
    type: "adapter test"
    hazards: []
    access: "n/a"
    numbers: "2 drones"
    execution: "leader flies the route, follower holds its slot"
task:
  family: formation
  params: {area: 10}
blue_force:
  composition: 2x_Strix_interceptor
success_criteria:
  - {text: "route flown in formation", metric: success, comparator: "==", value: 1}
episode: {duration_s: 20}
# A close pair (slot 7 m behind and beside the leader): the shield's separation is set for it.
safety: {min_separation_m: 2.0, margin_m: 0.5}
