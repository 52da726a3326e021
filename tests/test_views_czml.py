"""views.czml: an episode as a CZML document (read back by czml3 and by CesiumJS itself in
headless Chromium), the offline viewer folder, and their refusals."""

from __future__ import annotations

import dataclasses
import functools
import http.server
import io
import json
import os
import threading
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from defoneos_mava.errors import UserError
from defoneos_mava.scenario.build import build_env, load_scenario
from defoneos_mava.views import Zone, record_episode
from defoneos_mava.views.czml import EVENT_AFTER_S, EVENT_BEFORE_S, TEAM_RGBA, ZONE_RGBA, CzmlOptions, check_output_file, track_to_czml, write_czml
from defoneos_mava.views.viewer import CZML_NAME, check_dist, default_dist, write_viewer

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync",
                 # WebGL on the CPU (SwiftShader): recent Chromium offers it only when asked.
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    """scn-006 with a geofence and a no-fly zone added (no shipped scenario has all three kinds
    of zone) and a 20 s episode."""
    doc = yaml.safe_load((ROOT / "scenarios" / "scn-006-heathrow-swarm.yaml").read_text())
    doc["environment"]["geofence"] = [{"lat": 51.4760, "lon": -0.4660, "alt_m": 0}, {"lat": 51.4760, "lon": -0.4460, "alt_m": 0},
                                      {"lat": 51.4640, "lon": -0.4460, "alt_m": 0}, {"lat": 51.4640, "lon": -0.4660, "alt_m": 0}]
    doc["environment"]["no_fly_zones"] = [{"lat": 51.4730, "lon": -0.4500, "radius_m": 40, "name": "fuel farm"}]
    doc["episode"]["duration_s"] = 20
    path = tmp_path_factory.mktemp("czml") / "scn-006-zones.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.fixture(scope="module")
def track(scenario):
    loaded = load_scenario(scenario)
    env, params = build_env(loaded)
    o = loaded.scenario.origin
    return record_episode(env, params, lambda s, k: env.task.scripted_policy(s), jax.random.PRNGKey(0), title="scn-006 with zones", origin=(o.lat, o.lon, o.alt_m))


def _packets(text: str) -> dict[str, dict]:
    packets = json.loads(text)
    ids = [p["id"] for p in packets]
    assert len(ids) == len(set(ids)), "packet ids must be unique"
    return {p["id"]: p for p in packets}


def _interval_s(interval: str, epoch: str = "2026-01-01T12:00:00") -> tuple[float, float]:
    import datetime as dt

    base = dt.datetime.fromisoformat(epoch).replace(tzinfo=dt.timezone.utc)
    start, end = (dt.datetime.fromisoformat(x.replace("Z", "+00:00")) for x in interval.split("/"))
    return (start - base).total_seconds(), (end - base).total_seconds()


def test_czml_document_of_an_episode(track):
    text = track_to_czml(track)
    from czml3 import Document

    Document.model_validate_json(text)  # czml3's own models read it back
    packets = _packets(text)
    first = json.loads(text)[0]
    assert first["id"] == "document" and first["version"] == "1.0" and first["name"] == "scn-006 with zones"
    clock = first["clock"]
    assert _interval_s(clock["interval"]) == pytest.approx((0.0, float(track.t[-1]))) and clock["multiplier"] == 1.0

    drones = {k: p for k, p in packets.items() if k.startswith("drone/")}
    assert sorted(drones) == sorted(f"drone/{n}" for n in track.names)
    geo = track.geodetic()
    for d, name in enumerate(track.names):
        p = drones[f"drone/{name}"]
        samples = np.asarray(p["position"]["cartographicDegrees"]).reshape(-1, 4)
        assert samples.size == track.ticks * 4
        np.testing.assert_allclose(samples[:, 0], track.t, atol=1e-3)
        np.testing.assert_allclose(samples[:, 1:3], geo[:, d][:, [1, 0]], atol=1e-8)  # lon, lat: rounded to 1e-8 degrees
        np.testing.assert_allclose(samples[:, 3], geo[:, d, 2], atol=6e-4)  # height, to the millimetre
        rgba = TEAM_RGBA[track.team[d]]
        assert p["point"]["color"]["rgba"] == list(rgba) and p["path"]["material"]["solidColor"]["color"]["rgba"] == list(rgba)
        assert p["label"]["text"] == name and p["label"]["fillColor"]["rgba"] == list(rgba)
        on = np.nonzero(track.flying[:, d])[0]
        assert _interval_s(p["availability"]) == pytest.approx((track.t[on[0]], track.t[on[-1]]))
    assert TEAM_RGBA["blue"] != TEAM_RGBA["red"]

    events = [p for k, p in packets.items() if k.startswith("event/")]
    assert len(events) == len(track.events) and any(e.kind == "intercept_rogue" for e in track.events)
    for event, p in zip(track.events, sorted(events, key=lambda p: p["id"])):
        assert p["id"].endswith("/" + event.kind) and p["description"] == event.text
        start, end = _interval_s(p["availability"])
        assert start == pytest.approx(max(0.0, event.t - EVENT_BEFORE_S)) and end == pytest.approx(min(track.t[-1], event.t + EVENT_AFTER_S))
        if event.drone >= 0:  # the marker sits on its drone at the event's tick
            k = int(np.argmin(np.abs(track.t - event.t)))
            np.testing.assert_allclose(p["position"]["cartographicDegrees"], geo[k, event.drone][[1, 0, 2]], atol=1e-9)

    zones = {k.split("/")[-1]: p for k, p in packets.items() if k.startswith("zone/")}
    assert sorted(zones) == ["civilian", "geofence", "no_fly"]
    fence = zones["geofence"]["polygon"]
    assert len(fence["positions"]["cartographicDegrees"]) == 4 * 3 and fence["extrudedHeight"] == pytest.approx(track.ceiling_m) == 150.0
    lon, lat, _ = fence["positions"]["cartographicDegrees"][:3]
    assert (lat, lon) == pytest.approx((51.4760, -0.4660), abs=1e-6)
    assert zones["no_fly"]["ellipse"]["semiMajorAxis"] == 40.0 and zones["civilian"]["ellipse"]["semiMinorAxis"] == 30.0
    colours = {kind: tuple(p.get("polygon", p.get("ellipse"))["material"]["solidColor"]["color"]["rgba"]) for kind, p in zones.items()}
    assert colours == ZONE_RGBA and len(set(colours.values())) == 3
    assert len(packets) == 1 + track.drones + len(track.events) + len(track.zones)
    assert track_to_czml(track) == text  # the same track, the same document


def test_a_crashed_drone_is_shown_until_its_crash_and_an_absent_one_not_at_all(track):
    flying = track.flying.copy()
    flying[120:, 3] = False  # blue-3 falls out of the sky at tick 120
    flying[:, 5] = False  # blue-5 never takes part (a slot the scenario leaves empty)
    open_air = dataclasses.replace(track, flying=flying, ceiling_m=None, zones=(Zone("civilian", circle_ner=(10.0, 20.0, 15.0)),))
    packets = _packets(track_to_czml(open_air, CzmlOptions(multiplier=4.0)))
    assert json.loads(track_to_czml(open_air, CzmlOptions(multiplier=4.0)))[0]["clock"]["multiplier"] == 4.0
    assert _interval_s(packets[f"drone/{track.names[3]}"]["availability"]) == pytest.approx((0.0, track.t[119]))
    assert "crashed" in packets[f"drone/{track.names[3]}"]["description"]
    assert f"drone/{track.names[5]}" not in packets
    ellipse = packets["zone/00/civilian"]["ellipse"]
    # No ceiling: the zone reaches above the highest drone rather than being a flat disc.
    assert ellipse["extrudedHeight"] > float(track.geodetic()[..., 2].max()) - track.origin[2]


def test_write_czml_refuses_paths_it_cannot_write_and_leaves_nothing_behind(track, tmp_path):
    out = tmp_path / "episode.czml"
    text = write_czml(out, track)
    assert out.read_text() == text and sorted(p.name for p in tmp_path.iterdir()) == ["episode.czml"]
    with pytest.raises(UserError, match="is a folder"):
        check_output_file(tmp_path)
    nested = tmp_path / "new" / "folders" / "x.czml"  # missing folders are made, as for every output
    assert write_czml(nested, track) == nested.read_text()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(UserError, match="exists and is not a folder") as err:
        write_czml(blocker / "x.czml", track)
    assert str(blocker / "x.czml") in str(err.value)
    with pytest.raises(UserError, match="cannot create the folder"):
        write_czml(blocker / "sub" / "x.czml", track)
    with pytest.raises(UserError, match="could not write the CZML|not writable"):
        write_czml(Path("/proc/episode.czml"), track)  # a folder no one can add files to, root included
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_replay_cli_refuses_a_bad_czml_or_viewer_path_before_replaying(tmp_path, capsys):
    from defoneos_mava.replay import main

    # The run folder does not exist either: the output path is checked first, so that is the
    # error, and no replay (minutes on a real run) is wasted on output that cannot be written.
    for extra, expected in (
        (["--czml", str(Path(__file__) / "x.czml")], "CZML output: exists and is not a folder"),
        (["--czml", str(tmp_path)], "is a folder"),
        (["--viewer", str(Path(__file__))], "the viewer folder exists and is not empty"),
    ):
        with pytest.raises(SystemExit) as done:
            main([str(tmp_path / "no-run"), "--episode", "0", *extra])
        assert done.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and expected in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_viewer_cli_refuses_bad_input(tmp_path, capsys):
    from defoneos_mava.views.viewer import main

    bad = tmp_path / "bad.czml"
    for content, expected in (("[{\"id\": \"document\",", "not JSON"), ("{}", "not a CZML document"),
                              ('[{"id": "document", "name": "x", "version": "1.0"}, {"id": "p", "point": {"pixelSize": "big"}}]', "not a valid CZML document")):
        bad.write_text(content)
        with pytest.raises(SystemExit) as done:
            main([str(tmp_path / "v"), "--czml", str(bad)])
        assert done.value.code == 2 and expected in capsys.readouterr().err
    good = tmp_path / "good.czml"
    good.write_text('[{"id": "document", "name": "x", "version": "1.0"}]')
    empty_dist = tmp_path / "dist"
    empty_dist.mkdir()
    with pytest.raises(SystemExit) as done:
        main([str(tmp_path / "v"), "--czml", str(good), "--dist", str(empty_dist)])
    assert done.value.code == 2 and "run scripts/viewer" in capsys.readouterr().err
    assert not (tmp_path / "v").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# --- the page in a real browser --------------------------------------------------------------


def _browser_prerequisites() -> None:
    """The browser test runs everywhere by default and fails when what it needs is missing (CI
    installs both in .ci/run); DEFONEOS_SKIP_BROWSER=1 skips it on a machine without them."""
    if os.environ.get("DEFONEOS_SKIP_BROWSER") == "1":
        pytest.skip("DEFONEOS_SKIP_BROWSER=1: the headless-Chromium test of the viewer is skipped")
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium (or set DEFONEOS_SKIP_BROWSER=1 to skip this test)")
    try:
        check_dist(default_dist())
    except UserError as err:
        pytest.fail(f"{err} (or set DEFONEOS_SKIP_BROWSER=1 to skip this test)")


@pytest.fixture()
def served_viewer(track, tmp_path):
    _browser_prerequisites()
    folder = tmp_path / "viewer"
    write_viewer(folder, track_to_czml(track))
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield folder, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass


@pytest.mark.browser
def test_viewer_plays_the_czml_in_headless_chromium(served_viewer, track, tmp_path):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    folder, base = served_viewer
    packets = json.loads((folder / CZML_NAME).read_text())
    outside: list[str] = []  # any request that leaves this machine: there must be none
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
                                                        viewport={"width": 960, "height": 600})
        try:
            def gate(route):
                if route.request.url.startswith(base + "/"):
                    route.continue_()
                else:
                    outside.append(route.request.url)
                    route.abort()

            context.route("**/*", gate)
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{base}/index.html?czml={CZML_NAME}&t=12")
            page.wait_for_function("window.czmlLoaded || window.czmlError", timeout=60_000)
            assert page.evaluate("window.czmlError") is None, page.evaluate("window.czmlError")
            loaded = page.evaluate("window.czmlLoaded")
            # Every packet but the document's is an entity, under its own id.
            assert loaded["entities"] == len(packets) - 1 and sorted(loaded["ids"]) == sorted(p["id"] for p in packets[1:])
            assert loaded["name"] == track.title
            page.evaluate("window.defoneosViewer.clock.shouldAnimate = false")
            page.wait_for_function("window.defoneosViewer.scene.globe.tilesLoaded", timeout=60_000)
            page.wait_for_timeout(500)  # a few frames with every tile drawn
            # Where CesiumJS puts each drone on the screen now (null: not in view).
            shown = page.evaluate("""(() => {
                const v = window.defoneosViewer, now = v.clock.currentTime;
                return v.dataSources.get(0).entities.values.filter((e) => e.id.startsWith("drone/") && e.isAvailable(now)).map((e) => {
                    const xy = Cesium.SceneTransforms.worldToWindowCoordinates(v.scene, e.position.getValue(now));
                    return [e.id, xy ? [xy.x, xy.y] : null];
                });
            })()""")
            png = page.screenshot(path=str(tmp_path / "viewer.png"))

            page.goto(f"{base}/index.html?czml=missing.czml")
            page.wait_for_function("window.czmlLoaded || window.czmlError", timeout=30_000)
            assert "missing.czml" in page.evaluate("window.czmlError") and page.locator("#status.error").is_visible()

            # A file dropped onto the page replaces the failed one.
            page.evaluate("""(text) => {
                const files = new DataTransfer();
                files.items.add(new File([text], "dropped.czml", {type: "application/json"}));
                document.body.dispatchEvent(new DragEvent("drop", {dataTransfer: files, bubbles: true, cancelable: true}));
            }""", (folder / CZML_NAME).read_text())
            page.wait_for_function("window.czmlLoaded || (window.czmlError && !window.czmlError.includes('missing.czml'))", timeout=30_000)
            assert page.evaluate("window.czmlError") is None and page.evaluate("window.czmlLoaded.entities") == len(packets) - 1
            assert not page.locator("#status.error").is_visible()
        finally:
            context.close()
    assert not outside, f"the offline viewer reached beyond localhost: {outside[:5]}"
    assert not errors, errors
    assert len(shown) == track.drones  # at t = 12 s every drone is in flight
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    assert image.shape == (600, 960, 3) and image.std() > 20.0, "the screenshot is blank"
    # Each drone's marker is drawn where CesiumJS says the drone is, in its team's colour (a
    # marker may sit under another's, so most of each team, not all, must show).
    for team, rgba in TEAM_RGBA.items():
        seen = 0
        for drone_id, xy in shown:
            if xy is None or not drone_id.startswith(f"drone/{team}-"):
                continue
            x, y = int(round(xy[0])), int(round(xy[1]))
            patch = image[max(y - 3, 0):y + 4, max(x - 3, 0):x + 4].reshape(-1, 3)
            seen += bool((np.abs(patch - np.asarray(rgba[:3])).max(axis=-1) < 40).any())
        assert seen >= track.team.count(team) // 2, f"{seen} of the {team} team's markers show in its colour"
