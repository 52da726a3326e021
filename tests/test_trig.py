"""The polynomial sine, cosine and arctangent the physics uses instead of XLA's library calls."""

import jax
import numpy as np
import pytest

from defoneos_mava.sim import trig


def test_sincos_matches_float64_reference():
    x = np.concatenate([np.linspace(-20.0, 20.0, 400_001), np.linspace(-1e4, 1e4, 200_001), [0.0, -0.0, np.pi / 4, np.pi / 2]]).astype(np.float32)
    s, c = jax.jit(trig.sincos)(x)
    exact = x.astype(np.float64)
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(exact))) < 2e-7
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(exact))) < 2e-7
    # the quadrants: sin and cos of k pi/2 land on 0 and +-1 with the right signs
    s, c = trig.sincos(np.float32(np.pi / 2) * np.arange(-4, 5, dtype=np.float32))
    np.testing.assert_allclose(np.asarray(s), [0, 1, 0, -1, 0, 1, 0, -1, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(c), [1, 0, -1, 0, 1, 0, -1, 0, 1], atol=1e-6)


def test_atan2_within_three_ulps_in_every_quadrant():
    rng = np.random.default_rng(0)
    scale = rng.choice([1e-3, 1.0, 1e3], size=(2, 200_000))
    y, x = (rng.standard_normal((2, 200_000)) * scale).astype(np.float32)
    got = np.asarray(jax.jit(trig.atan2)(y, x), np.float64)
    exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(got - exact) / ulp) <= 3.0
    # every octant boundary and the axes
    ys = np.array([0, 1, 1, 1, 0, -1, -1, -1, 1, 2.5], np.float32)
    xs = np.array([1, 1, 0, -1, -1, -1, 0, 1, 2.5, 1], np.float32)
    np.testing.assert_allclose(np.asarray(trig.atan2(ys, xs)), np.arctan2(ys, xs), rtol=0, atol=3e-7)


@pytest.mark.parametrize(("y", "x", "expected"), [(0.0, 0.0, 0.0), (1.0, np.inf, 0.0), (np.inf, 1.0, np.pi / 2), (-np.inf, -1.0, -np.pi / 2)])
def test_atan2_edges(y, x, expected):
    assert float(trig.atan2(np.float32(y), np.float32(x))) == pytest.approx(expected, abs=1e-7)


def test_nan_in_nan_out():
    s, c = trig.sincos(np.array([np.nan, np.inf, -np.inf], np.float32))
    assert np.isnan(np.asarray(s)).all() and np.isnan(np.asarray(c)).all()
    assert np.isnan(np.asarray(trig.atan2(np.array([np.nan, 1.0], np.float32), np.array([1.0, np.nan], np.float32)))).all()
