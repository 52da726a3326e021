"""Airframes as data: the YAML schema, loading with clear errors, the per-drone parameter
pytree the dynamics read, and domain randomisation.

Units are SI; the body frame is FRD and rotor positions are (x forward, y right) in metres.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import ClassVar, Literal

import jax
import jax.numpy as jnp
import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import UserError
from ..struct import pytree_dataclass
from ..yamlio import load_model
from .controller import PX4_DEFAULTS

GRAVITY = 9.80665  # m/s^2, standard gravity (PX4's CONSTANTS_ONE_G)

Positive = Field(gt=0)
Vec3Positive = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RotorSpec(_Strict):
    position: tuple[float, float] = Field(description="rotor hub (x forward, y right), metres")
    direction: Literal["cw", "ccw"] = Field(description="spin direction seen from above")

    @pydantic.field_validator("position")
    @classmethod
    def _arm_length(cls, value: tuple[float, float]) -> tuple[float, float]:
        arm = float(np.hypot(*value))
        if not 1e-3 <= arm <= 5.0:
            raise ValueError(f"arm length {arm:.4f} m is outside 0.001..5 m")
        return value


class BatterySpec(_Strict):
    cells: int = Field(ge=1, le=14, description="LiPo cells in series")
    capacity_wh: float = Field(gt=0, le=5000)
    internal_resistance_ohm: float = Field(ge=0, le=5)
    avionics_power_w: float = Field(ge=0, le=2000)
    cell_voltage_full: float = Field(default=4.2, gt=0, le=5)
    cell_voltage_empty: float = Field(default=3.3, gt=0, le=5)
    cell_voltage_cutoff: float = Field(default=3.0, gt=0, le=5)

    @model_validator(mode="after")
    def _ordered(self) -> "BatterySpec":
        if not self.cell_voltage_cutoff <= self.cell_voltage_empty < self.cell_voltage_full:
            raise ValueError("need cell_voltage_cutoff <= cell_voltage_empty < cell_voltage_full")
        return self


class RandomizationSpec(_Strict):
    """Relative half-widths: a value is drawn uniformly in nominal * [1 - r, 1 + r]."""

    mass: float = Field(default=0.0, ge=0, le=0.5)
    inertia: float = Field(default=0.0, ge=0, le=0.5)
    thrust_coefficient: float = Field(default=0.0, ge=0, le=0.5)
    motor_time_constant: float = Field(default=0.0, ge=0, le=0.5)
    drag: float = Field(default=0.0, ge=0, le=0.9)


class AirframeSpec(_Strict):
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    mass: float = Field(gt=0, le=1000, description="kg")
    inertia: tuple[float, float, float] = Field(description="kg m^2, Ixx Iyy Izz (principal, FRD)")
    rotors: list[RotorSpec]
    thrust_coefficient: float = Field(gt=0, le=1.0, description="N/(rad/s)^2")
    max_rotor_speed: float = Field(gt=0, le=20000, description="rad/s")
    yaw_moment_coefficient: float = Field(gt=0, le=1.0, description="m (yaw torque per N thrust)")
    motor_time_constant_up: float = Field(gt=0, le=1.0, description="s")
    motor_time_constant_down: float = Field(gt=0, le=2.0, description="s")
    rotor_radius: float = Field(gt=0, le=3.0, description="m")
    propulsion_efficiency: float = Field(gt=0, le=1.0)
    drag_rotor: tuple[float, float, float] = Field(description="kg/rad per body axis")
    drag_quadratic: tuple[float, float, float] = Field(description="Cd*A per body axis, m^2")
    collision_radius: float = Field(gt=0, le=10.0, description="m")
    crash_speed: float = Field(gt=0, le=50.0, description="m/s")
    battery: BatterySpec
    randomization: RandomizationSpec = RandomizationSpec()
    controller: dict[str, float] = Field(default_factory=dict, description="PX4 parameter overrides")

    @pydantic.field_validator("inertia")
    @classmethod
    def _inertia_positive(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(value) <= 0:
            raise ValueError("every principal moment of inertia must be > 0")
        ixx, iyy, izz = value
        if ixx + iyy < izz or iyy + izz < ixx or izz + ixx < iyy:
            raise ValueError("moments violate the triangle inequality (not a physical body)")
        return value

    @pydantic.field_validator("rotors")
    @classmethod
    def _quadrotor(cls, value: list[RotorSpec]) -> list[RotorSpec]:
        if len(value) != 4:
            raise ValueError(f"a quadrotor has exactly 4 rotors, this lists {len(value)}")
        spins = sorted(r.direction for r in value)
        if spins != ["ccw", "ccw", "cw", "cw"]:
            raise ValueError("two rotors must spin cw and two ccw, or yaw cannot be controlled")
        return value

    @pydantic.field_validator("drag_rotor", "drag_quadratic")
    @classmethod
    def _non_negative(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(value) < 0:
            raise ValueError("drag coefficients must be >= 0")
        return value

    @pydantic.field_validator("controller")
    @classmethod
    def _known_parameters(cls, value: dict[str, float]) -> dict[str, float]:
        unknown = sorted(set(value) - set(PX4_DEFAULTS))
        if unknown:
            raise ValueError(f"unknown PX4 parameter(s) {unknown}; known: {sorted(PX4_DEFAULTS)}")
        return value

    @pydantic.field_validator("max_rotor_speed")
    @classmethod
    def _can_hover(cls, value: float, info: pydantic.ValidationInfo) -> float:
        mass, kf = info.data.get("mass"), info.data.get("thrust_coefficient")
        if mass is not None and kf is not None:
            ratio = 4 * kf * value**2 / (mass * GRAVITY)
            if ratio < 1.2:
                raise ValueError(
                    f"thrust-to-weight {ratio:.2f} is below 1.2, so it cannot fly; raise "
                    "max_rotor_speed or thrust_coefficient, or lower mass"
                )
        return value

    @pydantic.field_validator("motor_time_constant_down")
    @classmethod
    def _plausible_spin_down(cls, value: float, info: pydantic.ValidationInfo) -> float:
        up = info.data.get("motor_time_constant_up")
        if up is not None and value < 0.5 * up:
            raise ValueError("motor_time_constant_down is implausibly short against motor_time_constant_up")
        return value

    @property
    def max_rotor_thrust(self) -> float:
        return self.thrust_coefficient * self.max_rotor_speed**2


BUILTIN_AIRFRAMES = ("crazyflie", "strix")


def load_airframe(name_or_path: str | Path) -> AirframeSpec:
    """Load a built-in airframe by name (``crazyflie``, ``strix``) or any airframe YAML file."""
    if str(name_or_path) in BUILTIN_AIRFRAMES:
        ref = resources.files(__package__) / "airframes" / f"{name_or_path}.yaml"
        with resources.as_file(ref) as path:
            return load_model(AirframeSpec, path)
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml") and not path.exists():
        raise UserError(
            f"unknown airframe {str(name_or_path)!r}",
            fix=f"use one of {list(BUILTIN_AIRFRAMES)} or the path of an airframe YAML file",
        )
    return load_model(AirframeSpec, path)


@pytree_dataclass
class AirframeParams:
    """Per-drone physical parameters, every leaf with a leading ``(drones,)`` axis."""

    mass: jax.Array  # (D,)
    inertia: jax.Array  # (D, 3)
    rotor_x: jax.Array  # (D, 4) m forward
    rotor_y: jax.Array  # (D, 4) m right
    rotor_dir: jax.Array  # (D, 4) +1 ccw (yaws the body right, +z FRD), -1 cw
    kf: jax.Array  # (D,) N/(rad/s)^2
    max_rotor_speed: jax.Array  # (D,)
    km: jax.Array  # (D,) m
    tau_up: jax.Array  # (D,)
    tau_down: jax.Array  # (D,)
    rotor_area: jax.Array  # (D,) m^2, one disc
    efficiency: jax.Array  # (D,)
    drag_rotor: jax.Array  # (D, 3)
    drag_quadratic: jax.Array  # (D, 3)
    collision_radius: jax.Array  # (D,)
    crash_speed: jax.Array  # (D,)
    cells: jax.Array  # (D,)
    capacity_j: jax.Array  # (D,)
    internal_resistance: jax.Array  # (D,)
    avionics_power: jax.Array  # (D,)
    cell_v_full: jax.Array  # (D,)
    cell_v_empty: jax.Array  # (D,)
    cell_v_cutoff: jax.Array  # (D,)
    mixer: jax.Array  # (D, 4, 4): rotor thrusts = mixer @ (T, tau_x, tau_y, tau_z)
    torque_scale: jax.Array  # (D, 3) N m that a normalised torque of 1 means

    # Leaves with a trailing component axis, split into Vecs inside the physics loop.
    VECTOR_FIELDS: ClassVar[tuple[str, ...]] = (
        "inertia", "rotor_x", "rotor_y", "rotor_dir", "drag_rotor", "drag_quadratic", "torque_scale",
    )


def allocation_matrix(x: jax.Array, y: jax.Array, rotor_dir: jax.Array, km: jax.Array) -> jax.Array:
    """(..., 4, 4) map from rotor thrusts to (T, tau_x, tau_y, tau_z) in FRD.

    A rotor at (x, y) pushing up (-z) gives tau = r x F = (-y f, x f, 0); its drag torque on the
    body is opposite its spin: a ccw rotor (seen from above) yaws the body right (+z FRD).
    """
    ones = jnp.ones_like(x)
    return jnp.stack([ones, -y, x, rotor_dir * km[..., None]], axis=-2)


def derive(params: AirframeParams, *, geometry_changed: bool = True) -> AirframeParams:
    """Recompute the quantities that follow from the others (after randomisation). The mixer
    (a 4x4 inverse per drone) depends only on rotor positions, spins and km; when those did not
    change it is kept, which keeps every env reset cheap."""
    alloc = allocation_matrix(params.rotor_x, params.rotor_y, params.rotor_dir, params.km)
    f_max = params.kf * params.max_rotor_speed**2
    torque_scale = 0.5 * jnp.sum(jnp.abs(alloc[..., 1:, :]), axis=-1) * f_max[..., None]
    mixer = jnp.linalg.inv(alloc) if geometry_changed else params.mixer
    return AirframeParams(**{**vars(params), "mixer": mixer, "torque_scale": torque_scale})


def airframe_params(specs: AirframeSpec | list[AirframeSpec]) -> AirframeParams:
    """Stack nominal parameters for a world's drones (one spec for all, or one per drone)."""
    specs = [specs] if isinstance(specs, AirframeSpec) else list(specs)

    def col(fn) -> jax.Array:
        return jnp.asarray(np.array([fn(s) for s in specs], dtype=np.float32))

    params = AirframeParams(
        mass=col(lambda s: s.mass),
        inertia=col(lambda s: s.inertia),
        rotor_x=col(lambda s: [r.position[0] for r in s.rotors]),
        rotor_y=col(lambda s: [r.position[1] for r in s.rotors]),
        rotor_dir=col(lambda s: [1.0 if r.direction == "ccw" else -1.0 for r in s.rotors]),
        kf=col(lambda s: s.thrust_coefficient),
        max_rotor_speed=col(lambda s: s.max_rotor_speed),
        km=col(lambda s: s.yaw_moment_coefficient),
        tau_up=col(lambda s: s.motor_time_constant_up),
        tau_down=col(lambda s: s.motor_time_constant_down),
        rotor_area=col(lambda s: np.pi * s.rotor_radius**2),
        efficiency=col(lambda s: s.propulsion_efficiency),
        drag_rotor=col(lambda s: s.drag_rotor),
        drag_quadratic=col(lambda s: s.drag_quadratic),
        collision_radius=col(lambda s: s.collision_radius),
        crash_speed=col(lambda s: s.crash_speed),
        cells=col(lambda s: s.battery.cells),
        capacity_j=col(lambda s: s.battery.capacity_wh * 3600.0),
        internal_resistance=col(lambda s: s.battery.internal_resistance_ohm),
        avionics_power=col(lambda s: s.battery.avionics_power_w),
        cell_v_full=col(lambda s: s.battery.cell_voltage_full),
        cell_v_empty=col(lambda s: s.battery.cell_voltage_empty),
        cell_v_cutoff=col(lambda s: s.battery.cell_voltage_cutoff),
        mixer=jnp.zeros((len(specs), 4, 4), jnp.float32),
        torque_scale=jnp.zeros((len(specs), 3), jnp.float32),
    )
    return derive(params)


@pytree_dataclass
class RandomizationRanges:
    """Relative half-widths per drone, (D,) each."""

    mass: jax.Array
    inertia: jax.Array
    thrust_coefficient: jax.Array
    motor_time_constant: jax.Array
    drag: jax.Array


def randomization_ranges(specs: AirframeSpec | list[AirframeSpec], scale: float = 1.0) -> RandomizationRanges:
    specs = [specs] if isinstance(specs, AirframeSpec) else list(specs)
    pick = lambda name: jnp.asarray([getattr(s.randomization, name) * scale for s in specs], jnp.float32)
    return RandomizationRanges(*(pick(n) for n in ("mass", "inertia", "thrust_coefficient", "motor_time_constant", "drag")))


def randomize(params: AirframeParams, ranges: RandomizationRanges, key: jax.Array) -> AirframeParams:
    """Draw one world's airframes: each drone's values scaled by uniform factors in 1 +- r."""
    n = params.mass.shape[0]
    keys = jax.random.split(key, 6)

    def factor(k: jax.Array, r: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        u = jax.random.uniform(k, (n, *shape), minval=-1.0, maxval=1.0)
        return 1.0 + u * r.reshape((n,) + (1,) * len(shape))

    motor = factor(keys[3], ranges.motor_time_constant, ())
    drag = factor(keys[4], ranges.drag, ())
    out = AirframeParams(
        **{
            **vars(params),
            "mass": params.mass * factor(keys[0], ranges.mass, ()),
            "inertia": params.inertia * factor(keys[1], ranges.inertia, (3,)),
            "kf": params.kf * factor(keys[2], ranges.thrust_coefficient, ()),
            "tau_up": params.tau_up * motor,
            "tau_down": params.tau_down * motor,
            "drag_rotor": params.drag_rotor * drag[:, None],
            "drag_quadratic": params.drag_quadratic * drag[:, None],
        }
    )
    return derive(out, geometry_changed=False)  # positions, spins and km are not randomised
