"""The simulator: static config, traced parameters, initial states and the tick function.

``make_step(config, airframes)`` returns a pure ``step(params, state, command, key) -> state``
that advances one world by one control tick (``params.dt``, 50 ms by default): the slow
disturbances once, then ``config.substeps`` physics substeps (controller, motors, forces,
integration, ground, battery) in a ``lax.fori_loop``, then collisions. Batch over worlds with
``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Literal

import jax
import jax.numpy as jnp

from ..errors import UserError
from ..struct import pytree_dataclass, replace
from . import controller as ctl
from . import dynamics as dyn
from . import math3d as m3
from .airframe import AirframeParams, AirframeSpec, airframe_params, load_airframe
from .collision import collisions
from .environment import EnvironmentParams, SensorParams, advance_disturbances, calm_environment, perfect_sensors, wind_at
from .math3d import Vec
from .state import ControllerState, DroneState, battery_dead, zeros_state

ActionMode = Literal["velocity", "ctbr"]
Backend = Literal["jax", "mjx", "fused", "native"]
Integrator = Literal["euler", "rk4"]
# The backends that step a whole batch in one kernel: no one-world step to vmap, no stage barriers.
KERNEL_BACKENDS = ("native", "fused")

MIN_PHYSICS_HZ = 200.0


def part(name: str):
    """Label one part of the tick (``sim.<name>`` in XLA's op names) for a kernel trace
    (``bench physics --trace``); inside an env step they sit under its ``env.physics``. A label
    changes no computation."""
    return jax.named_scope(f"sim.{name}")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Compile-time choices. Changing any of these recompiles; everything else is data."""

    n_drones: int
    substeps: int = 10
    integrator: Integrator = "euler"
    action_mode: ActionMode = "velocity"
    backend: Backend = "jax"
    collisions: bool = True
    unroll: bool = False  # unroll the substep loop (measure before turning on)
    # Materialise each controller stage's outputs (velocity, attitude, rate, allocation) before
    # the next stage reads them. Without it XLA's CPU fusion puts the whole cascade into every
    # consumer and computes it again there (docs/physics.md): 1.6-2.5x slower on the CPU. On a GPU
    # the barriers cost 8 % and a 9x longer compile, so None (the default) turns them on where JAX's
    # default backend is the CPU only. The fused backend's single kernel ignores this.
    stage_barriers: bool | None = None
    # Run the substeps on every world's drones laid out as one column (``per_drone_column``),
    # which XLA's CPU backend vectorises whole: 1.25-1.4x at 16 drones a world on one core here.
    # It was not measured on a GPU, where it would write any parameter shared by every world out
    # once per drone, so None (the default) turns it on where JAX's default backend is the CPU.
    drone_column: bool | None = None
    fused_block: int = 128  # drones per kernel program in the fused backend
    fused_warps: int | None = None  # warps per kernel program (None: Pallas' default, 4)

    def __post_init__(self) -> None:
        if self.n_drones < 1:
            raise UserError("n_drones must be >= 1", field="n_drones")
        if self.substeps < 1:
            raise UserError("substeps must be >= 1", field="substeps")
        for name, allowed in (
            ("integrator", ("euler", "rk4")),
            ("action_mode", ("velocity", "ctbr")),
            ("backend", ("jax", "mjx", "fused", "native")),
        ):
            if getattr(self, name) not in allowed:
                raise UserError(f"{getattr(self, name)!r} is not one of {allowed}", field=name)
        if self.backend == "mjx" and self.integrator != "euler":
            raise UserError("the mjx backend integrates with MuJoCo's semi-implicit Euler only", field="integrator", fix="use integrator='euler'")


@pytree_dataclass
class SimParams:
    airframe: AirframeParams
    controller: ctl.ControllerParams
    environment: EnvironmentParams
    sensors: SensorParams
    dt: jax.Array  # () control tick, s


def resolve_airframes(airframes: str | AirframeSpec | Sequence[str | AirframeSpec], n_drones: int) -> list[AirframeSpec]:
    items = [airframes] if isinstance(airframes, (str, AirframeSpec)) else list(airframes)
    specs = [a if isinstance(a, AirframeSpec) else load_airframe(a) for a in items]
    if len(specs) == 1:
        specs = specs * n_drones
    if len(specs) != n_drones:
        raise UserError(f"got {len(specs)} airframes for {n_drones} drones", field="airframes", fix="give one, or one per drone")
    return specs


def make_params(
    config: SimConfig,
    airframes: str | AirframeSpec | Sequence[str | AirframeSpec],
    *,
    environment: EnvironmentParams | None = None,
    sensors: SensorParams | None = None,
    dt: float = 0.05,
) -> SimParams:
    specs = resolve_airframes(airframes, config.n_drones)
    if dt / config.substeps > 1.0 / MIN_PHYSICS_HZ + 1e-12:
        raise UserError(
            f"physics rate {config.substeps / dt:.0f} Hz is below {MIN_PHYSICS_HZ:.0f} Hz",
            field="substeps",
            fix=f"use substeps >= {math.ceil(dt * MIN_PHYSICS_HZ)} for a {dt * 1000:.0f} ms tick",
        )
    return SimParams(
        airframe=airframe_params(specs),
        controller=ctl.controller_params([s.controller for s in specs]),
        environment=environment if environment is not None else calm_environment(),
        sensors=sensors if sensors is not None else perfect_sensors(),
        dt=jnp.float32(dt),
    )


def hover_rotor_speed(af: AirframeParams) -> jax.Array:
    return jnp.sqrt(af.mass * dyn.GRAVITY / (4.0 * af.kf))


def init_state(params: SimParams, pos: jax.Array, yaw: jax.Array | None = None, *, airborne: bool = True) -> DroneState:
    """Drones at rest at ``pos`` (D, 3): airborne ones spinning at hover speed, grounded ones still."""
    af = params.airframe
    n = pos.shape[0]
    s = zeros_state(n)
    yaw = jnp.zeros((n,), jnp.float32) if yaw is None else jnp.asarray(yaw, jnp.float32)
    zero = jnp.zeros_like(yaw)
    speed = hover_rotor_speed(af) if airborne else jnp.zeros((n,), jnp.float32)
    return replace(
        s,
        pos=jnp.asarray(pos, jnp.float32),
        quat=m3.quat_from_euler_array(zero, zero, yaw),
        rotor_speed=jnp.broadcast_to(speed[:, None], (n, 4)).astype(jnp.float32),
        voltage=dyn.open_circuit_voltage(af, s.soc),
    )


# Structure-of-arrays views used inside the physics loop (see math3d).


def state_to_soa(s: DroneState) -> DroneState:
    s = m3.split_fields(s, DroneState.VECTOR_FIELDS)
    return replace(s, ctrl=m3.split_fields(s.ctrl, ControllerState.VECTOR_FIELDS))


def state_from_soa(s: DroneState) -> DroneState:
    s = m3.stack_fields(s, DroneState.VECTOR_FIELDS)
    return replace(s, ctrl=m3.stack_fields(s.ctrl, ControllerState.VECTOR_FIELDS))


def airframe_to_soa(af: AirframeParams) -> AirframeParams:
    af = m3.split_fields(af, AirframeParams.VECTOR_FIELDS)
    # mixer[j] is column j (rotor thrust per unit of wrench component j), a Vec over rotors.
    return replace(af, mixer=Vec(*(Vec.of(af.mixer[..., j]) for j in range(4))))


@pytree_dataclass
class SubstepInputs:
    """Everything a substep reads besides the state, per drone and in SoA form: held over the tick."""

    airframe: AirframeParams  # Vec fields
    controller: ctl.ControllerParams  # Vec fields
    command: Vec  # clipped setpoint
    wind: Vec  # air velocity, world NED
    h: jax.Array  # (D,) substep, s
    air_density: jax.Array  # (D,)
    alpha_up: jax.Array  # (D,) 1 - exp(-h / tau_up)
    alpha_down: jax.Array
    inv_disc_speed: jax.Array  # (D,) 1 / sqrt(2 rho A)
    f_max: jax.Array  # (D,) N, one rotor's thrust at full speed
    thr_hover: jax.Array  # (D,) normalised collective thrust that holds the weight


Integrate = Callable[[SubstepInputs, DroneState, dyn.Forces], DroneState]


def jax_integrator(config: SimConfig) -> Integrate:
    """The hand-written rigid-body step the config asks for (semi-implicit Euler or RK4)."""
    if config.integrator == "rk4":
        return lambda q, s, fr: dyn.integrate_rk4(q.airframe, s, q.h, q.air_density, q.wind)
    return lambda q, s, fr: dyn.integrate_euler(q.airframe, s, fr, q.h, _stage_barrier(config))


def _cpu_by_default(choice: bool | None) -> bool:
    """A CPU code-shape option: as chosen, or (None) on where JAX's default backend is the CPU."""
    return choice if choice is not None else jax.default_backend() == "cpu"


def stage_barriers_on(config: SimConfig) -> bool:
    """Whether this build puts barriers between the controller's stages (``SimConfig.stage_barriers``)."""
    if config.backend in KERNEL_BACKENDS:
        return False
    return _cpu_by_default(config.stage_barriers)


def drone_column_on(config: SimConfig) -> bool:
    """Whether this build runs the substeps on a column of drones (``SimConfig.drone_column``).
    The jax backend only: MJX's model holds one world's drones as they are."""
    if config.backend != "jax":
        return False
    return _cpu_by_default(config.drone_column)


def _stage_barrier(config: SimConfig):
    """``lax.optimization_barrier`` between controller stages where the build has them."""
    return jax.lax.optimization_barrier if stage_barriers_on(config) else (lambda values: values)


def rotor_targets(config: SimConfig, q: SubstepInputs, s: DroneState) -> tuple[Vec, DroneState]:
    """Run the controller cascade: rotor-speed targets and the updated controller state."""
    af, cp, command, h = q.airframe, q.controller, q.command, q.h
    materialise = _stage_barrier(config)
    airborne = s.pos.z < -1e-3
    f_max = q.f_max
    vel_int = s.ctrl.vel_int
    if config.action_mode == "velocity":
        vel_sp = Vec(command[0], command[1], command[2])
        thr_sp, vel_int = materialise(ctl.velocity_control(cp, vel_sp, s.vel, s.accel, vel_int, q.thr_hover, airborne, h))
        # PX4 offboard velocity + yaw rate: the yaw setpoint is the current heading.
        cos_yaw, sin_yaw = m3.heading(s.quat)
        q_sp = ctl.thrust_to_attitude(thr_sp, cos_yaw, sin_yaw)
        collective = thr_sp.norm()
        rate_sp = materialise(ctl.attitude_control(cp, s.quat, q_sp, command[3], materialise))
    else:
        collective = command[0]
        rate_sp = m3.clip(Vec(command[1], command[2], command[3]), -cp.rate_max, cp.rate_max)
    torque, rate_int, collective = materialise((*ctl.rate_control(cp, rate_sp, s.omega, s.ang_accel, s.ctrl.rate_int, airborne, h), collective))
    f_target = materialise(ctl.allocate(af.mixer, af.torque_scale, f_max, collective, torque, materialise))
    dead = s.crashed | battery_dead(s.soc, s.voltage, af.cells, af.cell_v_cutoff)
    limit = jnp.where(dead, 0.0, dyn.max_rotor_speed_available(af, s.voltage))
    inv_kf = 1.0 / af.kf
    target = f_target.map(lambda f: jnp.minimum(jnp.sqrt(f * inv_kf), limit))
    return target, replace(s, ctrl=replace(s.ctrl, vel_int=vel_int, rate_int=rate_int))


def clip_command(config: SimConfig, command: Vec) -> Vec:
    """The setpoint within the action mode's bounds (``command`` split by component)."""
    if config.action_mode == "velocity":
        return Vec(*(jnp.clip(c, -b, b) for c, b in zip(command, ctl.VELOCITY_BOUNDS, strict=True)))
    return Vec(jnp.clip(command[0], 0.0, 1.0), *command[1:])


StepFn = Callable[[SimParams, DroneState, jax.Array, jax.Array], DroneState]


def substep_inputs(config: SimConfig, af: AirframeParams, controller: ctl.ControllerParams, command: Vec, wind: Vec, dt: jax.Array, air_density: jax.Array) -> SubstepInputs:
    """The loop invariants of one tick's substeps from SoA parameters (``airframe_to_soa``, the
    controller's vector fields split) and per-drone ``dt`` and ``air_density``. The XLA path and
    the fused kernel both build their inputs here."""
    h = dt / config.substeps
    f_max = af.kf * af.max_rotor_speed**2
    return SubstepInputs(
        airframe=af,
        controller=controller,
        command=clip_command(config, command),
        wind=wind,
        h=h,
        air_density=air_density,
        alpha_up=1.0 - jnp.exp(-h / af.tau_up),
        alpha_down=1.0 - jnp.exp(-h / af.tau_down),
        # (a vacuum, air_density = 0, is allowed in tests: rotors there make no thrust to pay for)
        inv_disc_speed=1.0 / jnp.sqrt(jnp.maximum(2.0 * air_density * af.rotor_area, 1e-9)),
        f_max=f_max,
        thr_hover=ctl.hover_thrust(controller, af.mass, 4.0 * f_max),
    )


def tick_inputs(config: SimConfig, params: SimParams, state: DroneState, command: jax.Array, key: jax.Array) -> tuple[DroneState, SubstepInputs]:
    """The once-per-tick part: slow disturbances, then the loop invariants of the substeps."""
    env = params.environment
    n = config.n_drones
    state = advance_disturbances(env, state, key, params.dt)
    inputs = substep_inputs(
        config,
        airframe_to_soa(params.airframe),
        m3.split_fields(params.controller, ctl.ControllerParams.VECTOR_FIELDS),
        Vec.of(command),
        Vec.of(wind_at(env, state)),
        jnp.broadcast_to(params.dt, (n,)),
        jnp.broadcast_to(env.air_density, (n,)),
    )
    return state, inputs


def substep(config: SimConfig, integrate: Integrate, q: SubstepInputs, s: DroneState) -> DroneState:
    """One physics substep on the SoA state: controller, forces, integration, ground, battery, motors."""
    af = q.airframe
    target, s = rotor_targets(config, q, s)
    # The forces feed the integrator, the torques and the battery; without a barrier XLA's CPU
    # fusion computes them again in each (29 % of a tick's counted FLOPs, about 1.1x on this CPU).
    fr = _stage_barrier(config)(dyn.forces(af, q.air_density, s, q.wind))
    s = integrate(q, s, fr)
    s = dyn.ground_contact(af, s)
    soc, voltage = dyn.battery_step(af, s.soc, dyn.electrical_power(af, fr.rotor_thrust, q.inv_disc_speed), q.h)
    return replace(s, soc=soc, voltage=voltage, rotor_speed=dyn.motor_step(s.rotor_speed, target, q.alpha_up, q.alpha_down))


def finish_tick(config: SimConfig, params: SimParams, state: DroneState) -> DroneState:
    """The once-per-tick part after the substeps: drone-to-drone collisions."""
    if config.collisions and config.n_drones > 1:
        hit = collisions(state.pos, params.airframe.collision_radius, jnp.ones_like(state.crashed))
        state = replace(state, crashed=state.crashed | hit)
    return state


def as_drone_column(tree, n_drones: int, shape: tuple[int, ...]):
    """Every leaf of ``tree``, one value per drone (or one for all, which stays one), reshaped
    to ``shape``, ``(n_drones, 1)`` or ``(n_drones,)``."""

    def reshape(x: jax.Array) -> jax.Array:
        if x.size not in (1, n_drones):
            raise ValueError(f"a substep leaf of shape {x.shape} is not one value for each of {n_drones} drones")
        return x.reshape(shape if x.size == n_drones else (1,) * len(shape))

    return jax.tree.map(reshape, tree)


def per_drone_column(fn: Callable, n_drones: int) -> Callable:
    """``fn(*args)``, whose leaves hold one value per drone of a world and which treats every
    drone alone, run on the drones laid out as a column, ``(n, 1)``, and under ``jax.vmap`` on
    all the worlds' drones as one column.

    XLA's CPU backend compiles an elementwise kernel over the ``(worlds, drones)`` arrays a vmap
    makes of a world's ``(drones,)`` into code that builds its vectors one element at a time
    (a fused multiply-add and select kernel of the substep: 967 instructions, 480 of them
    element inserts, against 55 over a column), and an elementwise kernel over a plain vector
    with its reciprocal square roots and divides one element at a time. Over a column, each is
    a plain loop that LLVM vectorises whole (docs/physics.md). So ``fn`` runs on columns, and
    under ``jax.vmap`` the batching rule folds the worlds into the drones first (broadcasting
    what every world shares), calls the column function once, and unfolds the result; nested
    vmaps fold in turn. Every drone's arithmetic is the same in any layout; only the loops change.
    """

    def on_columns(*args):
        out = fn(*as_drone_column(args, n_drones, (n_drones, 1)))
        return jax.tree.map(lambda y: jnp.broadcast_to(y, (n_drones, 1)).reshape((n_drones,)), out)

    over_worlds = jax.custom_batching.custom_vmap(on_columns)

    @over_worlds.def_vmap
    def _(worlds: int, in_batched, *args):
        def fold(x: jax.Array, batched: bool) -> jax.Array:
            if not batched and x.size == 1:  # one value for all: it broadcasts within the kernels
                return x
            x = x if batched else jnp.broadcast_to(x, (worlds, *x.shape))
            return x.reshape((worlds * n_drones,))

        flat = jax.tree.map(fold, args, tuple(in_batched))
        out = per_drone_column(fn, worlds * n_drones)(*flat)
        return jax.tree.map(lambda y: y.reshape((worlds, n_drones)), out), jax.tree.map(lambda _: True, out)

    return over_worlds


def make_step(config: SimConfig, airframes: str | AirframeSpec | Sequence[str | AirframeSpec] | None = None) -> StepFn:
    """Build the tick function of one world for ``config``; batch it with ``jax.vmap``.

    The mjx backend needs the airframes (its MJCF). The kernel backends (native, fused) are
    batched by nature: use ``make_batched_step``.
    """
    if config.backend in KERNEL_BACKENDS:
        raise UserError(f"the {config.backend} backend steps whole batches", field="backend", fix="use make_batched_step")
    if config.backend == "mjx":
        if airframes is None:
            raise UserError("the mjx backend needs the airframes to build its MJCF", field="airframes")
        from .mjx_backend import make_mjx_integrator

        integrate = make_mjx_integrator(config, resolve_airframes(airframes, config.n_drones))
    else:
        integrate = jax_integrator(config)

    def run_substeps(inputs: SubstepInputs, soa: DroneState) -> DroneState:
        body = lambda _, s: substep(config, integrate, inputs, s)
        return jax.lax.fori_loop(0, config.substeps, body, soa, unroll=config.unroll)

    if drone_column_on(config):
        run_substeps = per_drone_column(run_substeps, config.n_drones)

    def step(params: SimParams, state: DroneState, command: jax.Array, key: jax.Array) -> DroneState:
        with part("inputs"):
            state, inputs = tick_inputs(config, params, state, command, key)
        with part("substeps"):
            soa = run_substeps(inputs, state_to_soa(state))
        with part("collisions"):
            return finish_tick(config, params, state_from_soa(soa))

    return step


BatchedStepFn = Callable[[SimParams, DroneState, jax.Array, jax.Array], DroneState]


def make_batched_step(
    config: SimConfig,
    airframes: str | AirframeSpec | Sequence[str | AirframeSpec] | None = None,
    *,
    params_batched: bool = False,
) -> BatchedStepFn:
    """The tick of a batch of worlds: ``step(params, states, commands, keys)`` with a leading
    ``(worlds,)`` axis on states, commands and keys (and on params if ``params_batched``)."""
    if config.backend == "fused":
        from .fused import make_fused_step

        return make_fused_step(config, params_batched=params_batched, block=config.fused_block)
    if config.backend == "native":
        from .native import make_native_step

        return make_native_step(config, params_batched=params_batched)
    return jax.vmap(make_step(config, airframes), in_axes=(0 if params_batched else None, 0, 0, 0))
