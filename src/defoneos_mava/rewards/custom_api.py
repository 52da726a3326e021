"""Code-backed reward signals: the documented way to give the registry a signal no family
computes (``rewards/custom.py`` is the operator's file).

A custom signal is a pure JAX function of a ``SignalContext`` returning one value per blue drone
(N,) or one for the team (); mark it with ``@signal(name, description)``. The loader imports the
file, collects the marked functions, and the env core calls them every tick, after the family's
own signals; registry expressions then read them by name like any other signal. Because this is
code, load it only from a file you trust (it runs with your permissions); YAML terms cannot run
code.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from ..errors import UserError


@dataclasses.dataclass(frozen=True)
class SignalContext:
    """What a custom signal sees after a tick: every drone's true state (blue first), blue's
    measurements, the task state, the stage parameters and the tick count."""

    drones: Any  # DroneState, (N + M, ...)
    meas: Any  # Measurement, blue's (N, ...)
    task: Any
    params: Any  # EnvParams
    step: jax.Array
    n_agents: int


@dataclasses.dataclass(frozen=True)
class CustomSignal:
    name: str
    description: str
    fn: Callable[[SignalContext], jax.Array] = dataclasses.field(compare=False)


def signal(name: str, description: str) -> Callable[[Callable], Callable]:
    """Mark ``fn(ctx) -> (N,) or ()`` as the custom signal ``name``."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ValueError(f"signal name {name!r} must be lower_snake_case")

    def mark(fn: Callable) -> Callable:
        fn.__reward_signal__ = (name, description)  # read by load_custom_signals
        return fn

    return mark


def load_custom_signals(path: str | Path | None) -> tuple[CustomSignal, ...]:
    """The marked functions of the file at ``path`` (none when it does not exist)."""
    if path is None or not Path(path).exists():
        return ()
    path = Path(path)
    spec = importlib.util.spec_from_file_location(f"defoneos_custom_signals_{abs(hash(str(path.resolve())))}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # an operator's file: report it, do not crash with its traceback
        raise UserError(f"cannot load custom signals ({type(err).__name__}: {err})", file=path, fix="fix the Python error in this file") from None
    found = []
    for value in vars(module).values():
        mark = getattr(value, "__reward_signal__", None)
        if mark is not None:
            found.append(CustomSignal(mark[0], mark[1], value))
    names = [s.name for s in found]
    for name in names:
        if names.count(name) > 1:
            raise UserError(f"custom signal {name!r} is defined twice", file=path, fix="give each @signal its own name")
    return tuple(sorted(found, key=lambda s: s.name))
