"""views.Track: an episode recorded tick by tick matches the rollout the evaluation flies."""

from pathlib import Path

import jax
import numpy as np

from defoneos_mava.envs.rollout import run_episode
from defoneos_mava.scenario.build import build_env, load_scenario
from defoneos_mava.views import record_episode

ROOT = Path(__file__).resolve().parents[1]


def test_track_of_an_intercept_scenario_matches_its_rollout():
    loaded = load_scenario(ROOT / "scenarios" / "scn-006-heathrow-swarm.yaml")
    env, params = build_env(loaded)
    policy = lambda s, k: env.task.scripted_policy(s)
    key = jax.random.fold_in(jax.random.PRNGKey(0), 3)
    o = loaded.scenario.origin
    track = record_episode(env, params, policy, key, title="scn-006", origin=(o.lat, o.lon, o.alt_m))
    final = jax.device_get(run_episode(env, params, policy, key, int(params.episode_ticks)))
    assert track.ticks == int(final.step) + 1  # the reset state, then every step to the end
    # The same loop and keys; XLA fuses the recording program differently, so the floats agree to
    # rounding, not bit for bit (a track is a view; the trajectory digest is the audit check).
    np.testing.assert_allclose(track.pos[-1], np.asarray(final.sim.pos), rtol=1e-5, atol=1e-3)
    assert track.team.count("blue") == env.n_agents and track.team.count("red") == env.n_adversaries
    assert [z.kind for z in track.zones] == ["civilian"] and track.ceiling_m == 150.0
    captures = [e for e in track.events if e.kind == "intercept_rogue"]
    assert len(captures) == int(round(float(final.metrics["signal_totals"]["capture"]))) > 0
    end = [e for e in track.events if e.drone == -1]
    assert len(end) == 1 and end[0].kind == ("success" if bool(final.success) else "failure" if bool(final.done) else "time_limit")
    lat, lon, alt = track.geodetic()[0, 0]
    assert abs(lat - o.lat) < 0.05 and abs(lon - o.lon) < 0.05 and not track.origin_is_default
