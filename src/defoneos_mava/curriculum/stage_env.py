"""A stage's env: a registered id (a built-in scenario) or a scenario file, its reward
weights over the run's registry (the family profile, then the stage's ``rewards``), and the
stage's env overrides on top.

Override keys are ``EnvParams`` fields (``wind_max``, ``comms_dropout``, ...), ``sensors.<f>``
for the sensor model, ``task.<f>`` for the family's own parameters, and ``team_size`` /
``adversaries`` for how many of the static agent and red slots fly. Values replace the leaf of
the same shape, so an override never recompiles the env and never changes its structure.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..envs import reward_binding
from ..envs.core import EnvParams, SwarmEnv
from ..envs.registry import make
from ..errors import UserError
from ..scenario.build import build_env, load_scenario
from ..struct import replace
from .schema import names_scenario_file, resolve_scenario

_STRUCTURAL = {"sensors", "task", "team_mask", "adversary_mask", "shield"}


def _set_leaf(obj: Any, name: str, value: Any, where: str, file: Path) -> Any:
    fields = {f.name for f in dataclasses.fields(obj)}
    if name not in fields:
        raise UserError(f"unknown env parameter {where!r}", file=file, field="overrides.env", fix=f"use one of {sorted(fields - _STRUCTURAL)}")
    old = getattr(obj, name)
    try:
        new = jnp.asarray(np.asarray(value), old.dtype)
    except (TypeError, ValueError):
        raise UserError(f"{where} must be a number or a list of numbers (got {value!r})", file=file, field="overrides.env") from None
    if new.shape != old.shape:
        raise UserError(f"{where} must have shape {list(old.shape)} (got {list(new.shape)})", file=file, field="overrides.env")
    return replace(obj, **{name: new})


def _first_k(mask: jnp.ndarray, k: Any, where: str, file: Path) -> jnp.ndarray:
    size = mask.shape[0]
    if not isinstance(k, int) or not 0 <= k <= size:
        raise UserError(f"{where} must be an integer from 0 to {size} (the env's static maximum)", file=file, field="overrides.env")
    return jnp.arange(size) < k


def apply_env_overrides(params: EnvParams, overrides: dict[str, Any], file: Path) -> EnvParams:
    for key, value in overrides.items():
        if key == "team_size":
            params = replace(params, team_mask=_first_k(params.team_mask, value, key, file))
        elif key == "adversaries":
            params = replace(params, adversary_mask=_first_k(params.adversary_mask, value, key, file))
        elif key.startswith("sensors."):
            params = replace(params, sensors=_set_leaf(params.sensors, key.removeprefix("sensors."), value, key, file))
        elif key.startswith("shield."):  # e.g. shield.enabled: true (off for bare registered ids)
            params = replace(params, shield=_set_leaf(params.shield, key.removeprefix("shield."), value, key, file))
        elif key.startswith("task."):
            params = replace(params, task=_set_leaf(params.task, key.removeprefix("task."), value, key, file))
        elif key in _STRUCTURAL:
            raise UserError(f"{key!r} cannot be overridden as a whole", file=file, field="overrides.env", fix=f"override its fields as '{key}.<name>'")
        else:
            params = _set_leaf(params, key, value, key, file)
    return params


@dataclasses.dataclass(frozen=True)
class StageEnv:
    env: SwarmEnv
    params: EnvParams
    scenario_path: Path | None = None  # the scenario file, when the stage names one
    scenario_digest: str | None = None  # its sha256 (audit records cite it)


def build_stage_env(
    env_name: str, overrides: dict[str, Any], file: Path, *, registry_path: str | Path | None = None, rewards: dict[str, float | None] | None = None,
) -> StageEnv:
    """The stage's env and parameters. ``registry_path`` is the run's reward registry (default:
    the project's); ``rewards`` (term -> weight, None for the registry default) goes on top of
    the family profile (and, for a scenario, of the scenario's own ``rewards``)."""
    if names_scenario_file(env_name):
        loaded = load_scenario(resolve_scenario(env_name, file))
        env, params = build_env(loaded, registry_path, rewards)
        return StageEnv(env, apply_env_overrides(params, overrides, file), loaded.path, loaded.digest)
    try:
        env, params = make(env_name)
    except UserError as err:
        raise UserError(err.message, file=file, field="env", fix=f"{err.fix}, or a scenario file (*.yaml)") from None
    env = dataclasses.replace(env, rewards=reward_binding.program_for(env.task, registry_path))
    weights = env.reward_program.weights(rewards, file=file, field="rewards")
    params = replace(params, reward_weights=jnp.asarray(weights, jnp.float32))
    return StageEnv(env, apply_env_overrides(params, overrides, file))
