# Bitcraze Crazyflie 2.x class micro quadrotor. SI units; body frame FRD (x forward, y right,
# z down); rotor directions as seen from above. Sources: DESIGN §7 (Förster 2015, Bitcraze).
name: crazyflie
description: Crazyflie 2.x class micro quadrotor (27 g)
mass: 0.027                     # kg
inertia: [1.4e-5, 1.4e-5, 2.17e-5]   # kg m^2, principal axes Ixx Iyy Izz
rotors:                          # PX4 quad-X numbering
  - {position: [0.028, 0.028], direction: ccw}     # 1 front right
  - {position: [-0.028, -0.028], direction: ccw}   # 2 rear left
  - {position: [0.028, -0.028], direction: cw}     # 3 front left
  - {position: [-0.028, 0.028], direction: cw}     # 4 rear right
thrust_coefficient: 2.88e-8     # N/(rad/s)^2  (= 3.16e-10 N/RPM^2)
max_rotor_speed: 2300.0         # rad/s (about 22,000 RPM): 0.152 N a rotor, thrust/weight 2.3
yaw_moment_coefficient: 0.006   # m: yaw reaction torque per newton of rotor thrust
motor_time_constant_up: 0.03    # s
motor_time_constant_down: 0.06  # s
rotor_radius: 0.0231            # m (46 mm propellers)
propulsion_efficiency: 0.3      # figure of merit x motor/ESC efficiency
drag_rotor: [9.18e-7, 9.18e-7, 1.03e-6]   # kg/rad: rotor drag = -k * sum(rotor speed) * v_air (body)
drag_quadratic: [0.0025, 0.0025, 0.005]   # m^2: Cd*A per body axis, force = -0.5 rho CdA |v| v
collision_radius: 0.06          # m
crash_speed: 3.0                # m/s vertical impact speed that breaks it
battery:
  cells: 1
  capacity_wh: 0.925            # 250 mAh, 3.7 V
  internal_resistance_ohm: 0.12
  avionics_power_w: 0.5
randomization:                  # relative half-widths of uniform ranges about nominal
  mass: 0.05
  inertia: 0.3                  # sources disagree by up to 2x (DESIGN §7)
  thrust_coefficient: 0.05
  motor_time_constant: 0.2
  drag: 0.2
controller:                     # PX4 parameters tuned for this airframe's slow motors
  MC_ROLLRATE_P: 0.08
  MC_ROLLRATE_I: 0.15
  MC_ROLLRATE_D: 0.001
  MC_PITCHRATE_P: 0.08
  MC_PITCHRATE_I: 0.15
  MC_PITCHRATE_D: 0.001
  MC_YAWRATE_P: 0.12
  MC_ROLL_P: 5.0
  MC_PITCH_P: 5.0
