"""The side-by-side baseline: a missing simulator is one clear error that writes nothing, and
(slow) both baselines really run beside our backend and the ratio is ours over theirs."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from defoneos_mava.bench import baseline

SRC = Path(__file__).resolve().parents[1] / "src"


def _run_with_broken(tmp_path: Path, sims: str, broken: list[str]) -> subprocess.CompletedProcess:
    """Run the command with the named packages made unimportable (a shadowing package that raises
    ImportError), so the path is tested whether or not they are installed here."""
    shadow = tmp_path / "shadow"
    for name in broken:
        (shadow / name).mkdir(parents=True)
        (shadow / name / "__init__.py").write_text(f"raise ImportError('{name} is hidden by the test')\n")
    out_dir = tmp_path / "out"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.pathsep.join([str(shadow), str(SRC)])}
    return subprocess.run(
        [sys.executable, "-m", "defoneos_mava.bench", "baseline", "--sims", sims, "--drones", "1", "--total", "2", "--ticks", "1", "--repeats", "1", "--output", str(out_dir)],
        capture_output=True, text=True, env=env, timeout=120,
    )


def test_missing_simulator_is_one_clear_error_and_writes_nothing(tmp_path):
    out = _run_with_broken(tmp_path, "vmas,crazyflow", ["vmas", "crazyflow"])
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and out.stderr.count("error:") == 1
    for needed in ("--sims", "vmas==1.5.2", "crazyflow==0.4.0", "requirements-baselines.lock", "CPU-only"):
        assert needed in out.stderr, (needed, out.stderr)
    assert not (tmp_path / "out").exists()  # not even the folder: no partial output


def test_only_the_missing_simulator_is_named(tmp_path):
    # crazyflow is hidden, vmas is not asked for: the message names crazyflow alone.
    out = _run_with_broken(tmp_path, "crazyflow", ["crazyflow"])
    assert out.returncode == 2 and "crazyflow==0.4.0" in out.stderr and "vmas==" not in out.stderr
    assert not (tmp_path / "out").exists()


def test_unknown_simulator_is_rejected():
    with pytest.raises(baseline.UserError, match="genesis"):
        baseline.parse_sims("vmas,genesis")


def test_missing_reports_only_what_fails_to_import():
    def importer(name: str):
        if name == "vmas":
            raise ModuleNotFoundError(name)

    assert baseline.missing(["vmas", "crazyflow"], importer) == ["vmas"]


def test_crazyflow_refusing_scipy_is_one_clear_error():
    def importer(name: str):
        raise RuntimeError("scipy has already been imported and the 'SCIPY_ARRAY_API' environment variable has not been set")

    with pytest.raises(baseline.UserError, match="SCIPY_ARRAY_API=1"):
        baseline.missing(["crazyflow"], importer)


def test_ratio_is_ours_over_theirs_at_matched_sizes():
    ours = {"drones_per_world": 4, "worlds": 8, "drone_ticks_per_s": 300.0}
    theirs = {"sim": "vmas", "drones_per_world": 4, "worlds": 8, "drone_ticks_per_s": 100.0}
    assert baseline.ratio(ours, theirs)["ours_over_theirs"] == 3.0
    with pytest.raises(AssertionError):
        baseline.ratio(ours, {**theirs, "worlds": 9})


def test_grid_keeps_drones_apart():
    xy = baseline.grid_xy(5)
    assert len(set(xy)) == 5
    assert min(math.dist(a, b) for i, a in enumerate(xy) for b in xy[i + 1:]) >= 5.0


@pytest.mark.slow
def test_both_baselines_run_beside_ours(tmp_path):
    # A fresh process, as a user runs it: crazyflow refuses to import into a process that has
    # imported scipy without SCIPY_ARRAY_API=1, which the command sets before anything else.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(SRC)}
    args = ["baseline", "--sims", "vmas,crazyflow", "--drones", "2", "--total", "8", "--ticks", "2", "--repeats", "2", "--output", str(tmp_path), "--machine", "test"]
    # cwd: crazyflow's MuJoCo writes MUJOCO_LOG.TXT where it runs.
    out = subprocess.run([sys.executable, "-m", "defoneos_mava.bench", *args], capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads((tmp_path / "baseline-test.json").read_text())
    assert result["benchmark"] == "baseline" and set(result["computes"]) == {"ours", "vmas", "crazyflow"}
    (ours,) = result["ours"]
    assert ours["backend"] == "jax" and ours["finite"] and ours["worlds"] == 4
    assert {r["sim"] for r in result["rows"]} == {"vmas", "crazyflow"}
    for r in result["rows"]:
        assert r["finite"] and r["worlds"] == 4 and r["drones_per_world"] == 2
        assert math.isfinite(r["drone_ticks_per_s"]) and r["drone_ticks_per_s"] > 0
        assert r["drone_ticks_per_s"] == pytest.approx(8 * 2 / r["median_s"])
        assert r["mean_displacement_m"] > 0  # the drones were really advanced
    assert next(r for r in result["rows"] if r["sim"] == "crazyflow")["steps_per_tick"] == 25
    for q in result["ratios"]:
        theirs = next(r for r in result["rows"] if r["sim"] == q["sim"])
        assert q["ours_over_theirs"] == pytest.approx(ours["drone_ticks_per_s"] / theirs["drone_ticks_per_s"])


def test_table_renders_a_baseline_file(tmp_path):
    from defoneos_mava.bench.table import update_readme

    env = {"device_kind": "cpu", "platform": "cpu", "cpu_model": "Test CPU", "cpu_count": 2, "jax": "0.11.2"}
    row = {"sim": "vmas", "version": "1.5.2", "device": "cpu", "drones_per_world": 2, "worlds": 4, "drones_in_flight": 8, "drone_ticks_per_s": 50.0}
    q = baseline.ratio({"drones_per_world": 2, "worlds": 4, "drone_ticks_per_s": 200.0}, row)
    result = {"machine": "test", "commit": "abc", "environment": env, "rows": [row], "ratios": [q]}
    (tmp_path / "baseline-test.json").write_text(json.dumps(result))
    text = update_readme(tmp_path).read_text()
    assert "### baseline: test" in text and "| vmas 1.5.2 | cpu | 2 | 4 | 8 | 50 | 200 | 4x |" in text
