"""``python -m defoneos_mava.envs.docs``: regenerate docs/observations.md from the slot table
and docs/tasks.md from the registry and each family's own docstring (its success predicate,
signals and mission slots are documented once, in code)."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

from .observations import markdown_table


def tasks_markdown() -> str:
    from .core import TICK_S
    from .registry import REGISTRY, make

    lines = [
        "# Task families and registered ids",
        "",
        "Generated from `src/defoneos_mava/envs/registry.py` and each family's module docstring by",
        "`python -m defoneos_mava.envs.docs`; do not edit by hand.",
        "",
        "| id | family | agents (blue) | adversaries (red) | layout | episode | airframe | hard stops |",
        "| --- | --- | ---: | ---: | --- | ---: | --- | --- |",
    ]
    families: dict[str, object] = {}
    for env_id in REGISTRY:
        env, params = make(env_id)
        task = env.task
        families.setdefault(task.name, task)
        seconds = int(params.episode_ticks) * TICK_S
        stops = ", ".join(f"`{s}`" for s in getattr(task, "hard_stop_signals", ())) or "none"
        lines.append(f"| `{env_id}` | {task.name} | {env.n_agents} | {env.n_adversaries} | {task.layout} | {seconds:.0f} s at {1 / TICK_S:.0f} Hz | {env.airframe} | {stops} |")
    for name, task in families.items():
        doc = inspect.getdoc(sys.modules[type(task).__module__]) or ""
        lines += ["", f"## {name}", "", doc]
    return "\n".join(lines) + "\n"


def rewards_markdown() -> str:
    """docs/rewards.md: every registry term and every signal an expression may read."""
    from ..rewards.registry import BUILTIN_SIGNALS, OPERATOR_SIGNALS
    from .reward_binding import family_classes, load
    from .signals import COMMON_SIGNALS

    registry, custom = load()
    lines = [
        "# Rewards: the registry and its signals",
        "",
        "Generated from `rewards/registry.yaml`, `rewards/custom.py` and the families' declared signals by",
        "`python -m defoneos_mava.envs.docs`; do not edit by hand. How a term's value is computed, who",
        "receives it, and how to add or re-weight one: `rewards/registry.yaml`'s header and",
        "`docs/training.md`.",
        "",
        "| term | category | expression | when | weight | hard stop | applies to | unit |",
        "| --- | --- | --- | --- | ---: | --- | --- | --- |",
    ]
    for t in registry.terms:
        lines.append(f"| `{t.name}` | {t.category} | `{t.expression}` | {t.when} | {t.weight:g} | {'yes' if t.hard_stop else ''} | {t.applies_to} | {t.unit} |")
    lines += ["", "## Profiles (the weights each family trains with; unnamed terms weigh 0)", ""]
    for family, weights in registry.profiles.items():
        lines.append(f"- **{family}**: " + ", ".join(f"`{k}` {('default' if v is None else f'{v:g}')}" for k, v in weights.items()))
    lines += ["", "## Signals", "", "Built-ins (every family):", ""]
    lines += [f"- `{k}`: {v}" for k, v in BUILTIN_SIGNALS.items()]
    lines += ["", "Common, from the env core (every family, per blue drone):", ""]
    lines += [f"- `{k}`: {v}" for k, v in COMMON_SIGNALS.items()]
    lines += ["", "Custom, from `rewards/custom.py`:", ""]
    lines += [f"- `{c.name}`: {c.description}" for c in custom] or ["- none"]
    for cls in family_classes():
        lines += ["", f"Family `{cls.name}`:", ""]
        lines += [f"- `{k}`: {v}" for k, v in cls.signals.items()]
    lines += ["", "Operator-only (counted by the runner, never part of a reward):", ""]
    lines += [f"- `{k}`: {v}" for k, v in OPERATOR_SIGNALS.items()]
    return "\n".join(lines) + "\n"


DOCS = {"docs/observations.md": markdown_table, "docs/tasks.md": tasks_markdown, "docs/rewards.md": rewards_markdown}


if __name__ == "__main__":
    for path, text in ((Path(k), f()) for k, f in DOCS.items()):
        path.write_text(text)
        print(f"wrote {path}")
