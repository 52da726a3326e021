"""Where the env meets the reward registry: which signals each family offers, and the compiled
``RewardProgram`` an env evaluates each tick (the default registry's, unless one is given).

``signal_universe()`` is every name any expression may read (all families' signals, the core's
common ones, the custom ones); the registry loader checks terms against it, and each family's
program keeps the terms its own signals can feed.
"""

from __future__ import annotations

import functools
from pathlib import Path

from ..rewards.custom_api import CustomSignal, load_custom_signals
from ..rewards.registry import Registry, RewardProgram, compile_program, default_registry_path, load_registry
from .signals import COMMON_SIGNALS


def family_classes() -> tuple[type, ...]:
    from .contest import Contest
    from .escort import Escort
    from .formation import Formation
    from .hover import Hover
    from .intercept import Intercept
    from .patrol import Patrol
    from .payload import Payload
    from .search import Search
    from .waypoint import Waypoint

    return (Hover, Waypoint, Formation, Search, Patrol, Escort, Intercept, Payload, Contest)


def family_signals(task_or_class: object) -> dict[str, str]:
    """A family's own signals and the core's common ones, name -> description."""
    return {**task_or_class.signals, **COMMON_SIGNALS}


def custom_path(registry_path: str | Path) -> Path:
    """``custom.py`` beside the registry file."""
    return Path(registry_path).parent / "custom.py"


def signal_universe(custom: tuple[CustomSignal, ...] = ()) -> dict[str, str]:
    names: dict[str, str] = dict(COMMON_SIGNALS)
    for cls in family_classes():
        names.update(cls.signals)
    names.update({c.name: c.description for c in custom})
    return names


def load(path: str | Path | None = None) -> tuple[Registry, tuple[CustomSignal, ...]]:
    """A registry file and the custom signals beside it, checked against every signal."""
    path = Path(path) if path is not None else default_registry_path()
    custom = load_custom_signals(custom_path(path))
    return load_registry(path, signal_universe(custom)), custom


@functools.lru_cache(maxsize=8)
def _default(path: str, mtime_ns: int) -> tuple[Registry, tuple[CustomSignal, ...]]:
    return load(path)


def program_for(task: object, registry_path: str | Path | None = None) -> RewardProgram:
    """The compiled program of ``task``'s family from a registry file (default: the project's)."""
    path = Path(registry_path) if registry_path is not None else default_registry_path()
    registry, custom = _default(str(path.resolve()), path.stat().st_mtime_ns if path.exists() else 0)
    return compile_program(registry, task.name, family_signals(task), custom)
