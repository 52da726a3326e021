"""Replay from the audit log: gate episodes of every stage of a run fly again to the recorded
trajectory digests; a tampered actor file or a bad episode index is refused."""

from __future__ import annotations

import random
import shutil
import textwrap
from pathlib import Path

import pytest

from defoneos_mava.curriculum.replay import gate_records, replay_episode
from defoneos_mava.curriculum.runner import RunOptions, StageFailed, run
from defoneos_mava.errors import UserError

TINY = "{num_worlds: 8, rollout_len: 10, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}"


def _curriculum(tmp: Path, stages: list[tuple[str, str]]) -> Path:
    body = "name: replay-test\nseed: 3\nstages:\n"
    for i, (sid, env) in enumerate(stages):
        body += textwrap.indent(textwrap.dedent(f"""
            - id: {sid}
              env: {env}
              episodes: 16
              extra_episodes: 0
              success_threshold: 1.0
              eval_episodes: 12
              init_from: {stages[i - 1][0] if i else 'null'}
              overrides:
                learner: {TINY}
                env: {{episode_ticks: 60}}
        """), "  ")
    path = tmp / "cur.yaml"
    path.write_text(body)
    return path


@pytest.fixture(scope="module")
def two_stage_run(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("replay")
    cur = _curriculum(tmp, [("s1", "hover-v0"), ("s2", "waypoint-v0")])
    out = tmp / "run"
    with pytest.raises(StageFailed):  # threshold 1.0 with a tiny budget: s1 fails its gate, by design
        run(RunOptions(curriculum=cur, output=out, progress=False, stages="s1"))
    # The second stage starts from the first's networks even though s1 failed its gate.
    shutil.copy(out / "stages" / "s1.npz", tmp / "s1.npz")
    out2 = tmp / "run2"
    (out2 / "stages").mkdir(parents=True)
    shutil.copy(tmp / "s1.npz", out2 / "stages" / "s1.npz")
    with pytest.raises(StageFailed):
        run(RunOptions(curriculum=cur, output=tmp / "run3", progress=False, stages="s2", from_run=out2))
    return tmp


def test_gate_episodes_of_each_stage_replay_to_their_recorded_digests(two_stage_run):
    rng = random.Random(0)
    for run_dir in (two_stage_run / "run", two_stage_run / "run3"):
        records = gate_records(run_dir)
        assert records and all(len(r["replay"]["episodes"]) == 12 for r in records)
        episode = rng.randrange(12)
        result = replay_episode(run_dir, episode)
        assert result.matches, result
        assert result.replayed_return == pytest.approx(result.recorded_return, abs=0.0)
        digests = {e["digest"] for e in records[-1]["replay"]["episodes"]}
        assert len(digests) == 12  # different seeds, different trajectories


def test_replay_refuses_a_tampered_actor_file_and_a_bad_index(two_stage_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(two_stage_run / "run", copy)
    with pytest.raises(UserError, match="episodes 0 to 11"):
        replay_episode(copy, 12)
    record = gate_records(copy)[-1]
    actor = copy / record["replay"]["actor_file"]
    data = bytearray(actor.read_bytes())
    data[-20] ^= 0xFF
    actor.write_bytes(bytes(data))
    with pytest.raises(UserError, match="differs from the audited one"):
        replay_episode(copy, 0)


def test_replay_cli_exit_codes(two_stage_run, capsys):
    from defoneos_mava.replay import main

    with pytest.raises(SystemExit) as done:
        main([str(two_stage_run / "run"), "--episode", "5", "--alone"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("MATCH: s1 gate attempt 1 episode 5") and "alone:" in out
    with pytest.raises(SystemExit) as done:
        main([str(two_stage_run / "nope"), "--episode", "0"])
    assert done.value.code == 2


def test_replay_cli_writes_the_episode_as_czml_and_a_viewer_folder(two_stage_run, tmp_path, capsys):
    import json
    import os

    from defoneos_mava.replay import main
    from defoneos_mava.views.viewer import CZML_NAME, default_dist

    out = tmp_path / "episode-5.czml"
    # The viewer folder needs the built page (scripts/viewer); DEFONEOS_SKIP_BROWSER=1 marks a
    # machine without npm, where only the CZML is checked.
    viewer = None if os.environ.get("DEFONEOS_SKIP_BROWSER") == "1" and not (default_dist() / "index.html").is_file() else tmp_path / "viewer"
    with pytest.raises(SystemExit) as done:
        main([str(two_stage_run / "run"), "--episode", "5", "--czml", str(out), *(["--viewer", str(viewer)] if viewer else [])])
    assert done.value.code == 0  # the digest check still decides the exit status
    printed = capsys.readouterr().out
    assert printed.startswith("MATCH: s1 gate attempt 1 episode 5") and f"czml: {out}" in printed
    packets = json.loads(out.read_text())
    assert packets[0]["id"] == "document" and packets[0]["name"] == "s1 gate attempt 1 episode 5"
    assert "no geodetic anchor" in packets[0]["description"]  # stage envs hang from lat 0, lon 0
    drones = [p for p in packets if p["id"].startswith("drone/")]
    assert drones and {p["id"] for p in drones} >= {"drone/blue-0"}
    ticks = len(drones[0]["position"]["cartographicDegrees"]) // 4
    assert 2 <= ticks <= 61 and all(len(p["position"]["cartographicDegrees"]) == ticks * 4 for p in drones)
    assert any(p["id"].startswith("event/") for p in packets)  # at least the episode's end
    if viewer:
        assert (viewer / CZML_NAME).read_text() == out.read_text() and (viewer / "Cesium" / "Cesium.js").is_file()
        assert f"viewer: {viewer}" in printed and "index.html?czml=episode.czml" in printed


COUNTER_DRONE_STAGES = [  # curricula/counter-drone-v1.yaml's seven stage envs
    ("s1_hover", "hover-v0"), ("s2_waypoint", "waypoint-v0"), ("s3_formation", "formation-v0"), ("s4_search", "search-v0"),
    ("s5_payload", "payload-v0"), ("s6_selfplay", "selfplay-v0"), ("s7_bvr", "bvr-v0"),
]


@pytest.mark.slow
@pytest.mark.parametrize("stage_id, env_id", COUNTER_DRONE_STAGES)
def test_a_random_gate_episode_of_every_curriculum_stage_replays(tmp_path, stage_id, env_id):
    """Every family the curriculum trains (self-play's opponent pool and bvr's identification
    included): a tiny run of that stage alone, then random gate episodes replayed to their
    recorded digests."""
    cur = _curriculum(tmp_path, [(stage_id, env_id)])
    with pytest.raises(StageFailed):  # threshold 1.0 on a tiny budget: the gate fails, its record stays
        run(RunOptions(curriculum=cur, output=tmp_path / "run", progress=False))
    records = gate_records(tmp_path / "run")
    assert records and records[-1]["stage"] == stage_id
    rng = random.Random(stage_id)
    for episode in rng.sample(range(12), 2):
        result = replay_episode(tmp_path / "run", episode)
        assert result.matches, result
