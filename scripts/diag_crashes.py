# Why a run's drones crash: fly EPISODES deterministic episodes of a run folder's latest learner
# checkpoint (checkpoints/latest.npz, mid-stage) and classify each blue crash: a collision (its
# sphere touching another drone's; with that drone's team) or a ground impact faster than the
# airframe's crash speed (with the descent speed the tick before), each with its payload and
# jamming state the tick before.
# Usage: python3 scripts/diag_crashes.py RUN_DIR [EPISODES] [-v: every crash] [--shield: fly with
# the safety shield on, docs/safety.md] [--actor=FILE: fly that stage or gate file's actor
# (RUN/stages/<id>.npz, RUN/gates/<id>/attempt-<k>.npz) instead of the latest checkpoint's]
import json, sys
from dataclasses import replace
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.curriculum.schema import load_curriculum
from defoneos_mava.curriculum.runner import _learner_config, checkpoint_template, stage_file_template
from defoneos_mava.curriculum.stage_env import build_stage_env
from defoneos_mava.learn import checkpoint as ckpt
from defoneos_mava.learn.mappo import make_learner, policy_mode
from defoneos_mava.envs.rollout import run_batch_traced

args = [a for a in sys.argv[1:] if not a.startswith("-")]; run_dir = Path(args[0]); episodes = int(args[1]) if len(args) > 1 else 64
info = json.loads((run_dir / "run.json").read_text())
file = Path(info["curriculum"])
stage = next(s for s in load_curriculum(file).stages if s.id == info["stages"][0])
built = build_stage_env(stage.env, stage.overrides.env, file, rewards=stage.rewards)
env, params = built.env, built.params
if "--shield" in sys.argv:
    params = replace(params, shield=replace(params.shield, enabled=jnp.asarray(True)))
learner = make_learner(_learner_config(info["preset"], stage, file, info["learner"]), env, params)
actor_file = next((Path(a.removeprefix("--actor=")) for a in sys.argv if a.startswith("--actor=")), None)
if actor_file is not None:
    actor = ckpt.load(actor_file, stage_file_template(actor_file))[0]["actor"]
else:
    latest = run_dir / "checkpoints" / "latest.npz"
    actor = ckpt.load(latest, checkpoint_template(learner, ckpt.read_document(latest)))[0]["learner"].actor
actor = jax.tree_util.tree_map(jnp.asarray, actor)
n = env.n_agents


def flags(s):
    """(D,) carrying, delivered and jammed (payload-v0's; other tasks have none), padded for red."""
    pad = lambda v: jnp.concatenate([v, jnp.zeros((s.sim.pos.shape[0] - n,), bool)])
    none = jnp.zeros((n,), bool)
    return tuple(pad(getattr(s.task, name, none)) for name in ("carrying", "delivered", "jammed"))


def fold(acc, s):
    """acc: the last tick's (crashed, vertical speed, carrying, delivered, jammed), then at each
    drone's crash: tick, altitude, those four the tick before (a crash zeroes them), the gap to
    the nearest other drone's sphere and whether it is blue, and the distance from the base."""
    (was, last_vz, last_carry, last_deliv, last_jam), at = acc
    pos = s.sim.pos
    dist = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1) + jnp.eye(pos.shape[0]) * 1e9
    new = s.sim.crashed & ~was
    blue = jnp.arange(pos.shape[0]) < n
    gap = dist - s.sim_params.airframe.collision_radius[:, None] - s.sim_params.airframe.collision_radius[None]
    now = (s.step, -pos[:, 2], last_vz, last_carry, last_deliv, last_jam, jnp.min(gap, 1), blue[jnp.argmin(gap, 1)], jnp.linalg.norm(pos[:, :2], axis=-1))
    at = tuple(jnp.where(new, v, old) for v, old in zip(now, at))
    return (was | s.sim.crashed, s.sim.vel[:, 2], *flags(s)), at


s0 = env.reset(jax.random.PRNGKey(0), params)
D = s0.sim.pos.shape[0]
f, i = jnp.zeros(D), jnp.zeros(D, bool)
init = ((i, f, i, i, i), (jnp.zeros(D, jnp.int32), f, f, i, i, i, f, i, f))
keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(12345), i))(jnp.arange(episodes))
policy = lambda s, k: policy_mode(actor, s.obs.agents_view)
final, acc = jax.jit(lambda p, ks: run_batch_traced(env, p, policy, ks, int(params.episode_ticks), fold, init))(params, keys)
crashed = np.array(acc[0][0])[:, :n]
tick, alt, vz, carry, deliv, jam, near, near_blue, from_base = (np.array(a)[:, :n] for a in acc[1])
team = np.asarray(params.team_mask)[:n].astype(bool)
crashed &= team
air = crashed & (near < 0.05)  # spheres touching, as the simulator's collision test (signals.py's margin)
ground = crashed & ~air
print(f"{run_dir}: {episodes} episodes, {int(team.sum())} blue drones each; success {float(np.mean(np.asarray(final.success))):.3f}, shield {'on' if bool(params.shield.enabled) else 'off'}")
print(f"blue crashes: {int(crashed.sum())} ({np.mean(np.any(crashed, 1)):.2f} of episodes have one)")
print(f"  on the ground: {int(ground.sum())}; descent speed the tick before, m/s, median {np.median(vz[ground]) if ground.any() else float('nan'):.2f}, carrying {int((ground & carry).sum())}, delivered {int((ground & deliv).sum())}")
print(f"  collisions: {int(air.sum())}; altitude m median {np.median(alt[air]) if air.any() else float('nan'):.2f}, with blue {int((air & near_blue).sum())}, with red {int((air & ~near_blue).sum())}, carrying {int((air & carry).sum())}, delivered {int((air & deliv).sum())}, jammed {int((air & jam).sum())}")
print(f"  crash tick median {np.median(tick[crashed]) if crashed.any() else float('nan'):.0f} of {int(params.episode_ticks)}")
if "-v" in sys.argv:
    for e, a in zip(*np.nonzero(crashed)):
        print(f"  episode {e} drone {a}: tick {tick[e, a]}, altitude {alt[e, a]:.2f} m, vz before {vz[e, a]:.2f} m/s, {from_base[e, a]:.0f} m from base{', jammed' if jam[e, a] else ''}, nearest sphere gap {near[e, a]:.2f} m ({'blue' if near_blue[e, a] else 'red'})")
if hasattr(final.task, "delivered"):  # payload-v0: how the carrying drones' episodes ended
    end = {k: np.asarray(getattr(final.task, k))[:, :n] & team for k in ("delivered", "lost", "carrying")}
    print("  at the end: " + ", ".join(f"{k} {int(v.sum())}" for k, v in end.items()) + f" of {int(team.sum()) * episodes} drones; episode ticks median {np.median(np.asarray(final.step)):.0f}")
if hasattr(final.task, "false_positives"):  # search-v0: what a failed search lacked
    found, fp, retasked = (np.asarray(getattr(final.task, k)) for k in ("found", "false_positives", "retasked"))
    all_found = found.all(axis=1)
    print(f"  at the end: all targets found {int(all_found.sum())}, a false positive {int((fp > 0).sum())} (both {int((all_found & (fp > 0)).sum())}), "
          f"re-tasked {int(retasked.sum())} of {episodes} episodes; targets found per episode, mean {found.sum(1).mean():.2f} of {found.shape[1]}; "
          f"episode ticks median {np.median(np.asarray(final.step)):.0f}")
if hasattr(final.task, "hill_ticks"):  # contest: how blue's episodes ended (the gate's red is the scripted team)
    hill, caps, won, lost = (np.asarray(getattr(final.task, k)) for k in ("hill_ticks", "captures", "won", "lost"))
    hold = int(np.asarray(params.task.hold_ticks))
    print(f"  at the end: won {int(won.sum())}, lost {int(lost.sum())} of {episodes}; red held the hill to the win in {int((hill[:, 1] >= hold).sum())}, "
          f"blue in {int((hill[:, 0] >= hold).sum())}; captures by blue mean {caps[:, 0].mean():.2f}, by red {caps[:, 1].mean():.2f}; "
          f"blue hill ticks median {np.median(hill[:, 0]):.0f}, red {np.median(hill[:, 1]):.0f}; episode ticks median {np.median(np.asarray(final.step)):.0f}")
