"""The hand-written JAX path against MuJoCo MJX: same airframe, same controller, same
commands and initial state; MJX does its own rigid-body maths and torque arms from sites."""

from __future__ import annotations

import numpy as np
from conftest import Flight


def attitude_error_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    dot = np.abs(np.sum(qa * qb, axis=-1)).clip(0.0, 1.0)
    return np.degrees(2 * np.arccos(dot))


def test_mjx_and_jax_agree_for_two_seconds(airframe):
    """Two drones, changing commands with yaw, 2 s: positions within 1 cm, attitude within 0.5 deg."""

    def command(t: int) -> np.ndarray:
        phase = (t // 10) % 4
        table = np.array(
            [
                [[3.0, -1.0, -1.0, 0.8], [0.0, 2.0, 0.5, -1.2]],
                [[-2.0, 1.5, 0.5, -0.5], [1.0, -1.0, -1.0, 1.0]],
                [[0.5, 3.0, 0.0, 1.5], [-3.0, 0.0, 0.3, 0.0]],
                [[0.0, 0.0, -2.0, -1.5], [2.0, 2.0, -0.5, 0.5]],
            ]
        )
        return table[phase]

    rec = lambda st: np.concatenate([np.asarray(st.pos), np.asarray(st.quat)], axis=-1)
    runs = {}
    for backend in ("jax", "mjx"):
        f = Flight(airframe, n_drones=2, backend=backend)
        _, runs[backend] = f.fly(f.start(), command, ticks=40, record=rec)
    a, b = runs["jax"], runs["mjx"]
    assert np.abs(a[..., :3] - b[..., :3]).max() < 0.01
    assert attitude_error_deg(a[..., 3:], b[..., 3:]).max() < 0.5
    # The run must actually manoeuvre for the comparison to mean something.
    assert np.abs(a[-1, :, :3] - a[0, :, :3]).max() > 1.0
