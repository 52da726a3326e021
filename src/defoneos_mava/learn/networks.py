"""The shared actor and the critic: plain MLPs over explicit parameter pytrees.

Inputs start with the id features (which agent slot, which team), then the observation, so a
layout that grows (``obs_v1`` 120 values to ``obs_v2`` 200) only appends input rows, and
``widen_inputs`` can add them with zero weights: the widened network computes exactly the old
function on the old inputs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

MAX_AGENTS = 16  # width of the agent-id one-hot: the largest team of the brochure (16v16)
ID_FEATURES = MAX_AGENTS + 1  # agent one-hot, then team (0 blue, 1 red)
ACTION_DIM = 4

Params = dict


def id_features(n_agents: int, team: int) -> jax.Array:
    """(N, 17): agent slot one-hot and the team flag."""
    if n_agents > MAX_AGENTS:
        raise ValueError(f"teams of more than {MAX_AGENTS} agents need a wider id one-hot")
    one_hot = jnp.eye(MAX_AGENTS, dtype=jnp.float32)[:n_agents]
    return jnp.concatenate([one_hot, jnp.full((n_agents, 1), float(team), jnp.float32)], axis=-1)


def _orthogonal(key: jax.Array, shape: tuple[int, int], gain: float) -> jax.Array:
    return jax.nn.initializers.orthogonal(gain)(key, shape, jnp.float32)


def init_mlp(key: jax.Array, sizes: list[int], out_gain: float) -> Params:
    """Orthogonal weights (gain sqrt 2 inside, ``out_gain`` on the last layer), zero biases."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (k, fan_in, fan_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        gain = out_gain if i == len(sizes) - 2 else math.sqrt(2.0)
        layers.append({"w": _orthogonal(k, (fan_in, fan_out), gain), "b": jnp.zeros((fan_out,), jnp.float32)})
    return {"layers": layers}


def mlp(params: Params, x: jax.Array) -> jax.Array:
    layers = params["layers"]
    for layer in layers[:-1]:
        x = jnp.tanh(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


def init_actor(key: jax.Array, in_size: int, hidden: tuple[int, ...], init_log_std: float) -> Params:
    params = init_mlp(key, [in_size, *hidden, ACTION_DIM], out_gain=0.01)
    params["log_std"] = jnp.full((ACTION_DIM,), init_log_std, jnp.float32)
    return params


def init_critic(key: jax.Array, in_size: int, hidden: tuple[int, ...]) -> Params:
    return init_mlp(key, [in_size, *hidden, 1], out_gain=1.0)


def actor_mean(params: Params, x: jax.Array) -> jax.Array:
    """Pre-squash action means; the policy's action is tanh of a Gaussian sample about them."""
    return mlp(params, x)


def critic_value(params: Params, x: jax.Array) -> jax.Array:
    return mlp(params, x)[..., 0]


def input_size(params: Params) -> int:
    return int(params["layers"][0]["w"].shape[0])


def widen_inputs(params: Params, new_size: int) -> Params:
    """Append zero-weight input rows up to ``new_size`` (the new inputs start ignored)."""
    first = params["layers"][0]
    old = first["w"].shape[0]
    if new_size < old:
        raise ValueError(f"cannot narrow a network from {old} to {new_size} inputs")
    w = jnp.concatenate([first["w"], jnp.zeros((new_size - old, first["w"].shape[1]), first["w"].dtype)], axis=0)
    return {**params, "layers": [{"w": w, "b": first["b"]}, *params["layers"][1:]]}
