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


if __name__ == "__main__":
    for path, text in ((Path("docs/observations.md"), markdown_table()), (Path("docs/tasks.md"), tasks_markdown())):
        path.write_text(text)
        print(f"wrote {path}")
