"""ONNX against JAX on the same observations: the exported file must fly what was evaluated.

The reference is the learner's own code path (``networks.actor_mean`` on the id features and the
observation, ``distribution.mode``, then the env's bounds), so a change there that the graph
does not follow shows up here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import onnxruntime as ort

from ..learn import distribution as dist
from ..learn import networks as nets
from .actor import ActorWeights


def random_inputs(obs_dim: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations in [-2, 2] (past the scaled range, so tanh saturates somewhere) and slots."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-2.0, 2.0, (count, obs_dim)).astype(np.float32), rng.integers(0, nets.MAX_AGENTS, count).astype(np.int64)


def jax_actions(weights: ActorWeights, bounds: tuple[float, ...], obs: np.ndarray, agent_index: np.ndarray) -> np.ndarray:
    ids = nets.id_features(nets.MAX_AGENTS, team=0)[agent_index]
    mean = nets.actor_mean(jax.tree_util.tree_map(jnp.asarray, weights.as_tree()), jnp.concatenate([ids, jnp.asarray(obs)], axis=-1))
    return np.asarray(dist.mode(mean) * jnp.asarray(bounds, jnp.float32))


def onnx_actions(model_bytes: bytes, obs: np.ndarray, agent_index: np.ndarray) -> np.ndarray:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # small graph; do not contend with the trainer for cores
    session = ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
    return session.run(["action"], {"obs": obs, "agent_index": agent_index})[0]


def max_abs_error(model_bytes: bytes, weights: ActorWeights, bounds: tuple[float, ...], count: int, seed: int = 0) -> float:
    """Largest difference in the normalised action (the actor's own output, in [-1, 1]).

    Measured before the scaling by the bounds because that is where the two float32 paths can
    agree: each is about 1e-5 m/s from the float64 value on a 15 m/s setpoint (a few float32
    steps of the mean, times 15), so in m/s they differ by up to about 1.5e-5 however carefully
    the graph is built. In [-1, 1] they agree to about 1e-6.
    """
    obs, agent_index = random_inputs(weights.obs_dim, count, seed)
    scale = np.asarray(bounds, np.float64)
    diff = onnx_actions(model_bytes, obs, agent_index).astype(np.float64) - jax_actions(weights, bounds, obs, agent_index).astype(np.float64)
    return float(np.max(np.abs(diff / scale)))
