"""Flight-dynamics checks of the JAX physics path and the PX4-style cascade.

Bounds stated here are also the documented performance envelope (docs/physics.md).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Flight

from defoneos_mava.sim import dynamics as dyn
from defoneos_mava.sim import math3d as m3
from defoneos_mava.sim.airframe import GRAVITY, load_airframe
from defoneos_mava.sim.environment import calm_environment
from defoneos_mava.struct import replace

DT = 0.05


def euler(state) -> np.ndarray:
    return np.asarray(m3.euler_of_array(state.quat))


def test_hover_holds_at_the_computed_hover_thrust(airframe):
    """Collective = m g / T_max in rate mode with zero rates holds altitude; the rotors settle at
    sqrt(m g / 4 kf)."""
    spec = load_airframe(airframe)
    hover = spec.mass * GRAVITY / (4 * spec.max_rotor_thrust)
    f = Flight(airframe, action_mode="ctbr")
    s0 = f.start()
    s, _ = f.fly(s0, np.array([hover, 0, 0, 0]), ticks=100)
    assert abs(float(s.pos[0, 2] - s0.pos[0, 2])) < 0.01
    assert float(jnp.abs(s.vel).max()) < 0.01
    expected_speed = math.sqrt(spec.mass * GRAVITY / (4 * spec.thrust_coefficient))
    np.testing.assert_allclose(np.asarray(s.rotor_speed[0]), expected_speed, rtol=1e-3)


def test_velocity_mode_hover_holds_position(airframe):
    f = Flight(airframe)
    s0 = f.start()
    s, _ = f.fly(s0, np.zeros(4), ticks=200)
    assert float(jnp.abs(s.pos - s0.pos).max()) < 0.01
    thrust = float(jnp.sum(load_airframe(airframe).thrust_coefficient * s.rotor_speed**2))
    np.testing.assert_allclose(thrust, load_airframe(airframe).mass * GRAVITY, rtol=5e-3)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_free_fall_matches_g(integrator):
    """Rotors stopped, no air: velocity grows at exactly g; position follows 1/2 g t^2 to the
    integrator's order (semi-implicit Euler is off by 1/2 g h t)."""
    f = Flight("strix", action_mode="ctbr", integrator=integrator, environment=calm_environment(air_density=0.0))
    s0 = f.start([[0.0, 0.0, -100.0]], airborne=False)
    ticks = 20
    s, _ = f.fly(s0, np.zeros(4), ticks=ticks)
    t = ticks * DT
    h = DT / f.config.substeps
    np.testing.assert_allclose(float(s.vel[0, 2]), GRAVITY * t, rtol=1e-5)
    fallen = float(s.pos[0, 2] - s0.pos[0, 2])
    if integrator == "euler":
        np.testing.assert_allclose(fallen, 0.5 * GRAVITY * t * (t + h), rtol=1e-5)
    else:
        np.testing.assert_allclose(fallen, 0.5 * GRAVITY * t * t, rtol=1e-5)
    assert float(jnp.abs(s.vel[0, :2]).max()) == 0.0


@pytest.mark.parametrize("rate", [1.0, -1.0])
def test_pure_yaw_command_yaws_the_right_way_without_tilt(airframe, rate):
    """A positive yaw rate turns the nose right (clockwise seen from above, +yaw in NED)."""
    f = Flight(airframe)
    s0 = f.start()
    s, hist = f.fly(s0, np.array([0, 0, 0, rate]), ticks=60, record=lambda st: np.concatenate([euler(st)[0], np.asarray(st.omega[0])]))
    roll_pitch = np.degrees(np.abs(hist[:, :2])).max()
    assert roll_pitch < 0.5, roll_pitch
    np.testing.assert_allclose(hist[-20:, 5], rate, rtol=0.03)
    yaw_unwrapped = np.unwrap(hist[:, 2])
    assert np.sign(yaw_unwrapped[-1]) == np.sign(rate)
    assert abs(yaw_unwrapped[-1]) > 0.8 * abs(rate) * 60 * DT
    assert float(jnp.abs(s.pos - s0.pos).max()) < 0.05


def step_metrics(t: np.ndarray, y: np.ndarray, target: float) -> tuple[float, float, float]:
    """(10-90 % rise time, overshoot fraction, final error fraction) of a step response."""
    frac = y / target
    t10 = t[np.argmax(frac >= 0.1)]
    t90 = t[np.argmax(frac >= 0.9)]
    return float(t90 - t10), float(max(frac.max() - 1.0, 0.0)), float(abs(frac[-1] - 1.0))


@pytest.mark.parametrize("axis, target", [(0, 2.0), (1, -3.0), (2, -1.5)])
def test_velocity_step_response_within_bounds(airframe, axis, target):
    """Step in the velocity setpoint: 10-90 % rise <= 1.5 s (horizontal) / 0.8 s (vertical),
    overshoot <= 15 %, steady-state error <= 2 % after 8 s."""
    f = Flight(airframe)
    cmd = np.zeros(4)
    cmd[axis] = target
    _, vel = f.fly(f.start(), cmd, ticks=160, record=lambda st: np.asarray(st.vel[0]))
    t = np.arange(1, 161) * DT
    rise, overshoot, final = step_metrics(t, vel[:, axis], target)
    assert rise <= (0.8 if axis == 2 else 1.5), rise
    assert overshoot <= 0.15, overshoot
    assert final <= 0.02, final
    others = [i for i in range(3) if i != axis]
    assert np.abs(vel[:, others]).max() < 0.05 * abs(target) + 0.02


def drag_force_x(spec, v_air: float, rotor_speed_sum: float, rho: float) -> float:
    """The drag law along body x for a level drone: rotor drag plus quadratic drag."""
    return -spec.drag_rotor[0] * rotor_speed_sum * v_air - 0.5 * rho * spec.drag_quadratic[0] * abs(v_air) * v_air


def test_wind_pushes_a_level_drone_downwind_as_its_drag_law_predicts(airframe):
    """Level attitude, hover thrust, 6 m/s wind from the south: ground speed follows
    m dv/dt = F_drag(v - w) and tends to the wind speed."""
    spec = load_airframe(airframe)
    wind = 6.0
    rho = 1.225
    hover = spec.mass * GRAVITY / (4 * spec.max_rotor_thrust)
    f = Flight(airframe, action_mode="ctbr", environment=calm_environment(wind_mean=[wind, 0.0, 0.0]))
    ticks = 400
    _, vx = f.fly(f.start(), np.array([hover, 0, 0, 0]), ticks=ticks, record=lambda st: float(st.vel[0, 0]))
    speed_sum = 4 * math.sqrt(spec.mass * GRAVITY / (4 * spec.thrust_coefficient))
    # Reference: the same drag law integrated finely with RK4.
    v, ref, h = 0.0, [], 1e-3
    acc = lambda u: drag_force_x(spec, u - wind, speed_sum, rho) / spec.mass
    for _ in range(ticks):
        for _ in range(int(DT / h)):
            k1 = acc(v)
            k2 = acc(v + 0.5 * h * k1)
            k3 = acc(v + 0.5 * h * k2)
            k4 = acc(v + h * k3)
            v += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ref.append(v)
    ref = np.array(ref)
    assert np.abs(vx - ref).max() < 0.03 * wind
    # Downwind, monotonically, towards the wind speed (the drag law's terminal speed).
    assert np.all(np.diff(vx) > 0) and vx[-1] < wind
    assert vx[-1] > (1 - math.exp(-1)) * wind


def test_position_hold_in_wind_leans_into_it_by_the_drag_law(airframe):
    """Zero velocity setpoint in an 8 m/s wind: ground speed goes to zero and the drone leans
    into the wind by the angle at which thrust balances weight and the drag law's force."""
    spec = load_airframe(airframe)
    wind = 8.0
    f = Flight(airframe, environment=calm_environment(wind_mean=[0.0, wind, 0.0]))
    s, _ = f.fly(f.start(), np.zeros(4), ticks=800)
    assert float(jnp.abs(s.vel[0]).max()) < 0.03
    roll = euler(s)[0, 0]
    speed_sum = float(jnp.sum(s.rotor_speed[0]))
    # Air velocity in the body frame of a drone rolled by phi, at rest in a wind along +y:
    # R_x(phi)^T (0, -w, 0) = (0, -w cos phi, w sin phi).
    c, s_ = math.cos(roll), math.sin(roll)
    v_air_y, v_air_z = -wind * c, wind * s_
    fy = -spec.drag_rotor[1] * speed_sum * v_air_y - 0.5 * 1.225 * spec.drag_quadratic[1] * abs(v_air_y) * v_air_y
    fz = -spec.drag_rotor[2] * speed_sum * v_air_z - 0.5 * 1.225 * spec.drag_quadratic[2] * abs(v_air_z) * v_air_z
    drag_y, drag_z = c * fy - s_ * fz, s_ * fy + c * fz
    # Thrust T (0, sin phi, -cos phi) balances weight and drag: tan phi = -D_y / (m g + D_z).
    expected = math.atan2(-drag_y, spec.mass * GRAVITY + drag_z)
    assert roll < 0  # left wing down, into a wind blowing towards +y (east)
    assert abs(math.degrees(roll - expected)) < 1.0


def test_battery_drains_monotonically_and_sag_lowers_the_climb_rate():
    f = Flight("strix")
    s0 = f.start()
    _, hist = f.fly(s0, np.zeros(4), ticks=400, record=lambda st: (float(st.soc[0]), float(st.voltage[0])))
    soc, volt = hist[:, 0], hist[:, 1]
    assert np.all(np.diff(soc) < 0)
    assert np.all(np.diff(volt) <= 1e-4)
    assert soc[-1] < soc[0]

    # Maximum climb: full collective, level, for one second.
    full_throttle = Flight("strix", action_mode="ctbr")

    def climb_rate(initial_soc: float) -> float:
        s = full_throttle.start()
        soc = jnp.full_like(s.soc, initial_soc)
        s = replace(s, soc=soc, voltage=dyn.open_circuit_voltage(full_throttle.params.airframe, soc))
        s, _ = full_throttle.fly(s, np.array([1.0, 0, 0, 0]), ticks=20)
        return -float(s.vel[0, 2])

    full, low = climb_rate(1.0), climb_rate(0.08)
    assert full > 12.0
    assert low < 0.9 * full, (full, low)


def test_a_dead_battery_stops_the_motors():
    f = Flight("crazyflie")
    s = f.start()
    s = replace(s, soc=jnp.zeros_like(s.soc), voltage=jnp.zeros_like(s.voltage))
    s, _ = f.fly(s, np.zeros(4), ticks=20)
    assert float(jnp.max(s.rotor_speed)) < 100.0
    assert float(s.vel[0, 2]) > 5.0


@pytest.mark.parametrize("height, crash", [(0.2, False), (6.0, True)])
def test_ground_contact_never_below_ground_and_hard_impacts_crash(height, crash):
    f = Flight("strix", action_mode="ctbr")
    s0 = f.start([[0.0, 0.0, -height]], airborne=False)
    s, z = f.fly(s0, np.zeros(4), ticks=40, record=lambda st: float(st.pos[0, 2]))
    assert z.max() <= 0.0
    assert float(s.pos[0, 2]) == 0.0
    assert bool(s.crashed[0]) is crash
    assert float(jnp.abs(s.vel).max()) == 0.0


def test_takeoff_from_the_ground():
    f = Flight("strix")
    s0 = f.start([[0.0, 0.0, 0.0]], airborne=False)
    s, _ = f.fly(s0, np.array([0, 0, -2.0, 0]), ticks=60)
    assert float(s.pos[0, 2]) < -3.0
    assert not bool(s.crashed[0])


def test_collisions_flag_overlapping_drones_only():
    f = Flight("crazyflie", n_drones=3, action_mode="ctbr")
    spec = load_airframe("crazyflie")
    hover = spec.mass * GRAVITY / (4 * spec.max_rotor_thrust)
    s0 = f.start([[0.0, 0.0, -5.0], [0.08, 0.0, -5.0], [5.0, 0.0, -5.0]])
    s, _ = f.fly(s0, np.array([hover, 0, 0, 0]), ticks=1)
    assert s.crashed.tolist() == [True, True, False]


def test_rk4_and_euler_agree_on_a_manoeuvre(airframe):
    cmd = lambda t: np.array([3.0, -2.0, -1.0, 0.8]) if t < 40 else np.array([-1.0, 1.0, 0.5, -0.5])
    rec = lambda st: np.asarray(st.pos[0])
    _, a = Flight(airframe, integrator="euler").fly(Flight(airframe).start(), cmd, ticks=80, record=rec)
    _, b = Flight(airframe, integrator="rk4").fly(Flight(airframe).start(), cmd, ticks=80, record=rec)
    assert np.abs(a - b).max() < 0.05


def test_velocity_commands_are_clipped_to_the_offboard_bounds():
    f = Flight("strix")
    s, _ = f.fly(f.start(), np.array([100.0, 0, 0, 0]), ticks=200)
    assert float(s.vel[0, 0]) < 15.0 + 0.3


def test_the_stage_barriers_change_the_speed_not_the_flight(airframe):
    # SimConfig.stage_barriers only decides where XLA may fuse; a manoeuvre flown with and
    # without it agrees to float rounding (fusion may change the order of a few roundings).
    cmd = lambda t: np.array([4.0, -3.0, -2.0, 1.0]) if t < 30 else np.array([-2.0, 2.0, 1.0, -1.0])
    rec = lambda st: np.concatenate([np.asarray(st.pos[0]), np.asarray(st.quat[0])])
    _, on = Flight(airframe, stage_barriers=True).fly(Flight(airframe).start(), cmd, ticks=60, record=rec)
    _, off = Flight(airframe, stage_barriers=False).fly(Flight(airframe).start(), cmd, ticks=60, record=rec)
    assert np.abs(on - off).max() < 1e-3
