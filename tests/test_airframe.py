"""Airframes as data: built-ins load, derived quantities are right, randomisation stays in its
ranges, and every kind of bad file ends in one clear line naming the file and field."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from defoneos_mava.errors import UserError
from defoneos_mava.sim import airframe as afm
from defoneos_mava.sim import simulator as sim

BUILTIN = Path(afm.__file__).parent / "airframes" / "strix.yaml"


def test_builtins_load_with_sane_thrust_to_weight():
    for name, lo, hi in (("crazyflie", 1.8, 3.0), ("strix", 4.0, 5.0)):
        spec = afm.load_airframe(name)
        ratio = 4 * spec.max_rotor_thrust / (spec.mass * afm.GRAVITY)
        assert lo < ratio < hi, (name, ratio)


def test_mixer_inverts_the_allocation_and_torque_signs_follow_frd():
    af = afm.airframe_params(afm.load_airframe("strix"))
    alloc = afm.allocation_matrix(af.rotor_x, af.rotor_y, af.rotor_dir, af.km)
    np.testing.assert_allclose(np.asarray(af.mixer[0] @ alloc[0]), np.eye(4), atol=1e-5)
    # More thrust on the front rotors pitches the nose up (+pitch about FRD y).
    front = np.asarray(af.rotor_x[0]) > 0
    wrench = np.asarray(alloc[0]) @ np.where(front, 2.0, 1.0)
    assert wrench[2] > 0 and abs(wrench[1]) < 1e-9 and abs(wrench[3]) < 1e-9
    # More thrust on the ccw rotors yaws the body right (+z FRD).
    ccw = np.asarray(af.rotor_dir[0]) > 0
    wrench = np.asarray(alloc[0]) @ np.where(ccw, 2.0, 1.0)
    assert wrench[3] > 0


def test_randomisation_stays_within_its_ranges():
    spec = afm.load_airframe("crazyflie")
    nominal = afm.airframe_params([spec] * 64)
    ranges = afm.randomization_ranges([spec] * 64)
    drawn = afm.randomize(nominal, ranges, jax.random.PRNGKey(0))
    ratio = np.asarray(drawn.mass / nominal.mass)
    assert ratio.min() >= 1 - spec.randomization.mass - 1e-6 and ratio.max() <= 1 + spec.randomization.mass + 1e-6
    assert ratio.std() > 0.01
    inertia = np.asarray(drawn.inertia / nominal.inertia)
    assert inertia.min() >= 0.7 - 1e-6 and inertia.max() <= 1.3 + 1e-6
    # Derived quantities follow the drawn values.
    alloc = afm.allocation_matrix(drawn.rotor_x, drawn.rotor_y, drawn.rotor_dir, drawn.km)
    np.testing.assert_allclose(np.asarray(jnp.einsum("dij,djk->dik", drawn.mixer, alloc)), np.broadcast_to(np.eye(4), (64, 4, 4)), atol=1e-4)


def write_mutation(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load(BUILTIN.read_text())
    mutate(data)
    path = tmp_path / "airframe.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


MISTAKES = {
    "unknown key": (lambda d: d.update(masss=1.0), "masss"),
    "wrong type": (lambda d: d.update(mass="heavy"), "mass"),
    "negative mass": (lambda d: d.update(mass=-1.0), "mass"),
    "three rotors": (lambda d: d.update(rotors=d["rotors"][:3]), "rotors"),
    "bad spin": (lambda d: d["rotors"][0].update(direction="sideways"), "rotors.0.direction"),
    "cannot hover": (lambda d: d.update(mass=20.0), "max_rotor_speed"),
    "unphysical inertia": (lambda d: d.update(inertia=[0.01, 0.01, 0.5]), "inertia"),
    "battery order": (lambda d: d["battery"].update(cell_voltage_empty=4.3), "battery"),
    "unknown PX4 parameter": (lambda d: d["controller"].update(MC_ROLLRATE_Q=1.0), "controller"),
    "randomisation too wide": (lambda d: d["randomization"].update(mass=0.9), "randomization.mass"),
    "missing field": (lambda d: d.pop("crash_speed"), "crash_speed"),
}


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_bad_airframe_raises_one_user_error_naming_file_and_field(tmp_path, mistake):
    mutate, field = MISTAKES[mistake]
    path = write_mutation(tmp_path, mutate)
    with pytest.raises(UserError) as info:
        afm.load_airframe(path)
    err = info.value
    assert err.file == str(path)
    assert err.field == field
    assert err.line is not None and err.line >= 1


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", "defoneos_mava.sim", *args], capture_output=True, text=True, env=env, timeout=120)


def test_cli_reports_a_bad_airframe_in_one_line_without_traceback(tmp_path):
    path = write_mutation(tmp_path, lambda d: d.update(mass=-2.0))
    out = run_cli("airframe", str(path))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1
    assert str(path) in lines[0] and "mass" in lines[0] and "Fix:" in lines[0]
    assert out.stdout == ""


def test_cli_reports_invalid_yaml_with_its_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nmass: [1, 2\ninertia: 3\n")
    out = run_cli("airframe", str(path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"{path}:" in out.stderr and "not valid YAML" in out.stderr


def test_cli_describes_a_good_airframe():
    out = run_cli("airframe", "strix")
    assert out.returncode == 0, out.stderr
    assert "thrust/weight 4.53" in out.stdout


def test_unknown_airframe_name_is_a_user_error():
    with pytest.raises(UserError, match="unknown airframe"):
        afm.load_airframe("hummingbird")


def test_physics_rate_below_200_hz_is_refused():
    with pytest.raises(UserError, match="below 200 Hz") as info:
        sim.make_params(sim.SimConfig(n_drones=1, substeps=5), "strix", dt=0.05)
    assert info.value.field == "substeps"
