"""Reading and writing the council's files, with one-line errors that name the file and the fix.

Writes are atomic (a temporary file in the same folder, flushed, then renamed), so a file is
either the old one or the new one, never half of each. Private keys are created 0600 from the
first byte and never replace an existing file: losing a reviewer's key by a typo is worse than
an error. (The same few lines as ``learn.checkpoint.atomic_write_bytes``, kept here so that the
council's command line, which reviewers run on their own machines, does not load JAX.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import UserError
from ..fileio import atomic_write, write_new_private
from .canonical import canonical_json


def read_bytes(path: str | Path, what: str, fix: str) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{what} not found", file=path, fix=fix) from None
    except IsADirectoryError:
        raise UserError(f"{what} is a folder, not a file", file=path, fix=fix) from None
    except OSError as err:
        raise UserError(f"{what} cannot be read ({err.strerror})", file=path, fix=fix) from None


def read_json(path: str | Path, what: str, fix: str) -> Any:
    return parse_json_bytes(read_bytes(path, what, fix), path, what, fix)


def parse_json_bytes(data: bytes, path: str | Path, what: str, fix: str) -> Any:
    """JSON from bytes already read (so a digest of those bytes describes what was parsed)."""
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"{what} is not UTF-8 text", file=path, fix=fix) from None
    except json.JSONDecodeError as err:
        raise UserError(f"{what} is not valid JSON ({err.msg})", file=path, line=err.lineno, fix=fix) from None


def write_atomic(path: str | Path, data: bytes, mode: int = 0o644) -> None:
    atomic_write(path, data, mode=mode)


def write_json(path: str | Path, value: Any) -> None:
    """Canonical JSON plus a newline (what is signed is what is stored), atomically."""
    write_atomic(path, canonical_json(value) + b"\n")


def write_private(path: str | Path, data: bytes) -> None:
    """Write a secret: 0600 from creation, atomic, and never over an existing file."""
    if not write_new_private(path, data):
        raise UserError("a key file is already there; it was not overwritten", file=path, fix="choose another path, or move the old key away first")
