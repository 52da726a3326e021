"""The native backend: a whole control tick of many drones as one loop of CPU vector code,
compiled from the very same Python functions as the XLA path.

XLA's CPU backend runs each substep as about 150 kernels, each reading its inputs from memory
and writing its outputs back, and copies a producer with several consumers into each of them
(benchmarks/README.md). The fused backend solved the same problem on the GPU with one Pallas
kernel per block of drones; Pallas has no CPU compiler. So here one drone's tick is traced on
its scalar components (``drone_tick``: the slow disturbances with ``environment``'s own
arithmetic and the drone's own elements of the world's random draws, ``threefry``, then the
fused kernel's body, ``kernels.substeps_of``), and every equation of that jaxpr becomes one C++
statement on GCC vector-extension values that hold ``LANES`` drones each. A C++ compiler builds
it once per configuration and layout (cached on disk, keyed by a hash of the source, the
compiler and the CPU) into an XLA FFI handler, which XLA calls like any other operation inside
jit and scan and which spreads the drones over XLA's intra-op threads. Collisions stay in XLA.

Every drone runs the same instructions whatever its place in the batch: there is no scalar
remainder loop (a partial last block repeats its last drone in the spare lanes and stores only
the real ones), the two interleaved blocks run the same statements, and each operation rounds
once (no fast-math, no fused multiply-adds), so a drone stepped alone is bit-equal to the same
drone inside a batch, and a fresh process gives the same bits. (The kernel runs on XLA's
threads, in their floating-point mode: subnormal results are flushed to zero.) It is not
bit-equal to the XLA path (its own ``exp``, and ``log`` in the inverse error function of the
normal draws, vector versions of Cephes', within an ulp or two of XLA's; XLA's CPU code fuses
multiplies and adds and may round a division an ulp off), so, as with the fused backend,
``tests/test_native.py`` holds it to the XLA path within float tolerance, and a run and its
replay must use the same backend.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
from jax.extend import core as jcore

from ..errors import UserError
from . import controller as ctl
from . import threefry
from .airframe import AirframeParams
from .environment import DisturbanceNoise, EnvironmentParams, apply_disturbances
from .kernels import DISTURBANCES, Operand, check_splittable, finish_batch, moving_state, operand, soa, substeps_of, vehicle_operands
from .math3d import Vec
from .simulator import SimConfig, SimParams, jax_integrator, part
from .state import DroneState


def cpu_info() -> dict[str, str]:
    """The first processor's fields in /proc/cpuinfo (Linux; empty elsewhere)."""
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            info.setdefault(name.strip(), value.strip())
    except OSError:
        pass
    return info


def cpu_flags() -> str:
    """The CPU's feature flags (x86 or Arm), which ``-march=native`` compiles for."""
    info = cpu_info()
    return info.get("flags") or info.get("Features") or platform.processor()


# Drones per vector: one AVX-512 register of float32 where the CPU has them, else two AVX2
# ones (or four NEON ones); GCC splits a wider vector over the registers there are.
LANES = 16 if "avx512f" in cpu_flags().split() else 8
# Blocks whose statements are interleaved: two gave 1.45x on this CPU's one core over one
# block (a substep is a long dependent chain; two keep the core busy), three and four no more.
GROUPS = 2
# Every operation rounds once, as IEEE says: no fast-math (no reassociation; NaN and infinity
# kept) and no fusing of multiplies and adds. Fused, the kernel ran 6 % faster here, but whether
# GCC fuses a statement is its own choice, and it could choose differently for the two
# interleaved blocks, where a drone's place in the batch decides its block. Integers wrap as
# XLA's do (-fwrapv). -O3 was 7 % slower than -O2 here, -O1 2.2x slower.
FLAGS = ("-O2", "-march=native", "-std=c++17", "-fPIC", "-shared", "-ffp-contract=off", "-fno-math-errno", "-fwrapv")
CACHE_ENV = "DEFONEOS_NATIVE_CACHE"  # where the compiled kernels go (default: ~/.cache/defoneos-mava/native)

# Where one lane finds its row of an operand: its drone over all worlds, its slot within its
# world (a parameter shared by every world), its world, or the one row every drone shares.
_ROWS = {(True, True): "drone", (True, False): "slot", (False, True): "world", (False, False): "shared"}


# --- jaxpr to C++ ------------------------------------------------------------------------------

_CTYPE = {np.dtype("float32"): "f32v", np.dtype("bool"): "i32v", np.dtype("int32"): "i32v", np.dtype("uint32"): "u32v"}
_BINARY = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"gt": ">", "lt": "<", "ge": ">=", "le": "<=", "eq": "==", "ne": "!="}
_BITWISE = {"and": "&", "or": "|", "xor": "^"}
_SHIFTS = ("shift_left", "shift_right_logical", "shift_right_arithmetic")
# One C library call a lane, for what the physics does not use on its hot path (``exp`` and the
# normal draws' ``log`` have vector versions in the prelude); every lane calls the same scalar
# function, so no lane differs from another.
_LANEWISE = {
    "log": "logf", "log1p": "log1pf", "expm1": "expm1f", "tanh": "tanhf",
    "sin": "sinf", "cos": "cosf", "tan": "tanf", "floor": "__builtin_floorf", "ceil": "__builtin_ceilf",
    "sqrt": "__builtin_sqrtf",
}
_LANEWISE2 = {"atan2": "atan2f", "pow": "powf", "rem": "fmodf"}
_IDENTITY = ("optimization_barrier", "copy", "copy_p", "reshard", "pvary", "mesh_cast", "sharding_constraint")  # no-ops on one value

PRELUDE = r"""
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
constexpr int L = LANES_VALUE;
typedef float f32v __attribute__((vector_size(4 * L)));
typedef int32_t i32v __attribute__((vector_size(4 * L)));  // int32 values, and bools as -1 / 0
typedef uint32_t u32v __attribute__((vector_size(4 * L)));  // random bits

static inline f32v F(float x) { return f32v{} + x; }
static inline i32v I(int32_t x) { return i32v{} + x; }
static inline u32v U(uint32_t x) { return u32v{} + x; }
static inline f32v mask_to_float(i32v m) { return __builtin_convertvector(m & 1, f32v); }
static inline f32v vabs(f32v x) { return (f32v)((i32v)x & 0x7fffffff); }
// XLA's max and min propagate NaN; the vector max and min instructions return the second
// operand. (XLA's also order -0 below +0; here equal operands give the second. Ordering them
// cost a fifth of the kernel's speed, and no physics value depends on the sign of a zero.)
static inline f32v vmax(f32v a, f32v b) { return a != a ? a : (a > b ? a : b); }
static inline f32v vmin(f32v a, f32v b) { return a != a ? a : (a < b ? a : b); }
template <class T> static inline T imax(T a, T b) { return a > b ? a : b; }
template <class T> static inline T imin(T a, T b) { return a < b ? a : b; }
static inline f32v vsign(f32v x) { return x > 0 ? F(1.0f) : (x < 0 ? F(-1.0f) : x); }
// Float to integer as XLA converts: toward zero, saturating out of range, NaN to zero.
static inline i32v float_to_i32(f32v x) {
  const i32v t = __builtin_convertvector(x != x ? F(0.0f) : x, i32v);
  return x >= 2147483648.0f ? I(2147483647) : (x < -2147483648.0f ? I(-2147483647 - 1) : t);
}
static inline u32v float_to_u32(f32v x) {
  const u32v t = __builtin_convertvector(x != x || x < 0.0f ? F(0.0f) : vmin(x, F(4294967040.0f)), u32v);
  return x >= 4294967296.0f ? U(4294967295u) : t;
}
#define LANEWISE(name, fn) \
  static inline f32v name(f32v x) { f32v r; for (int l = 0; l < L; ++l) r[l] = fn(x[l]); return r; }
#define LANEWISE2(name, fn) \
  static inline f32v name(f32v x, f32v y) { f32v r; for (int l = 0; l < L; ++l) r[l] = fn(x[l], y[l]); return r; }
LANEWISE_DEFINITIONS

// The natural logarithm of positive normal numbers (Cephes' logf: the mantissa reduced to
// [sqrt(1/2), sqrt(2)), a degree-9 polynomial), in vector arithmetic: the C library's logf is
// one scalar call a lane, nine of them a drone every tick in the disturbances.
static inline f32v vlog(f32v x) {
  const i32v bits = (i32v)x;
  f32v e = __builtin_convertvector(((bits >> 23) & 0xff) - 126, f32v);
  f32v m = (f32v)((bits & 0x807fffff) | 0x3f000000);  // x = m * 2^e, m in [0.5, 1)
  const i32v low = m < 0.707106781186547524f;
  e = low ? e - 1.0f : e;
  m = low ? m + m - 1.0f : m - 1.0f;
  const f32v z = m * m;
  f32v y = F(7.0376836292e-2f);
  y = y * m - 1.1514610310e-1f; y = y * m + 1.1676998740e-1f; y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f; y = y * m - 1.6668057665e-1f; y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f; y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  y = y - 2.12194440e-4f * e;
  y = y - 0.5f * z;
  return m + y + 0.693359375f * e;
}
// e^x (Cephes' expf: x = n ln 2 + r with ln 2 in two parts, a degree-6 polynomial in r, then
// times 2^n in two powers of two, each exact) in vector arithmetic: the C library's expf is one
// scalar call a lane, three of them a drone every tick (the gust's decay and the motor lags).
static inline f32v vexp(f32v x) {
  const f32v t = vmin(vmax(x, F(-104.0f)), F(89.0f));  // beyond these e^x is 0 or inf in float32
  const f32v n = lw_floor(t * 1.44269504088896341f + 0.5f);
  const f32v r = t - n * 0.693359375f + n * 2.12194440e-4f;
  f32v p = F(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f; p = p * r + 8.3334519073e-3f; p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f; p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.0f;
  const i32v half = __builtin_convertvector(n, i32v) >> 1, rest = __builtin_convertvector(n, i32v) - half;
  return p * (f32v)((half + 127) << 23) * (f32v)((rest + 127) << 23);
}
// log(1 + y) for y in (-1, 0]: log(u) * y / (u - 1) with u = 1 + y makes up for the rounding of u.
static inline f32v vlog1p(f32v y) {
  const f32v u = 1.0f + y;
  return u == 1.0f ? y : vlog(u) * (y / (u - 1.0f));
}
// The inverse error function as XLA expands it for float32 (M. Giles' single-precision
// polynomials in w = -log(1 - x^2)): within a few ulps of XLA's.
static inline f32v verfinv(f32v x) {
  const f32v w = -vlog1p(-x * x);
  const i32v central = w < 5.0f;
  const f32v t = central ? w - 2.5f : lw_sqrt(w) - 3.0f;
  static const float a[9] = {2.81022636e-08f, 3.43273939e-07f, -3.5233877e-06f, -4.39150654e-06f, 0.00021858087f,
                             -0.00125372503f, -0.00417768164f, 0.246640727f, 1.50140941f};
  static const float b[9] = {-0.000200214257f, 0.000100950558f, 0.00134934322f, -0.00367342844f, 0.00573950773f,
                             -0.0076224613f, 0.00943887047f, 1.00167406f, 2.83297682f};
  f32v p = central ? F(a[0]) : F(b[0]);
  for (int i = 1; i < 9; ++i) p = (central ? F(a[i]) : F(b[i])) + p * t;
  const f32v y = vabs(x) == 1.0f ? x * __builtin_inff() : p * x;
  return vabs(x) <= 1.0f ? y : F(__builtin_nanf(""));  // outside [-1, 1], and NaN: NaN
}
static inline u32v lane_index(const int64_t* rows) {
  u32v x;
  for (int l = 0; l < L; ++l) x[l] = static_cast<uint32_t>(rows[l]);
  return x;
}
static inline f32v load(const float* p, const int64_t* rows, int64_t k, int64_t c) {
  f32v x;
  for (int l = 0; l < L; ++l) x[l] = p[rows[l] * k + c];
  return x;
}
static inline void store(float* p, int64_t first, int64_t valid, int64_t k, int64_t c, f32v x) {
  for (int64_t l = 0; l < valid; ++l) p[(first + l) * k + c] = x[l];
}
"""

HANDLER = r"""
// Blocks are claimed in chunks from one counter by the calling thread and by XLA's intra-op
// threads. The state lives on the heap so that a pool task which starts after the work is done
// finds nothing left and touches nothing freed; the caller waits only for chunks being run.
struct Work {
  const float* in[N_IN];
  float* out[N_OUT];
  int64_t n = 0, chunks = 0;
  std::atomic<int64_t> next{0}, done{0};
  std::mutex mutex;
  std::condition_variable all_done;
  void run() {
    for (int64_t c; (c = next.fetch_add(1)) < chunks;) {
      const int64_t first = c * CHUNK * STRIDE, last = std::min(n, first + CHUNK * STRIDE);
      for (int64_t i = first; i < last; i += STRIDE) tick_block(in, out, i, n);
      if (done.fetch_add(1) + 1 == chunks) { std::lock_guard<std::mutex> lock(mutex); all_done.notify_all(); }
    }
  }
};

constexpr int64_t D = DRONES;  // drones a world

static ffi::Error tick(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets) {
  if (args.size() != N_IN || rets.size() != N_OUT) return ffi::Error::InvalidArgument("defoneos native tick: wrong number of operands");
  // Every operand's size, from the first's drone count and each one's rows (ROWS: 0 a row a
  // drone, 1 a row a slot of a world, 2 a row a world, 3 one row), so that no load runs past one.
  static const int ROWS[N_IN] = {ROWS_VALUES};
  static const int64_t SIZES[N_IN] = {SIZE_VALUES}, OUT_SIZES[N_OUT] = {OUT_SIZE_VALUES};
  auto work = std::make_shared<Work>();
  for (int i = 0; i < N_IN; ++i) {
    auto b = args.get<ffi::AnyBuffer>(i);
    if (b.has_error()) return b.error();
    const int64_t count = static_cast<int64_t>(b.value().element_count());
    if (i == 0) work->n = count / SIZES[0];
    const int64_t n = work->n, rows[4] = {n, D, n / D, 1};
    if (b.value().element_type() != ffi::DataType::F32 || n % D != 0 || count != rows[ROWS[i]] * SIZES[i])
      return ffi::Error::InvalidArgument("defoneos native tick: operand " + std::to_string(i) + " is not the size its layout needs");
    work->in[i] = static_cast<const float*>(b.value().untyped_data());
  }
  for (int j = 0; j < N_OUT; ++j) {
    auto r = rets.get<ffi::AnyBuffer>(j);
    if (r.has_error()) return r.error();
    if (static_cast<int64_t>(r.value()->element_count()) != work->n * OUT_SIZES[j])
      return ffi::Error::InvalidArgument("defoneos native tick: result " + std::to_string(j) + " is not the size of the state");
    work->out[j] = static_cast<float*>(r.value()->untyped_data());
  }
  work->chunks = (work->n + CHUNK * STRIDE - 1) / (CHUNK * STRIDE);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->chunks - 1);
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([work] { work->run(); });
  work->run();
  std::unique_lock<std::mutex> lock(work->mutex);
  work->all_done.wait(lock, [&] { return work->done.load() == work->chunks; });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(defoneos_native_tick, tick,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().RemainingArgs().RemainingRets());
"""

CHUNK = 16  # blocks of LANES drones claimed at a time by one thread


def _float_literal(x: float) -> str:
    if math.isnan(x):
        return "__builtin_nanf(\"\")"
    if math.isinf(x):
        return "__builtin_inff()" if x > 0 else "(-__builtin_inff())"
    return f"{float(np.float32(x)).hex()}f"


class _Emitter:
    """Writes one C++ statement per jaxpr equation, every value a vector of LANES drones."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._count = 0

    def fresh(self, prefix: str = "v") -> str:
        self._count += 1
        return f"{prefix}{self._count}@"  # "@": the group's suffix, filled in by ``_interleave``

    def declare(self, aval, expr: str) -> str:
        name = self.fresh()
        self.lines.append(f"{_ctype(aval)} {name} = {expr};")
        return name

    def constant(self, value, aval) -> str:
        value = np.asarray(value, dtype=None if aval is None else aval.dtype)
        if value.shape != ():
            raise NotImplementedError(f"the native backend handles scalar constants only, not shape {value.shape}")
        if value.dtype == np.float32:
            return f"F({_float_literal(float(value))})"
        if value.dtype == np.bool_:
            return f"I({-1 if bool(value) else 0})"
        if value.dtype == np.int32:
            return f"I({int(value)})"
        if value.dtype == np.uint32:
            return f"U({int(value)}u)"
        raise NotImplementedError(f"the native backend has no C type for {value.dtype}")

    def jaxpr(self, jaxpr: jcore.Jaxpr, consts: Sequence[str], args: Sequence[str]) -> list[str]:
        env: dict = {}
        for var, expr in zip(jaxpr.constvars, consts, strict=True):
            env[var] = expr
        for var, expr in zip(jaxpr.invars, args, strict=True):
            env[var] = expr

        def read(atom) -> str:
            return self.constant(atom.val, atom.aval) if isinstance(atom, jcore.Literal) else env[atom]

        for eqn in jaxpr.eqns:
            for var in (*eqn.invars, *eqn.outvars):
                if var.aval.shape != ():
                    raise NotImplementedError(f"the native backend handles scalars only: {eqn.primitive.name} has shape {var.aval.shape}")
            outs = self.equation(eqn, [read(a) for a in eqn.invars])
            for var, expr in zip(eqn.outvars, outs, strict=True):
                if not isinstance(var, jcore.DropVar):
                    env[var] = expr
        return [read(v) for v in jaxpr.outvars]

    def closed(self, closed: jcore.ClosedJaxpr, args: Sequence[str]) -> list[str]:
        consts = [self.constant(c, None) for c in closed.consts]
        return self.jaxpr(closed.jaxpr, consts, args)

    def equation(self, eqn: jcore.JaxprEqn, x: list[str]) -> list[str]:
        name, params = eqn.primitive.name, eqn.params
        aval = eqn.outvars[0].aval if eqn.outvars else None
        is_float = [np.dtype(v.aval.dtype) == np.float32 for v in eqn.invars]
        if name in ("pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "remat"):
            sub = params.get("jaxpr") or params.get("call_jaxpr") or params.get("fun_jaxpr")
            return self.closed(sub, x) if isinstance(sub, jcore.ClosedJaxpr) else self.jaxpr(sub, [], x)
        if name == "scan":
            return self.scan(eqn, x)
        if name in _IDENTITY:
            return list(x)
        if name == "div" and not is_float[0]:  # C's integer division by zero traps; XLA's gives -1
            raise NotImplementedError("the native backend has no C++ for integer division")
        if name in _BINARY:
            return [self.declare(aval, f"{x[0]} {_BINARY[name]} {x[1]}")]
        if name in _SHIFTS:
            return [self.shift(aval, name, eqn.invars[1], x[0], x[1])]
        is_bool = [np.dtype(v.aval.dtype) == np.bool_ for v in eqn.invars]
        if name in _COMPARE and is_bool[0] and name not in ("eq", "ne"):  # as 1 and 0, not -1 and 0
            return [self.declare(aval, f"({x[0]} & 1) {_COMPARE[name]} ({x[1]} & 1)")]
        if name in _COMPARE:
            return [self.declare(aval, f"{x[0]} {_COMPARE[name]} {x[1]}")]
        if name in _BITWISE:
            return [self.declare(aval, f"{x[0]} {_BITWISE[name]} {x[1]}")]
        if name == "not":
            return [self.declare(aval, f"~{x[0]}")]
        if name == "neg":
            return [self.declare(aval, f"-{x[0]}")]
        if name in ("max", "min") and is_bool[0]:
            return [self.declare(aval, f"{x[0]} {'|' if name == 'max' else '&'} {x[1]}")]
        if name == "reduce_precision" and (params["exponent_bits"], params["mantissa_bits"]) == (8, 23):
            return list(x)  # float32's own precision
        if name in ("max", "min"):
            fn = ("v" if is_float[0] else "i") + name
            return [self.declare(aval, f"{fn}({x[0]}, {x[1]})")]
        if name == "abs":
            return [self.declare(aval, f"vabs({x[0]})" if is_float[0] else f"({x[0]} < 0 ? -{x[0]} : {x[0]})")]
        if name == "sign" and is_float[0]:
            return [self.declare(aval, f"vsign({x[0]})")]
        if name == "square":
            return [self.declare(aval, f"{x[0]} * {x[0]}")]
        if name == "rsqrt":
            return [self.declare(aval, f"F(1.0f) / lw_sqrt({x[0]})")]
        if name == "exp" and is_float[0]:
            return [self.declare(aval, f"vexp({x[0]})")]
        if name in _LANEWISE and is_float[0]:
            return [self.declare(aval, f"lw_{name}({x[0]})")]
        if name in _LANEWISE2 and all(is_float):
            return [self.declare(aval, f"lw_{name}({x[0]}, {x[1]})")]
        if name == "erf_inv" and is_float[0]:
            return [self.declare(aval, f"verfinv({x[0]})")]
        if name == "bitcast_convert_type":
            return [self.declare(aval, f"({_ctype(aval)}){x[0]}")]  # a vector cast reinterprets the bits
        if name == "integer_pow":
            return [self.integer_pow(aval, x[0], params["y"])]
        if name == "select_n":
            return [self.select_n(aval, np.dtype(eqn.invars[0].aval.dtype), x)]
        if name == "clamp":
            fn = "v" if is_float[1] else "i"
            return [self.declare(aval, f"{fn}min({fn}max({x[1]}, {x[0]}), {x[2]})")]
        if name == "convert_element_type":
            return [self.convert(aval, np.dtype(eqn.invars[0].aval.dtype), np.dtype(params["new_dtype"]), x[0])]
        if name in ("broadcast_in_dim", "reshape", "squeeze", "expand_dims"):
            return [x[0]]
        raise NotImplementedError(f"the native backend has no C++ for the primitive {name!r}")

    def shift(self, aval, name: str, amount, x: str, y: str) -> str:
        """XLA's shifts: by 32 or more, zero (or the sign bits for an arithmetic right shift),
        where C's are undefined; a right shift is logical or arithmetic whatever the type."""
        signed, unsigned = "i32v", "u32v"
        if name == "shift_left":
            shifted, fill = f"({x} << {y})", "0"
        elif name == "shift_right_logical":
            shifted, fill = f"({_ctype(aval)})(({unsigned}){x} >> ({unsigned}){y})", "0"
        else:
            shifted = f"({_ctype(aval)})(({signed}){x} >> ({signed}){y})"
            fill = f"({_ctype(aval)})(({signed}){x} >> 31)"
        if isinstance(amount, jcore.Literal) and 0 <= int(amount.val) < 32:
            return self.declare(aval, shifted)  # the rotations of threefry: no guard needed
        return self.declare(aval, f"(({unsigned}){y} < 32u) ? {shifted} : {fill}")

    def integer_pow(self, aval, x: str, y: int) -> str:
        """``x ** y`` by the same square-and-multiply steps as JAX's lowering."""
        if y == 0:
            return "F(1.0f)" if np.dtype(aval.dtype) == np.float32 else "I(1)"
        power, acc, base = abs(y), None, x
        while power > 0:
            if power & 1:
                acc = base if acc is None else self.declare(aval, f"{acc} * {base}")
            power >>= 1
            if power > 0:
                base = self.declare(aval, f"{base} * {base}")
        return self.declare(aval, f"F(1.0f) / {acc}") if y < 0 else acc

    def select_n(self, aval, which: np.dtype, x: list[str]) -> str:
        predicate, cases = x[0], x[1:]
        if which == np.bool_:
            return self.declare(aval, f"{predicate} ? {cases[1]} : {cases[0]}")
        expr = cases[-1]
        for i in range(len(cases) - 2, -1, -1):
            expr = f"({predicate} == {i} ? {cases[i]} : {expr})"
        return self.declare(aval, expr)

    def convert(self, aval, old: np.dtype, new: np.dtype, x: str) -> str:
        if old == new:
            return x
        if new == np.bool_:
            return self.declare(aval, f"({x} != 0)")
        if old == np.bool_:
            return self.declare(aval, f"mask_to_float({x})" if new == np.float32 else f"({_ctype(aval)})({x} & 1)")
        if np.float32 not in (old, new):  # between int32 and uint32: the same bits
            return self.declare(aval, f"({_ctype(aval)}){x}")
        if old == np.float32:
            return self.declare(aval, f"float_to_{new.name[0]}32({x})")
        return self.declare(aval, f"__builtin_convertvector({x}, f32v)")

    def scan(self, eqn: jcore.JaxprEqn, x: list[str]) -> list[str]:
        """A ``fori_loop``'s scan (no scanned inputs or outputs) as a C++ loop over the carry."""
        p = eqn.params
        if "ft_in" in p:  # (consts, carry, scanned) and (carry, stacked) as flat lists
            n_consts, n_carry, n_xs = (len(list(group)) for group in p["ft_in"].update(x).unpack())
            n_ys = len(list(p["ft_out"].update(eqn.outvars).unpack()[1]))
        else:
            n_consts, n_carry = p["num_consts"], p["num_carry"]
            n_xs, n_ys = len(x) - n_consts - n_carry, len(eqn.outvars) - n_carry
        body = p["jaxpr"]
        inner = body.jaxpr if isinstance(body, jcore.ClosedJaxpr) else body
        if n_xs or n_ys or p["reverse"]:
            raise NotImplementedError("the native backend runs scans with a carry only (a fori_loop)")
        carry_avals = [v.aval for v in inner.invars[n_consts:]]
        carry = []
        for aval, init in zip(carry_avals, x[n_consts:], strict=True):
            name = self.fresh("c")
            self.lines.append(f"{_ctype(aval)} {name} = {init};")
            carry.append(name)
        self.lines.append(f"for (int64_t step = 0; step < {int(p['length'])}; ++step) {{")
        args = [*x[:n_consts], *carry]
        outs = self.closed(body, args) if isinstance(body, jcore.ClosedJaxpr) else self.jaxpr(body, [], args)
        staged = [self.declare(aval, out) for aval, out in zip(carry_avals, outs, strict=True)]
        self.lines.extend(f"{c} = {s};" for c, s in zip(carry, staged, strict=True))
        self.lines.append("}")
        return carry


def _interleave(lines: list[str], groups: int) -> list[str]:
    """Each statement once per group, ``@`` in its names replaced by the group's suffix (and
    ``GROUP@`` by its number); control lines (no ``@``) once."""
    out = []
    for line in lines:
        if "@" not in line:
            out.append(line)
            continue
        out += [line.replace("GROUP@", str(g)).replace("@", f"_{g}") for g in range(groups)]
    return out


def _ctype(aval) -> str:
    dtype = np.dtype(aval.dtype)
    if dtype not in _CTYPE:
        raise NotImplementedError(f"the native backend has no C type for {dtype}")
    return _CTYPE[dtype]


@dataclasses.dataclass(frozen=True)
class _Layout:
    """What the kernel is compiled for: the operands (in the order the call passes them) and
    the moving state's fields (the first operands, and the results, in order)."""

    operands: tuple[tuple[tuple[str, str], Operand], ...]
    state: tuple[str, ...]


def drone_tick(config: SimConfig, integrate, values: dict, slot: jax.Array) -> dict:
    """One drone's tick up to the collisions, from its operands (``soa`` components by
    (group, field)) and its index within its world: the slow disturbances from the drone's own
    elements of the world's draws (``threefry``), then the substeps (``kernels.substeps_of``).
    The new state by name."""
    env = EnvironmentParams(**{f.name: values["environment", f.name] for f in dataclasses.fields(EnvironmentParams)})
    key = tuple(jax.lax.bitcast_convert_type(k, jnp.uint32) for k in values["tick", "key"])
    gust_key, gyro_key, accel_key = (threefry.split_key(key, i) for i in range(3))  # advance_disturbances' split

    def draw(k):  # this drone's row of jax.random.normal(k, (drones, 3))
        return Vec(*(threefry.normal_from_bits(threefry.bits_at(k, slot * 3 + c)) for c in range(3)))

    before = DroneState(**{f.name: values.get(("state", f.name)) for f in dataclasses.fields(DroneState)})
    after = apply_disturbances(env, before, DisturbanceNoise(draw(gust_key), draw(gyro_key), draw(accel_key)), values["tick", "dt"])
    substep_values = {k: v for k, v in values.items() if k[0] != "environment" and k[1] not in (*DISTURBANCES, "key")}
    substep_values |= {("tick", "gust"): after.gust, ("tick", "wind_mean"): env.wind_mean, ("tick", "air_density"): env.air_density}
    return {**substeps_of(config, integrate, substep_values), **{name: getattr(after, name) for name in DISTURBANCES}}


def _program(closed: jcore.ClosedJaxpr, sizes_in: Sequence[tuple[str, int]], sizes_out: Sequence[int], drones: int, slot: bool) -> str:
    """The whole C++ source of a kernel that runs ``closed`` for every drone. Its inputs, after
    the drone's index within its world if ``slot``, are the components of each operand in turn
    (``sizes_in``: how each drone finds its row, ``_ROWS``, and the row's size); its outputs the
    components of each per-drone result (``sizes_out``: row sizes)."""
    emit = _Emitter()
    loads = [emit.declare(jax.ShapeDtypeStruct((), jnp.uint32), "lane_index(slot@)")] if slot else []
    for index, (rows, size) in enumerate(sizes_in):
        loads += [emit.declare(jax.ShapeDtypeStruct((), jnp.float32), f"load(in[{index}], {rows}@, {size}, {c})") for c in range(size)]
    results = iter(emit.closed(closed, loads))
    for index, size in enumerate(sizes_out):
        emit.lines += [f"store(out[{index}], first@, valid@, {size}, {c}, {next(results)});" for c in range(size)]

    lanewise = "\n".join(
        [f"LANEWISE(lw_{k}, {v})" for k, v in _LANEWISE.items()] + [f"LANEWISE2(lw_{k}, {v})" for k, v in _LANEWISE2.items()]
    )
    prelude = PRELUDE.replace("LANES_VALUE", str(LANES)).replace("LANEWISE_DEFINITIONS", lanewise)
    setup = [
        "const int64_t first@ = first + GROUP@ * L;",
        "const int64_t valid@ = std::max<int64_t>(0, std::min<int64_t>(L, n - first@));",
        "int64_t drone@[L], slot@[L], world@[L], shared@[L] = {};",
        "for (int l = 0; l < L; ++l) {",
        "  drone@[l] = std::min<int64_t>(first@ + l, n - 1);",
        "  slot@[l] = drone@[l] % D;",
        "  world@[l] = drone@[l] / D;",
        "}",
        "(void)slot@; (void)world@; (void)shared@;",
    ]
    body = "\n  ".join(_interleave(setup + emit.lines, GROUPS))
    block = f"""
// {GROUPS} blocks of L drones from drone `first` on, each statement written once per block, so
// that the core has independent work while one block waits on a result. Lanes past the last
// drone repeat it and are not stored.
static void tick_block(const float* const* in, float* const* out, int64_t first, int64_t n) {{
  constexpr int64_t D = {drones};
  {body}
}}
"""
    handler = (
        HANDLER.replace("N_IN", str(len(sizes_in)))
        .replace("N_OUT", str(len(sizes_out)))
        .replace("ROWS_VALUES", ", ".join(str(list(_ROWS.values()).index(rows)) for rows, _ in sizes_in))
        .replace("OUT_SIZE_VALUES", ", ".join(str(size) for size in sizes_out))
        .replace("SIZE_VALUES", ", ".join(str(size) for _, size in sizes_in))
        .replace("DRONES", str(drones))
        .replace("CHUNK", str(CHUNK))
        .replace("STRIDE", str(GROUPS * LANES))
    )
    return prelude + block + handler


def kernel_source(config: SimConfig, layout: _Layout) -> str:
    """The C++ of one tick for every drone (collisions aside): loads, the traced physics, stores."""
    integrate = jax_integrator(config)
    ops = dict(layout.operands)

    def per_drone(slot, *flat):
        it = iter(flat)
        values = {key: soa(op.shape, [next(it) for _ in range(op.size)]) for key, op in layout.operands}
        out = drone_tick(config, integrate, values, slot)
        return [c for name in layout.state for c in (out[name] if isinstance(out[name], Vec) else [out[name]])]

    n_inputs = sum(op.size for _, op in layout.operands)
    scalar = jax.ShapeDtypeStruct((), jnp.float32)
    closed = jax.make_jaxpr(per_drone)(jax.ShapeDtypeStruct((), jnp.uint32), *[scalar] * n_inputs)
    sizes_in = [(_ROWS[op.per_drone, op.batched], op.size) for _, op in layout.operands]
    return _program(closed, sizes_in, [ops["state", name].size for name in layout.state], config.n_drones, slot=True)


def elementwise(fn, n_inputs: int):
    """``fn``, a function of ``n_inputs`` float32 scalars returning a list of float32 scalars,
    compiled to a native kernel over flat float32 arrays of one length: the tests hold the
    emitter's C++ for each primitive to XLA's with it."""
    scalar = jax.ShapeDtypeStruct((), jnp.float32)
    closed = jax.make_jaxpr(fn)(*[scalar] * n_inputs)
    source = _program(closed, [("drone", 1)] * n_inputs, [1] * len(closed.out_avals), drones=1, slot=False)
    target = _register(source)

    def call(*arrays: jax.Array) -> list[jax.Array]:
        out = [jax.ShapeDtypeStruct(arrays[0].shape, jnp.float32)] * len(closed.out_avals)
        return jax.ffi.ffi_call(target, out)(*arrays)

    return call


# --- compile, load, register --------------------------------------------------------------------


def _compiler() -> str:
    cxx = os.environ.get("CXX", "g++")
    path = shutil.which(cxx)
    if path is None:
        raise UserError(
            f"the native backend compiles its kernel with a C++ compiler, and {cxx!r} was not found",
            field="backend",
            fix="install g++ (or set CXX to a GCC-compatible compiler), or use backend='jax'",
        )
    return path


def _cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV) or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "defoneos-mava", "native")
    return Path(root)


def library_path(source: str) -> Path:
    """Where ``source``'s compiled kernel is kept: named by a hash of everything that makes it."""
    cxx = _compiler()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=False).stdout
    key = "\0".join([source, cxx, version, *FLAGS, platform.machine(), cpu_flags(), jax.ffi.include_dir(), jaxlib.__version__])
    return _cache_dir() / f"tick-{hashlib.sha256(key.encode()).hexdigest()[:20]}.so"


def compile_kernel(source: str) -> Path:
    """The shared library of ``source``, compiled once and kept in the cache directory."""
    library = library_path(source)
    if library.exists():
        return library
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        src, built = Path(tmp) / "tick.cc", Path(tmp) / "tick.so"
        src.write_text(source)
        command = [_compiler(), *FLAGS, f"-I{jax.ffi.include_dir()}", str(src), "-o", str(built)]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise RuntimeError(f"compiling the native kernel failed ({command[0]}):\n{result.stderr[-4000:]}")
        os.replace(built, library)  # atomic: another process sees the whole library or none
    return library


@functools.cache
def _register(source: str) -> str:
    """The FFI target of ``source``'s kernel, compiled (or found in the cache) and loaded.
    Registration is per process (XLA's table of custom calls), so the library stays loaded."""
    library = compile_kernel(source)
    try:
        handle = ctypes.cdll.LoadLibrary(str(library))
    except OSError:  # a damaged file in the cache: build it again
        library.unlink(missing_ok=True)
        try:
            handle = ctypes.cdll.LoadLibrary(str(compile_kernel(source)))
        except OSError as err:
            raise UserError(
                f"the native kernel was built but cannot be loaded from {library}: {err}",
                field="backend",
                fix=f"point {CACHE_ENV} at a directory where shared libraries may run, or use backend='jax'",
            ) from None
    name = f"defoneos_native_{library.stem.removeprefix('tick-')}"
    jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(handle.defoneos_native_tick), platform="cpu")
    _LOADED.append(handle)
    return name


@functools.cache
def _target(config: SimConfig, layout: _Layout) -> str:
    return _register(kernel_source(config, layout))


_LOADED: list[ctypes.CDLL] = []


def _state(s: DroneState) -> dict[str, jax.Array]:
    """Every per-drone field the kernel reads and writes, by name (``kernels.moving_state`` and
    the slow disturbances)."""
    return {**moving_state(s), **{name: getattr(s, name) for name in DISTURBANCES}}


def _key_words(keys: jax.Array) -> jax.Array:
    """The worlds' keys as (worlds, 2) uint32 words, the Threefry key ``threefry`` reproduces."""
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if jax.random.key_impl(keys) != jax.random.key_impl(jax.random.key(0, impl="threefry2x32")):
            raise UserError("the native backend draws Threefry numbers; these keys are another PRNG", field="keys", fix="use jax.random.PRNGKey or threefry2x32 keys")
        keys = jax.random.key_data(keys)
    if keys.dtype != jnp.uint32 or keys.shape[-1:] != (2,):
        raise UserError(f"the native backend needs Threefry keys, uint32 (worlds, 2); got {keys.dtype}{tuple(keys.shape)}", field="keys")
    threefry.check_partitionable()
    return keys


def native_operands(params: SimParams, state: dict[str, jax.Array], commands: jax.Array, keys: jax.Array, params_batched: bool) -> dict:
    """Every array the kernel reads, with where each drone finds its row: (group, field) ->
    (array, layout). The state (``_state``) comes first, in the order the kernel writes it."""
    check_splittable(params.airframe, AirframeParams.VECTOR_FIELDS, params_batched)
    check_splittable(params.controller, ctl.ControllerParams.VECTOR_FIELDS, params_batched)
    world_operand = lambda array: (array, operand(array, per_drone=False, batched=params_batched))
    operands = {("state", name): (array, operand(array, per_drone=True, batched=True)) for name, array in state.items()}
    operands |= vehicle_operands(params, params_batched)
    operands["tick", "command"] = commands, operand(commands, per_drone=True, batched=True)
    words = jax.lax.bitcast_convert_type(_key_words(keys), jnp.float32)  # every operand is float32
    operands["tick", "key"] = words, operand(words, per_drone=False, batched=True)
    operands["tick", "dt"] = world_operand(params.dt)
    env = params.environment
    operands |= {("environment", f.name): world_operand(getattr(env, f.name)) for f in dataclasses.fields(EnvironmentParams)}
    worlds, drones = state["pos"].shape[:2]
    for (group, name), (array, op) in operands.items():
        lead = (worlds,) * op.batched + (drones,) * op.per_drone
        if tuple(array.shape) != lead + op.shape:
            raise ValueError(f"native tick: {group}.{name} has shape {tuple(array.shape)}, not {lead + op.shape} ({worlds} worlds of {drones} drones)")
    return operands


def native_tick(config: SimConfig, operands: dict, state: dict[str, jax.Array]) -> list[jax.Array]:
    """The kernel's call: the new state, flat, in ``state``'s order."""
    layout = _Layout(operands=tuple((k, op) for k, (_, op) in operands.items()), state=tuple(state))
    n_total = math.prod(state["pos"].shape[:-1])
    call = jax.ffi.ffi_call(
        _target(config, layout),
        [jax.ShapeDtypeStruct((n_total * operands["state", k][1].size,), jnp.float32) for k in layout.state],
        # The kernel loads a block's state before it stores it: the new state goes over the old.
        input_output_aliases={i: i for i in range(len(layout.state))},
    )
    return call(*(jnp.asarray(array, jnp.float32).reshape(-1) for array, _ in operands.values()))


def make_native_step(config: SimConfig, *, params_batched: bool = False):
    """The batched tick (``simulator.make_batched_step``) with everything but collisions in the
    native kernel."""
    if jax.default_backend() != "cpu":
        raise UserError(f"the native backend runs on the CPU, and JAX's default backend is {jax.default_backend()!r}", field="backend", fix="use backend='fused' on a GPU")

    def step(params: SimParams, states: DroneState, commands: jax.Array, keys: jax.Array) -> DroneState:
        state = _state(states)
        operands = native_operands(params, state, commands, keys, params_batched)
        with part("substeps"):
            out = native_tick(config, operands, state)
        return finish_batch(config, params, states, state, out, params_batched)

    return step
