"""Canonical JSON for council documents: the audit log's RFC 8785 form (``audit.canonical``),
restricted to strings, integers, booleans, null, lists and objects with string keys.

Signatures are over bytes, so two parties must turn the same statement into the same bytes.
Floats are refused here as well, so that a reviewer's own tooling never has to reproduce JCS
number formatting: times are whole seconds and digests are hex strings.
"""

from __future__ import annotations

import hashlib
from typing import Any

from ..audit.canonical import canonical_json as _jcs


def _check(value: Any, where: str) -> None:
    if value is None or isinstance(value, (str, bool, int)):
        return  # bool is an int subclass; both are exact
    if isinstance(value, float):
        raise TypeError(f"{where}: floats are not allowed in canonical JSON (use integers)")
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: object keys must be strings (got {type(key).__name__})")
            _check(item, f"{where}.{key}")
        return
    raise TypeError(f"{where}: {type(value).__name__} is not a JSON value")


def canonical_json(value: Any) -> bytes:
    """``value`` as canonical JSON bytes; ``TypeError`` for anything outside the rules."""
    _check(value, "$")
    return _jcs(value)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def digest_of(value: Any) -> str:
    """SHA-256 (hex) of ``value``'s canonical JSON."""
    return sha256_hex(canonical_json(value))
