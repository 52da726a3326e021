"""The adapter: flies a trained policy (or the family's scripted baseline) on PX4 vehicles, real
SITL or the project's endpoint, over MAVLink, through one seeded episode of a scenario.

Phases, each with a clear error when it does not happen:

1. connect: a heartbeat and position telemetry from every vehicle;
2. stream: velocity setpoints at 20 Hz of vehicle time from here to the end (PX4 accepts
   offboard only with a live stream, and fails safe to Hold if it stops);
3. arm, take off (NAV_TAKEOFF) to each drone's start height, switch to offboard;
4. position: fly each vehicle to the episode's start point;
5. episode: every 50 ms of vehicle time, rebuild the drones from telemetry, let the env build
   the observation (``mirror.Mirror``), run the policy, send its action as a LOCAL_NED
   velocity + yaw-rate setpoint (type mask 0x5C7); until the episode ends;
6. land (NAV_LAND) and wait for PX4 to disarm on the ground.

Telemetry, decisions and events go to an MCAP log. Afterwards the same seeded episode can be
run in the JAX env (``reference_episode``) and the two compared (``rms_position_difference``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..envs.core import TICK_S, EnvParams, EnvState, SwarmEnv
from ..errors import UserError
from ..sim.controller import VELOCITY_BOUNDS
from ..sim.geo import GeoOrigin
from . import px4
from .flight_log import FlightLog
from .link import RESULT_NAMES, EndpointAddress, VehicleLink
from .mirror import Mirror, TelemetryDrones, episode_functions, episode_keys
from .px4 import mavlink

BOUNDS = np.asarray(VELOCITY_BOUNDS)
STREAM_PERIOD_S = 0.05  # 20 Hz of vehicle time: the env's tick, and well above PX4's 2 Hz
POSITION_GAIN = 0.8  # 1/s: the positioning phase's P controller
POSITION_SPEED_MAX = 4.0  # m/s
AT_START_M = 0.4
SETTLED_SPEED_MS = 0.25
# s of wall time a refused vehicle has for its telemetry to show the command's goal already met
REFUSAL_GRACE_S = 2.0


# -- policies ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Policy:
    """What flies the drones: ``decide(state) -> (N, 4)`` velocity commands in m/s (NED) and
    rad/s (yaw rate), already bounded and zero for agents the env masks."""

    name: str
    digest: str
    decide: Callable[[EnvState], np.ndarray]


def _bounded(state: EnvState, normalised: jax.Array) -> jax.Array:
    """The env's own action handling: clip to [-1, 1], zero where masked, scale to m/s."""
    flying = state.obs.action_mask
    return jnp.where(flying[:, None], jnp.clip(normalised, -1.0, 1.0), 0.0) * jnp.asarray(BOUNDS)


def load_policy(spec: str, env: SwarmEnv) -> Policy:
    """``scripted`` (the family's baseline), a stage checkpoint (.npz) or run folder, or an
    ONNX file exported by ``export_onnx`` (inputs ``obs``, ``agent_index``; output ``action``
    in m/s)."""
    if spec == "scripted":
        fn = jax.jit(lambda s: _bounded(s, env.task.scripted_policy(s)))
        return Policy(f"scripted baseline ({env.task.name})", "", lambda s: np.asarray(fn(s), np.float64))
    path = Path(spec)
    if not path.exists():
        raise UserError("no such policy file or folder", file=path, field="--policy", fix="pass RUN/stages/<id>.npz, a run folder, an exported .onnx, or 'scripted'")
    if path.suffix == ".onnx":
        return _onnx_policy(path, env)
    from ..curriculum.evaluation import load_actor
    from ..learn.mappo import policy_mode

    actor, digest = load_actor(path, env.obs_size)
    fn = jax.jit(lambda s: _bounded(s, policy_mode(actor, s.obs.agents_view)))
    return Policy(f"checkpoint {path}", digest, lambda s: np.asarray(fn(s), np.float64))


def _onnx_policy(path: Path, env: SwarmEnv) -> Policy:
    try:
        import onnxruntime as ort
    except ImportError:
        raise UserError("onnxruntime is not installed", field="--policy", fix="install the project's locked dependencies, or pass the stage checkpoint instead") from None
    data = path.read_bytes()
    try:
        session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    except Exception as err:
        raise UserError(f"not a readable ONNX model ({type(err).__name__})", file=path, field="--policy", fix="pass a file written by python -m defoneos_mava.export_onnx") from None
    inputs = {i.name: i for i in session.get_inputs()}
    if set(inputs) != {"obs", "agent_index"} or [o.name for o in session.get_outputs()] != ["action"]:
        raise UserError(f"the model's inputs {sorted(inputs)} are not obs and agent_index (output action)", file=path, field="--policy", fix="export the policy with python -m defoneos_mava.export_onnx")
    width = inputs["obs"].shape[1]
    if isinstance(width, int) and width != env.obs_size:
        raise UserError(f"the model takes {width} observation values but this scenario gives {env.obs_size}", file=path, field="--policy", fix="use a policy of a stage with the same observation layout")
    index = np.arange(env.n_agents, dtype=np.int64)

    def decide(s: EnvState) -> np.ndarray:
        view = np.asarray(s.obs.agents_view, np.float32)
        action = session.run(["action"], {"obs": view, "agent_index": index})[0].astype(np.float64)
        action = np.clip(action, -BOUNDS, BOUNDS)
        return np.where(np.asarray(s.obs.action_mask)[:, None], action, 0.0)

    return Policy(f"onnx {path}", hashlib.sha256(data).hexdigest(), decide)


# -- the JAX reference ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EpisodeTrace:
    """Positions (T + 1, N, 3), mission NED, at every step from reset, and how it ended."""

    positions: np.ndarray
    success: bool
    steps: int
    team_return: float
    late_decisions: int = 0  # decisions made more than a tick after their time (a slow host)


def reference_episode(env: SwarmEnv, params: EnvParams, policy: Policy, seed: int, episode: int, max_ticks: int | None = None) -> EpisodeTrace:
    """The same seeded episode flown entirely in the JAX env, with the same policy (each step
    is ``env.step``: the physics tick, then ``advance``)."""
    fns = episode_functions(env)
    k_reset, _ = episode_keys(seed, episode)
    state = fns.reset(k_reset, params)
    ticks = int(params.episode_ticks) if max_ticks is None else min(max_ticks, int(params.episode_ticks))
    positions = [np.asarray(state.sim.pos[: env.n_agents])]
    while not bool(state.done | state.truncated) and int(state.step) < ticks:
        shielded = fns.shield(state, jnp.asarray(policy.decide(state), jnp.float32))
        state = fns.advance(state, fns.physics(state, shielded.setpoint), shielded)
        positions.append(np.asarray(state.sim.pos[: env.n_agents]))
    return EpisodeTrace(np.stack(positions), bool(state.success), int(state.step), float(state.metrics["return"]))


def rms_position_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square distance between two position traces over the steps both have."""
    t = min(len(a), len(b))
    return float(np.sqrt(np.mean(np.sum((a[:t] - b[:t]) ** 2, axis=-1))))


# -- flying -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FlyConfig:
    endpoints: list[EndpointAddress]
    seed: int = 0
    episode: int = 0
    max_ticks: int | None = None  # stop the episode early (tests, rehearsals)
    connect_timeout_s: float = 30.0  # wall
    link_timeout_s: float = 3.0  # wall: silence longer than this is a lost link
    ack_timeout_s: float = 5.0  # wall, per command (retried every second)
    phase_timeout_s: float = 120.0  # vehicle time, for takeoff, positioning and landing


@dataclasses.dataclass(frozen=True)
class FlightResult:
    trace: EpisodeTrace
    vehicle_seconds: float
    log_messages: int
    origin: GeoOrigin | None = None  # the mission frame flown (the scenario's, at the home altitude)


class Fleet:
    """The vehicles' links, the setpoint stream and the vehicle clock."""

    def __init__(self, config: FlyConfig, origin: GeoOrigin, log: FlightLog | None) -> None:
        self.config, self.log = config, log
        self.links = [VehicleLink(a, i) for i, a in enumerate(config.endpoints)]
        self.origin = origin  # the mission frame; its altitude is set from vehicle 0's home
        self.setpoints = np.zeros((len(self.links), 4))
        self.streaming = False
        self._next_stream = -math.inf
        self.texts_seen = [0] * len(self.links)

    def close(self) -> None:
        for link in self.links:
            link.close()

    def event(self, text: str, **fields) -> None:
        if self.log:
            self.log.write("/event", {"text": text, **fields}, self.vehicle_time())

    # -- the clock and the pump -------------------------------------------------------------

    def vehicle_time(self) -> float:
        """Vehicle 0's clock (time_boot_ms of its latest attitude or position), s."""
        best = 0.0
        for kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            m = self.links[0].latest.get(kind)
            if m is not None:
                best = max(best, m.time_boot_ms / 1000.0)
        return best

    def pump(self) -> None:
        """Read every link, check none has gone quiet, stream setpoints when due."""
        wall = time.monotonic()
        for i, link in enumerate(self.links):
            link.poll()
            if link.sysid is not None and wall - link.last_heard > self.config.link_timeout_s:
                raise UserError(
                    f"lost the link to {link.describe()}: nothing heard for {self.config.link_timeout_s:g} s",
                    field="--endpoints", fix="check that PX4 SITL (or python -m defoneos_mava.sitl) is still running and reachable",
                )
            for text in link.texts[self.texts_seen[i]:]:
                self.event("statustext", vehicle=i, statustext=text)
            self.texts_seen[i] = len(link.texts)
        now = self.vehicle_time()
        if self.streaming and now >= self._next_stream:
            for link, sp in zip(self.links, self.setpoints):
                link.send_velocity(sp[:3], sp[3])
            self._next_stream = max(self._next_stream + STREAM_PERIOD_S, now) if math.isfinite(self._next_stream) else now + STREAM_PERIOD_S

    def stream_now(self) -> None:
        for link, sp in zip(self.links, self.setpoints):
            link.send_velocity(sp[:3], sp[3])
        self._next_stream = self.vehicle_time() + STREAM_PERIOD_S

    def wait_until(self, done: Callable[[], bool], what: str, timeout_s: float, *, wall: bool = False, fix: str = "") -> None:
        """Pump until ``done()``; ``timeout_s`` is vehicle time unless ``wall``."""
        clock = time.monotonic if wall else self.vehicle_time
        start_wall, start = time.monotonic(), clock()
        while not done():
            self.pump()
            if clock() - start > timeout_s or (not wall and time.monotonic() - start_wall > max(4 * timeout_s, 30.0)):
                raise UserError(f"{what} did not happen within {timeout_s:g} s", field="--endpoints", fix=fix or "check the vehicles' STATUSTEXT in the flight log")
            time.sleep(0.001)

    # -- commands -------------------------------------------------------------------------------

    def command_all(
        self, what: str, command: int, params_for: Callable[[int], tuple[float, ...]], *, fix: str,
        only: list[int] | None = None, already_done: Callable[[int], bool] | None = None,
    ) -> None:
        """Send ``command`` to every vehicle (or those in ``only``) and insist each accepts it.
        A refusal from a vehicle that ``already_done`` says is where the command would put it
        counts as done: telemetry lags the vehicle, so it is checked again for a grace period
        (PX4 refuses to land a vehicle that touched down or disarmed a moment ago)."""
        pending, refused = {}, {}
        for i, link in enumerate(self.links):
            if only is not None and i not in only:
                continue
            link.acks.clear()
            link.send_command(command, *params_for(i))
            pending[i] = time.monotonic()
        start = time.monotonic()
        while pending or refused:
            self.pump()
            for i in list(refused):
                if already_done is not None and already_done(i):
                    del refused[i]
                elif time.monotonic() - refused[i][0] > REFUSAL_GRACE_S:
                    link, ack = self.links[i], refused[i][1]
                    why = f" ({link.texts[-1]})" if link.texts else ""
                    raise UserError(f"{link.describe()} refused {what}: {RESULT_NAMES.get(ack.result, ack.result)}{why}", field="--endpoints", fix=fix)
            for i in list(pending):
                link = self.links[i]
                ack = next((a for a in link.acks if a.command == command and a.result != mavlink.MAV_RESULT_IN_PROGRESS), None)
                if ack is not None:
                    self.event("ack", vehicle=i, command=command, result=int(ack.result))
                    del pending[i]
                    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
                        refused[i] = (time.monotonic() if already_done else -math.inf, ack)
                elif time.monotonic() - pending[i] > 1.0:  # PX4 clients retransmit commands
                    link.send_command(command, *params_for(i))
                    pending[i] = time.monotonic()
            if pending and time.monotonic() - start > self.config.ack_timeout_s:
                who = ", ".join(self.links[i].describe() for i in pending)
                raise UserError(f"no answer to {what} from {who} within {self.config.ack_timeout_s:g} s", field="--endpoints", fix="check the link; PX4 answers every COMMAND_LONG with a COMMAND_ACK")
            time.sleep(0.001)

    # -- telemetry --------------------------------------------------------------------------------

    def drones(self) -> TelemetryDrones:
        pos, vel, quat, omega, voltage, soc = [], [], [], [], [], []
        for link in self.links:
            g, lp, aq, st = (link.latest[k] for k in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "SYS_STATUS"))
            n, e, d = self.origin.to_ned(g.lat / 1e7, g.lon / 1e7, g.alt / 1000.0)
            pos.append([float(n), float(e), float(d)])
            vel.append([lp.vx, lp.vy, lp.vz])
            quat.append([aq.q1, aq.q2, aq.q3, aq.q4])
            omega.append([aq.rollspeed, aq.pitchspeed, aq.yawspeed])
            voltage.append(st.voltage_battery / 1000.0)
            soc.append(max(st.battery_remaining, 0) / 100.0)
        a = lambda x: np.asarray(x, np.float64)
        return TelemetryDrones(a(pos), a(vel), a(quat), a(omega), a(voltage), a(soc))

    def position_stamps(self) -> list[int]:
        return [link.latest["GLOBAL_POSITION_INT"].time_boot_ms for link in self.links]

    def has_telemetry(self) -> bool:
        need = ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "SYS_STATUS", "EXTENDED_SYS_STATE")
        return all(all(k in link.latest for k in need) for link in self.links)


def fly(env: SwarmEnv, params: EnvParams, policy: Policy, scenario_origin: GeoOrigin, config: FlyConfig, log: FlightLog | None = None, recorder=None,
        on_tick: Callable[[float, GeoOrigin, TelemetryDrones], None] | None = None) -> FlightResult:
    """Fly one seeded episode on the vehicles at ``config.endpoints``; always try to land.
    ``recorder`` (a ``views.TrackRecorder``) is handed every state of the episode, from the
    reset state on, so the flight can be drawn as a Track (``fly --record``);
    ``on_tick(vehicle seconds, origin, drones)`` sees every episode tick's telemetry (live views)."""
    if env.n_adversaries:
        raise UserError("this family has red drones, which the adapter cannot fly or sense over MAVLink", field="--scenario", fix="fly a cooperative family (hover, waypoint, formation, search, patrol)")
    if len(config.endpoints) != env.n_agents:
        raise UserError(f"the scenario's blue force has {env.n_agents} drones but {len(config.endpoints)} vehicles were given", field="--vehicles", fix=f"pass --vehicles {env.n_agents} (and as many --endpoints)")
    fleet = Fleet(config, scenario_origin, log)
    flying = False
    try:
        fleet.event("connect", endpoints=[a.text for a in config.endpoints])
        fleet.wait_until(lambda: all(l.sysid is not None for l in fleet.links), "a heartbeat from every vehicle", config.connect_timeout_s, wall=True,
                         fix="start PX4 SITL (or python -m defoneos_mava.sitl --vehicles N) and check the ports: vehicle i sends to 14540+i")
        # Compile the episode's steps and the policy now, on the ground: compiling at the first
        # decisions would leave the vehicles flying the first command for as long as XLA takes.
        mirror = Mirror(env, params, config.seed, config.episode)
        policy.decide(mirror.state), policy.decide(mirror.warm)
        if recorder is not None:
            recorder.warm(mirror.warm)  # its compile too: mid-episode it would stall the stream
        starts = mirror.start_positions()
        fleet.wait_until(fleet.has_telemetry, "position and attitude telemetry from every vehicle", config.connect_timeout_s, wall=True)
        home_alt = fleet.links[0].latest["GLOBAL_POSITION_INT"].alt / 1000.0 - fleet.links[0].latest["GLOBAL_POSITION_INT"].relative_alt / 1000.0
        fleet.origin = GeoOrigin(scenario_origin.lat, scenario_origin.lon, home_alt)  # scenario altitudes are above this ground
        fleet.event("connected", sysids=[l.sysid for l in fleet.links], home_alt_m=home_alt)

        fleet.streaming = True  # zero velocity until the policy flies
        fleet.command_all("arming", px4.CMD_ARM_DISARM, lambda i: (1.0,), fix="check the vehicle's pre-arm checks (STATUSTEXT in the log)")
        flying = True
        heights = -starts[:, 2]
        fleet.command_all("takeoff", px4.CMD_NAV_TAKEOFF, lambda i: (math.nan, 0.0, 0.0, math.nan, math.nan, math.nan, home_alt + float(heights[i])), fix="check the takeoff height is allowed (MIS_TAKEOFF_ALT, geofence)")
        fleet.event("takeoff", heights_m=heights)
        fleet.wait_until(lambda: np.all(np.abs(fleet.drones().pos[:, 2] - starts[:, 2]) < 0.5), "takeoff to the start heights", config.phase_timeout_s)
        fleet.command_all("offboard mode", px4.CMD_DO_SET_MODE, lambda i: (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(px4.MainMode.OFFBOARD), 0.0),
                          fix="PX4 accepts offboard only while setpoints stream faster than 2 Hz: check the link's rate")

        def steer_to_start() -> bool:
            d = fleet.drones()
            err = starts - d.pos
            vel = POSITION_GAIN * err
            speed = np.linalg.norm(vel, axis=-1, keepdims=True)
            vel = np.where(speed > POSITION_SPEED_MAX, vel * POSITION_SPEED_MAX / np.maximum(speed, 1e-9), vel)
            fleet.setpoints[:, :3], fleet.setpoints[:, 3] = vel, 0.0
            return bool(np.all(np.linalg.norm(err, axis=-1) < AT_START_M) and np.all(np.linalg.norm(d.vel, axis=-1) < SETTLED_SPEED_MS))

        fleet.wait_until(steer_to_start, "reaching the episode's start points", config.phase_timeout_s)
        fleet.event("episode start", starts=starts)

        trace = _episode(fleet, mirror, policy, env, config, log, recorder, on_tick)
        fleet.event("episode end", success=trace.success, steps=trace.steps, team_return=trace.team_return)
        fleet.setpoints[:] = 0.0
        _land(fleet, config)
        flying = False
        return FlightResult(trace, fleet.vehicle_time(), log.messages if log else 0, fleet.origin)
    finally:
        if flying:  # an error mid-flight: ask every vehicle still heard from to land
            for link in fleet.links:
                link.send_command(px4.CMD_NAV_LAND)
        fleet.close()


def _episode(fleet: Fleet, mirror: Mirror, policy: Policy, env: SwarmEnv, config: FlyConfig, log: FlightLog | None, recorder=None,
             on_tick: Callable[[float, GeoOrigin, TelemetryDrones], None] | None = None) -> EpisodeTrace:
    ticks = int(mirror.state.params.episode_ticks) if config.max_ticks is None else min(config.max_ticks, int(mirror.state.params.episode_ticks))
    state = mirror.state
    if recorder is not None:
        recorder.add(state)
    positions = [np.asarray(state.sim.pos[: env.n_agents])]
    mirror.prime(fleet.drones())
    # Step t: act on state t (from reset, then from telemetry), wait one tick of vehicle time,
    # rebuild state t + 1 from what the vehicles report: the JAX episode's loop, physics aside.
    next_decision = fleet.vehicle_time()
    late = 0
    while True:
        now = fleet.vehicle_time()
        late += now - next_decision > TICK_S  # a whole tick behind the vehicles' clock
        shielded = mirror.fns.shield(state, jnp.asarray(policy.decide(state), jnp.float32))  # the env's own safety filter
        command = np.asarray(shielded.setpoint, np.float64)
        fleet.setpoints[:] = command
        fleet.stream_now()  # the decision goes out at once; the stream carries on from here
        if log:
            log.write("/decision", {"step": int(state.step), "action": command, "reward": np.asarray(state.reward), "obs": np.asarray(state.obs.agents_view)}, now)
        next_decision += TICK_S
        used = fleet.position_stamps()
        # The next tick of vehicle time, and a position newer than the last one used from every
        # vehicle (after a stall on a busy host, rather than several decisions on one report).
        fleet.wait_until(lambda: fleet.vehicle_time() >= next_decision and all(a > b for a, b in zip(fleet.position_stamps(), used)), "the next telemetry tick", 10.0)
        drones = fleet.drones()
        if on_tick is not None:
            on_tick(fleet.vehicle_time(), fleet.origin, drones)
        state = mirror.advance(drones, shielded)
        positions.append(np.asarray(state.sim.pos[: env.n_agents]))
        if recorder is not None:
            recorder.add(state)
        if log:
            for i, link in enumerate(fleet.links):
                log.write("/telemetry", {"vehicle": i, "sysid": link.sysid, "pos": drones.pos[i], "vel": drones.vel[i], "quat": drones.quat[i], "mode": link.mode, "armed": link.armed}, fleet.vehicle_time())
        if bool(state.done | state.truncated) or int(state.step) >= ticks:
            break
    return EpisodeTrace(np.stack(positions), bool(state.success), int(state.step), float(state.metrics["return"]), late)


def _land(fleet: Fleet, config: FlyConfig) -> None:
    # A vehicle the policy already put on the ground is not flying: PX4 refuses to land it.
    down = lambda i: not fleet.links[i].armed or fleet.links[i].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    airborne = [i for i in range(len(fleet.links)) if not down(i)]
    if airborne:
        fleet.command_all("landing", px4.CMD_NAV_LAND, lambda i: (), fix="land the vehicles by hand (QGroundControl) and check their STATUSTEXT", only=airborne, already_done=down)
    fleet.streaming = False
    fleet.event("land", vehicles=airborne)
    on_ground = lambda: all(l.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND for l in fleet.links)
    fleet.wait_until(on_ground, "landing", config.phase_timeout_s)
    # PX4 disarms by itself a moment after landing (COM_DISARM_LAND); ask, should it not.
    try:
        fleet.wait_until(lambda: not any(l.armed for l in fleet.links), "the automatic disarm", 2 * px4.PX4_PARAMS.COM_DISARM_LAND + 2.0)
    except UserError:
        fleet.command_all("disarming", px4.CMD_ARM_DISARM, lambda i: (0.0,), fix="disarm the vehicles by hand", only=[i for i, l in enumerate(fleet.links) if l.armed])
    fleet.event("disarmed")
