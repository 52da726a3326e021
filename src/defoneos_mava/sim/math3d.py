"""Vectors and quaternions stored component by component (structure of arrays).

Inside the physics loop every 3-vector, quaternion and per-rotor quantity is a ``Vec``: a tuple
of same-shaped arrays, one per component. Arithmetic reads like vector maths, but XLA only ever
sees elementwise operations on whole arrays: no concatenations, no strided slices, no
reductions over a 3-wide axis. That is what lets a whole tick fuse into a few SIMD-friendly
kernels on the CPU and the GPU (an (N, 3) layout was 4-15x slower; see docs/physics.md).

Quaternions are (w, x, y, z), Hamilton convention, rotating body vectors into the world frame.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from . import trig


@jax.tree_util.register_pytree_node_class
class Vec:
    """A small fixed-size vector of arrays, with elementwise arithmetic."""

    __slots__ = ("c",)

    def __init__(self, *components: Any) -> None:
        self.c = tuple(components)

    # pytree protocol
    def tree_flatten(self):
        return self.c, None

    @classmethod
    def tree_unflatten(cls, _aux, children):
        return cls(*children)

    # construction and conversion
    @classmethod
    def of(cls, array: jax.Array) -> "Vec":
        """Split the trailing axis of ``array`` into components."""
        return cls(*(array[..., i] for i in range(array.shape[-1])))

    def stack(self) -> jax.Array:
        return jnp.stack(self.c, axis=-1)

    def __len__(self) -> int:
        return len(self.c)

    def __getitem__(self, i: int) -> jax.Array:
        return self.c[i]

    def __iter__(self):
        return iter(self.c)

    @property
    def x(self) -> jax.Array:
        return self.c[0]

    @property
    def y(self) -> jax.Array:
        return self.c[1]

    @property
    def z(self) -> jax.Array:
        return self.c[2]

    # elementwise arithmetic with a Vec or a broadcastable array/scalar
    def _zip(self, other: Any, fn: Callable[[Any, Any], Any]) -> "Vec":
        if isinstance(other, Vec):
            return Vec(*(fn(a, b) for a, b in zip(self.c, other.c, strict=True)))
        return Vec(*(fn(a, other) for a in self.c))

    def __add__(self, o):
        return self._zip(o, lambda a, b: a + b)

    def __radd__(self, o):
        return self._zip(o, lambda a, b: b + a)

    def __sub__(self, o):
        return self._zip(o, lambda a, b: a - b)

    def __rsub__(self, o):
        return self._zip(o, lambda a, b: b - a)

    def __mul__(self, o):
        return self._zip(o, lambda a, b: a * b)

    def __rmul__(self, o):
        return self._zip(o, lambda a, b: b * a)

    def __truediv__(self, o):
        return self._zip(o, lambda a, b: a / b)

    def __neg__(self):
        return Vec(*(-a for a in self.c))

    def map(self, fn: Callable[[jax.Array], jax.Array]) -> "Vec":
        return Vec(*(fn(a) for a in self.c))

    def sum(self) -> jax.Array:
        out = self.c[0]
        for a in self.c[1:]:
            out = out + a
        return out

    def max(self) -> jax.Array:
        out = self.c[0]
        for a in self.c[1:]:
            out = jnp.maximum(out, a)
        return out

    def min(self) -> jax.Array:
        out = self.c[0]
        for a in self.c[1:]:
            out = jnp.minimum(out, a)
        return out

    def dot(self, o: "Vec") -> jax.Array:
        return (self * o).sum()

    def norm(self) -> jax.Array:
        return jnp.sqrt(self.dot(self))


def zip_map(fn: Callable[..., jax.Array], *vecs: Any) -> Vec:
    """Apply ``fn`` componentwise; non-Vec arguments are broadcast to every component."""
    n = next(len(v) for v in vecs if isinstance(v, Vec))
    return Vec(*(fn(*(v[i] if isinstance(v, Vec) else v for v in vecs)) for i in range(n)))


def where(cond: jax.Array, a: Vec | Any, b: Vec | Any) -> Vec:
    return zip_map(lambda x, y: jnp.where(cond, x, y), a, b)


def clip(v: Vec, lo: Any, hi: Any) -> Vec:
    return zip_map(jnp.clip, v, lo, hi)


def vec3(x: Any, y: Any, z: Any) -> Vec:
    return Vec(x, y, z)


def cross(a: Vec, b: Vec) -> Vec:
    return Vec(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def normalize(a: Vec, eps: float = 1e-12) -> Vec:
    # One reciprocal square root and a multiply per component: a divide is several instructions
    # on a GPU and among the slowest arithmetic on a CPU.
    return a * jax.lax.rsqrt(jnp.maximum(a.dot(a), eps * eps))


# quaternions: Vec(w, x, y, z)


def quat_mul(p: Vec, q: Vec) -> Vec:
    pw, px, py, pz = p.c
    qw, qx, qy, qz = q.c
    return Vec(
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conj(q: Vec) -> Vec:
    return Vec(q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Vec) -> Vec:
    return q * jax.lax.rsqrt(q.dot(q))


def quat_canonical(q: Vec) -> Vec:
    """The same rotation with w >= 0."""
    return where(q[0] < 0, -q, q)


def quat_imag(q: Vec) -> Vec:
    return Vec(q[1], q[2], q[3])


def rotate(q: Vec, v: Vec) -> Vec:
    """R(q) v: a body-frame vector in the world frame."""
    u = quat_imag(q)
    t = 2.0 * cross(u, v)
    return v + q[0] * t + cross(u, t)


def rotate_inv(q: Vec, v: Vec) -> Vec:
    """R(q)^T v: a world-frame vector in the body frame."""
    return rotate(quat_conj(q), v)


def body_z(q: Vec) -> Vec:
    """Third column of R(q): the body z axis (down in FRD) in the world frame."""
    w, x, y, z = q.c
    return Vec(2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def heading(q: Vec) -> tuple[jax.Array, jax.Array]:
    """(cos yaw, sin yaw) from the body x axis' horizontal projection, without trigonometry."""
    w, x, y, z = q.c
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    n = jnp.sqrt(r00 * r00 + r10 * r10)
    ok = n > 1e-9
    inv = 1.0 / jnp.where(ok, n, 1.0)
    return jnp.where(ok, r00 * inv, 1.0), jnp.where(ok, r10 * inv, 0.0)


def yaw_of(q: Vec) -> jax.Array:
    w, x, y, z = q.c
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def euler_of(q: Vec) -> Vec:
    """(roll, pitch, yaw), ZYX Tait-Bryan angles as PX4 reports them."""
    w, x, y, z = q.c
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    return Vec(roll, pitch, yaw_of(q))


def quat_from_euler(roll: jax.Array, pitch: jax.Array, yaw: jax.Array) -> Vec:
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return Vec(
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_from_rotation_vector(r: Vec) -> Vec:
    """exp map of a rotation vector (angle * unit axis), with its series near zero."""
    angle = r.norm()
    small = angle < 1e-4
    safe = jnp.where(small, 1.0, angle)
    sin_half, cos_half = trig.sincos(0.5 * angle)
    k = jnp.where(small, 0.5 - angle * angle / 48.0, sin_half / safe)
    return Vec(cos_half, r.x * k, r.y * k, r.z * k)


def quat_between(src: Vec, dst: Vec) -> Vec:
    """Shortest rotation taking unit vector ``src`` onto unit vector ``dst`` (PX4 Quatf(v1, v2))."""
    c = src.dot(dst)
    axis = cross(src, dst)
    q = Vec(1.0 + c, axis.x, axis.y, axis.z)
    zero = jnp.zeros_like(c)
    # Opposite vectors: 180 degrees about any axis orthogonal to src.
    use_x = jnp.abs(src.x) > jnp.abs(src.z)
    ortho = where(use_x, Vec(-src.y, src.x, zero), Vec(zero, -src.z, src.y))
    flip = Vec(zero, ortho.x, ortho.y, ortho.z)
    return quat_normalize(where(c < -1.0 + 1e-6, flip, q))


def quat_from_dcm_columns(cx: Vec, cy: Vec, cz: Vec) -> Vec:
    """Quaternion of the rotation matrix with columns cx, cy, cz (Shepperd's method)."""
    r00, r10, r20 = cx.c
    r01, r11, r21 = cy.c
    r02, r12, r22 = cz.c
    tr = r00 + r11 + r22
    c0 = Vec(1 + tr, r21 - r12, r02 - r20, r10 - r01)
    c1 = Vec(r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20)
    c2 = Vec(r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21)
    c3 = Vec(r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22)
    # The best-conditioned candidate, chosen by comparisons (no reductions).
    use0 = tr >= jnp.maximum(r00, jnp.maximum(r11, r22))
    use1 = ~use0 & (r00 >= r11) & (r00 >= r22)
    use2 = ~use0 & ~use1 & (r11 >= r22)
    q = where(use0, c0, where(use1, c1, where(use2, c2, c3)))
    return quat_canonical(quat_normalize(q))


# array-level conveniences for code outside the physics loop


def euler_of_array(quat: jax.Array) -> jax.Array:
    return euler_of(Vec.of(quat)).stack()


def quat_from_euler_array(roll: jax.Array, pitch: jax.Array, yaw: jax.Array) -> jax.Array:
    return quat_from_euler(roll, pitch, yaw).stack()


def split_fields(obj: Any, names: tuple[str, ...]) -> Any:
    """A copy of dataclass ``obj`` with the named array fields split into Vecs."""
    import dataclasses

    return dataclasses.replace(obj, **{n: Vec.of(getattr(obj, n)) for n in names})


def stack_fields(obj: Any, names: tuple[str, ...]) -> Any:
    """Inverse of ``split_fields``."""
    import dataclasses

    return dataclasses.replace(obj, **{n: getattr(obj, n).stack() for n in names})
