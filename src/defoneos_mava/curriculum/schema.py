"""The curriculum file: stages, their budgets, gates and overrides, validated with pydantic.

A stage names a registered env id or a scenario file (``*.yaml``, relative to the curriculum
file's folder, else the working directory), an episode budget, the gate (``success_threshold`` over ``eval_episodes`` seeded episodes), where its
parameters start (``init_from``), reward weights on top of the family profile (``rewards``:
term -> weight, null for the registry's default), overrides of learner hyperparameters and env parameters,
whether release needs the council (``bft_council``) and how many episodes go in one audit record
(``audit_every``; the brochure's ``sigil_per_episode`` is accepted as an alias). A stage on a
scenario file that leaves those two unset takes them from the scenario's own ``council.review``
and ``audit.emit_per_episode`` when the scenario sets them; a stage's own value wins.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import pydantic

from ..errors import UserError
from ..yamlio import read_yaml, validate


class StageOverrides(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    learner: dict[str, Any] = {}  # PPOConfig fields
    env: dict[str, Any] = {}  # EnvParams fields; "task.<name>" for the family's own; "team_size"


class Stage(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid", populate_by_name=True)

    id: str = pydantic.Field(pattern=r"^[a-z0-9_]+$")
    env: str
    episodes: int = pydantic.Field(gt=0, description="training budget in episodes")
    success_threshold: float = pydantic.Field(gt=0.0, le=1.0)
    eval_episodes: int = pydantic.Field(500, ge=10)
    extra_episodes: int | None = pydantic.Field(None, ge=0, description="budget after a failed gate; default half of episodes")
    init_from: str | None = None
    overrides: StageOverrides = StageOverrides()
    rewards: dict[str, float | None] = {}  # term -> weight over the family profile (null: the registry's default)
    bft_council: Literal["required", "optional", "none"] = "none"
    audit_every: int = pydantic.Field(100, gt=0, alias="sigil_per_episode", description="episodes per audit record")
    description: str = ""

    @property
    def extra_budget(self) -> int:
        return self.episodes // 2 if self.extra_episodes is None else self.extra_episodes


class Curriculum(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    name: str
    version: str | float | int = "1"
    description: str = ""
    seed: int = 0
    stages: list[Stage] = pydantic.Field(min_length=1)

    def stage(self, stage_id: str) -> Stage:
        for s in self.stages:
            if s.id == stage_id:
                return s
        raise KeyError(stage_id)

    def select(self, ids: str | None, *, file: str | Path) -> list[Stage]:
        """The stages to run, in curriculum order (``ids``: comma-separated, or all)."""
        if not ids:
            return list(self.stages)
        wanted = [i.strip() for i in ids.split(",") if i.strip()]
        known = [s.id for s in self.stages]
        for w in wanted:
            if w not in known:
                raise UserError(f"unknown stage {w!r}", file=file, field="--stages", fix=f"use some of {known}")
        return [s for s in self.stages if s.id in wanted]


def load_curriculum(path: str | Path) -> Curriculum:
    data, lines = read_yaml(path)
    curriculum = validate(Curriculum, data, file=path, lines=lines)
    seen: set[str] = set()
    for i, stage in enumerate(curriculum.stages):
        if stage.id in seen:
            raise UserError(f"stage id {stage.id!r} appears twice", file=path, line=lines.get(("stages", i, "id")), field=f"stages.{i}.id", fix="give every stage its own id")
        if stage.init_from is not None and stage.init_from not in seen:
            raise UserError(
                f"stage {stage.id!r} starts from {stage.init_from!r}, which is not an earlier stage",
                file=path, line=lines.get(("stages", i, "init_from")), field=f"stages.{i}.init_from",
                fix=f"use one of {sorted(seen) or 'the earlier stages (none here)'} or null",
            )
        seen.add(stage.id)
    curriculum.stages = [_with_scenario_rules(stage, path) for stage in curriculum.stages]
    return curriculum


SCENARIO_SUFFIXES = (".yaml", ".yml")


def names_scenario_file(env: str) -> bool:
    return env.endswith(SCENARIO_SUFFIXES)


def resolve_scenario(env: str, curriculum_file: Path) -> Path:
    """A scenario path relative to the curriculum file's folder, else to the working directory
    (so ``scenarios/scn-006-....yaml`` works from the repository root)."""
    given = Path(env)
    candidates = [given] if given.is_absolute() else [Path(curriculum_file).parent / given, Path.cwd() / given]
    for path in candidates:
        if path.is_file():
            return path
    raise UserError(
        f"scenario file {env!r} not found (looked in {', '.join(str(c) for c in candidates)})",
        file=curriculum_file, field="env", fix="give the path relative to the curriculum file's folder or the working directory, or a registered env id",
    )


def _with_scenario_rules(stage: Stage, curriculum_file: str | Path) -> Stage:
    """The stage with the scenario's council and audit rules where the stage sets none."""
    if not names_scenario_file(stage.env):
        return stage
    from ..scenario.schema import load_scenario

    scenario = load_scenario(resolve_scenario(stage.env, Path(curriculum_file))).scenario
    update = {}
    if "bft_council" not in stage.model_fields_set and "council" in scenario.model_fields_set and "review" in scenario.council.model_fields_set:
        update["bft_council"] = scenario.council.review
    if "audit_every" not in stage.model_fields_set and "audit" in scenario.model_fields_set and "emit_per_episode" in scenario.audit.model_fields_set:
        update["audit_every"] = scenario.audit.emit_per_episode
    return stage.model_copy(update=update) if update else stage
