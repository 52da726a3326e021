"""``python -m defoneos_mava.evaluate ... --record DIR``: the first K evaluation episodes as
Foxglove MCAP files, with the evaluation's own keys; bad arguments fail before anything flies."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from foxglove_check import read_foxglove

from defoneos_mava import evaluate
from defoneos_mava.curriculum import evaluation
from defoneos_mava.envs.core import TICK_S
from defoneos_mava.views.foxglove import SIM_EPOCH_NS

PAIR = Path(__file__).parent / "data" / "scn-formation-pair.yaml"  # 2 drones, 20 s episodes


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_record_writes_the_first_episodes_with_the_evaluations_keys(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(evaluation, "BATCH", 2)  # 2 worlds per jitted call, not 64
    data = yaml.safe_load(PAIR.read_text())
    data["episode"] = {**data["episode"], "duration_s": 4.0}  # short episodes: the compiles are the cost
    short = tmp_path / PAIR.name
    short.write_text(yaml.safe_dump(data, sort_keys=False))
    report, record = tmp_path / "report", tmp_path / "fox"
    evaluate.main(["--scripted", "--scenario", str(short), "--episodes", "3", "--seed", "4", "--report", str(report), "--record", str(record), "--record-episodes", "2"])
    assert sorted(p.name for p in record.iterdir()) == ["episode-0.mcap", "episode-1.mcap"]
    assert "telemetry of 2 episode(s) for Foxglove" in capsys.readouterr().out
    results = json.loads((report / "evaluation.json").read_text())["episode_results"]
    paths = []
    for i in range(2):
        topics = read_foxglove(record / f"episode-{i}.mcap")
        assert set(topics) == {"/drones/blue-0/fix", "/drones/blue-1/fix", "/tf", "/scene", "/events"}
        fixes = topics["/drones/blue-0/fix"]
        # The recorded episode is the evaluated one: its length, and how it ended.
        assert len(fixes) == round(results[i]["seconds"] / TICK_S) + 1 == len(topics["/tf"]) == len(topics["/scene"])
        assert fixes[0][0] == SIM_EPOCH_NS and abs(fixes[0][1].latitude - 47.397742) < 0.01
        ends = [m.name for _, m in topics["/events"] if m.name.startswith("episode/")]
        assert ends == ["episode/success"] if results[i]["success"] else ends in (["episode/failure"], ["episode/time_limit"])
        paths.append(np.array([[m.latitude, m.longitude] for _, m in topics["/drones/blue-1/fix"]]))
    # Episodes 0 and 1 fly different keys: the follower's paths differ.
    t = min(len(p) for p in paths)
    assert not np.allclose(paths[0][:t], paths[1][:t], rtol=0, atol=1e-7)


@pytest.mark.parametrize("extra, field", [
    (["--record-episodes", "0"], "--record-episodes: must be at least 1"),
    (["--record-episodes", "3"], "--record-episodes: 3 episodes to record but only 2 evaluated"),
])
def test_bad_record_counts_fail_before_flying(tmp_path, capsys, extra, field):
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--scripted", "--scenario", str(PAIR), "--episodes", "2", "--report", str(tmp_path / "r"), "--record", str(tmp_path / "fox"), *extra])
    assert ex.value.code == 2
    assert field in _error_line(capsys)
    assert not (tmp_path / "r").exists() and not (tmp_path / "fox").exists()


def test_record_episodes_without_record_fails(tmp_path, capsys):
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--scripted", "--scenario", str(PAIR), "--episodes", "2", "--report", str(tmp_path / "r"), "--record-episodes", "1"])
    assert ex.value.code == 2 and "--record-episodes: needs --record" in _error_line(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only folders")
def test_unwritable_record_folder_fails_cleanly(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(SystemExit) as ex:
            evaluate.main(["--scripted", "--scenario", str(PAIR), "--episodes", "2", "--report", str(tmp_path / "r"), "--record", str(locked / "fox")])
    finally:
        locked.chmod(0o700)
    assert ex.value.code == 2
    line = _error_line(capsys)
    assert str(locked / "fox") in line and "--record" in line
    assert not (tmp_path / "r").exists()


def test_record_folder_that_is_a_file_fails_cleanly(tmp_path, capsys):
    taken = tmp_path / "fox"
    taken.write_text("not a folder")
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--scripted", "--scenario", str(PAIR), "--episodes", "2", "--report", str(tmp_path / "r"), "--record", str(taken)])
    assert ex.value.code == 2
    line = _error_line(capsys)
    assert str(taken) in line and "not a folder" in line
    assert not (tmp_path / "r").exists()


def test_record_folder_that_cannot_be_created_fails_cleanly(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder would go")
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--scripted", "--scenario", str(PAIR), "--episodes", "2", "--report", str(tmp_path / "r"), "--record", str(blocker / "fox")])
    assert ex.value.code == 2
    line = _error_line(capsys)
    assert str(blocker / "fox") in line and "cannot create the folder" in line
    assert not (tmp_path / "r").exists()
