# "Strix" interceptor class: PX4 x500 frame with motors raised to 20 N each (thrust/weight 4.5).
# SI units; body frame FRD; rotor directions as seen from above. Sources: DESIGN §7, PX4 x500.
name: strix
description: Strix interceptor quadrotor (x500 frame, 1.8 kg, 4 x 20 N)
mass: 1.8
inertia: [0.0189, 0.0189, 0.0349]      # x500 inertia scaled to this mass
rotors:
  - {position: [0.174, 0.174], direction: ccw}
  - {position: [-0.174, -0.174], direction: ccw}
  - {position: [0.174, -0.174], direction: cw}
  - {position: [-0.174, 0.174], direction: cw}
thrust_coefficient: 2.0e-5      # N/(rad/s)^2
max_rotor_speed: 1000.0         # rad/s: 20 N a rotor
yaw_moment_coefficient: 0.016
motor_time_constant_up: 0.0125
motor_time_constant_down: 0.025
rotor_radius: 0.127             # m (10-inch propellers)
propulsion_efficiency: 0.45
drag_rotor: [8.06e-5, 8.06e-5, 4.0e-5]
drag_quadratic: [0.04, 0.04, 0.08]
collision_radius: 0.35
crash_speed: 4.0
battery:
  cells: 4
  capacity_wh: 74.0             # 5000 mAh 4S
  internal_resistance_ohm: 0.03
  avionics_power_w: 8.0
randomization:
  mass: 0.1
  inertia: 0.3
  thrust_coefficient: 0.05
  motor_time_constant: 0.2
  drag: 0.2
controller:
  MC_ROLLRATE_P: 0.08
  MC_ROLLRATE_I: 0.12
  MC_ROLLRATE_D: 0.0015
  MC_PITCHRATE_P: 0.08
  MC_PITCHRATE_I: 0.12
  MC_PITCHRATE_D: 0.0015
  MC_YAWRATE_P: 0.4             # more yaw authority per rad/s than the x500's default needs
