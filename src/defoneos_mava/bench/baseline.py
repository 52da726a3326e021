"""Side-by-side baselines: another simulator a user would pick instead, timed in the same process
as our ``jax`` backend at the same worlds x drones, in the same unit (drone-ticks/s: one drone
advanced one 50 ms tick, that simulator's own controller and integration substeps included).

The simulators do not compute the same thing, so every row carries ``computes``: the state, the
integrator, the substeps, whether a controller and motors are in the loop. Read a ratio with it.

- ``vmas`` (PyTorch): ``vmas.simulator.dynamics.drone.Drone`` in a real VMAS ``World`` of
  ``batch_dim = worlds`` and one agent per drone, stepped through ``Environment.step``.
- ``crazyflow`` (JAX + MuJoCo): ``crazyflow.Sim`` in its first-principles dynamics under its
  state (position/velocity) controller, the mode closest to ours.

Both are optional (``pip install -r requirements-baselines.lock``); ``require`` checks them all
before anything is measured, so a missing one writes nothing.
"""

from __future__ import annotations

import importlib
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from ..errors import UserError
from .common import time_call

TICK_S = 0.05  # one of our control ticks; every simulator is advanced this much per drone-tick
INSTALL = "pip install -r requirements-baselines.lock (or pip install 'defoneos-mava[baselines]')"


@dataclass(frozen=True)
class Computes:
    """What one drone-tick costs a simulator, so a ratio can be read fairly."""

    state: str
    integrator: str
    substeps_per_tick: int
    controller: str
    motors: str
    other: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Baseline:
    name: str
    module: str  # what is imported to check it is installed
    package: str  # the pinned distribution(s) the error names
    note: str  # said when it is missing (why it may be missing on this machine)
    computes: Computes


# VMAS settings chosen to match a 50 ms tick: World dt = 50 ms (one env step is one tick), the
# Drone's own 12-state integration by RK4 over that 50 ms (its better integrator), and 10 world
# substeps so the 2-D force/collision integration runs at our 200 Hz.
VMAS_DT = TICK_S
VMAS_SUBSTEPS = 10
VMAS_INTEGRATION = "rk4"

# crazyflow at its default rates: 500 Hz dynamics, state controller at 100 Hz, attitude controller
# at 500 Hz; 25 sim steps make one 50 ms tick.
CRAZYFLOW_FREQ = 500
CRAZYFLOW_DYNAMICS = "first_principles"
CRAZYFLOW_CONTROL = "state"
CRAZYFLOW_INTEGRATOR = "euler"

BASELINES: dict[str, Baseline] = {
    "vmas": Baseline(
        name="vmas",
        module="vmas",
        package="vmas==1.5.2 (with torch)",
        note="on the GPU machine carry the wheels from scripts/baseline_wheels.sh (.wheels-baselines/)",
        computes=Computes(
            state="12 floats per drone in Drone (roll, pitch, yaw, body rates, velocity, position) plus VMAS's 2-D entity state (pos, vel, rot, ang_vel)",
            integrator=f"Drone: one {VMAS_INTEGRATION} step of {VMAS_DT * 1000:.0f} ms on the 12-state rigid body; World: semi-implicit Euler over {VMAS_SUBSTEPS} substeps of the 2-D force it derives",
            substeps_per_tick=VMAS_SUBSTEPS,
            controller="none: the action is collective thrust and three body torques",
            motors="none (no rotor speeds, no motor lag, no mixer)",
            other="VMAS world drag (its default) and sphere-sphere collisions between agents every substep; a trivial scenario (observation = pos, vel; reward = 0) so Environment.step runs",
        ),
    ),
    "crazyflow": Baseline(
        name="crazyflow",
        module="crazyflow",
        package="crazyflow==0.4.0 (with casadi)",
        note="crazyflow is a CPU-only baseline here: it needs casadi, a 93 MB wheel that cannot travel to the GPU machine (64 MiB carry limit); run --sims vmas there",
        computes=Computes(
            state="17 floats per drone (position, quaternion, velocity, body rates, four rotor speeds) plus force/torque and controller state",
            integrator=f"{CRAZYFLOW_INTEGRATOR}, {CRAZYFLOW_FREQ} Hz",
            substeps_per_tick=round(TICK_S * CRAZYFLOW_FREQ),
            controller=f"Mellinger cascade ({CRAZYFLOW_CONTROL} mode): state -> attitude at 100 Hz, attitude -> force/torque at 500 Hz, force/torque -> rotor speeds",
            motors="rotor speed dynamics (first-order asymmetric), quadratic thrust and drag torque curves",
            other=f"{CRAZYFLOW_DYNAMICS} dynamics with body drag; floor clip; no drone-drone collisions, no battery, no wind",
        ),
    ),
}

OURS = Computes(
    state="44 floats per drone (position, quaternion, velocity, body rates, motor speeds, battery, controller integrators, disturbances)",
    integrator="semi-implicit Euler, 200 Hz",
    substeps_per_tick=10,
    controller="full PX4-style cascade every substep: velocity -> acceleration/attitude -> rates -> mixer",
    motors="first-order motor lag per rotor, thrust and torque from rotor speed",
    other="aerodynamic drag, battery sag, slow disturbances once a tick, ground, drone-drone collisions once a tick",
)


def parse_sims(text: str) -> list[str]:
    """The simulators named on the command line, checked against the known ones."""
    sims = [s for s in text.split(",") if s]
    unknown = [s for s in sims if s not in BASELINES]
    if not sims or unknown:
        raise UserError(f"unknown simulator(s) {unknown or sims}", field="--sims", fix=f"use some of {', '.join(BASELINES)}")
    return sims


def missing(sims: list[str], importer: Callable[[str], Any] = importlib.import_module) -> list[str]:
    """The requested simulators whose package cannot be imported here."""
    if "crazyflow" in sims:
        # crazyflow refuses to import once scipy was imported without this flag (it needs
        # scipy's array API); set it before anything of ours can pull scipy in.
        os.environ.setdefault("SCIPY_ARRAY_API", "1")
    gone = []
    for s in sims:
        try:
            importer(BASELINES[s].module)
        except ImportError:
            gone.append(s)
        except RuntimeError as err:  # crazyflow's own refusal, when scipy came in first without the flag
            if "SCIPY_ARRAY_API" not in str(err):
                raise
            raise UserError("crazyflow refuses to load: scipy was imported before SCIPY_ARRAY_API=1 was set", field="--sims", fix="export SCIPY_ARRAY_API=1 before starting Python") from None
    return gone


def require(sims: list[str]) -> None:
    """One clear error, before anything is measured, when a requested simulator is missing."""
    gone = missing(sims)
    if gone:
        what = "; ".join(f"{s} needs {BASELINES[s].package}: {BASELINES[s].note}" for s in gone)
        raise UserError(f"simulator(s) {', '.join(gone)} not installed ({what})", field="--sims", fix=f"{INSTALL}, or leave them out of --sims")


def grid_xy(drones: int, spacing: float = 5.0) -> list[tuple[float, float]]:
    """The hover grid our benchmark uses: drones far enough apart that none collide."""
    side = math.ceil(math.sqrt(drones))
    return [((i % side) * spacing, (i // side) * spacing) for i in range(drones)]


def _row(sim: str, version: str, device: str, drones: int, worlds: int, ticks: int, steps_per_tick: int, setup_s: float, median: float, times: list[float], finite: bool, **extra: Any) -> dict[str, Any]:
    return {
        "sim": sim,
        "version": version,
        "device": device,
        "drones_per_world": drones,
        "worlds": worlds,
        "drones_in_flight": drones * worlds,
        "ticks": ticks,
        "steps_per_tick": steps_per_tick,
        "setup_s": round(setup_s, 3),
        "median_s": median,
        "times_s": times,
        "drone_ticks_per_s": drones * worlds * ticks / median,
        "finite": finite,
        **extra,
    }


def measure_vmas(drones: int, worlds: int, ticks: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    """VMAS Drone dynamics: ``ticks`` calls of ``Environment.step`` per timed call."""
    import torch
    import vmas
    from vmas.simulator.core import Agent, Sphere, World
    from vmas.simulator.dynamics.drone import Drone
    from vmas.simulator.environment import Environment
    from vmas.simulator.scenario import BaseScenario

    device = "cuda" if torch.cuda.is_available() else "cpu"
    xy = grid_xy(drones)

    class Hover(BaseScenario):
        def make_world(self, batch_dim: int, device: torch.device, **kwargs: Any) -> World:
            world = World(batch_dim, device, dt=VMAS_DT, substeps=VMAS_SUBSTEPS)
            for i in range(drones):
                world.add_agent(Agent(f"drone_{i}", shape=Sphere(0.15), collide=True, dynamics=Drone(world, integration=VMAS_INTEGRATION)))
            return world

        def reset_world_at(self, env_index: int | None = None) -> None:
            for agent, (x, y) in zip(self.world.agents, xy):
                pos = torch.tensor([x, y], dtype=torch.float32, device=self.world.device)
                agent.set_pos(pos if env_index is not None else pos.expand(self.world.batch_dim, 2), batch_index=env_index)

        def observation(self, agent: Agent) -> torch.Tensor:
            return torch.cat([agent.state.pos, agent.state.vel], dim=-1)

        def reward(self, agent: Agent) -> torch.Tensor:
            return torch.zeros(self.world.batch_dim, device=self.world.device)

    t0 = time.perf_counter()
    env = Environment(Hover(), num_envs=worlds, device=device, continuous_actions=True, seed=seed)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    # Constant random commands (our benchmark holds random setpoints too): thrust +-0.5 N around
    # the hover thrust the Drone adds itself, torques small enough to stay inside its 30 degrees.
    scale = torch.tensor([0.5, 1e-3, 1e-3, 1e-3])
    actions = [((torch.rand(worlds, 4, generator=gen) * 2 - 1) * scale).to(device) for _ in range(drones)]
    setup_s = time.perf_counter() - t0
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def call() -> None:
        with torch.no_grad():
            for _ in range(ticks):
                env.step(actions)
        sync()

    median, times = time_call(call, repeats)  # call() blocks itself (torch sync, block_until_ready)
    finite = all(bool(torch.isfinite(a.dynamics.drone_state).all()) and bool(torch.isfinite(a.state.pos).all()) for a in env.world.agents)
    # Proof that the drones moved: the mean climb or sink of the Drone's own z.
    moved = statistics.fmean(float(a.dynamics.drone_state[:, 11].abs().mean()) for a in env.world.agents)
    return _row("vmas", vmas.__version__, device, drones, worlds, ticks, 1, setup_s, median, times, finite, mean_displacement_m=moved, torch=torch.__version__, torch_threads=torch.get_num_threads(), settings={"dt": VMAS_DT, "substeps": VMAS_SUBSTEPS, "integration": VMAS_INTEGRATION, "collide": True})


def measure_crazyflow(drones: int, worlds: int, ticks: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    """crazyflow ``Sim.step`` for the sim steps that make ``ticks`` 50 ms ticks per timed call."""
    from importlib.metadata import version

    import jax
    import jax.numpy as jnp
    from crazyflow import Sim

    platform = jax.devices()[0].platform
    t0 = time.perf_counter()
    sim = Sim(n_worlds=worlds, n_drones=drones, dynamics=CRAZYFLOW_DYNAMICS, control=CRAZYFLOW_CONTROL, integrator=CRAZYFLOW_INTEGRATOR, freq=CRAZYFLOW_FREQ, device=platform, rng_key=seed)
    steps_per_tick = round(TICK_S * sim.freq)
    # Hold each drone at a random point within 1 m of 1 m above its start: the whole cascade runs.
    start = sim.data.states.pos
    offset = jax.random.uniform(jax.random.PRNGKey(seed), start.shape, minval=-1.0, maxval=1.0) + jnp.array([0.0, 0.0, 1.0])
    # The command is [pos, vel, acc, attitude quaternion xyzw, body rates]; its quaternion must
    # be a unit one (identity: yaw 0), else the controller's yaw is NaN.
    cmd = jnp.zeros((worlds, drones, 16)).at[..., :3].set(start + offset).at[..., 12].set(1.0)
    sim.state_control(cmd)
    setup_s = time.perf_counter() - t0
    n_steps = steps_per_tick * ticks

    def call() -> None:
        sim.step(n_steps)
        jax.block_until_ready(sim.data)

    t0 = time.perf_counter()
    call()  # the first call compiles; timed separately from the warm-up time_call does
    compile_s = time.perf_counter() - t0
    median, times = time_call(call, repeats)  # call() blocks itself (torch sync, block_until_ready)
    finite = bool(jnp.all(jnp.isfinite(sim.data.states.pos))) and bool(jnp.all(jnp.isfinite(sim.data.states.rotor_vel)))
    moved = float(jnp.mean(jnp.linalg.norm(sim.data.states.pos - start, axis=-1)))  # proof that they flew
    return _row("crazyflow", version("crazyflow"), platform, drones, worlds, ticks, steps_per_tick, setup_s, median, times, finite, mean_displacement_m=moved, compile_s=round(compile_s, 3), settings={"dynamics": CRAZYFLOW_DYNAMICS, "control": CRAZYFLOW_CONTROL, "integrator": CRAZYFLOW_INTEGRATOR, "freq_hz": CRAZYFLOW_FREQ})


MEASURE: dict[str, Callable[[int, int, int, int], dict[str, Any]]] = {"vmas": measure_vmas, "crazyflow": measure_crazyflow}


def ratio(ours: dict[str, Any], theirs: dict[str, Any]) -> dict[str, Any]:
    """Our throughput over theirs at one worlds x drones (above 1: ours is faster)."""
    assert (ours["drones_per_world"], ours["worlds"]) == (theirs["drones_per_world"], theirs["worlds"]), "ratio of unmatched sizes"
    return {
        "sim": theirs["sim"],
        "drones_per_world": ours["drones_per_world"],
        "worlds": ours["worlds"],
        "ours_drone_ticks_per_s": ours["drone_ticks_per_s"],
        "theirs_drone_ticks_per_s": theirs["drone_ticks_per_s"],
        "ours_over_theirs": ours["drone_ticks_per_s"] / theirs["drone_ticks_per_s"],
    }
