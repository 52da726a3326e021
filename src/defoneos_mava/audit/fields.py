"""Record fields for the runner: what one audit record says about one batch of episodes.

``AuditLog.append`` takes any JSON object; this module fixes the shape of the one the curriculum
runner writes per batch (docs/audit.md lists every field):

    body = episode_batch_record(
        stage="hover-1", chunk=12,
        episode_keys=episode_keys_field(stage_key, worlds=w, episodes=e),
        returns=r, lengths=n, successes=s, trajectory_digests=digest_hex(d),
        digests={"config": ..., "reward_registry": ..., "scenario": ..., "parameters": ...},
        environment=environment_field(),
    )

Episode keys are not stored; the rule and its inputs are (DESIGN section 4). Episode ``e`` of
world ``w`` in a stage starts from

    episode_key = fold_in(fold_in(stage_key, w), e)

(``jax.random.fold_in``, the stage key as its raw uint32 words), so a record of thousands of
episodes carries two small integer lists, and ``replay`` rebuilds any one episode's key alone with
``episode_key_from_field``. JAX is imported inside the functions that need it, so importing the
audit package stays cheap.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from .. import __version__

EPISODE_KEY_RULE = "fold_in(fold_in(stage_key, world), episode)"
RECORD_KIND = "episode_batch"


def episode_key(stage_key, world, episode):
    """The rule itself, jit- and vmap-friendly: the key episode ``episode`` of ``world`` starts from."""
    import jax

    return jax.random.fold_in(jax.random.fold_in(stage_key, world), episode)


def key_words(key) -> list[int]:
    """A JAX key (raw ``uint32[2]`` or typed) as its raw uint32 words."""
    import jax

    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return [int(w) for w in np.asarray(jax.device_get(key), np.uint32).reshape(-1)]


def episode_keys_field(stage_key, *, worlds: Sequence[int], episodes: Sequence[int]) -> dict[str, Any]:
    """The rule's inputs for a batch: episode i ran in world ``worlds[i]`` as its ``episodes[i]``-th."""
    worlds = [int(w) for w in np.asarray(worlds).reshape(-1)]
    episodes = [int(e) for e in np.asarray(episodes).reshape(-1)]
    if len(worlds) != len(episodes):
        raise ValueError(f"{len(worlds)} worlds but {len(episodes)} episode counters")
    if any(w < 0 for w in worlds) or any(e < 0 for e in episodes):
        raise ValueError("world indices and episode counters are non-negative")
    return {"rule": EPISODE_KEY_RULE, "stage_key": key_words(stage_key), "world": worlds, "episode": episodes}


def episode_key_from_field(field: Mapping[str, Any], i: int):
    """Rebuild the key of the ``i``-th episode of a record (a raw uint32[2] key, as ``PRNGKey`` gives)."""
    import jax.numpy as jnp

    if field.get("rule") != EPISODE_KEY_RULE:
        raise ValueError(f"unknown episode key rule {field.get('rule')!r}")
    stage_key = jnp.asarray(np.asarray(field["stage_key"], np.uint32))
    return episode_key(stage_key, field["world"][i], field["episode"][i])


def episode_batch_record(
    *,
    stage: str,
    chunk: int,
    episode_keys: Mapping[str, Any],
    returns: Sequence[float],
    lengths: Sequence[int],
    successes: Sequence[bool],
    trajectory_digests: Sequence[str],
    digests: Mapping[str, str],
    environment: Mapping[str, Any],
) -> dict[str, Any]:
    """One record's body; per-episode lists are in the same order as ``episode_keys``.

    Returns are stored as JSON numbers (the float32 values widened to double exactly, written in
    their shortest round-trip form), so the statistics are recomputable from the record itself.
    """
    returns = [float(x) for x in np.asarray(returns, np.float64).reshape(-1)]
    lengths = [int(x) for x in np.asarray(lengths).reshape(-1)]
    successes = [bool(x) for x in np.asarray(successes).reshape(-1)]
    trajectory_digests = [str(d) for d in trajectory_digests]
    n = len(episode_keys["world"])
    for name, values in (("returns", returns), ("lengths", lengths), ("successes", successes),
                         ("trajectory_digests", trajectory_digests)):
        if len(values) != n:
            raise ValueError(f"{name} has {len(values)} entries for {n} episodes")
    if not all(math.isfinite(x) for x in returns):
        raise ValueError("a return is NaN or infinite; the runner stops on non-finite values before auditing")
    return {
        "kind": RECORD_KIND,
        "stage": stage,
        "chunk": int(chunk),
        "episodes": {
            "count": n,
            "keys": dict(episode_keys),
            "return": returns,
            "length": lengths,
            "success": successes,
            "trajectory_digest": trajectory_digests,
        },
        "return_stats": _stats(returns),
        "digests": {str(k): str(v) for k, v in digests.items()},
        "environment": dict(environment),
    }


def environment_field() -> dict[str, Any]:
    """Software versions, device and XLA flags: what a bit-identical replay needs to match."""
    import jax

    devices = jax.devices()
    return {
        "software": {name: _version(name) for name in ("defoneos-mava", "jax", "jaxlib", "numpy", "mcap")}
        | {"python": platform.python_version()},
        "platform": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _stats(returns: list[float]) -> dict[str, float] | None:
    if not returns:
        return None
    a = np.asarray(returns, np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def _version(distribution: str) -> str:
    if distribution == "defoneos-mava":
        return __version__
    try:
        return version(distribution)
    except PackageNotFoundError:
        return "not installed"
