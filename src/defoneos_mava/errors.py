"""User-facing errors: one clear message naming what and where, and a non-zero exit.

Library code raises ``UserError`` for anything a user can cause and fix (a bad file, an
out-of-range value, a missing key). Entry points wrap ``main`` with ``exit_on_user_error`` so
the user sees one line with the location and the fix, never a traceback.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


class UserError(Exception):
    """A mistake the user can fix. Carries where it is and how to fix it."""

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        line: int | None = None,
        field: str | None = None,
        fix: str | None = None,
    ) -> None:
        self.message = message
        self.file = str(file) if file is not None else None
        self.line = line
        self.field = field
        self.fix = fix
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.file:
            where = self.file + (f":{self.line}" if self.line else "") + ": "
        field = f"{self.field}: " if self.field else ""
        fix = f" Fix: {self.fix}" if self.fix else ""
        return f"{where}{field}{self.message}.{fix}" if not self.message.endswith(".") else (
            f"{where}{field}{self.message}{fix}"
        )


EXIT_USER_ERROR = 2


def exit_on_user_error(main: Callable[..., Any]) -> Callable[..., Any]:
    """Run ``main``; turn a ``UserError`` into one line on stderr and exit status 2."""

    @functools.wraps(main)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return main(*args, **kwargs)
        except UserError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(EXIT_USER_ERROR)

    return wrapper
