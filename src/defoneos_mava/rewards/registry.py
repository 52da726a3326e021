"""The reward registry: ``rewards/registry.yaml`` read, validated and compiled.

Each term is a name, a safe expression over documented signals (``expr``), when it applies
(``event``: every tick, the expression counts events; ``per_second``: times the 50 ms tick;
``episode_end``: only on the tick an episode ends), a weight (the registry's default value per
unit), whether it penalises a hard-stop event, and who it applies to:

- ``agent``: each drone gets its own value (a team-wide signal is given to every drone);
- ``team``: every drone gets the team's total (per-drone values summed over the flying team);
- ``operator``: never part of any reward. These are the audit terms (records emitted,
  council votes, checkpoints saved); no action of a drone can change them, so they are
  computed by the runner and reported, and they cannot shape behaviour.

``profiles`` give each task family the weights it trains with; terms a profile does not name
weigh 0 there. A compiled ``RewardProgram`` holds every term the family's signals can feed, so a
changed weight is new data, never a recompile.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import pydantic

from ..errors import UserError
from ..yamlio import read_yaml, validate
from .custom_api import CustomSignal
from .expr import Expression, ExpressionError, compile_expression

Category = Literal["mission_outcome", "safety", "coordination", "robustness", "counter_adversary", "audit", "shaping"]
# The brochure's six categories; "shaping" holds the dense per-family guidance terms, which the
# brochure's 34 do not include.
BROCHURE_CATEGORIES = ("mission_outcome", "safety", "coordination", "robustness", "counter_adversary", "audit")

# Signals every family's reward may read besides its own, filled by the env core.
BUILTIN_SIGNALS = {
    "elapsed_seconds": "s since the episode began",
    "max_seconds": "s, the episode's time limit",
    "episode_end": "1 on the tick the episode ends (termination or time limit), else 0",
    "success": "1 while the family's success predicate holds (final at the episode's end)",
}
# What the runner counts for the operator-only terms (never visible to a drone).
OPERATOR_SIGNALS = {
    "records_emitted": "audit records written",
    "council_votes": "council verdicts recorded for a release",
    "checkpoints_saved": "checkpoints written",
    "council_override_violations": "exports or flights attempted against a council verdict",
}


class Term(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    name: str = pydantic.Field(pattern=r"^[a-z][a-z0-9_]*$")
    category: Category
    expression: str
    when: Literal["event", "per_second", "episode_end"]
    weight: float
    hard_stop: bool = False
    applies_to: Literal["agent", "team", "operator"]
    unit: str
    description: str


class RegistryFile(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    version: int = pydantic.Field(ge=1)
    terms: list[Term] = pydantic.Field(min_length=1)
    profiles: dict[str, dict[str, float | None]] = {}


@dataclasses.dataclass(frozen=True)
class Registry:
    """A validated registry: its terms in file order, the family profiles, and where it came
    from (``digest`` is the sha256 of the file's bytes, recorded in audit records)."""

    terms: tuple[Term, ...]
    expressions: Mapping[str, Expression] = dataclasses.field(compare=False)
    profiles: Mapping[str, Mapping[str, float | None]]
    path: str
    digest: str

    def term(self, name: str) -> Term:
        for t in self.terms:
            if t.name == name:
                return t
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.terms)


def default_registry_path() -> Path:
    """``rewards/registry.yaml`` in the working directory, else the one in this checkout."""
    here = Path("rewards/registry.yaml")
    return here if here.exists() else Path(__file__).resolve().parents[3] / "rewards" / "registry.yaml"


def load_registry(path: str | Path | None, signal_names: Mapping[str, str] | set[str]) -> Registry:
    """Read and validate a registry; every agent/team term must compile over ``signal_names``
    (all signals any family, the core or ``rewards/custom.py`` provides), every operator term
    over ``OPERATOR_SIGNALS``. One ``UserError`` names the file, line, term and fix."""
    path = Path(path) if path is not None else default_registry_path()
    data, lines = read_yaml(path)
    parsed = validate(RegistryFile, data, file=path, lines=lines)
    agent_signals = set(signal_names) | set(BUILTIN_SIGNALS)
    expressions: dict[str, Expression] = {}
    for i, term in enumerate(parsed.terms):
        where = dict(file=path, line=lines.get(("terms", i, "expression"), lines.get(("terms", i))), field=f"terms.{i}.expression ({term.name})")
        if term.name in expressions:
            raise UserError(f"term {term.name!r} appears twice", **{**where, "line": lines.get(("terms", i, "name"), where["line"]), "field": f"terms.{i}.name"}, fix="give every term its own name")
        allowed = set(OPERATOR_SIGNALS) if term.applies_to == "operator" else agent_signals
        try:
            expressions[term.name] = compile_expression(term.expression, allowed)
        except ExpressionError as err:
            fix = "operator terms read only " + ", ".join(sorted(OPERATOR_SIGNALS)) if term.applies_to == "operator" else "use a documented signal (docs/rewards.md) or add one in rewards/custom.py"
            col = f" at column {err.column}" if err.column else ""
            raise UserError(f"{err}{col} in {term.expression!r}", **where, fix=fix) from None
        if term.applies_to == "operator" and term.category != "audit":
            raise UserError("only audit terms can be operator-only", **{**where, "field": f"terms.{i}.applies_to"}, fix="use agent or team")
    for family, weights in parsed.profiles.items():
        for name in weights:
            if name not in expressions:
                raise UserError(f"profile {family!r} weighs unknown term {name!r}", file=path, line=lines.get(("profiles", family, name)), field=f"profiles.{family}.{name}", fix="name a term defined under terms")
            if parsed.terms[list(expressions).index(name)].applies_to == "operator":
                raise UserError(f"profile {family!r} weighs operator-only term {name!r}", file=path, line=lines.get(("profiles", family, name)), field=f"profiles.{family}.{name}", fix="operator terms are never part of a reward; remove it")
    return Registry(tuple(parsed.terms), expressions, parsed.profiles, str(path), hashlib.sha256(path.read_bytes()).hexdigest())


@dataclasses.dataclass(frozen=True)
class RewardProgram:
    """One family's compiled reward: ``contributions(weights, signals, team_mask)`` gives the
    (N, T) per-drone value of each term this tick; the reward is their sum over terms."""

    family: str
    names: tuple[str, ...]
    whens: tuple[str, ...]
    applies: tuple[str, ...]
    hard_stops: tuple[bool, ...]
    expressions: tuple[Expression, ...] = dataclasses.field(compare=False)
    default_weights: tuple[float, ...]  # the family's profile
    registry_defaults: tuple[float, ...]  # each term's own weight in the registry
    registry_digest: str
    custom: tuple[CustomSignal, ...] = ()  # code-backed signals the env core computes each tick

    @property
    def structure(self) -> tuple:
        """What a recompile depends on (terms and their expressions), not the weights."""
        return (self.names, self.whens, self.applies, tuple(e.source for e in self.expressions))

    def contributions(self, weights: jax.Array, signals: Mapping[str, jax.Array], team_mask: jax.Array, tick_s: float) -> jax.Array:
        n = team_mask.shape[0]
        columns = []
        for expr, when, applies in zip(self.expressions, self.whens, self.applies):
            raw = expr(signals)
            if applies == "team" and raw.ndim:
                raw = jnp.sum(jnp.where(team_mask, raw, 0.0))  # per-drone values: the team's total
            value = jnp.broadcast_to(raw, (n,))  # a team-wide value reaches every drone
            if when == "per_second":
                value = value * tick_s
            elif when == "episode_end":
                value = value * signals["episode_end"]
            columns.append(value)
        if not columns:
            return jnp.zeros((n, 0), jnp.float32)
        return jnp.stack(columns, axis=-1) * weights[None, :]

    def weights(self, overrides: Mapping[str, float | None] | None = None, *, file: str | Path | None = None, field: str = "rewards", lines: Mapping[str, int | None] | None = None) -> np.ndarray:
        """The (T,) weights: the family profile, with ``overrides`` (term -> weight, or None for
        the registry's default) on top. An override of a term this family cannot compute is an
        error naming it."""
        w = np.asarray(self.default_weights, np.float32).copy()
        for name, value in (overrides or {}).items():
            if name not in self.names:
                raise UserError(
                    f"reward term {name!r} cannot apply to the {self.family} family (unknown term, an operator-only term, or one that reads signals this family does not have)",
                    file=file, line=(lines or {}).get(name), field=f"{field}.{name}", fix=f"use some of {list(self.names)}",
                )
            i = self.names.index(name)
            w[i] = np.float32(self.registry_defaults[i] if value is None else value)
        return w


def compile_program(registry: Registry, family: str, family_signals: Mapping[str, str] | set[str], custom: tuple[CustomSignal, ...] = ()) -> RewardProgram:
    """The family's program: every agent/team term whose signals the family provides (its own,
    the core's, the built-ins and the custom ones), weighted by the family's profile."""
    available = set(family_signals) | set(BUILTIN_SIGNALS) | {c.name for c in custom}
    profile = registry.profiles.get(family, {})
    chosen = [t for t in registry.terms if t.applies_to != "operator" and registry.expressions[t.name].signals <= available]
    missing = [name for name in profile if name not in {t.name for t in chosen}]
    if missing:
        term = registry.term(missing[0])
        need = sorted(registry.expressions[term.name].signals - available)
        raise UserError(
            f"profile {family!r} weighs term {term.name!r}, which reads signals the {family} family does not have: {need}",
            file=registry.path, field=f"profiles.{family}.{term.name}", fix=f"remove it from the profile, or use signals of this family: {sorted(available)}",
        )
    defaults = tuple(float(t.weight) for t in chosen)
    weights = tuple(float(t.weight if profile.get(t.name, 0.0) is None else profile.get(t.name, 0.0)) for t in chosen)
    return RewardProgram(
        family=family,
        names=tuple(t.name for t in chosen),
        whens=tuple(t.when for t in chosen),
        applies=tuple(t.applies_to for t in chosen),
        hard_stops=tuple(t.hard_stop for t in chosen),
        expressions=tuple(registry.expressions[t.name] for t in chosen),
        default_weights=weights,
        registry_defaults=defaults,
        registry_digest=registry.digest,
        custom=custom,
    )
