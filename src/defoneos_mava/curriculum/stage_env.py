"""A stage's env: the registered id (a built-in scenario) with the stage's env overrides.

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

from ..envs.core import EnvParams, SwarmEnv
from ..envs.registry import make
from ..errors import UserError
from ..struct import replace

_STRUCTURAL = {"sensors", "task", "team_mask", "adversary_mask"}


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
        elif key.startswith("task."):
            params = replace(params, task=_set_leaf(params.task, key.removeprefix("task."), value, key, file))
        elif key in _STRUCTURAL:
            raise UserError(f"{key!r} cannot be overridden as a whole", file=file, field="overrides.env", fix=f"override its fields as '{key}.<name>'")
        else:
            params = _set_leaf(params, key, value, key, file)
    return params


def build_stage_env(env_id: str, overrides: dict[str, Any], file: Path) -> tuple[SwarmEnv, EnvParams]:
    try:
        env, params = make(env_id)
    except UserError as err:
        raise UserError(err.message, file=file, field="env", fix=err.fix) from None
    return env, apply_env_overrides(params, overrides, file)
