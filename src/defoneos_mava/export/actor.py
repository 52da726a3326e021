"""The deterministic actor as plain arrays: what a checkpoint holds and what ONNX will compute.

The learner's deterministic action (``mappo.policy_mode``, what the gate evaluates) is
``tanh(MLP([id features, obs]))``, and the env turns that into the offboard setpoint by scaling
with ``VELOCITY_BOUNDS`` (vx, vy, vz in m/s NED, yaw rate in rad/s). There is no observation
normaliser to fold in: the env already scales each observation slot (positions by 100 m,
velocities by 15 m/s, ...; docs/observations.md), and the learner feeds observations as they are.

The id features are the agent's slot one-hot (16 wide) and the team flag; an exported policy
flies blue, so the flag is 0 and only the slot remains, as the ``agent_index`` input.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..envs.observations import SIZES
from ..errors import UserError
from ..learn.networks import ACTION_DIM, ID_FEATURES, MAX_AGENTS
from ..sim.controller import VELOCITY_BOUNDS

ACTION_BOUNDS = tuple(float(b) for b in VELOCITY_BOUNDS)
ACTION_LAYOUT = "vx, vy, vz (m/s, NED), yaw_rate (rad/s): PX4 offboard velocity setpoint"


@dataclasses.dataclass(frozen=True)
class ActorWeights:
    """The actor MLP's layers (w: (in, out), b: (out,)), float32; tanh between layers."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]

    @property
    def obs_dim(self) -> int:
        return self.layers[0][0].shape[0] - ID_FEATURES

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(w.shape[1] for w, _ in self.layers[:-1])

    def as_tree(self) -> dict:
        """The learner's parameter layout (``networks.actor_mean`` takes this)."""
        return {"layers": [{"w": w, "b": b} for w, b in self.layers]}


def actor_weights(actor: dict, file: str) -> ActorWeights:
    """The actor's layers from a stage file's ``actor`` entry, checked for a consistent chain."""
    layers = tuple((np.asarray(l["w"], np.float32), np.asarray(l["b"], np.float32)) for l in actor["layers"])
    if not layers:
        raise UserError("the checkpoint's actor has no layers", file=file, fix="export a stage file written by the trainer (RUN/stages/<id>.npz)")
    width = layers[0][0].shape[0]
    for i, (w, b) in enumerate(layers):
        if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
            raise UserError(f"actor layer {i} has weights {list(w.shape)} and bias {list(b.shape)}, which do not chain", file=file, fix="export a stage file written by the trainer")
        width = w.shape[1]
    if width != ACTION_DIM:
        raise UserError(f"the actor outputs {width} values, not the {ACTION_DIM} of a velocity setpoint", file=file)
    weights = ActorWeights(layers)
    observation_schema(weights.obs_dim, file)
    return weights


def observation_schema(obs_dim: int, file: str) -> str:
    """``obs_v1`` (120) or ``obs_v2`` (200): the layout the actor's inputs were trained on."""
    for name, size in SIZES.items():
        if size == obs_dim:
            return name
    known = ", ".join(f"{n} ({s} + {ID_FEATURES} id features)" for n, s in SIZES.items())
    raise UserError(f"the actor takes {obs_dim + ID_FEATURES} inputs, which match no observation layout ({known})", file=file, fix="export a stage file written by the trainer")


def split_first_layer(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows for the agent slots (16, H), rows for the observation (D, H)). The team row is
    dropped: blue's flag is 0, so it adds nothing. Multiplying a one-hot by the slot rows picks
    one row, which ONNX does exactly with a Gather."""
    return w[:MAX_AGENTS], w[ID_FEATURES:]
