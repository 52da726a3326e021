"""The native backend (``sim/native.py``): its C++ for each primitive against XLA's, the whole
tick against the XLA path within float tolerance, every drone bit-equal wherever it sits in a
batch, and its failures (no compiler, a damaged cache, keys it cannot reproduce)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import needs_compiler

from defoneos_mava.errors import UserError
from defoneos_mava.sim import native
from defoneos_mava.sim import simulator as sim
from defoneos_mava.sim.environment import calm_environment


WINDY = dict(wind_mean=[3.0, -1.0, 0.0], gust_std=2.0, gyro_bias_walk=0.01, accel_bias_walk=0.05, gps_spoof_rate=[0.1, 0.0, 0.0])


def ulps(got: np.ndarray, want: np.ndarray) -> int:
    """The largest distance in float32 steps between two arrays (NaN equal to NaN)."""
    def ordered(x):
        i = np.asarray(x, np.float32).view(np.int32).astype(np.int64)
        return np.where(i < 0, -(i & 0x7FFFFFFF), i)

    same = (got == want) | (np.isnan(got) & np.isnan(want))
    return int(np.where(same, 0, np.abs(ordered(got) - ordered(want))).max())


WIDE = np.concatenate([np.linspace(-100.0, 100.0, 4001), [0.0, -0.0, 1e-30, -87.5, 88.8, np.inf, -np.inf, np.nan]]).astype(np.float32)
UNIT = np.concatenate([np.linspace(-0.99999994, 0.99999994, 4001), [-1.0, 1.0, 0.0]]).astype(np.float32)


@pytest.mark.parametrize(
    ("name", "fn", "x", "within"),
    [
        # (XLA's CPU code fuses multiplies and adds, the kernel rounds each: an ulp apart)
        ("arithmetic, selects and comparisons", lambda v: jnp.where(v > 1.5, v * 3.0 - 2.0, -v + 7.0), WIDE, 1),
        ("division (XLA's CPU code rounds it within an ulp, the kernel exactly)", lambda v: v / 7.0, WIDE, 1),
        ("max and min (NaN propagates)", lambda v: jnp.minimum(jnp.maximum(v, -3.0), jnp.float32(2.0)) + jnp.abs(v), WIDE, 0),
        ("integer powers", lambda v: v**5, WIDE, 0),
        ("negative integer powers (a division)", lambda v: v**-2, WIDE, 1),
        ("floor, conversions to int and back", lambda v: jnp.floor(v) + (v.astype(jnp.int32) * 3).astype(jnp.float32), WIDE[np.isfinite(WIDE)], 0),
        ("square root and its reciprocal", lambda v: jnp.sqrt(jnp.abs(v)) + jax.lax.rsqrt(jnp.abs(v) + 1.0), WIDE, 1),
        ("exp (its own vector version)", jnp.exp, WIDE, 1),
        ("log1p (the inverse error function's)", lambda v: jnp.log1p(-v * v), UNIT, 2),
        ("the inverse error function", jax.lax.erf_inv, UNIT, 2),
        ("a fori_loop", lambda v: jax.lax.fori_loop(0, 5, lambda i, c: c * 0.5 + i.astype(jnp.float32), v), WIDE, 0),
    ],
)
@needs_compiler
def test_each_primitive_computes_what_xla_computes(name, fn, x, within):
    got = np.asarray(native.elementwise(lambda v: [fn(v)], 1)(jnp.asarray(x))[0])
    want = np.asarray(jax.jit(fn)(jnp.asarray(x)))
    assert ulps(got, want) <= within, name


@needs_compiler
def test_random_bits_in_the_kernel_are_jax_randoms():
    from defoneos_mava.sim import threefry

    key = jax.random.PRNGKey(42)
    words = jax.lax.bitcast_convert_type(key, jnp.float32)

    def fn(j, k1, k2):  # element j (a float here) of jax.random.normal(key, (n,))
        pair = tuple(jax.lax.bitcast_convert_type(k, jnp.uint32) for k in (k1, k2))
        return [threefry.normal_from_bits(threefry.bits_at(pair, j.astype(jnp.uint32)))]

    n = 999
    index = jnp.arange(n, dtype=jnp.float32)
    got = native.elementwise(fn, 3)(index, jnp.full(n, words[0]), jnp.full(n, words[1]))[0]
    assert ulps(np.asarray(got), np.asarray(jax.random.normal(key, (n,)))) <= 4  # the bits exact, the log and erfinv within ulps


@needs_compiler
def test_an_unknown_primitive_is_named():
    with pytest.raises(NotImplementedError, match="'erf'"):
        native.elementwise(lambda v: [jax.lax.erf(v)], 1)


def fly(backend: str, *, worlds: int = 7, drones: int = 5, ticks: int = 30, airframes=("strix", "crazyflie", "strix", "strix", "crazyflie"), **config):
    cfg = sim.SimConfig(n_drones=drones, backend=backend, **config)
    params = sim.make_params(cfg, list(airframes[:drones]), environment=calm_environment(**WINDY))
    pos = jnp.stack([jnp.arange(drones) * 5.0, jnp.zeros(drones), jnp.full(drones, -20.0)], -1)
    state = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(worlds))
    step = jax.jit(sim.make_batched_step(cfg, list(airframes[:drones])))
    cmd = jax.random.uniform(jax.random.PRNGKey(3), (worlds, drones, 4), minval=-1.0, maxval=1.0) * jnp.array([4.0, 4.0, 2.0, 1.0])
    if cfg.action_mode == "ctbr":
        cmd = jnp.concatenate([jnp.full((worlds, drones, 1), 0.45), cmd[..., 1:] * 0.3], -1)
    for t in range(ticks):
        state = step(params, state, cmd, jax.random.split(jax.random.PRNGKey(t), worlds))
    return jax.device_get(state)


def assert_close(a, b):
    for name in ("pos", "vel", "quat", "omega", "rotor_speed", "gust", "gyro_bias", "accel_bias", "gps_spoof"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=2e-4, rtol=1e-4, err_msg=name)
    np.testing.assert_allclose(b.soc, a.soc, atol=1e-6)
    np.testing.assert_allclose(b.ctrl.vel_int, a.ctrl.vel_int, atol=1e-4)
    np.testing.assert_allclose(b.ctrl.rate_int, a.ctrl.rate_int, atol=1e-4)
    assert (a.crashed == b.crashed).all()


@pytest.mark.parametrize("config", [{}, {"integrator": "rk4"}, {"action_mode": "ctbr"}])
@needs_compiler
def test_native_flies_what_the_xla_path_flies(config):
    # 35 drones: whole blocks and a partial one; gusts, drift and spoofing on.
    a, b = fly("jax", **config), fly("native", **config)
    assert_close(a, b)
    assert np.abs(a.pos[..., :2] - a.pos[:1, :, :2]).max() > 0.05  # the worlds' gusts differ
    assert np.abs(a.gyro_bias).max() > 1e-3


@needs_compiler
def test_a_world_alone_is_bit_equal_to_it_in_a_batch_of_1024():
    worlds, pick = 1024, 522  # its drones in both of a block's vectors (16 lanes) and in the next block
    config = sim.SimConfig(n_drones=3, backend="native")
    params = sim.make_params(config, "crazyflie", environment=calm_environment(**WINDY))
    pos = jnp.array([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0], [0.0, 3.0, -5.0]])
    states = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(worlds))
    cmds = jax.random.uniform(jax.random.PRNGKey(4), (worlds, 3, 4), minval=-2.0, maxval=2.0)
    step = jax.jit(sim.make_batched_step(config))
    one = jax.tree_util.tree_map(lambda x: x[pick : pick + 1], states)
    for k in jax.random.split(jax.random.PRNGKey(5), 20):
        keys = jax.random.split(k, worlds)
        states = step(params, states, cmds, keys)
        one = step(params, one, cmds[pick : pick + 1], keys[pick : pick + 1])
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[pick : pick + 1], states)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(one.pos - pos).max()) > 0.1


@needs_compiler
def test_typed_threefry_keys_work_and_other_prngs_are_refused():
    config = sim.SimConfig(n_drones=2, backend="native")
    params = sim.make_params(config, "strix")
    state = jax.vmap(lambda _: sim.init_state(params, jnp.array([[0.0, 0.0, -5.0], [4.0, 0.0, -5.0]])))(jnp.arange(3))
    step = sim.make_batched_step(config)
    cmd = jnp.zeros((3, 2, 4))
    raw = jax.random.split(jax.random.PRNGKey(0), 3)
    typed = jax.random.wrap_key_data(raw, impl="threefry2x32")
    np.testing.assert_array_equal(step(params, state, cmd, typed).pos, step(params, state, cmd, raw).pos)
    with pytest.raises(UserError, match="another PRNG"):
        step(params, state, cmd, jax.random.split(jax.random.key(0, impl="rbg"), 3))
    with pytest.raises(UserError, match="Threefry keys"):
        step(params, state, cmd, jnp.zeros((3, 2), jnp.int32))


def test_no_compiler_is_one_clear_error(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-compiler-here")
    with pytest.raises(UserError, match="'no-such-compiler-here' was not found"):
        native.compile_kernel("int x;")


@needs_compiler
def test_a_damaged_library_in_the_cache_is_built_again(tmp_path, monkeypatch):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    fn = lambda v: [v * 1.25 + 0.5]  # a kernel no other test builds
    scalar = jax.ShapeDtypeStruct((), jnp.float32)
    source = native._program(jax.make_jaxpr(fn)(scalar), [("drone", 1)], [1], drones=1, slot=False)
    library = native.library_path(source)
    library.parent.mkdir(parents=True, exist_ok=True)
    library.write_bytes(b"not a shared library")
    out = native.elementwise(fn, 1)(jnp.arange(40, dtype=jnp.float32))[0]
    np.testing.assert_array_equal(np.asarray(out), np.arange(40, dtype=np.float32) * 1.25 + 0.5)
    assert library.read_bytes()[:4] == b"\x7fELF"


@needs_compiler
def test_a_compile_error_shows_the_compilers_message():
    with pytest.raises(RuntimeError, match="compiling the native kernel failed"):
        native.compile_kernel("this is not C++")


@needs_compiler
def test_integer_shifts_follow_xla_beyond_the_word():
    # XLA's shifts by 32 or more give zero (or the sign), where C's are undefined; right shifts
    # are logical or arithmetic whatever the type. The amounts are data here, not constants.
    x = jnp.asarray(np.array([1, -8, 12345, -1, 2**31 - 1, 7], np.int32)).astype(jnp.float32)
    amount = jnp.asarray([0.0, 3.0, 31.0, 32.0, 40.0, 5.0])

    def fn(v, a):
        i, u, n = v.astype(jnp.int32), jax.lax.bitcast_convert_type(v.astype(jnp.int32), jnp.uint32), a.astype(jnp.uint32)
        shifted = [
            jax.lax.shift_left(i, n.astype(jnp.int32)),
            jax.lax.shift_right_logical(i, n.astype(jnp.int32)),
            jax.lax.shift_right_arithmetic(i, n.astype(jnp.int32)),
            jax.lax.bitcast_convert_type(jax.lax.shift_right_logical(u, n), jnp.int32),
        ]
        return [(s & 0xFFFF).astype(jnp.float32) for s in shifted] + [(s >> 16).astype(jnp.float32) for s in shifted]

    got = native.elementwise(fn, 2)(x, amount)
    want = jax.jit(fn)(x, amount)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


@needs_compiler
def test_bools_and_the_inverse_error_function_outside_its_domain():
    # Bools are held as -1 / 0 masks: their max, min and order must still be those of 1 and 0.
    # erf_inv is NaN outside [-1, 1].
    a = jnp.asarray([1.0, 1.0, -1.0, -1.0, 0.0, 2.0, -3.0])
    b = jnp.asarray([1.0, -1.0, 1.0, -1.0, 0.0, 2.0, 5.0])

    def fn(x, y):
        p, q = x > 0, y > 0
        bools = [jnp.maximum(p, q), jnp.minimum(p, q), p > q, p <= q]
        return [v.astype(jnp.float32) for v in bools] + [jax.lax.erf_inv(x * 0.75 + y)]

    for got, want in zip(native.elementwise(fn, 2)(a, b), jax.jit(fn)(a, b), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)


@needs_compiler
def test_operands_of_the_wrong_size_are_refused_before_the_kernel_reads_them():
    config = sim.SimConfig(n_drones=3, backend="native")
    params = sim.make_params(config, "strix")
    state = jax.vmap(lambda _: sim.init_state(params, jnp.zeros((3, 3)).at[:, 2].set(-5.0)))(jnp.arange(8))
    step = sim.make_batched_step(config)
    with pytest.raises(ValueError, match=r"tick.key has shape \(1, 2\), not \(8, 2\)"):
        step(params, state, jnp.zeros((8, 3, 4)), jax.random.split(jax.random.PRNGKey(0), 1))
    with pytest.raises(ValueError, match=r"tick.command has shape \(1, 3, 4\)"):
        step(params, state, jnp.zeros((1, 3, 4)), jax.random.split(jax.random.PRNGKey(0), 8))
