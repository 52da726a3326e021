"""MAPPO and IPPO in the Anakin shape: one jitted ``update_chunk`` runs K updates, each a
rollout, GAE, then epochs of minibatches, every loop a ``lax.scan``.

Read top to bottom: ``PPOConfig`` (the hyperparameters), ``LearnerState`` (everything a run
needs to continue bit for bit), ``make_learner`` (init, the rollout step, the loss, one update,
the chunk) and ``evaluate`` (seeded deterministic episodes for the gate).

One shared actor flies every agent of the learning team (parameter sharing; the agent-id and
team features let it specialise). MAPPO's critic sees the global state plus the id features;
IPPO's sees the agent's own observation. In self-play stages the red team is flown by frozen
snapshots from ``LearnerState.opponents``: the worlds are split into equal groups, one per
snapshot, so each snapshot's results are counted separately (win/draw/loss, for Elo).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pydantic
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..distributed import compiled_in_step
from ..envs.core import AutoReset, EnvParams, EnvState, SwarmEnv
from ..audit import digest as trajectory
from ..envs.rollout import run_batch, run_batch_traced
from ..struct import pytree_dataclass, replace
from . import distribution as dist
from . import networks as nets
from .gae import gae


TEACHER_BOUND = 0.995  # |action| of a teacher's target: atanh(0.995) = 3.0, a mean the actor can reach


class PPOConfig(pydantic.BaseModel):
    """Learner hyperparameters (a curriculum stage's ``overrides.learner`` sets any of them)."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    algorithm: Literal["mappo", "ippo"] = "mappo"
    num_worlds: int = pydantic.Field(64, ge=1)
    rollout_len: int = pydantic.Field(64, ge=1)
    updates_per_chunk: int = pydantic.Field(4, ge=1)
    epochs: int = pydantic.Field(4, ge=1)
    minibatches: int = pydantic.Field(4, ge=1)
    learning_rate: float = pydantic.Field(3e-4, gt=0)
    gamma: float = pydantic.Field(0.99, gt=0, le=1)
    gae_lambda: float = pydantic.Field(0.95, ge=0, le=1)
    clip_eps: float = pydantic.Field(0.2, gt=0)
    ent_coef: float = pydantic.Field(0.0, ge=0)
    vf_coef: float = pydantic.Field(0.5, ge=0)
    max_grad_norm: float = pydantic.Field(0.5, gt=0)
    actor_hidden: tuple[int, ...] = (128, 128)
    critic_hidden: tuple[int, ...] = (256, 256)
    init_log_std: float = -0.5
    # A stage that starts from another keeps its actor's weights but, by default, restarts the
    # exploration noise at init_log_std: the previous stage may have shrunk it to what its own
    # task needed, too little to explore a new one.
    restart_exploration: bool = True
    value_norm: bool = True
    reward_scale: float = pydantic.Field(1.0, gt=0)
    opponent_pool: int = pydantic.Field(4, ge=1)  # opponents played at once in self-play, one world group each
    # Of those, the world groups flown by the family's scripted red team (the gate's opponent)
    # instead of a snapshot; the rest play snapshots of the learner (learn/selfplay.py).
    scripted_opponents: int = pydantic.Field(1, ge=0)
    # Kickstarting (Schmitt et al., 2018): while teacher_coef > 0 the actor's loss also pulls its
    # policy towards the family's scripted pilot's action on the states the learner visits,
    # the weight falling linearly to zero over teacher_updates updates of the stage. The learner
    # flies (the data stay on-policy, and the pilot labels what the learner sees, so it is taught
    # where it actually goes); the gate judges the learner alone. Off by default.
    teacher_coef: float = pydantic.Field(0.0, ge=0)
    teacher_updates: int = pydantic.Field(200, ge=1)

    @pydantic.model_validator(mode="after")
    def _shapes_divide(self) -> "PPOConfig":
        if (self.num_worlds * self.rollout_len) % self.minibatches:
            raise ValueError(f"num_worlds x rollout_len ({self.num_worlds * self.rollout_len}) must divide into {self.minibatches} minibatches")
        if self.scripted_opponents > self.opponent_pool:
            raise ValueError(f"scripted_opponents ({self.scripted_opponents}) cannot exceed opponent_pool ({self.opponent_pool})")
        return self


@pytree_dataclass
class ValueNorm:
    """Running mean and variance of the value targets (the critic predicts normalised values)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


@pytree_dataclass
class LearnerState:
    actor: dict
    critic: dict
    opt_state: Any
    value_norm: ValueNorm
    env: EnvState  # batched over worlds
    key: jax.Array
    updates: jax.Array  # () int32, updates done in this stage
    opponents: Any  # stacked actor parameters (P, ...) in self-play stages, else None
    digest: jax.Array  # (W, 2) uint32: each world's running digest of its current training episode


@pytree_dataclass
class Transition:
    view: jax.Array  # (W, N, D) the observation acted on
    global_state: jax.Array  # (W, G)
    mask: jax.Array  # (W, N) agent was flying
    u: jax.Array  # (W, N, 4) pre-squash action
    log_prob: jax.Array  # (W, N)
    value: jax.Array  # (W, N) V(s_t), denormalised
    final_value: jax.Array  # (W, N) V of the final observation if an episode ended here
    reward: jax.Array  # (W, N)
    terminated: jax.Array  # (W,)
    truncated: jax.Array  # (W,)
    info: dict  # finished episodes' results (W,)
    episode_digest: jax.Array  # (W, 2) the trajectory digest of an episode that ended here, else 0
    teacher: jax.Array | None  # (W, N, 4) the scripted pilot's pre-squash actions for these views (kickstarting), else None


@dataclasses.dataclass(frozen=True)
class Learner:
    config: PPOConfig
    env: SwarmEnv
    env_params: EnvParams
    init: Callable[[jax.Array], LearnerState]
    update_chunk: Callable[[LearnerState], tuple[LearnerState, dict]]
    adopt: Callable[[LearnerState, dict, dict, ValueNorm], LearnerState]  # start from given networks
    # Host or single-device arrays into the chunk's layout (a restored checkpoint, adopted
    # networks, a new opponent stack). Across processes jit cannot place them itself: every
    # array must already be a global array over the mesh.
    place: Callable[[LearnerState], LearnerState]
    actor_input_size: int
    critic_input_size: int

    @property
    def selfplay(self) -> bool:
        return self.env.has_opponent_view

    def agent_steps_per_chunk(self) -> int:
        c = self.config
        return c.updates_per_chunk * c.rollout_len * c.num_worlds * self.env.n_agents


def actor_inputs(view: jax.Array, team: int) -> jax.Array:
    """(..., N, 17 + D): id features, then the observation."""
    ids = nets.id_features(view.shape[-2], team)
    return jnp.concatenate([jnp.broadcast_to(ids, view.shape[:-1] + ids.shape[-1:]), view], axis=-1)


def policy_mode(actor: dict, view: jax.Array, team: int = 0) -> jax.Array:
    """Deterministic actions (N, 4) for observations (N, D): what evaluation and export fly."""
    return dist.mode(nets.actor_mean(actor, actor_inputs(view, team)))


def _masked_mean(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def _update_value_norm(vn: ValueNorm, x: jax.Array, w: jax.Array) -> ValueNorm:
    """Merge a weighted batch into the running moments (Chan et al.'s parallel update)."""
    n = jnp.sum(w)
    mean_b = _masked_mean(x, w)
    var_b = _masked_mean((x - mean_b) ** 2, w)
    total = vn.count + n
    delta = mean_b - vn.mean
    mean = vn.mean + delta * n / jnp.maximum(total, 1.0)
    m2 = vn.var * vn.count + var_b * n + delta**2 * vn.count * n / jnp.maximum(total, 1.0)
    return ValueNorm(mean=mean, var=m2 / jnp.maximum(total, 1.0), count=total)


def make_learner(config: PPOConfig, env: SwarmEnv, env_params: EnvParams, devices: list | None = None) -> Learner:
    """The learner for one stage. With several ``devices`` the worlds are split across them
    (data parallel: each device steps its share of the worlds; XLA all-reduces the gradients);
    the result is the same computation as on one device, up to float reassociation. The devices
    may belong to several processes (``jax.devices()`` after ``jax.distributed.initialize``):
    the state is then one global array per leaf, each process holding its devices' worlds."""
    auto = AutoReset(env)
    c = config
    n, m = env.n_agents, env.n_adversaries
    selfplay = env.has_opponent_view
    pool = c.opponent_pool if selfplay else 0
    if selfplay and c.num_worlds % pool:
        raise ValueError(f"num_worlds ({c.num_worlds}) must be a multiple of opponent_pool ({pool}) in self-play")
    actor_size = nets.ID_FEATURES + env.obs_size
    critic_size = nets.ID_FEATURES + (env.global_size if c.algorithm == "mappo" else env.obs_size)
    optimizer = optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(c.learning_rate, eps=1e-5))
    world_steps = c.num_worlds * c.rollout_len
    kickstart = c.teacher_coef > 0

    # -- networks over (W, N, ...) batches ---------------------------------------------------

    def critic_inputs(view: jax.Array, global_state: jax.Array) -> jax.Array:
        if c.algorithm == "ippo":
            return actor_inputs(view, 0)
        ids = nets.id_features(n, 0)
        lead = view.shape[:-2]
        return jnp.concatenate(
            [jnp.broadcast_to(ids, lead + ids.shape), jnp.broadcast_to(global_state[..., None, :], lead + (n, global_state.shape[-1]))], axis=-1
        )

    def normalised_value(critic: dict, view: jax.Array, global_state: jax.Array) -> jax.Array:
        return nets.critic_value(critic, critic_inputs(view, global_state))

    def denormalise(vn: ValueNorm, v: jax.Array) -> jax.Array:
        return v * jnp.sqrt(vn.var + 1e-8) + vn.mean if c.value_norm else v

    # A family whose red side sees a mirrored world (contest) says how to turn red's view into
    # the one blue would have and the actions back, so a blue snapshot can fly red. The snapshot
    # then plays as it learned, as team 0; the team flag tells sides apart only for a family
    # that gives red an unmirrored view.
    mirror_view = getattr(env.task, "mirror_view", lambda v: v)
    mirror_actions = getattr(env.task, "mirror_actions", lambda a: a)

    def red_actions(opponents: Any, envs: EnvState, key: jax.Array) -> jax.Array:
        """(W, M, 4): snapshot p flies the red team of world group p (worlds p W/P to
        (p + 1) W/P); the last scripted_opponents groups fly the scripted team (SnapshotPool.draw
        puts the scripted slots last)."""
        x = actor_inputs(mirror_view(envs.opponent_obs), 0 if hasattr(env.task, "mirror_view") else 1).reshape(pool, c.num_worlds // pool, m, actor_size)
        mean = jax.vmap(nets.actor_mean)(opponents, x)
        _, action, _ = dist.sample(key, mean, opponents["log_std"][:, None, None, :])
        action = mirror_actions(action.reshape(c.num_worlds, m, nets.ACTION_DIM))
        if not c.scripted_opponents:
            return action
        scripted_world = np.arange(c.num_worlds) // (c.num_worlds // pool) >= pool - c.scripted_opponents
        return jnp.where(jnp.asarray(scripted_world)[:, None, None], jax.vmap(env.task.adversary_policy)(envs), action)

    # -- init --------------------------------------------------------------------------------

    def init(key: jax.Array) -> LearnerState:
        k_actor, k_critic, k_env, k_run = jax.random.split(key, 4)
        actor = nets.init_actor(k_actor, actor_size, c.actor_hidden, c.init_log_std)
        critic = nets.init_critic(k_critic, critic_size, c.critic_hidden)
        envs = jax.vmap(auto.reset, in_axes=(0, None))(jax.random.split(k_env, c.num_worlds), env_params)
        opponents = jax.tree_util.tree_map(lambda a: jnp.stack([a] * pool), actor) if selfplay else None
        return LearnerState(
            actor=actor,
            critic=critic,
            opt_state=optimizer.init((actor, critic)),
            value_norm=ValueNorm(mean=jnp.float32(0.0), var=jnp.float32(1.0), count=jnp.float32(0.0)),
            env=envs,
            key=k_run,
            updates=jnp.int32(0),
            opponents=opponents,
            digest=trajectory.init_digest(c.num_worlds),
        )

    def adopt(state: LearnerState, actor: dict, critic: dict, value_norm: ValueNorm) -> LearnerState:
        """``state`` with these networks and a fresh optimiser (a stage that starts from another)."""
        opponents = jax.tree_util.tree_map(lambda a: jnp.stack([a] * pool), actor) if selfplay else None
        return replace(state, actor=actor, critic=critic, value_norm=value_norm, opt_state=optimizer.init((actor, critic)), opponents=opponents)

    # -- rollout -----------------------------------------------------------------------------

    def rollout(state: LearnerState, key: jax.Array) -> tuple[tuple[EnvState, jax.Array], Transition]:
        def env_step(carry: tuple[EnvState, jax.Array], k: jax.Array):
            envs, digest = carry
            k_act, k_red = jax.random.split(k)
            view, glob = envs.obs.agents_view, envs.obs.global_state
            mean = nets.actor_mean(state.actor, actor_inputs(view, 0))
            u, action, log_prob = dist.sample(k_act, mean, state.actor["log_std"])
            value = denormalise(state.value_norm, normalised_value(state.critic, view, glob))
            if selfplay:
                red = red_actions(state.opponents, envs, k_red)
                nxt = auto.step_batch(envs, action, red)
            else:
                nxt = auto.step_batch(envs, action)
            final = denormalise(state.value_norm, normalised_value(state.critic, nxt.info["final_agents_view"], nxt.info["final_global_state"]))
            info = {k: v for k, v in nxt.info.items() if not k.startswith("final_")}
            # The trajectory digest folds in each step's physical state, the actions taken from it
            # and the rewards they earned; an episode's digest is complete on its last step.
            digest = trajectory.mix(digest, (envs.sim, action, nxt.reward))
            finished = nxt.info["episode_finished"]
            # The pilot's action before the squash (a saturated one held just inside the box).
            teacher = jnp.arctanh(jnp.clip(jax.vmap(env.task.scripted_policy)(envs), -TEACHER_BOUND, TEACHER_BOUND)) if kickstart else None
            t = Transition(
                view=view, global_state=glob, mask=envs.obs.action_mask, u=u, log_prob=log_prob, value=value, final_value=final,
                reward=nxt.reward * c.reward_scale, terminated=nxt.done, truncated=nxt.truncated, info=info,
                episode_digest=jnp.where(finished[:, None], digest, jnp.uint32(0)), teacher=teacher,
            )
            digest = jnp.where(finished[:, None], trajectory.init_digest(c.num_worlds), digest)
            return (nxt, digest), t

        return jax.lax.scan(env_step, (state.env, state.digest), jax.random.split(key, c.rollout_len))

    # -- loss --------------------------------------------------------------------------------

    def teacher_weight(updates: jax.Array) -> jax.Array:
        """The kickstarting weight at this update of the stage: teacher_coef falling linearly to 0."""
        return c.teacher_coef * jnp.maximum(0.0, 1.0 - updates.astype(jnp.float32) / c.teacher_updates)

    def loss_fn(params: tuple[dict, dict], batch: dict, teach: jax.Array) -> tuple[jax.Array, dict]:
        actor, critic = params
        w = batch["mask"].astype(jnp.float32)
        mean = nets.actor_mean(actor, actor_inputs(batch["view"], 0))
        log_prob = dist.log_prob(batch["u"], mean, actor["log_std"])
        log_ratio = log_prob - batch["log_prob"]
        ratio = jnp.exp(log_ratio)
        adv = batch["advantage"]
        adv_mean = _masked_mean(adv, w)
        adv = (adv - adv_mean) / (jnp.sqrt(_masked_mean((adv - adv_mean) ** 2, w)) + 1e-8)
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - c.clip_eps, 1.0 + c.clip_eps) * adv)
        policy_loss = -_masked_mean(surrogate, w)
        value = normalised_value(critic, batch["view"], batch["global_state"])
        value_loss = 0.5 * _masked_mean((value - batch["target"]) ** 2, w)
        entropy = dist.entropy(actor["log_std"])
        total = policy_loss + c.vf_coef * value_loss - c.ent_coef * entropy
        # Kickstarting's cross-entropy for a deterministic teacher: the negative log-density of
        # the pilot's action under the policy, before the squash (the squash's Jacobian does not
        # depend on the parameters). It moves the mean and also the noise, towards the size of
        # the learner's remaining error: measured on S6, a policy that kept the initial noise
        # while it imitated flew well only with that noise, and its deterministic action, which
        # the gate flies, drifted off the states it had trained on and lost every game.
        teacher_loss = -_masked_mean(dist.gaussian_log_prob(batch["teacher"], mean, actor["log_std"]), w) if kickstart else jnp.float32(0.0)
        total = total + teach * teacher_loss
        return total, {
            "loss": total,
            "policy_loss": policy_loss,
            "value_loss": value_loss,
            "entropy": entropy,
            "approx_kl": _masked_mean(ratio - 1.0 - log_ratio, w),
            "clip_fraction": _masked_mean((jnp.abs(ratio - 1.0) > c.clip_eps).astype(jnp.float32), w),
            "teacher_loss": teacher_loss,
            "teacher_weight": teach,
        }

    # -- one update --------------------------------------------------------------------------

    def update(state: LearnerState, _) -> tuple[LearnerState, dict]:
        key, k_roll, k_epochs = jax.random.split(state.key, 3)
        (envs, digest), traj = rollout(state, k_roll)
        last = denormalise(state.value_norm, normalised_value(state.critic, envs.obs.agents_view, envs.obs.global_state))
        next_values = jnp.concatenate([traj.value[1:], last[None]], axis=0)
        advantage, returns = gae(
            traj.reward, traj.value, next_values, traj.final_value,
            traj.terminated[..., None], traj.truncated[..., None], c.gamma, c.gae_lambda,
        )
        vn = _update_value_norm(state.value_norm, returns, traj.mask.astype(jnp.float32)) if c.value_norm else state.value_norm
        target = (returns - vn.mean) / jnp.sqrt(vn.var + 1e-8) if c.value_norm else returns
        flat = lambda x: x.reshape((world_steps,) + x.shape[2:])
        batch = {
            "view": flat(traj.view), "global_state": flat(traj.global_state), "mask": flat(traj.mask), "u": flat(traj.u),
            "log_prob": flat(traj.log_prob), "advantage": flat(advantage), "target": flat(target),
        }
        if kickstart:
            batch["teacher"] = flat(traj.teacher)
        teach = teacher_weight(state.updates)

        def epoch(carry, k):
            perm = jax.random.permutation(k, world_steps)
            shuffled = jax.tree_util.tree_map(lambda x: x[perm].reshape((c.minibatches, -1) + x.shape[1:]), batch)

            def minibatch(carry, mb):
                params, opt_state = carry
                grads, stats = jax.grad(loss_fn, has_aux=True)(params, mb, teach)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), stats

            return jax.lax.scan(minibatch, carry, shuffled)

        (params, opt_state), stats = jax.lax.scan(epoch, ((state.actor, state.critic), state.opt_state), jax.random.split(k_epochs, c.epochs))
        new = replace(state, actor=params[0], critic=params[1], opt_state=opt_state, value_norm=vn, env=envs, key=key, updates=state.updates + 1, digest=digest)
        return new, (jax.tree_util.tree_map(jnp.mean, stats), episode_totals(traj.info, pool, c.num_worlds), episode_log(traj))

    def update_chunk(state: LearnerState) -> tuple[LearnerState, dict]:
        """K updates; returns the chunk's mean losses, its finished episodes' sums and whether
        the loss and every parameter stayed finite."""
        state, (stats, totals, log) = jax.lax.scan(update, state, None, length=c.updates_per_chunk)
        stats = jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), stats)
        totals = jax.tree_util.tree_map(lambda x: jnp.sum(x, axis=0), totals)
        finite = jnp.all(jnp.isfinite(stats["loss"]))
        for leaf in jax.tree_util.tree_leaves((state.actor, state.critic)):
            finite = finite & jnp.all(jnp.isfinite(leaf))
        # (K * T, W) per rollout step and world: what the audit records of finished episodes need.
        log = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), log)
        return state, {**stats, **totals, "finite": finite, "episode_log": log}

    init_fn, chunk_fn, place = jax.jit(init), jax.jit(update_chunk), lambda state: state
    if devices is not None and len(devices) > 1:
        if c.num_worlds % len(devices):
            raise ValueError(f"num_worlds ({c.num_worlds}) must be a multiple of the {len(devices)} devices")
        mesh = Mesh(np.asarray(devices), ("worlds",))
        shardings = state_shardings(jax.eval_shape(init, jax.random.PRNGKey(0)), mesh)
        init_fn = jax.jit(init, out_shardings=shardings)
        chunk_fn = jax.jit(update_chunk, in_shardings=(shardings,), out_shardings=(shardings, NamedSharding(mesh, PartitionSpec())))
        place = lambda state: place_state(state, shardings)
        if jax.process_count() > 1:
            chunk_fn = compiled_in_step(chunk_fn, "update_chunk")
    return Learner(
        config=c, env=env, env_params=env_params, init=init_fn, update_chunk=chunk_fn, adopt=adopt, place=place,
        actor_input_size=actor_size, critic_input_size=critic_size,
    )


def state_shardings(state: LearnerState, mesh: Mesh) -> LearnerState:
    """Worlds split along the mesh axis; parameters, optimiser state and keys replicated."""
    split, whole = NamedSharding(mesh, PartitionSpec("worlds")), NamedSharding(mesh, PartitionSpec())
    return replace(
        jax.tree_util.tree_map(lambda _: whole, state),
        env=jax.tree_util.tree_map(lambda _: split, state.env),
        digest=split,
    )


def place_state(state: LearnerState, shardings: LearnerState) -> LearnerState:
    """Every leaf as a global array with its sharding. Host data (the same on every process)
    is cut into this process's shards directly, which needs no communication; a global array
    laid out otherwise is resharded."""

    def one(x: Any, sharding: NamedSharding) -> jax.Array:
        if isinstance(x, jax.Array) and x.committed and x.sharding == sharding:
            return x
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, sharding)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(one, state, shardings)


def episode_log(traj: Transition) -> dict:
    """(T, W) per step and world: whether an episode ended there, and its digest and results."""
    info = traj.info
    return {
        "finished": info["episode_finished"], "digest": traj.episode_digest, "return": info["episode_return"],
        "success": info["episode_success"], "length": info["episode_length"], "hard_stops": info["episode_hard_stops"],
    }


def episode_totals(info: dict, pool: int, num_worlds: int) -> dict:
    """Sums over the episodes that finished in a rollout (time and world axes)."""
    done = info["episode_finished"].astype(jnp.float32)
    out = {
        "episodes": jnp.sum(done),
        "sum_success": jnp.sum(info["episode_success"].astype(jnp.float32)),
        "sum_return": jnp.sum(info["episode_return"]),
        "sum_length": jnp.sum(info["episode_length"].astype(jnp.float32)),
        "sum_hard_stops": jnp.sum((info["episode_hard_stops"] > 0).astype(jnp.float32)),
        "sum_crashes": jnp.sum(info["episode_crashes"].astype(jnp.float32)),
    }
    if pool:
        # (P, 3): wins, draws, losses of the learner against each snapshot's world group.
        outcome = info["episode_outcome"].reshape(info["episode_outcome"].shape[0], pool, num_worlds // pool)
        finished = done.reshape(outcome.shape)
        out["outcomes"] = jnp.stack([jnp.sum(finished * (outcome == v), axis=(0, 2)) for v in (1, 0, -1)], axis=-1)
    return out


@pytree_dataclass
class Evaluation:
    final: EnvState  # (E, ...) each episode's final state
    digests: jax.Array  # (E, 2) uint32: each episode's trajectory digest (audit.digest)


def trajectory_fold(digest: jax.Array, state: EnvState) -> jax.Array:
    """One world's running trajectory digest (2,): every drone's full physical state and the
    team's rewards, bit for bit, folded in at every step."""
    tree = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], (state.sim, state.reward, state.step))
    return trajectory.mix(digest[None], tree)[0]


def make_evaluator(env: SwarmEnv, params: EnvParams, episodes: int, *, digests: bool = False) -> Callable[..., Any]:
    """``evaluate(actor, key, params=None)``: final states of ``episodes`` deterministic-policy
    episodes, one jitted call (``params`` defaults to the stage's; new values of the same shape,
    such as re-read reward weights, do not recompile); with ``digests``, an ``Evaluation`` that
    also holds each episode's trajectory digest. Episode i starts from ``fold_in(key, i)``, so any
    one can be replayed; red (if any) flies its scripted policy, a fixed yardstick across
    snapshots."""
    ticks = int(params.episode_ticks)

    @jax.jit
    def run(actor: dict, key: jax.Array, p: EnvParams) -> tuple[EnvState, jax.Array]:
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(episodes))
        policy = lambda s, k: policy_mode(actor, s.obs.agents_view)
        if not digests:
            return run_batch(env, p, policy, keys, ticks), jnp.zeros((episodes, 2), jnp.uint32)
        return run_batch_traced(env, p, policy, keys, ticks, trajectory_fold, trajectory.init_digest(1)[0])

    def evaluate(actor: dict, key: jax.Array, p: EnvParams | None = None) -> Any:
        final, d = run(actor, key, params if p is None else p)
        return Evaluation(final, d) if digests else final

    return evaluate
