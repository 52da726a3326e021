"""``python -m defoneos_mava.fly ... --record FILE.mcap``: a live flight on the project's SITL
stand-in, its telemetry in Foxglove's schemas, checked against the flight log's own telemetry."""

from __future__ import annotations

import numpy as np
import pytest

from foxglove_check import read_foxglove
from test_mavlink import FORMATION_EPISODE, FORMATION_PAIR, Running

from defoneos_mava.sim import geo


@pytest.mark.slow
def test_fly_records_the_flight_in_foxglove_schemas(tmp_path):
    from defoneos_mava import fly
    from defoneos_mava.mavlink.flight_log import read_log

    w = Running(2, speed=2.0)
    try:
        endpoints = ",".join(f"udpin:127.0.0.1:{w.config.offboard_port_base + i}" for i in range(2))
        for c in w.clients:  # the adapter listens on these ports instead
            c.close()
        log, record = tmp_path / "flight.mcap", tmp_path / "fox" / "flight-foxglove.mcap"
        summary = fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--endpoints", endpoints,
                            "--episode", str(FORMATION_EPISODE), "--log", str(log), "--record", str(record), "--connect-timeout", "90", "--max-seconds", "3"])
    finally:
        w.close()
    steps = summary["mission"]["steps"]
    assert summary["record"] == str(record)
    topics = read_foxglove(record)
    assert set(topics) == {"/drones/blue-0/fix", "/drones/blue-1/fix", "/tf", "/scene", "/events"}
    # The reset state, then one state per decision: the flight log's decisions, plus one.
    for topic in ("/drones/blue-0/fix", "/drones/blue-1/fix", "/tf", "/scene"):
        assert len(topics[topic]) == steps + 1, topic
    # On the episode's clock: a tick apart, from the wall time the episode began.
    stamps = np.array([t for t, _ in topics["/drones/blue-0/fix"]])
    assert np.all(np.diff(stamps) == 50_000_000) and abs(stamps[0] / 1e9 - record.stat().st_mtime) < 600
    # Every fix is where the vehicle said it was (the flight log's /telemetry, mission NED).
    telemetry = [body for topic, body in read_log(log) if topic == "/telemetry"]
    home_alt = next(body["home_alt_m"] for topic, body in read_log(log) if topic == "/event" and body["text"] == "connected")
    for v in range(2):
        pos = np.array([b["pos"] for b in telemetry if b["vehicle"] == v])
        fixes = topics[f"/drones/blue-{v}/fix"][1:]
        assert len(fixes) == len(pos)
        lat, lon, alt = geo.ned_to_geodetic(pos[:, 0], pos[:, 1], pos[:, 2], 47.397742, 8.545594, home_alt)
        np.testing.assert_allclose([[m.latitude, m.longitude] for _, m in fixes], np.stack([lat, lon], -1), atol=1e-7)
        np.testing.assert_allclose([m.altitude for _, m in fixes], alt, atol=0.05)


@pytest.mark.parametrize("name, message", [("flight.json", "must name an .mcap file"), ("file/flight.mcap", "exists and is not a folder"), ("file/sub/flight.mcap", "cannot create the folder")])
def test_fly_refuses_a_record_path_it_could_not_write_before_connecting(tmp_path, capsys, name, message):
    from defoneos_mava import fly

    (tmp_path / "file").write_text("a file where a folder would go")
    with pytest.raises(SystemExit) as ex:
        fly.main(["--policy", "scripted", "--scenario", str(FORMATION_PAIR), "--vehicles", "2", "--record", str(tmp_path / name), "--log", str(tmp_path / "f.mcap")])
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--record" in err[0] and message in err[0]
    assert not (tmp_path / "f.mcap").exists()
