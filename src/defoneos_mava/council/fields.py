"""Strict readers for fields of the council's JSON documents.

Every document is parsed into a frozen dataclass before anything is computed from it, and a
field of the wrong type is an error, not a coercion: a roster threshold of ``"23"`` or ``23.0``
is refused rather than guessed at, because what is signed must be exactly what was meant.
Errors carry the field's path; the caller that knows the file adds it (``in_file``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from ..errors import UserError

HEX64 = re.compile(r"^[0-9a-f]{64}$")


def in_file(err: UserError, path: str | Path) -> UserError:
    """The same error, now naming the file it came from."""
    return UserError(err.message, file=path, line=err.line, field=err.field, fix=err.fix)


def need_object(value: Any, field: str) -> dict:
    if not isinstance(value, dict):
        raise UserError(f"must be a JSON object (got {type(value).__name__})", field=field)
    return value


def only_keys(obj: dict, allowed: set[str], field: str) -> None:
    extra = sorted(set(obj) - allowed)
    if extra:
        raise UserError(f"unknown key {extra[0]!r}", field=field, fix=f"use only {sorted(allowed)}")


def need(obj: dict, key: str, field: str) -> Any:
    if key not in obj:
        raise UserError("is missing", field=f"{field}.{key}" if field else key)
    return obj[key]


def need_int(obj: dict, key: str, field: str, minimum: int | None = None) -> int:
    value = need(obj, key, field)
    name = f"{field}.{key}" if field else key
    if type(value) is not int:  # bool is an int subclass, and floats are refused on purpose
        raise UserError(f"must be an integer (got {value!r})", field=name)
    if minimum is not None and value < minimum:
        raise UserError(f"must be at least {minimum} (got {value})", field=name)
    return value


def optional_int(obj: dict, key: str, field: str) -> int | None:
    if obj.get(key) is None:
        return None
    return need_int(obj, key, field)


def need_str(obj: dict, key: str, field: str) -> str:
    value = need(obj, key, field)
    if not isinstance(value, str) or not value:
        raise UserError(f"must be a non-empty string (got {value!r})", field=f"{field}.{key}" if field else key)
    return value


def need_bool(obj: dict, key: str, field: str, default: bool) -> bool:
    value = obj.get(key, default)
    if not isinstance(value, bool):
        raise UserError(f"must be true or false (got {value!r})", field=f"{field}.{key}" if field else key)
    return value


def need_hex(obj: dict, key: str, field: str, size: int) -> bytes:
    """``size`` bytes written as lowercase hex (one spelling per value, so digests agree)."""
    value = need(obj, key, field)
    name = f"{field}.{key}" if field else key
    if not isinstance(value, str) or not re.fullmatch(rf"[0-9a-f]{{{2 * size}}}", value):
        raise UserError(f"must be {size} bytes as {2 * size} lowercase hex digits (got {value!r:.80})", field=name)
    return bytes.fromhex(value)


def need_format(obj: dict, want: str, fix: str, field: str = "format") -> None:
    """Checked first, so a file of the wrong kind is named as such, not as a list of odd keys."""
    got = obj.get("format")
    if got != want:
        raise UserError(f"is {got!r}, expected {want!r} (not this kind of file, or another version)", field=field, fix=fix)
