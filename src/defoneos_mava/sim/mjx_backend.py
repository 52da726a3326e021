"""MuJoCo MJX as the reference backend for the same airframes.

An MJCF is generated from the airframe parameters: one free body per drone in a NED world
(gravity +z), inertia from the airframe, four rotor sites, and one actuator per rotor whose
site transmission applies the thrust along the site's -z and the yaw reaction torque about its
z. Contacts and constraints are off. Our controller, motor lag, battery and drag drive it: drag
enters as an applied world-frame force. MuJoCo then does the rigid-body part (its own mass
matrix, Coriolis terms and torque arms from site positions) with its semi-implicit Euler, which
is what the parity test checks the hand-written path against.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from ..struct import replace
from .airframe import GRAVITY, AirframeSpec
from .dynamics import Forces
from .math3d import Vec, quat_normalize
from .state import DroneState


def _import_mjx():
    # MJX logs a warning when the optional warp backend is absent; it is not used here.
    logging.getLogger("absl").setLevel(logging.ERROR)
    import mujoco
    from mujoco import mjx

    return mujoco, mjx


def airframe_mjcf(specs: Sequence[AirframeSpec], timestep: float) -> str:
    """MJCF text for one world holding ``len(specs)`` drones."""
    bodies, actuators = [], []
    for i, s in enumerate(specs):
        sites = []
        for j, rotor in enumerate(s.rotors):
            x, y = rotor.position
            sites.append(f'<site name="d{i}_r{j}" pos="{x} {y} 0" size="{s.rotor_radius * 0.2}"/>')
            sign = 1.0 if rotor.direction == "ccw" else -1.0
            actuators.append(
                f'<general name="d{i}_m{j}" site="d{i}_r{j}" gear="0 0 -1 0 0 {sign * s.yaw_moment_coefficient}" '
                f'ctrllimited="false"/>'
            )
        ixx, iyy, izz = s.inertia
        arm = max(np.hypot(*r.position) for r in s.rotors)
        bodies.append(
            f'<body name="drone{i}" pos="0 0 {-1.0 - i}">'
            f'<freejoint name="drone{i}_free"/>'
            f'<inertial pos="0 0 0" mass="{s.mass}" diaginertia="{ixx} {iyy} {izz}"/>'
            f'<geom type="box" size="{arm} {arm} {arm * 0.2}" contype="0" conaffinity="0" mass="0"/>'
            + "".join(sites)
            + "</body>"
        )
    return (
        '<mujoco model="defoneos_swarm">'
        '<compiler inertiafromgeom="false" angle="radian"/>'
        f'<option timestep="{timestep}" gravity="0 0 {GRAVITY}" integrator="Euler" density="0" viscosity="0">'
        '<flag contact="disable" constraint="disable" gravity="enable"/></option>'
        f'<worldbody>{"".join(bodies)}</worldbody>'
        f'<actuator>{"".join(actuators)}</actuator>'
        "</mujoco>"
    )


def make_mjx_integrator(config, specs: Sequence[AirframeSpec]):
    """An ``integrate(params, state, forces, h, wind)`` that advances the rigid bodies with MJX."""
    mujoco, mjx = _import_mjx()
    # The MJCF timestep is only a default: each call sets the substep from params.dt.
    model = mujoco.MjModel.from_xml_string(airframe_mjcf(specs, 0.05 / config.substeps))
    mx = mjx.put_model(model)
    template = mjx.make_data(mx)
    n = config.n_drones

    def integrate(q, s: DroneState, fr: Forces) -> DroneState:
        af, h = q.airframe, q.h[0]
        gear = mx.actuator_gear.at[:, 5].set((af.rotor_dir.stack() * af.km[:, None]).reshape(-1))
        m = mx.replace(
            body_mass=mx.body_mass.at[1:].set(af.mass),
            body_inertia=mx.body_inertia.at[1:].set(af.inertia.stack()),
            actuator_gear=gear,
            opt=mx.opt.replace(timestep=h),
        )
        qpos = jnp.concatenate([s.pos.stack(), s.quat.stack()], axis=-1).reshape(-1)
        qvel = jnp.concatenate([s.vel.stack(), s.omega.stack()], axis=-1).reshape(-1)
        xfrc = jnp.zeros((n + 1, 6), jnp.float32).at[1:, :3].set(fr.drag_world.stack())
        d = template.replace(qpos=qpos, qvel=qvel, ctrl=fr.rotor_thrust.stack().reshape(-1), xfrc_applied=xfrc)
        d = mjx.step(m, d)
        qpos = d.qpos.reshape(n, 7)
        qvel = d.qvel.reshape(n, 6)
        vel, omega = Vec.of(qvel[:, :3]), Vec.of(qvel[:, 3:])
        quat = quat_normalize(Vec.of(qpos[:, 3:]))
        return replace(
            s,
            pos=Vec.of(qpos[:, :3]),
            vel=vel,
            quat=quat,
            omega=omega,
            accel=(vel - s.vel) / h,
            ang_accel=(omega - s.omega) / h,
        )

    return integrate
