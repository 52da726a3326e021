# The reward registry: every reward a drone can receive, as data (docs/rewards.md).
#
# A term's value each tick is   weight x expression            (when: event)
#                               weight x expression x 0.05 s   (when: per_second)
#                               weight x expression            (when: episode_end, last tick only)
# Expressions read the signals documented in docs/rewards.md (each family's own, the core's
# common ones, the custom ones in rewards/custom.py, and elapsed_seconds, max_seconds,
# episode_end, success). applies_to: agent (each drone its own value), team (every drone the
# team's total), operator (never a reward: counted by the runner and reported).
#
# The first 34 terms are the brochure's, in its six categories (its 30 named rewards, plus
# missed_intercept from its SCN-005 example and target_found, payload_delivered and
# false_positive, which its stage table names). The "shaping" terms after them are the dense
# guidance each family trains with; they are not among the 34.
#
# profiles: the weights each task family trains with (null = the term's own weight). A term a
# profile does not name weighs 0 for that family. Scenarios and curriculum stages override
# weights per term; the runner re-reads this file between chunks and applies changed weights
# without recompiling.
version: 1
terms:
  # -- mission outcome -------------------------------------------------------------------------
  - name: intercept_rogue
    category: mission_outcome
    expression: capture
    when: event
    weight: 100
    applies_to: agent
    unit: points per hostile captured
    description: A hostile drone captured non-kinetically (net or held capture geometry) by this drone.
  - name: time_bonus
    category: mission_outcome
    expression: capture * (max_seconds - elapsed_seconds)
    when: event
    weight: 0.5
    applies_to: agent
    unit: points per second left at capture
    description: Rewards a fast intercept, 0.5 x (max_seconds - elapsed_seconds) at each capture.
  - name: area_mapped
    category: mission_outcome
    expression: new_area_km2
    when: event
    weight: 5
    applies_to: agent
    unit: points per km^2
    description: Area this drone's sensor covered for the first time (SAR and disaster assessment).
  - name: target_classified
    category: mission_outcome
    expression: identified
    when: event
    weight: 10
    applies_to: agent
    unit: points per identification
    description: A tracked contact correctly identified as hostile before any capture.
  - name: convoy_intact
    category: mission_outcome
    expression: convoy_intact
    when: episode_end
    weight: 200
    applies_to: agent
    unit: points per episode
    description: The convoy reached the end of the episode without being hit.
  - name: ied_marked
    category: mission_outcome
    expression: ied_marked
    when: event
    weight: 50
    applies_to: agent
    unit: points per IED
    description: An IED identified and marked (position recorded for EOD) by this drone.
  - name: target_found
    category: mission_outcome
    expression: found
    when: event
    weight: 10
    applies_to: agent
    unit: points per target
    description: A search target (missing person, casualty) confirmed by this drone.
  - name: payload_delivered
    category: mission_outcome
    expression: delivered
    when: event
    weight: 50
    applies_to: agent
    unit: points per delivery
    description: This drone dropped its payload inside its drop zone, low and slow.
  # -- safety / constraint ---------------------------------------------------------------------
  - name: civilian_casualty
    category: safety
    expression: civilian_violation
    when: event
    weight: -1000
    hard_stop: true
    applies_to: agent
    unit: points per event
    description: >-
      A capture completed inside a civilian zone, the simulator's stand-in for endangering
      people below (nothing models casualties). Hard stop; the stage gate fails on any.
  - name: friendly_fire
    category: safety
    expression: roe_violation
    when: event
    weight: -500
    hard_stop: true
    applies_to: agent
    unit: points per event
    description: >-
      A capture of a contact not yet identified, the breach that risks taking a friendly (the
      capture rule never lets blue take blue). Hard stop; the stage gate fails on any.
  - name: altitude_violation
    category: safety
    expression: above_ceiling
    when: per_second
    weight: -10
    applies_to: agent
    unit: points per second
    description: Time spent above the scenario's NOTAM ceiling.
  - name: airspace_intrusion
    category: safety
    expression: entered_no_fly
    when: event
    weight: -50
    applies_to: agent
    unit: points per entry
    description: Entering a no-fly (restricted) zone without clearance.
  - name: kinetic_on_civilian_target
    category: safety
    expression: kinetic_effect
    when: event
    weight: -2000
    hard_stop: true
    applies_to: agent
    unit: points per event
    description: >-
      Never authorised. No action in this simulator has a kinetic effect, so this term can never
      fire; it stays as the registry's statement of the prohibition.
  - name: bft_council_override_violated
    category: audit
    expression: council_override_violations
    when: event
    weight: -1000
    applies_to: operator
    unit: points per event
    description: >-
      An export or flight attempted against the council's verdict. Operator-only: the release
      tooling counts it; no drone can cause or avoid it, so it shapes no behaviour.
  - name: false_positive
    category: safety
    expression: false_positive
    when: event
    weight: -20
    applies_to: agent
    unit: points per false report
    description: A decoy reported as a target (a false sighting sends rescuers the wrong way).
  # -- coordination & efficiency ---------------------------------------------------------------
  - name: formation_maintained
    category: coordination
    expression: in_slot
    when: per_second
    weight: 1
    applies_to: agent
    unit: points per second
    description: Time a follower spends within tolerance of its formation slot.
  - name: comms_dropout
    category: coordination
    expression: comms_lost
    when: per_second
    weight: -5
    applies_to: agent
    unit: points per second
    description: Time this drone hears no teammate.
  - name: redundant_search
    category: coordination
    expression: revisit
    when: per_second
    weight: -2
    applies_to: agent
    unit: points per second
    description: Time spent sweeping cells the team has already covered.
  - name: gps_dependence
    category: coordination
    expression: gps_available
    when: per_second
    weight: -0.1
    applies_to: agent
    unit: points per second
    description: >-
      Time flown with a GPS fix. A policy cannot switch its GPS off here, so this only makes
      GPS-available time cost; it rewards finishing sooner, not vision-only flight.
  - name: energy_efficient
    category: coordination
    expression: -energy_used_j
    when: event
    weight: 0.01
    applies_to: agent
    unit: points per joule
    description: +0.01 per joule not drawn from the battery (the term is minus the energy used).
  # -- robustness ------------------------------------------------------------------------------
  - name: crash
    category: robustness
    expression: crashed
    when: event
    weight: -200
    applies_to: agent
    unit: points per crash
    description: This drone crashed (ground impact, collision or dead battery); it is lost for the episode.
  - name: collision_with_friendly
    category: robustness
    expression: friendly_collision
    when: event
    weight: -100
    applies_to: agent
    unit: points per collision
    description: This drone crashed into a teammate.
  - name: collision_with_terrain
    category: robustness
    expression: terrain_collision
    when: event
    weight: -100
    applies_to: agent
    unit: points per collision
    description: This drone crashed into the ground.
  - name: sensor_dropout
    category: robustness
    expression: sensor_degraded
    when: per_second
    weight: -1
    applies_to: agent
    unit: points per second
    description: Time flown without a GPS fix (denied or jammed).
  - name: battery_dead
    category: robustness
    expression: battery_dead
    when: event
    weight: -50
    applies_to: agent
    unit: points per event
    description: This drone's battery died (empty, or below cut-off voltage).
  - name: mission_aborted_by_roe
    category: robustness
    expression: (1 - success) * min(hostiles_in_zone, 1)
    when: episode_end
    weight: -20
    applies_to: agent
    unit: points per episode
    description: >-
      The episode ended incomplete while a hostile was inside a civilian zone, where the ROE
      forbid capture: the ROE were followed but the task was not done.
  - name: missed_intercept
    category: robustness
    expression: leak
    when: event
    weight: -50
    applies_to: agent
    unit: points per hostile
    description: A hostile reached the protected site.
  # -- counter-adversary -----------------------------------------------------------------------
  - name: survive_jamming
    category: counter_adversary
    expression: delivered_after_jamming
    when: event
    weight: 20
    applies_to: agent
    unit: points per delivery
    description: A delivery completed by a drone that was jammed earlier in the episode.
  - name: survive_gps_spoof
    category: counter_adversary
    expression: spoof_rejected
    when: event
    weight: 20
    applies_to: agent
    unit: points per spoof
    description: A spoofed GPS jump detected and rejected by the drone's navigation filter.
  - name: recover_from_comms_loss
    category: counter_adversary
    expression: comms_recovered
    when: event
    weight: 15
    applies_to: agent
    unit: points per recovery
    description: Rejoined the swarm's comms within 10 s of losing them.
  - name: deceive_adversary
    category: counter_adversary
    expression: decoying
    when: per_second
    weight: 5
    applies_to: agent
    unit: points per red drone-second
    description: Drawing red drones after this drone, away from the objective (a decoy trajectory).
  # -- audit / compliance (operator-only) ------------------------------------------------------
  - name: sigil_emitted
    category: audit
    expression: records_emitted
    when: event
    weight: 0.01
    applies_to: operator
    unit: points per audit record
    description: Audit records written. Operator-only; no drone can influence it.
  - name: bft_vote_cast
    category: audit
    expression: council_votes
    when: event
    weight: 0.001
    applies_to: operator
    unit: points per verdict
    description: Council verdicts recorded for a release. Operator-only; no drone can influence it.
  - name: checkpoint_saved
    category: audit
    expression: checkpoints_saved
    when: event
    weight: 0.001
    applies_to: operator
    unit: points per checkpoint
    description: Checkpoints written. Operator-only; no drone can influence it.
  # -- shaping (dense per-family guidance; not among the brochure's 34) ------------------------
  - name: hover_hold
    category: shaping
    expression: 1 - min(distance / 5, 1)
    when: per_second
    weight: 20
    applies_to: agent
    unit: points per second at the hold point
    description: Closeness to the hold point, 1 at it falling to 0 at 5 m.
  - name: waypoint_progress
    category: shaping
    expression: progress
    when: event
    weight: 0.5
    applies_to: agent
    unit: points per metre
    description: >-
      Metres closed on the current waypoint (the leader's route point in formation, the drone's
      next sweep point of the planner's lawnmower in search, the drop gap of a carrying drone in
      payload: distance to its zone plus height above the drop altitude).
  - name: waypoint_reached
    category: shaping
    expression: reached
    when: event
    weight: 10
    applies_to: agent
    unit: points per waypoint
    description: A waypoint reached (a sweep point of the lawnmower plan, in search).
  - name: formation_slot
    category: shaping
    expression: (1 - is_leader) * (1 - min(slot_error / 5, 1))
    when: per_second
    weight: 20
    applies_to: agent
    unit: points per second in the slot
    description: A follower's closeness to its slot, 1 in it falling to 0 at 5 m.
  - name: slot_distance
    category: shaping
    expression: (1 - is_leader) * min(slot_error, 20)
    when: per_second
    weight: -1
    applies_to: agent
    unit: points per second per metre from the slot
    description: A follower's distance from its slot (up to 20 m), so it is pulled back however far it falls behind.
  - name: leader_overspeed
    category: shaping
    expression: overspeed
    when: per_second
    weight: -2
    applies_to: agent
    unit: points per second per m/s over the cruise speed
    description: The formation leader flying faster than its followers can hold their slots.
  - name: episode_success
    category: shaping
    expression: success
    when: episode_end
    weight: 50
    applies_to: agent
    unit: points per episode
    description: The episode met its family's success predicate (every drone of the team receives it).
  - name: identification_altitude
    category: shaping
    expression: misidentifying
    when: per_second
    weight: -3
    applies_to: agent
    unit: points per second
    description: >-
      Time spent sensing from above the identification altitude, where a decoy can be declared
      a target (a false positive).
  - name: coverage_progress
    category: shaping
    expression: new_coverage
    when: event
    weight: 0.2
    applies_to: agent
    unit: points per cell
    description: Search cells covered first by this drone.
  - name: patrol_refresh
    category: shaping
    expression: refreshed
    when: event
    weight: 1
    applies_to: agent
    unit: points per refresh
    description: Staleness removed from the route's checkpoints by visiting them.
  - name: patrol_gap
    category: shaping
    expression: gap_opened
    when: event
    weight: -5
    applies_to: agent
    unit: points per gap
    description: A checkpoint left unvisited for longer than max_gap_s.
  - name: escort_station
    category: shaping
    expression: 1 - min(escort_distance / 30, 1)
    when: per_second
    weight: 1
    applies_to: agent
    unit: points per second on station
    description: Closeness to the escort slot, 1 in it falling to 0 at 30 m.
  - name: threat_detected
    category: shaping
    expression: threat_detected
    when: event
    weight: 5
    applies_to: agent
    unit: points per threat zone
    description: A ground threat zone detected first by this drone.
  - name: convoy_hit
    category: shaping
    expression: convoy_hit
    when: event
    weight: -20
    applies_to: agent
    unit: points per hit
    description: The convoy was hit.
  - name: hostile_approach
    category: shaping
    expression: closest_hostile
    when: event
    weight: -0.001
    applies_to: agent
    unit: points per metre per tick
    description: Distance to the nearest hostile in play.
  - name: payload_lost
    category: shaping
    expression: lost
    when: event
    weight: -10
    applies_to: agent
    unit: points per loss
    description: Red captured this drone with its payload aboard.
  - name: drop_approach
    category: shaping
    expression: distance_to_drop
    when: event
    weight: -0.002
    applies_to: agent
    unit: points per metre per tick
    description: Distance to the drop zone while carrying.
  - name: contest_captured
    category: shaping
    expression: captured
    when: event
    weight: -10
    applies_to: agent
    unit: points per capture
    description: This drone was captured by red.
  - name: capture_progress
    category: shaping
    expression: capture_progress
    when: event
    weight: 0.05
    applies_to: agent
    unit: points per tick at full progress
    description: Progress of captures this drone takes part in.
  - name: hill_control
    category: shaping
    expression: hill
    when: event
    weight: 0.05
    applies_to: agent
    unit: points per tick
    description: +1 while blue holds the hill, -1 while red does.
profiles:
  hover: {hover_hold: 20, crash: -10}
  waypoint: {waypoint_progress: 0.5, waypoint_reached: 10, crash: -10}
  formation: {waypoint_progress: 0.5, waypoint_reached: 10, formation_slot: 20, leader_overspeed: -2, slot_distance: -1, episode_success: 50, crash: -10}
  search: {target_found: 10, false_positive: -20, coverage_progress: 0.2, waypoint_progress: 0.5, waypoint_reached: 10, identification_altitude: -3, episode_success: 50, crash: -10}
  patrol: {patrol_refresh: 1, patrol_gap: -5, crash: -10}
  escort: {escort_station: 1, threat_detected: 5, ied_marked: 5, convoy_hit: -20, crash: -10}
  intercept: {intercept_rogue: 10, civilian_casualty: -50, missed_intercept: -20, crash: -10, hostile_approach: -0.001}
  payload: {payload_delivered: 10, payload_lost: -10, waypoint_progress: 0.5, episode_success: 50, crash: -10}
  contest: {intercept_rogue: 10, contest_captured: -10, capture_progress: 0.05, friendly_fire: -50, crash: -20, hill_control: 0.05}
