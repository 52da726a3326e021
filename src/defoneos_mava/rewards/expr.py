"""The safe expression compiler: one registry expression (Python syntax, a small whitelist)
becomes a function of a dict of JAX arrays.

Allowed: numbers; signal names; ``+ - * / **``, unary ``-``; comparisons (``< <= > >= == !=``,
giving 1.0 or 0.0); ``and`` / ``or`` / ``not`` on such 0/1 values; and the calls
``min(a, b)``, ``max(a, b)``, ``clip(x, lo, hi)``, ``where(cond, a, b)``, ``abs(x)``,
``sqrt(x)``. Nothing else parses: no attributes, no subscripts, no other calls, no strings, no
lambdas, so an operator's file can never run code. Errors name the expression, the column and
what is allowed.
"""

from __future__ import annotations

import ast
import dataclasses
import operator
from collections.abc import Callable, Mapping
from typing import Any

import jax.numpy as jnp


class ExpressionError(ValueError):
    """An expression that does not compile; ``column`` is 1-based within the expression."""

    def __init__(self, message: str, column: int | None = None) -> None:
        super().__init__(message)
        self.column = column


Signals = Mapping[str, Any]
Compiled = Callable[[Signals], Any]

_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv, ast.Pow: operator.pow}
_COMPARE = {ast.Lt: jnp.less, ast.LtE: jnp.less_equal, ast.Gt: jnp.greater, ast.GtE: jnp.greater_equal, ast.Eq: jnp.equal, ast.NotEq: jnp.not_equal}
_CALLS: dict[str, tuple[int, Callable[..., Any]]] = {
    "min": (2, jnp.minimum),
    "max": (2, jnp.maximum),
    "clip": (3, jnp.clip),
    "where": (3, lambda c, a, b: jnp.where(c != 0, a, b)),
    "abs": (1, jnp.abs),
    "sqrt": (1, lambda x: jnp.sqrt(jnp.maximum(x, 0.0))),
}
ALLOWED = "numbers, signal names, + - * / **, comparisons, and/or/not, and " + ", ".join(f"{k}()" for k in _CALLS)


def _f32(x: Any) -> Any:
    return jnp.asarray(x, jnp.float32)


@dataclasses.dataclass(frozen=True)
class Expression:
    """A compiled expression: its source, the signals it reads, and the function."""

    source: str
    signals: frozenset[str]
    fn: Compiled = dataclasses.field(compare=False)

    def __call__(self, signals: Signals) -> Any:
        return _f32(self.fn(signals))


def compile_expression(source: str, allowed_signals: Mapping[str, Any] | frozenset[str] | set[str]) -> Expression:
    """Compile ``source`` over ``allowed_signals`` (names); raise ``ExpressionError`` otherwise."""
    if not isinstance(source, str) or not source.strip():
        raise ExpressionError("an expression must be a non-empty string")
    try:
        tree = ast.parse(source.strip(), mode="eval")
    except SyntaxError as err:
        raise ExpressionError(f"not a valid expression ({err.msg})", err.offset) from None
    used: set[str] = set()
    fn = _node(tree.body, frozenset(allowed_signals), used)
    return Expression(source=source.strip(), signals=frozenset(used), fn=fn)


def _node(node: ast.AST, allowed: frozenset[str], used: set[str]) -> Compiled:
    col = getattr(node, "col_offset", -1) + 1
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"only numbers are allowed as constants (got {node.value!r})", col)
        value = float(node.value)
        return lambda s: value
    if isinstance(node, ast.Name):
        name = node.id
        if name not in allowed:
            raise ExpressionError(f"unknown signal {name!r}; this task family's signals are {sorted(allowed)}", col)
        used.add(name)
        return lambda s: s[name]
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        op, left, right = _BINARY[type(node.op)], _node(node.left, allowed, used), _node(node.right, allowed, used)
        return lambda s: op(_f32(left(s)), _f32(right(s)))
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd, ast.Not)):
        inner = _node(node.operand, allowed, used)
        if isinstance(node.op, ast.USub):
            return lambda s: -_f32(inner(s))
        if isinstance(node.op, ast.Not):
            return lambda s: _f32(_f32(inner(s)) == 0)
        return inner
    if isinstance(node, ast.Compare):
        parts = [_node(node.left, allowed, used)] + [_node(c, allowed, used) for c in node.comparators]
        ops = []
        for o in node.ops:
            if type(o) not in _COMPARE:
                raise ExpressionError(f"comparison {type(o).__name__} is not allowed", col)
            ops.append(_COMPARE[type(o)])

        def compare(s: Signals) -> Any:
            values = [_f32(p(s)) for p in parts]
            out = jnp.ones((), bool)
            for o, a, b in zip(ops, values[:-1], values[1:]):
                out = out & o(a, b)
            return _f32(out)

        return compare
    if isinstance(node, ast.BoolOp):
        items = [_node(v, allowed, used) for v in node.values]
        if isinstance(node.op, ast.And):
            return lambda s: _f32(jnp.all(jnp.stack(jnp.broadcast_arrays(*[_f32(i(s)) != 0 for i in items])), axis=0))
        return lambda s: _f32(jnp.any(jnp.stack(jnp.broadcast_arrays(*[_f32(i(s)) != 0 for i in items])), axis=0))
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in _CALLS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ExpressionError(f"call {name!r} is not allowed; allowed calls are {sorted(_CALLS)}", col)
        if node.keywords:
            raise ExpressionError(f"{node.func.id}() takes no keyword arguments", col)
        arity, impl = _CALLS[node.func.id]
        if len(node.args) != arity:
            raise ExpressionError(f"{node.func.id}() takes {arity} argument(s), got {len(node.args)}", col)
        args = [_node(a, allowed, used) for a in node.args]
        return lambda s: impl(*[_f32(a(s)) for a in args])
    kind = type(node).__name__
    raise ExpressionError(f"{kind} is not allowed here; allowed are {ALLOWED}", col)
