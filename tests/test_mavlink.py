"""The PX4-SITL-style endpoint over UDP with a pymavlink client, and the adapter flying it.

The endpoint runs in a thread of the test process at a speed factor (vehicle time runs faster
than the wall clock), on a free block of ports, so parallel runs do not collide.
"""

from __future__ import annotations

import math
from pathlib import Path
import random
import threading
import time

import numpy as np
import pytest

from mavlink_client import Client, Streamer, free_port_block, mavlink

from defoneos_mava.mavlink import px4
from defoneos_mava.mavlink.endpoint import Endpoint, EndpointConfig
from defoneos_mava.mavlink.vehicle import Kinematics, Vehicle, parse_setpoint

SPEED = 4.0  # vehicle seconds per wall second in these tests


class Running:
    """An endpoint serving in a background thread, and a client per vehicle."""

    def __init__(self, vehicles: int = 1, speed: float = SPEED) -> None:
        base = free_port_block(2 * vehicles)
        self.config = EndpointConfig(vehicles=vehicles, speed_factor=speed, vehicle_port_base=base, offboard_port_base=base + vehicles)
        self.endpoint = Endpoint(self.config)
        self.clients = [Client(base + vehicles + i, base + i, target_system=i + 1) for i in range(vehicles)]
        self.thread = threading.Thread(target=self.endpoint.run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.endpoint.stop()
        self.thread.join(timeout=10)
        self.endpoint.close()
        for c in self.clients:
            c.close()

    def sleep(self, vehicle_seconds: float) -> None:
        """Wait until the vehicles' clock has moved on by ``vehicle_seconds`` (however busy the
        host is), draining the clients meanwhile."""
        until = self.endpoint.now + vehicle_seconds
        while self.endpoint.now < until:
            for c in self.clients:
                c.poll(0.01)
                c.inbox.clear()

    def wall(self, vehicle_seconds: float) -> float:
        return vehicle_seconds / self.config.speed_factor


@pytest.fixture(scope="module")
def world():
    w = Running(1)
    w.clients[0].wait_for("HEARTBEAT", timeout=60)  # the first tick compiles the world
    yield w
    w.close()


def heartbeat_mode(c: Client):
    hb = c.wait_for("HEARTBEAT")
    return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), px4.decode_custom_mode(hb.custom_mode)


def fresh(c: Client, kind: str, after: float, timeout: float = 5.0):
    """The first ``kind`` stamped (time_boot_ms) at or after vehicle time ``after``."""
    return c.wait_for(kind, timeout, lambda m: m.time_boot_ms >= after * 1000)


def land_and_disarm(w: Running, c: Client) -> None:
    """Back to the ground, disarmed, in Hold: the state every flight test starts from."""
    arm, _ = heartbeat_mode(c)
    if arm:
        c.command(px4.CMD_NAV_LAND)
        c.wait_for("HEARTBEAT", timeout=w.wall(60) + 5, predicate=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def take_off(w: Running, c: Client, height: float = 5.0) -> None:
    assert c.command(px4.CMD_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    ack = c.command(px4.CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, w.config.origin.alt + height)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for("LOCAL_POSITION_NED", timeout=w.wall(20) + 5, predicate=lambda m: m.z < -(height - 0.3))
    c.wait_for("HEARTBEAT", timeout=w.wall(5) + 3, predicate=lambda m: px4.decode_custom_mode(m.custom_mode) == (4, 3))


# -- pure rules, no network -------------------------------------------------------------------


def test_custom_mode_encoding_matches_px4():
    assert px4.FlightMode.OFFBOARD.custom_mode == 6 << 16
    assert px4.FlightMode.HOLD.custom_mode == 4 << 16 | 3 << 24
    assert px4.decode_custom_mode(px4.encode_custom_mode(4, 6)) == (4, 6)
    assert px4.flight_mode_of(4, 0) is px4.FlightMode.HOLD and px4.flight_mode_of(3, 0) is None


def test_setpoint_frames_and_masks():
    yaw = math.pi / 2  # facing east: body forward is world east
    body = parse_setpoint(px4.FRAME_BODY_NED, 0x5C7, 2.0, 0.0, -1.0, math.nan, 0.3, yaw)
    np.testing.assert_allclose(body.vel, [0.0, 2.0, -1.0], atol=1e-9)
    assert body.yaw_rate == 0.3
    local = parse_setpoint(px4.FRAME_LOCAL_NED, 0x9C7, 1.0, 0.0, 0.0, 1.0, math.nan, yaw)
    assert local.yaw == 1.0 and local.yaw_rate is None
    assert parse_setpoint(px4.FRAME_LOCAL_NED, 0x0DF8, 1, 1, 1, 0, 0, 0) is None  # a position target
    assert parse_setpoint(7, 0x5C7, 1, 1, 1, 0, 0, 0) is None  # LOCAL_OFFSET_NED is not flown
    assert parse_setpoint(1, 0x5C7, math.nan, 0, 0, 0, 0, 0) is None


def test_offboard_loss_failsafe_rule():
    v = Vehicle(0, np.zeros(3))
    kin = Kinematics(np.array([0.0, 0.0, -5.0]), np.zeros(3), 0.0)
    v.armed, v.landed = True, False
    sp = parse_setpoint(1, 0x5C7, 1, 0, 0, 0, 0, 0)
    for t in (0.0, 0.1, 0.2):
        v.receive_setpoint(sp, t)
    assert v.stream_live(0.25) and not v.stream_live(0.75)  # > 2 Hz: younger than 0.5 s
    v.mode = px4.FlightMode.OFFBOARD
    v.update(kin, 1.1)
    assert v.mode is px4.FlightMode.OFFBOARD
    v.update(kin, 1.25)  # 1.05 s since the last setpoint > COM_OF_LOSS_T
    assert v.mode is px4.FlightMode.HOLD and "lost" in v.failsafe_text


# -- over UDP --------------------------------------------------------------------------------


def test_heartbeat_fields_and_rate(world):
    c = world.clients[0]
    beats = []
    until = world.endpoint.now + 3.2  # vehicle seconds, however busy the host
    while world.endpoint.now < until:
        c.poll(0.02)
        beats += [m for m in c.inbox if m.get_type() == "HEARTBEAT"]
        c.inbox.clear()
    assert 2 <= len(beats) <= 4  # 1 Hz of vehicle time
    hb = beats[-1]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION", "GPS_RAW_INT", "LOCAL_POSITION_NED"):
        c.wait_for(kind, timeout=3)
    status = c.latest["SYS_STATUS"]
    assert status.onboard_control_sensors_health & px4.HEALTHY_SENSORS == px4.HEALTHY_SENSORS


def test_requests_autopilot_version_home_and_unsupported(world):
    c = world.clients[0]
    ack = c.command(px4.CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    version = c.wait_for("AUTOPILOT_VERSION", timeout=3, keep=True)
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(px4.CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == mavlink.MAV_RESULT_ACCEPTED
    home = c.wait_for("HOME_POSITION", timeout=3, keep=True)
    assert abs(home.latitude / 1e7 - world.config.origin.lat) < 1e-6
    assert c.command(31999).result == mavlink.MAV_RESULT_UNSUPPORTED  # not a command PX4 flies here
    assert c.command(px4.CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 200_000).result == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for("BATTERY_STATUS", timeout=2)


def test_ack_goes_to_the_senders_ids(world):
    c = world.clients[0]
    ack = c.command(px4.CMD_ARM_DISARM, 0)  # disarm while disarmed: accepted, nothing changes
    assert (ack.target_system, ack.target_component) == (255, 190)
    c.mav.srcSystem, c.mav.srcComponent = 42, 7
    try:
        ack = c.command(px4.CMD_ARM_DISARM, 0)
        assert (ack.target_system, ack.target_component) == (42, 7)
    finally:
        c.mav.srcSystem, c.mav.srcComponent = 255, 190


def test_offboard_refused_without_setpoints_then_accepted_and_flies_local_ned(world):
    c = world.clients[0]
    land_and_disarm(world, c)
    take_off(world, c)
    ack = c.command(px4.CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    streamer = Streamer(c, 20.0 * SPEED, vx=2.0, vy=-1.0, vz=0.0)  # 20 Hz of vehicle time
    try:
        world.sleep(0.6)
        ack = c.command(px4.CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert heartbeat_mode(c) == (True, (6, 0))
        world.sleep(4.0)
        lp = c.wait_for("LOCAL_POSITION_NED")
        assert abs(lp.vx - 2.0) < 0.3 and abs(lp.vy + 1.0) < 0.3 and abs(lp.vz) < 0.3
    finally:
        streamer.stop()
    # Setpoint loss: Hold after COM_OF_LOSS_T (1 s of vehicle time), not before.
    lost_at = world.endpoint.now
    hb = c.wait_for("HEARTBEAT", timeout=world.wall(3) + 2, predicate=lambda m: px4.decode_custom_mode(m.custom_mode) == (4, 3))
    held_at = world.endpoint.now
    assert 0.9 <= held_at - lost_at <= 2.2  # 1 s from the last setpoint, plus up to one heartbeat period to see it
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    world.sleep(3.0)
    lp = c.wait_for("LOCAL_POSITION_NED")
    assert math.hypot(lp.vx, lp.vy) < 0.5  # holding


def test_body_ned_velocity_with_yaw_rate(world):
    c = world.clients[0]
    arm, _ = heartbeat_mode(c)
    if not arm:
        take_off(world, c)
    streamer = Streamer(c, 20.0 * SPEED, vx=0.0, vy=0.0, vz=0.0)
    try:
        world.sleep(0.6)
        assert c.command(px4.CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
        # Yaw to face east by yaw rate, then fly "forward" in BODY_NED: the world velocity is east.
        streamer.set(frame=px4.FRAME_BODY_NED, type_mask=px4.MASK_VELOCITY_YAW_RATE, yaw_rate=0.5)
        c.wait_for("ATTITUDE", timeout=world.wall(8) + 3, predicate=lambda m: abs(m.yaw - math.pi / 2) < 0.15)
        assert abs(c.latest["ATTITUDE"].yawspeed - 0.5) < 0.15
        streamer.set(yaw_rate=0.0, vx=2.0)
        world.sleep(4.0)
        lp = c.wait_for("LOCAL_POSITION_NED")
        assert abs(lp.vy - 2.0) < 0.35 and abs(lp.vx) < 0.5
        # An absolute yaw (0x9C7) brings it back north.
        streamer.set(frame=px4.FRAME_LOCAL_NED, type_mask=px4.MASK_VELOCITY_YAW, vx=0.0, yaw=0.0)
        c.wait_for("ATTITUDE", timeout=world.wall(8) + 3, predicate=lambda m: abs(m.yaw) < 0.1)
    finally:
        streamer.stop()


def test_land_and_disarm(world):
    c = world.clients[0]
    arm, _ = heartbeat_mode(c)
    if not arm:
        take_off(world, c, 3.0)
    assert c.command(px4.CMD_ARM_DISARM, 0).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # not in the air
    assert c.command(px4.CMD_NAV_LAND).result == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for("EXTENDED_SYS_STATE", timeout=3, predicate=lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING)
    c.wait_for("EXTENDED_SYS_STATE", timeout=world.wall(40) + 5, predicate=lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND)
    c.wait_for("HEARTBEAT", timeout=world.wall(5) + 3, predicate=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    lp = c.wait_for("LOCAL_POSITION_NED")
    assert lp.z > -0.2


# -- fuzz -----------------------------------------------------------------------------------


def fuzz_packets(count: int, seed: int = 0) -> list[bytes]:
    """Random bytes, well-formed messages with random (and non-finite) fields, and mutations of
    both: bit flips, truncations, extensions, wrong lengths and wrong CRCs."""
    rng = random.Random(seed)
    enc = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    wild = lambda: rng.choice([0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 1e30, -1e30, rng.uniform(-1e4, 1e4)])  # (no force-disarm 21196: a valid kill is not malformed input)
    def well_formed() -> bytes:
        kind = rng.randrange(5)
        if kind == 0:
            cmd = rng.choice([400, 176, 22, 21, 512, 520, 410, rng.randrange(65536)])
            m = mavlink.MAVLink_command_long_message(rng.choice([0, 1, rng.randrange(256)]), rng.choice([0, 1, rng.randrange(256)]), cmd, rng.randrange(256), *(wild() for _ in range(7)))
        elif kind == 1:
            m = mavlink.MAVLink_set_position_target_local_ned_message(
                rng.randrange(2**32), rng.choice([0, 1]), 1, rng.choice([1, 8, rng.randrange(256)]), rng.choice([0x5C7, 0x9C7, rng.randrange(65536)]),
                *(wild() for _ in range(11)),
            )
        elif kind == 2:
            m = mavlink.MAVLink_command_int_message(1, 1, rng.randrange(256), rng.choice([400, 22, 176, rng.randrange(65536)]), 0, 0, *(wild() for _ in range(4)), rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), wild())
        elif kind == 3:
            m = mavlink.MAVLink_heartbeat_message(rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.randrange(2**32), rng.randrange(256), 3)
        else:
            m = mavlink.MAVLink_param_request_list_message(1, 1)
        try:
            return m.pack(enc, force_mavlink1=rng.random() < 0.2)
        except Exception:  # a value the encoder itself refuses
            return bytes(rng.randrange(256) for _ in range(20))

    packets = []
    for _ in range(count):
        roll = rng.random()
        if roll < 0.25:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
        elif roll < 0.5:
            data = well_formed()
        else:
            data = bytearray(well_formed())
            how = rng.randrange(5)
            if how == 0 and data:
                for _ in range(rng.randint(1, 4)):
                    data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            elif how == 1:
                data = data[: rng.randrange(len(data) + 1)]
            elif how == 2:
                data += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
            elif how == 3 and len(data) > 2:
                data[1] = rng.randrange(256)  # payload length
            elif how == 4:
                data = data + data + data[: rng.randrange(len(data) + 1)]  # several, the last torn
            data = bytes(data)
        packets.append(data)
    return packets


def test_fuzz_then_a_well_behaved_client_still_flies(world):
    c = world.clients[0]
    endpoint = world.endpoint
    before_ticks, before_rejected = endpoint.ticks, endpoint.rejected
    for k, data in enumerate(fuzz_packets(10_000)):
        c.sock.sendto(data, c.vehicle)
        if k % 200 == 199:  # let the socket buffer drain: a flood that is dropped tests nothing
            world.sleep(0.05)
    world.sleep(1.0)
    assert world.thread.is_alive() and endpoint.ticks > before_ticks
    assert endpoint.rejected > before_rejected
    # A hostile SET_MESSAGE_INTERVAL may have silenced streams: a client asks for its defaults.
    for msg_id in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_ATTITUDE):
        assert c.command(px4.CMD_SET_MESSAGE_INTERVAL, msg_id, 0).result == mavlink.MAV_RESULT_ACCEPTED
    arm, _ = heartbeat_mode(c)
    if arm:  # the fuzz may have armed and launched it: bring it down first
        c.command(px4.CMD_NAV_LAND)
        c.wait_for("HEARTBEAT", timeout=world.wall(120) + 5, predicate=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    take_off(world, c, 3.0)
    streamer = Streamer(c, 20.0 * SPEED, vx=0.0, vy=1.5, vz=0.0)
    try:
        world.sleep(0.6)
        assert c.command(px4.CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
        world.sleep(4.0)
        lp = c.wait_for("LOCAL_POSITION_NED")
        assert abs(lp.vy - 1.5) < 0.3
    finally:
        streamer.stop()
    land_and_disarm(world, c)


# -- the adapter ---------------------------------------------------------------------------------

FORMATION_PAIR = Path(__file__).parent / "data" / "scn-formation-pair.yaml"
FORMATION_EPISODE = 2  # seed 0, episode 2 (without the shield the scripted pair succeeds in the JAX env in 7.5 s)


def test_adapter_flies_the_scripted_formation_on_two_vehicles(tmp_path):
    """The adapter's whole path (connect, arm, takeoff, offboard, the mirror's observations,
    the policy, MCAP, land, disarm) with the formation family's scripted baseline on two
    endpoint vehicles; compared with the same seeded episode in the JAX env."""
    from defoneos_mava import fly
    from defoneos_mava.mavlink.flight_log import read_log

    w = Running(2, speed=2.0)  # faster than 2x, a shared 2-core host falls behind the vehicles
    try:
        endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
        for c in w.clients:  # the adapter listens on these ports instead
            c.close()
        log = tmp_path / "flight.mcap"
        summary = fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints,
                            "--episode", str(FORMATION_EPISODE), "--log", str(log), "--compare", "--connect-timeout", "90"])
    finally:
        w.close()
    print(summary)
    # Both sides fly the shield (the scenario's default): the pair's outcome over MAVLink is the
    # JAX episode's, and the trajectories agree.
    assert summary["mission"]["success"] == summary["jax_reference"]["success"]
    assert abs(summary["mission"]["steps"] - summary["jax_reference"]["steps"]) <= 20
    assert summary["jax_reference"]["rms_position_difference_m"] < 1.5
    assert all(not v.armed and v.landed for v in w.endpoint.vehicles)
    topics = [t for t, _ in read_log(log)]
    assert topics.count("/decision") == summary["mission"]["steps"] and topics.count("/telemetry") == 2 * summary["mission"]["steps"]
    print(summary)


def test_adapter_without_vehicles_says_so_and_exits_2(tmp_path, capsys):
    from defoneos_mava import fly

    base = free_port_block(2)
    endpoints = f"udpin:127.0.0.1:{base},udpin:127.0.0.1:{base + 1}"
    with pytest.raises(SystemExit) as exit_info:
        fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints, "--connect-timeout", "1", "--log", str(tmp_path / "f.mcap")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "a heartbeat from every vehicle did not happen" in err and "Fix:" in err and "Traceback" not in err


def _bare_pair() -> Running:
    """Two simulated vehicles with the test's own clients closed, for fly.main to connect to."""
    w = Running(2)
    for c in w.clients:
        c.close()
    return w


def _fly_scripted_pair(w: Running, log: Path) -> int:
    """fly.main with the scripted formation policy against ``w``; its exit code (w is closed)."""
    from defoneos_mava import fly

    endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
    try:
        with pytest.raises(SystemExit) as exit_info:
            fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints, "--connect-timeout", "60", "--log", str(log)])
    finally:
        w.close()
    return exit_info.value.code


@pytest.mark.slow
def test_adapter_reports_a_refused_arm_and_exits_2(tmp_path, capsys):
    w = _bare_pair()
    w.endpoint.vehicles[1]._arm_disarm = lambda *a: (mavlink.MAV_RESULT_DENIED, "Arming denied: test")
    assert _fly_scripted_pair(w, tmp_path / "f.mcap") == 2
    err = capsys.readouterr().err
    assert "vehicle 1 (sysid 2)" in err and "refused arming: denied (Arming denied: test)" in err
    assert (tmp_path / "f.mcap").exists()  # the log of what happened is kept


@pytest.mark.slow
def test_adapter_accepts_a_land_refused_because_the_vehicle_is_already_down(tmp_path, capsys):
    """PX4 refuses to land a vehicle that is not flying; when that vehicle disarmed a moment
    before the command arrived, the adapter's telemetry still shows it armed. The refusal is the
    goal already met, not an error (seen in a loaded run: a policy put the leader down)."""
    w = _bare_pair()
    vehicle = w.endpoint.vehicles[0]
    original = vehicle.command

    def down_just_before_land(msg, kin, now):
        if int(msg.command) == px4.CMD_NAV_LAND and vehicle.armed:
            vehicle._disarm()  # it touched down and disarmed just before the command came in
        return original(msg, kin, now)

    vehicle.command = down_just_before_land
    from defoneos_mava import fly

    endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
    try:
        fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints, "--connect-timeout", "60", "--log", str(tmp_path / "f.mcap")])
    finally:
        w.close()
    assert not vehicle.armed and "refused" not in capsys.readouterr().err  # the patched path ran, and passed


@pytest.mark.slow
def test_adapter_reports_a_lost_link(tmp_path, capsys):
    """The endpoint goes away once the vehicles are armed: one message, exit 2, and the adapter
    does not hang."""
    w = _bare_pair()
    original = w.endpoint.vehicles[0]._takeoff

    def takeoff_then_vanish(*args):
        threading.Timer(0.2, w.endpoint.stop).start()  # the SITL "crashes" mid-takeoff
        return original(*args)

    w.endpoint.vehicles[0]._takeoff = takeoff_then_vanish
    assert _fly_scripted_pair(w, tmp_path / "f.mcap") == 2
    assert "lost the link to vehicle 0 (sysid 1)" in capsys.readouterr().err


@pytest.mark.slow
def test_adapter_flies_a_trained_formation_policy(tmp_path):
    """A formation policy trained here at smoke size with the project's learner (``train``),
    flown from its stage checkpoint by the adapter on two endpoint vehicles, and compared with
    the same seeded episode in the JAX env. A policy this small has learned little, so the
    bound is on the comparison, not on the mission."""
    import os
    import subprocess
    import sys
    import textwrap

    from defoneos_mava import fly

    root = Path(__file__).resolve().parents[1]
    curriculum = tmp_path / "tiny-formation.yaml"
    curriculum.write_text(textwrap.dedent("""
        name: tiny-formation
        stages:
          - id: f1
            env: formation-v0
            episodes: 64
            success_threshold: 0.01
            eval_episodes: 10
            init_from: null
            overrides:
              learner: {num_worlds: 8, rollout_len: 16, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}
              env: {episode_ticks: 100}
    """).lstrip())
    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "defoneos_mava.train", "--curriculum", str(curriculum), "--output", str(run), "--no-progress"],
                          capture_output=True, text=True, timeout=1200, env={**os.environ, "JAX_PLATFORMS": "cpu"}, cwd=root)
    stage = run / "stages" / "f1.npz"
    assert stage.exists(), done.stderr[-2000:]
    w = Running(2, speed=2.0)
    try:
        for c in w.clients:
            c.close()
        endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
        summary = fly.main(["--policy", str(stage), "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints,
                            "--episode", str(FORMATION_EPISODE), "--max-seconds", "10", "--log", str(tmp_path / "trained.mcap"), "--compare", "--connect-timeout", "120"])
    finally:
        w.close()
    print(summary)
    assert summary["mission"]["steps"] > 0
    assert summary["jax_reference"]["rms_position_difference_m"] < 5.0
    assert all(not v.armed for v in w.endpoint.vehicles)


def test_cli_mistakes_are_one_line_errors(tmp_path, capsys):
    from defoneos_mava import fly, sitl

    for argv in (["--vehicles", "0"], ["--origin", "north,south"], ["--speed-factor", "0"]):
        with pytest.raises(SystemExit) as exit_info:
            sitl.main(argv)
        assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        fly.main(["--policy", str(tmp_path / "missing.npz"), "--scenario", str(FORMATION_PAIR), "--vehicles", "2"])
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", "tcp:localhost:1,udpin::2"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("error: ") == 5 and "Traceback" not in err
    assert "--speed-factor" in err and "no such policy file" in err and "cannot read endpoint 'tcp:localhost:1'" in err


@pytest.mark.slow
def test_sitl_command_serves_heartbeats():
    import os
    import subprocess
    import sys

    base = free_port_block(2)
    client = Client(base + 1, base)
    proc = subprocess.Popen([sys.executable, "-m", "defoneos_mava.sitl", "--vehicles", "1", "--speed-factor", "2", "--duration", "60",
                             "--vehicle-port-base", str(base), "--offboard-port-base", str(base + 1)],
                            env={**os.environ, "JAX_PLATFORMS": "cpu"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        hb = client.wait_for("HEARTBEAT", timeout=120)
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1
        assert client.command(px4.CMD_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        client.close()


def test_onnx_policy_reads_obs_and_agent_index_and_gives_m_per_s(tmp_path):
    """The ONNX path of the adapter on a hand-built graph with export_onnx's interface."""
    from types import SimpleNamespace

    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from defoneos_mava.errors import UserError
    from defoneos_mava.mavlink.adapter import BOUNDS, load_policy

    obs_dim, n = 120, 2
    w = np.zeros((obs_dim, 4), np.float32)
    w[0, 0] = 1.0  # action x follows obs slot 0
    slot = np.array([[0.0, 0.5, 0.0, 0.0], [0.0, -0.5, 0.0, 0.0]] + [[0.0] * 4] * 14, np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["a"]), helper.make_node("Gather", ["slot", "agent_index"], ["b"], axis=0),
         helper.make_node("Add", ["a", "b"], ["c"]), helper.make_node("Tanh", ["c"], ["t"]), helper.make_node("Mul", ["t", "bounds"], ["action"])],
        "policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_dim]), helper.make_tensor_value_info("agent_index", TensorProto.INT64, ["batch"])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 4])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(slot, "slot"), numpy_helper.from_array(BOUNDS.astype(np.float32), "bounds")],
    )
    path = tmp_path / "policy.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    env = SimpleNamespace(obs_size=obs_dim, n_agents=n)
    policy = load_policy(str(path), env)
    view = np.zeros((n, obs_dim), np.float32)
    view[0, 0] = 0.2
    state = SimpleNamespace(obs=SimpleNamespace(agents_view=view, action_mask=np.array([True, False])))
    action = policy.decide(state)
    np.testing.assert_allclose(action[0], [math.tanh(0.2) * 15.0, math.tanh(0.5) * 15.0, 0.0, 0.0], rtol=1e-5)
    np.testing.assert_allclose(action[1], 0.0)  # a masked agent commands nothing, as in the env
    with pytest.raises(UserError, match="observation values"):
        load_policy(str(path), SimpleNamespace(obs_size=200, n_agents=n))
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(UserError, match="not a readable ONNX model"):
        load_policy(str(tmp_path / "junk.onnx"), env)


def _climber():
    """A policy that breaks the NOTAM ceiling: every drone climbs at 8 m/s."""
    from defoneos_mava.mavlink.adapter import Policy

    climb = np.array([[0.0, 0.0, -8.0, 0.0]])
    return Policy("climb at 8 m/s", "", lambda s: np.where(np.asarray(s.obs.action_mask)[:, None], climb, 0.0))


@pytest.mark.slow
def test_adapter_flies_the_envs_shield_against_a_policy_that_climbs_through_the_ceiling(tmp_path):
    """The same violating policy on two endpoint vehicles, with the scenario's shield on and
    off: on, the filtered setpoints it sends keep both vehicles under the ceiling, as the JAX
    episode with the same filter does; off, both climb through it (over MAVLink and in JAX)."""
    import yaml

    from defoneos_mava.mavlink.adapter import FlyConfig, fly, reference_episode
    from defoneos_mava.mavlink.flight_log import FlightLog, read_log
    from defoneos_mava.mavlink.link import parse_endpoint
    from defoneos_mava.scenario.build import build_env, load_scenario
    from defoneos_mava.sim.geo import GeoOrigin

    ceiling, ticks = 30.0, 100
    policy = _climber()
    peaks = {}
    for shield_on in (True, False):
        doc = yaml.safe_load(FORMATION_PAIR.read_text())
        doc["environment"] = {"notam_ceiling_m": ceiling}
        doc["safety"] = {**doc["safety"], "enabled": shield_on}
        path = tmp_path / f"ceiling-{shield_on}.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        loaded = load_scenario(path)
        env, params = build_env(loaded)
        o = loaded.scenario.origin
        w = _bare_pair()
        endpoints = [parse_endpoint(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}") for i in range(2)]
        log = tmp_path / f"flight-{shield_on}.mcap"
        flight_log = FlightLog(log)
        try:
            result = fly(env, params, policy, GeoOrigin(o.lat, o.lon, o.alt_m), FlyConfig(endpoints=endpoints, max_ticks=ticks, connect_timeout_s=60), flight_log)
        finally:
            flight_log.close(keep=True)
            w.close()
        ref = reference_episode(env, params, policy, 0, 0, ticks)
        peaks[shield_on] = (float((-result.trace.positions[..., 2]).max()), float((-ref.positions[..., 2]).max()))  # highest altitude
        sent = np.array([body["action"] for topic, body in read_log(log) if topic == "/decision"])
        if shield_on:
            assert sent[:, :, 2].max() > -8.0  # the climb was cut back before it reached PX4
    (flown_on, jax_on), (flown_off, jax_off) = peaks[True], peaks[False]
    assert flown_on < ceiling and jax_on < ceiling, peaks
    assert flown_off > ceiling and jax_off > ceiling, peaks
