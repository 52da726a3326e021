"""views.foxglove and views.hud on one recorded intercept episode (two teams, a civilian zone,
the NOTAM ceiling): the MCAP file read back with the mcap reader and validated against the
official Foxglove schemas, the HUD frame, the GIF."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from foxglove_check import read_foxglove

from defoneos_mava.scenario.build import build_env, load_scenario
from defoneos_mava.views import record_episode
from defoneos_mava.views.foxglove import SIM_EPOCH_NS, drone_topic, heading_rad, track_mcap, write_mcap
from defoneos_mava.views.hud import gif_ticks, hud_frame, write_gif

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def track():
    loaded = load_scenario(ROOT / "scenarios" / "scn-006-heathrow-swarm.yaml")
    env, params = build_env(loaded)
    o = loaded.scenario.origin
    key = jax.random.fold_in(jax.random.PRNGKey(0), 0)
    return record_episode(env, params, lambda s, k: env.task.scripted_policy(s), key, title="scn-006 episode 0", origin=(o.lat, o.lon, o.alt_m))


@pytest.fixture(scope="module")
def mcap_file(track, tmp_path_factory):
    return write_mcap(track, tmp_path_factory.mktemp("fox") / "episode.mcap")


def test_every_message_decodes_with_the_official_schemas(track, mcap_file):
    topics = read_foxglove(mcap_file)
    shown = [d for d in range(track.drones) if track.flying[:, d].any()]
    assert set(topics) == {drone_topic(track.names[d]) for d in shown} | {"/tf", "/scene", "/events"}
    for topic in ("/tf", "/scene", *(drone_topic(track.names[d]) for d in shown)):
        assert len(topics[topic]) == track.ticks, topic
    assert len(topics["/events"]) == len(track.events)


def test_location_fixes_are_the_tracks_geodetic_positions_on_the_episode_clock(track, mcap_file):
    topics = read_foxglove(mcap_file)
    geo = track.geodetic()
    expected_ns = SIM_EPOCH_NS + np.round(track.t * 1e9).astype(np.int64)
    for d in range(track.drones):
        fixes = topics.get(drone_topic(track.names[d]), [])
        if not fixes:
            continue
        lla = np.array([[m.latitude, m.longitude, m.altitude] for _, m in fixes])
        np.testing.assert_allclose(lla, geo[:, d], rtol=0, atol=1e-9)
        assert [t for t, _ in fixes] == expected_ns.tolist()
        assert all(m.frame_id == track.names[d] for _, m in fixes)
        assert {kv.key: kv.value for kv in fixes[-1][1].metadata}["team"] == track.team[d]
        i = track.ticks // 2
        assert math.isclose(fixes[i][1].heading, heading_rad(track.quat[i, d]), abs_tol=1e-9)
        v = fixes[i][1].velocity  # ENU
        np.testing.assert_allclose([v.y, v.x, -v.z], track.vel[i, d], atol=1e-5)


def test_transforms_hang_each_body_frame_from_ned_below_enu(track, mcap_file):
    tfs = read_foxglove(mcap_file)["/tf"]
    first = tfs[0][1].transforms
    enu_ned = first[0]
    assert (enu_ned.parent_frame_id, enu_ned.child_frame_id) == ("enu", "ned")
    q = enu_ned.rotation  # rotates NED's north (1, 0, 0) onto ENU's y axis, down onto -z
    rot = np.array([[1 - 2 * (q.y**2 + q.z**2), 2 * (q.x * q.y - q.z * q.w), 2 * (q.x * q.z + q.y * q.w)],
                    [2 * (q.x * q.y + q.z * q.w), 1 - 2 * (q.x**2 + q.z**2), 2 * (q.y * q.z - q.x * q.w)],
                    [2 * (q.x * q.z - q.y * q.w), 2 * (q.y * q.z + q.x * q.w), 1 - 2 * (q.x**2 + q.y**2)]])
    np.testing.assert_allclose(rot @ [1, 0, 0], [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(rot @ [0, 0, 1], [0, 0, -1], atol=1e-9)
    i = track.ticks - 1
    body = {tf.child_frame_id: tf for tf in tfs[i][1].transforms[1:]}
    for d, name in enumerate(track.names):
        if name in body:
            tf = body[name]
            assert tf.parent_frame_id == "ned"
            np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], track.pos[i, d], atol=1e-4)
            np.testing.assert_allclose([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z], track.quat[i, d], atol=1e-6)


def test_scene_draws_drones_trails_and_zones_and_logs_the_events(track, mcap_file):
    topics = read_foxglove(mcap_file)
    entities = {e.id: e for e in topics["/scene"][-1][1].entities}
    zone = next(z for z in track.zones if z.kind == "civilian")
    civ = next(e for k, e in entities.items() if k.endswith("/civilian"))
    c = civ.cylinders[0]
    assert (c.pose.position.x, c.pose.position.y) == pytest.approx(zone.circle_ner[:2]) and c.size.x == pytest.approx(2 * zone.circle_ner[2])
    ceiling = entities["zone/ceiling"].lines[0]
    assert all(p.z == pytest.approx(-track.ceiling_m) for p in ceiling.points)
    for name in track.names:
        if drone_topic(name) in topics:
            assert entities[f"drone/{name}"].frame_id == name and entities[f"drone/{name}"].frame_locked
            assert entities[f"trail/{name}"].lines[0].points
    logs = [m for _, m in topics["/events"]]
    assert [m.message for m in logs] == [e.text for e in sorted(track.events, key=lambda e: e.t)]
    assert sum(m.name.startswith("episode/") for m in logs) == 1  # how it ended


def test_the_file_is_reproducible_and_the_epoch_moves_every_stamp(track, mcap_file):
    assert track_mcap(track) == mcap_file.read_bytes()
    later = track_mcap(track, epoch_ns=SIM_EPOCH_NS + 10**9)
    assert later != mcap_file.read_bytes()


def test_hud_frame_is_an_rgb_picture_of_the_episode(track):
    frame = hud_frame(track, track.ticks // 2)
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[:2] == (600, 960)
    # Not blank: many colours, and both team colours on the map.
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    blue = np.all(np.abs(frame.astype(int) - [0x26, 0x73, 0xFF]) < 10, axis=-1).sum()
    red = np.all(np.abs(frame.astype(int) - [0xFF, 0x33, 0x33]) < 10, axis=-1).sum()
    assert blue > 100 and red > 100
    assert not np.array_equal(frame, hud_frame(track, 0))  # the picture moves with the tick
    with pytest.raises(IndexError):
        hud_frame(track, track.ticks)


def test_gif_has_the_subsampled_frame_count(track, tmp_path):
    path = write_gif(track, tmp_path / "episode.gif", fps=5, max_frames=12)
    ticks = gif_ticks(track, 12)
    assert len(ticks) == 12 and ticks[0] == 0 and ticks[-1] == track.ticks - 1
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 12
        assert gif.info["duration"] == 200  # ms per frame at 5 fps
    assert [p.name for p in tmp_path.iterdir()] == ["episode.gif"]  # no temporary left behind
    with pytest.raises(ValueError):
        write_gif(track, tmp_path / "x.gif", fps=0)
