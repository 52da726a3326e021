"""Canonical JSON (RFC 8785, "JCS"): the one byte form in which audit messages are hashed and signed.

Two writers that mean the same value must produce the same bytes, or hashes stop meaning
anything. The rules, as JCS states them:

- objects: members sorted by key, compared as UTF-16 code units (not code points: a key holding
  an emoji sorts before one holding U+FB33); keys are strings; no duplicate keys;
- no whitespace anywhere; UTF-8 output; strings escape only ``"``, ``\\`` and the controls below
  U+0020 (``\\b \\t \\n \\f \\r`` short, the rest as ``\\u00xx``), everything else is literal;
- numbers are IEEE-754 doubles written the way ECMAScript's ``Number.prototype.toString`` writes
  them (shortest round-trip digits; plain notation for 1e-6 <= |x| < 1e21, else ``1e+21`` style;
  ``-0`` is ``0``). NaN and infinities have no form and are refused.

One tightening of our own: a Python ``int`` is accepted only within +-(2**53 - 1), where a double
holds it exactly; beyond that JCS would silently round it, so we refuse it (store such a value as a
string). ``bool`` is never taken for an ``int``. Anything else (numpy scalars, bytes, sets) is
refused too: callers convert explicitly, so the record says what they meant.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

MAX_SAFE_INTEGER = 2**53 - 1


class CanonicalJSONError(ValueError):
    """A value with no canonical form, or bytes that are not canonical. ``path`` says where."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def canonical_json(value: Any) -> bytes:
    """The RFC 8785 canonical UTF-8 bytes of ``value`` (dicts, lists, str, int, float, bool, None)."""
    parts: list[str] = []
    _encode(value, "$", parts)
    text = "".join(parts)
    try:
        return text.encode("utf-8")
    except UnicodeEncodeError as err:  # a lone surrogate somewhere: not Unicode text at all
        raise CanonicalJSONError("$", f"string holds a lone surrogate at character {err.start}") from None


def parse_canonical(data: bytes) -> Any:
    """Parse ``data`` and insist it is already in canonical form (so its hash is the value's hash)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise CanonicalJSONError("$", f"not UTF-8 (byte {err.start})") from None
    try:
        value = json.loads(text, object_pairs_hook=_no_duplicate_keys, parse_constant=_no_constants,
                           parse_int=_integer_literal)
    except CanonicalJSONError:
        raise
    except (ValueError, RecursionError) as err:
        raise CanonicalJSONError("$", f"not JSON ({err})") from None
    if canonical_json(value) != data:
        raise CanonicalJSONError("$", "JSON is not in canonical form (RFC 8785)")
    return value


def format_number(x: float | int) -> str:
    """A number as JCS writes it (ECMAScript ``Number.prototype.toString`` of the double)."""
    if isinstance(x, bool):
        raise TypeError("a bool is not a number here")
    if isinstance(x, int):
        if abs(x) > MAX_SAFE_INTEGER:
            raise OverflowError(f"integer {x} is outside +-(2**53 - 1); store it as a string")
        return str(x)
    if not math.isfinite(x):
        raise ValueError(f"{x} has no JSON form")
    if x == 0:
        return "0"  # also for -0.0, as ECMAScript does
    sign = "-" if x < 0 else ""
    digits, point = _shortest_digits(abs(x))
    k = len(digits)
    if k <= point <= 21:
        body = digits + "0" * (point - k)
    elif 0 < point <= 21:
        body = digits[:point] + "." + digits[point:]
    elif -6 < point <= 0:
        body = "0." + "0" * (-point) + digits
    else:
        exponent = point - 1
        mantissa = digits if k == 1 else digits[0] + "." + digits[1:]
        body = f"{mantissa}e{'+' if exponent > 0 else '-'}{abs(exponent)}"
    return sign + body


def _shortest_digits(x: float) -> tuple[str, int]:
    """(digits, point) with x = 0.<digits> * 10**point and the fewest digits that round-trip.

    Python's ``repr`` already picks the shortest round-tripping digits, nearest the true value
    and ties to even, which is exactly the choice ECMAScript prescribes; only the layout differs.
    """
    mantissa, _, exp = repr(x).partition("e")
    whole, _, frac = mantissa.partition(".")
    digits = whole + frac
    point = len(whole) + (int(exp) if exp else 0)
    stripped = digits.lstrip("0")
    point -= len(digits) - len(stripped)
    return stripped.rstrip("0"), point


def _encode(value: Any, path: str, out: list[str]) -> None:
    if value is None:
        out.append("null")
    elif value is True:
        out.append("true")
    elif value is False:
        out.append("false")
    elif isinstance(value, str):
        out.append(json.dumps(value, ensure_ascii=False))
    elif type(value) is int or type(value) is float:  # exact types: numpy scalars must be converted by the caller
        try:
            out.append(format_number(value))
        except (OverflowError, ValueError) as err:
            raise CanonicalJSONError(path, str(err)) from None
    elif isinstance(value, Mapping):
        for key in value:
            if not isinstance(key, str):
                raise CanonicalJSONError(path, f"object key {key!r} is not a string")
        out.append("{")
        for i, key in enumerate(sorted(value, key=_utf16_order(path))):
            if i:
                out.append(",")
            out.append(json.dumps(key, ensure_ascii=False))
            out.append(":")
            _encode(value[key], f"{path}.{key}", out)
        out.append("}")
    elif isinstance(value, (list, tuple)):
        out.append("[")
        for i, item in enumerate(value):
            if i:
                out.append(",")
            _encode(item, f"{path}[{i}]", out)
        out.append("]")
    else:
        raise CanonicalJSONError(
            path, f"{type(value).__name__} has no JSON form; convert it (float(), int(), str(), list()) first"
        )


def _utf16_order(path: str):
    def key(name: str) -> bytes:
        try:
            return name.encode("utf-16-be")
        except UnicodeEncodeError:
            raise CanonicalJSONError(path, f"object key {name!r} holds a lone surrogate") from None

    return key


def _integer_literal(text: str) -> int | float:
    # JCS numbers are doubles: a large float such as 2.0**60 is written as an integer literal, so
    # beyond the exact-int range a literal reads back as the double it denotes (and if it does not
    # denote one exactly, re-encoding differs and the bytes are refused as non-canonical).
    value = int(text)
    return value if abs(value) <= MAX_SAFE_INTEGER else float(value)


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise CanonicalJSONError("$", f"duplicate object key {key!r}")
        obj[key] = value
    return obj


def _no_constants(name: str) -> Any:
    raise CanonicalJSONError("$", f"{name} is not JSON")
