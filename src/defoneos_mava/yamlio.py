"""Load operator-written YAML and validate it against a pydantic model, with errors that name
the file, the line, the field and the fix.

PyYAML's composed node graph keeps the line of every mapping key and value; we walk it once to
map each field path to its line, so a pydantic error location becomes ``file:line: field``.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from .errors import UserError

M = TypeVar("M", bound=pydantic.BaseModel)
FieldPath = tuple[str | int, ...]


def _line_index(node: yaml.Node, path: FieldPath, out: dict[FieldPath, int]) -> None:
    out[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            child = path + (str(key.value),)
            _line_index(value, child, out)
            out[child] = key.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_index(item, path + (i,), out)


def read_yaml(path: str | Path) -> tuple[Any, dict[FieldPath, int]]:
    """Parse a YAML file; return the data and a map from field path to line number."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError("file not found", file=path, fix="check the path") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"cannot read file ({err.__class__.__name__})", file=path) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise UserError(
            f"not valid YAML: {problem}",
            file=path,
            line=mark.line + 1 if mark else None,
            fix="check indentation, colons and quoting near this line",
        ) from None
    lines: dict[FieldPath, int] = {}
    if node is not None:
        _line_index(node, (), lines)
    return data, lines


def _nearest_line(lines: dict[FieldPath, int], loc: FieldPath) -> int | None:
    for cut in range(len(loc), -1, -1):
        if loc[:cut] in lines:
            return lines[loc[:cut]]
    return None


def _fix_for(error: dict[str, Any]) -> str | None:
    kind = error["type"]
    if kind == "value_error":
        return None  # our validators' messages already say what to change
    if kind == "extra_forbidden":
        return "remove this key or correct its spelling"
    if kind == "missing":
        return "add this field"
    ctx = error.get("ctx") or {}
    for bound, word in (("gt", "greater than"), ("ge", "at least"), ("lt", "less than"), ("le", "at most")):
        if bound in ctx:
            return f"use a value {word} {ctx[bound]}"
    if kind.endswith("_type") or kind.endswith("_parsing"):
        return "use a value of the expected type"
    return "see the schema in the docs"


def validate(model: type[M], data: Any, *, file: str | Path, lines: dict[FieldPath, int] | None = None) -> M:
    """Validate ``data`` against ``model``; raise one ``UserError`` for the first problem."""
    lines = lines or {}
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as err:
        errors = err.errors()
        # A misspelt key shows up twice: as an unknown key and as a missing one. The unknown
        # key is where the user's eye should go, with the missing name as the suggestion.
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        loc = tuple(first["loc"])
        if first["type"] == "extra_forbidden":
            missing = [str(e["loc"][-1]) for e in errors if e["type"] == "missing" and tuple(e["loc"][:-1]) == loc[:-1]]
            close = difflib.get_close_matches(str(loc[-1]), missing, n=1)
            if close:
                field = ".".join(str(p) for p in loc)
                raise UserError("unknown key", file=file, line=_nearest_line(lines, loc), field=field, fix=f"did you mean {close[0]!r}?") from None
        field = ".".join(str(p) for p in loc) or "(top level)"
        message = first["msg"].removeprefix("Value error, ")
        if first["type"] not in ("missing",) and "input" in first and not isinstance(first["input"], dict):
            message += f" (got {first['input']!r})"
        raise UserError(message, file=file, line=_nearest_line(lines, loc), field=field, fix=_fix_for(first)) from None


def load_model(model: type[M], path: str | Path) -> M:
    """Read a YAML file and validate it against ``model``."""
    data, lines = read_yaml(path)
    return validate(model, data, file=path, lines=lines)
