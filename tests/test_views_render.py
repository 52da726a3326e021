"""The Gymnasium and PettingZoo faces' ``render_mode``: "telemetry" draws the HUD of the episode
so far from the states the env saw, "cesium" gives the same Track as CZML, None/"none" draws
nothing, anything else is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from defoneos_mava.envs.wrappers import RENDER_MODES, GymSwarmEnv, SwarmParallelEnv


def test_gym_telemetry_renders_the_episode_so_far():
    env = GymSwarmEnv("hover-v0", render_mode="telemetry")
    assert env.render_mode == "telemetry" and "telemetry" in env.metadata["render_modes"]
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
    env.reset(seed=3)
    first = env.render()
    for _ in range(10):
        env.step(np.array([0.5, 0.0, 0.0, 0.0], np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20  # a picture, not a blank
    assert not np.array_equal(first, frame)  # the clock and the trail moved on
    track = env._renderer._recorder.track()
    assert track.ticks == 11 and track.t[-1] == pytest.approx(0.5) and track.origin_is_default
    env.reset(seed=4)  # a new episode starts a new history
    assert env._renderer._recorder.track().ticks == 1


def test_parallel_env_telemetry_and_none():
    env = SwarmParallelEnv("formation-v0", render_mode="telemetry")
    env.reset(seed=0)
    env.step({a: np.zeros(4, np.float32) for a in env.agents})
    frame = env.render()
    assert frame.shape[2] == 3 and frame.std() > 0
    track = env._renderer._recorder.track()
    assert track.ticks == 2 and track.team.count("blue") == env.env.n_agents
    quiet = SwarmParallelEnv("formation-v0", render_mode="none")
    quiet.reset(seed=0)
    assert quiet.render_mode is None and quiet.render() is None and quiet._renderer._recorder is None


def test_gym_cesium_renders_the_episode_so_far_as_czml():
    env = GymSwarmEnv("hover-v0", render_mode="cesium")
    env.reset(seed=1)
    for _ in range(4):
        env.step(np.zeros(4, np.float32))
    packets = json.loads(env.render())
    assert packets[0]["id"] == "document"
    drones = [p for p in packets if "position" in p and "cartographicDegrees" in p["position"]]
    assert len(drones) == env.env.n_agents
    assert len(drones[0]["position"]["cartographicDegrees"]) == 5 * 4  # 5 ticks of (t, lon, lat, h)


def test_unknown_render_mode_is_refused_by_name():
    assert RENDER_MODES == ("telemetry", "cesium")
    for face in (GymSwarmEnv, SwarmParallelEnv):
        with pytest.raises(ValueError, match=r"render_mode 'rgb_array' is not one of 'telemetry', 'cesium', None, 'none'"):
            face("hover-v0" if face is GymSwarmEnv else "formation-v0", render_mode="rgb_array")
