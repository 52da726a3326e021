"""``python -m defoneos_mava.bench physics|env|train|baseline|profile [options]``: run a benchmark, print a table and
write ``benchmarks/<name>-<machine>.json``."""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path

from ..distributed import peak_device_memory_bytes
from ..errors import UserError, exit_on_user_error


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError("expected positive integers")
    return values


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.bench", description=__doc__)
    sub = p.add_subparsers(dest="bench", required=True)
    ph = sub.add_parser("physics", help="physics ticks: drone-ticks/s for each backend")
    ph.add_argument("--backends", default="jax,mjx", help="comma list of jax, native, fused, mjx")
    ph.add_argument("--blocks", type=_ints, default=[128], help="fused backend: drones per kernel program")
    ph.add_argument("--warps", type=_ints, default=[4], help="fused backend: warps per kernel program (GPU)")
    ph.add_argument("--trace", action="store_true", help="trace each row's kernels: time per kernel and per part of the tick")
    ph.add_argument("--airframe", default="strix")
    ph.add_argument("--drones", type=_ints, default=[1, 16, 32], help="drones per world")
    ph.add_argument("--total", type=_ints, default=[4096], help="drones in flight (worlds = total / drones)")
    ph.add_argument("--mjx-max-total", type=int, default=4096, help="cap on drones in flight for mjx")
    ph.add_argument("--ticks", type=int, default=20, help="ticks per timed call")
    ph.add_argument("--substeps", type=int, default=10)
    ph.add_argument("--unroll", choices=["off", "on", "both"], default="off")
    ph.add_argument(
        "--stage-barriers",
        choices=["auto", "off", "on", "both"],
        default="auto",
        help="barriers between the controller's stages (SimConfig.stage_barriers; jax and mjx); auto: on for the CPU only",
    )
    ph.add_argument("--devices", type=_ints, default=[1], help="comma list: devices the worlds are split over (jax backend; on the CPU, forced host devices: 2 uses both cores of a 2-core machine)")
    ph.add_argument("--repeats", type=int, default=5)
    ph.add_argument("--output", type=Path, default=Path("benchmarks"))
    ph.add_argument("--machine", default=None, help="name in the output file (default: detected)")
    ev = sub.add_parser("env", help="env steps: agent-steps/s for each registered id")
    ev.add_argument("--ids", default=None, help="comma list of registered ids (default: all)")
    ev.add_argument("--worlds", type=_ints, default=[1024], help="comma list of world counts")
    ev.add_argument("--total", type=_ints, default=None, help="comma list of drones in flight, red included (worlds = total / drones per world); overrides --worlds")
    ev.add_argument("--physics", default="jax", help="comma list of the env's physics backends: jax, native, fused")
    ev.add_argument("--ticks", type=int, default=50)
    ev.add_argument("--repeats", type=int, default=3)
    ev.add_argument("--trace", action="store_true", help="trace each row's kernels: time per kernel and per part of the step")
    ev.add_argument("--output", type=Path, default=Path("benchmarks"))
    ev.add_argument("--machine", default=None)
    tr = sub.add_parser("train", help="MAPPO updates end to end: agent-steps/s for registered ids")
    tr.add_argument("--ids", default="formation-v0", help="comma list of registered ids (empty: all)")
    tr.add_argument("--worlds", type=_ints, default=[256], help="comma list of world counts")
    tr.add_argument("--rollout-len", type=_ints, default=[64], help="comma list of rollout lengths")
    tr.add_argument("--minibatches", type=_ints, default=[4], help="comma list of minibatch counts")
    tr.add_argument("--physics", default="jax", help="comma list of the env's physics backends: jax, native, fused")
    tr.add_argument("--epochs", type=int, default=4)
    tr.add_argument("--repeats", type=int, default=3)
    tr.add_argument("--output", type=Path, default=Path("benchmarks"))
    tr.add_argument("--machine", default=None)
    tr.add_argument("--floors", action="store_true", help="count each row's floors (FLOPs, bytes a fused update must move) from shapes, without compiling or timing it: floors-train-<machine>.json")
    bl = sub.add_parser("baseline", help="another simulator (vmas, crazyflow) beside our jax backend at matched worlds x drones, as ratios")
    bl.add_argument("--sims", default="vmas,crazyflow", help="comma list of vmas, crazyflow")
    bl.add_argument("--airframe", default="strix")
    bl.add_argument("--drones", type=_ints, default=[32], help="drones per world")
    bl.add_argument("--total", type=_ints, default=[4096], help="drones in flight (worlds = total / drones)")
    bl.add_argument("--ticks", type=int, default=20, help="50 ms ticks per timed call")
    bl.add_argument("--substeps", type=int, default=10, help="our substeps per tick")
    bl.add_argument("--repeats", type=int, default=5)
    bl.add_argument("--torch-threads", type=int, default=0, help="vmas on the CPU: torch intra-op threads (0: torch's default)")
    bl.add_argument("--output", type=Path, default=Path("benchmarks"))
    bl.add_argument("--machine", default=None, help="name in the output file (default: detected)")
    pr = sub.add_parser("profile", help="an env step timed whole and in its parts, with kernel counts")
    pr.add_argument("--ids", default="hover-v0,bvr-v0", help="comma list of registered ids")
    pr.add_argument("--worlds", type=_ints, default=[256], help="comma list of world counts")
    pr.add_argument("--repeats", type=int, default=10)
    pr.add_argument("--fused", action="store_true", help="also time the step and the tick on the fused physics")
    pr.add_argument("--trace", action="store_true", help="trace step_batch's kernels: time per kernel and per part of the step")
    pr.add_argument("--no-vmapped", action="store_true", help="leave out vmap(step) and the shield's sweeps (shares are then of step_batch)")
    pr.add_argument("--output", type=Path, default=Path("benchmarks"))
    pr.add_argument("--machine", default=None)
    tb = sub.add_parser("table", help="rewrite the generated tables in benchmarks/README.md from the JSON files")
    tb.add_argument("--dir", type=Path, default=Path("benchmarks"))
    return p


def run_physics(args: argparse.Namespace) -> dict:
    from . import physics

    backends = [b for b in args.backends.split(",") if b]
    for b in backends:
        if b not in ("jax", "native", "fused", "mjx"):
            raise UserError(f"unknown backend {b!r}", field="--backends", fix="use jax, native, fused and/or mjx")
    choice = {"off": [False], "on": [True], "both": [True, False], "auto": [None]}
    unrolls, barriers = choice[args.unroll], choice[args.stage_barriers]
    if max(args.devices) > 1:
        _host_devices(max(args.devices))
        _check_split(args.total, args.drones, args.devices)  # before any row, so a bad split writes nothing
    rows = []
    for total in args.total:
        for drones in args.drones:
            worlds = max(1, total // drones)
            for backend in backends:
                if backend == "mjx" and drones * worlds > args.mjx_max_total:
                    continue
                if backend == "jax":
                    variants = [(u, 128, sb, None, d) for d in args.devices for u in unrolls for sb in barriers]
                elif backend == "native":
                    variants = [(False, 128, None, None, 1)]  # one device: the kernel runs on XLA's intra-op threads
                elif backend == "fused":
                    variants = [(False, b, True, w, 1) for b in args.blocks for w in args.warps]
                else:
                    variants = [(False, 128, sb, None, 1) for sb in barriers]
                for unroll, block, stage_barriers, warps, devices in variants:
                    try:
                        spec = physics.Row(backend, args.airframe, drones, worlds, args.ticks, args.substeps, unroll, block, stage_barriers, warps, devices)
                        row = physics.measure(spec, args.repeats, args.trace)
                    except UserError:
                        raise
                    except Exception as err:  # a backend that fails to compile here is reported, not fatal
                        print(f"{backend} drones/world={drones} worlds={worlds}: FAILED {type(err).__name__}: {str(err)[:2000]}", flush=True)
                        continue
                    rows.append(row)
                    _write_physics(args, rows)  # after every row, so a run cut off at its limit keeps what it measured
                    print(
                        f"{backend:5s} unroll={str(unroll):5s} barriers={'-' if row['stage_barriers'] is None else str(row['stage_barriers']):5s} "
                        f"block={block if backend == 'fused' else '-':>4} warps={warps or '-'} devices={devices} drones/world={drones:3d} worlds={worlds:8d} "
                        f"in flight={drones * worlds:9d}  {row['drone_ticks_per_s']:.3e} drone-ticks/s "
                        f"(compile {row['compile_s']:.1f} s, finite={row['finite']})",
                        flush=True,
                    )
                    if "trace" in row:
                        parts = ", ".join(f"{k} {v['us_per_call']:.0f} us/{v['launches_per_call']:.0f}" for k, v in row["trace"]["stages"].items())
                        print(f"      kernels per call: {row['trace']['kernel_us_per_call']:.0f} us ({parts})", flush=True)
    if not rows:
        raise UserError("no benchmark row ran (every backend failed; see the lines above)", field="--backends")
    result = _write_physics(args, rows)
    for q in result["over_mjx"]:
        print(f"{q['backend']}/mjx throughput at {q['drones_per_world']} drones x {q['worlds']} worlds: {q['over_mjx']:.1f}x")
    return result


def _host_devices(n: int) -> None:
    """Give the CPU backend ``n`` devices; it must not have started yet (nothing has run)."""
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:
        raise UserError(f"cannot give the CPU {n} devices: {err}", field="--devices", fix="run the benchmark in a fresh process") from None


def _check_split(totals: list[int], drones_per_world: list[int], devices: list[int]) -> None:
    from .physics import check_split

    for n in devices:
        for total in totals:
            for drones in drones_per_world:
                check_split(max(1, total // drones), n, f" ({total} drones in flight, {drones} a world)")


def over_mjx(rows: list[dict]) -> list[dict]:
    """Each jax, native or fused row's throughput over MJX's at the same worlds x drones, from the same run."""
    ratios = []
    for j in rows:
        if j["backend"] not in ("jax", "native", "fused") or j["unroll"] or j.get("devices", 1) != 1:  # like with like: one device
            continue
        same_size = [r for r in rows if r["backend"] == "mjx" and (r["drones_per_world"], r["worlds"]) == (j["drones_per_world"], j["worlds"])]
        # jax against the MJX build with the same stage barriers; the kernels (which have none: None) against the first
        match = [r for r in same_size if j.get("stage_barriers") is None or r.get("stage_barriers") == j.get("stage_barriers")][:1]
        for r in match:
            ratios.append(
                {
                    "backend": j["backend"],
                    "fused_block": j["fused_block"],
                    "stage_barriers": j.get("stage_barriers"),
                    "drones_per_world": r["drones_per_world"],
                    "worlds": r["worlds"],
                    "over_mjx": j["drone_ticks_per_s"] / r["drone_ticks_per_s"],
                }
            )
    return ratios


def _write_physics(args: argparse.Namespace, rows: list[dict]) -> dict:
    """The physics result so far, with the MJX-to-JAX ratios at matched sizes, written out."""
    from .common import environment_record, git_commit, machine_name

    result = {
        "benchmark": "physics",
        "unit": "drone-ticks/s (one drone, one 50 ms tick, controller and all substeps)",
        "machine": args.machine or machine_name(),
        "commit": git_commit(Path.cwd()),
        "environment": environment_record(),
        "peak_memory_bytes": peak_device_memory_bytes(),
        "rows": rows,
        "over_mjx": over_mjx(rows),
    }
    write_result(args.output, "physics", result)
    return result


def run_baseline(args: argparse.Namespace) -> dict:
    from . import baseline

    sims = baseline.parse_sims(args.sims)
    baseline.require(sims)  # before anything runs: a missing simulator writes nothing
    from . import physics
    from .common import environment_record, git_commit, machine_name

    commit = git_commit(Path.cwd())  # read before the run: the code measured, not the tree at its end
    if "vmas" in sims and args.torch_threads > 0:
        # On a small shared CPU torch's default (one thread a core) can stall for whole
        # scheduler quanta at every op; one thread was up to 60x faster here and steady.
        import torch

        torch.set_num_threads(args.torch_threads)
    ours_rows, rows, ratios = [], [], []
    env = environment_record()
    env["scipy_array_api"] = os.environ.get("SCIPY_ARRAY_API", "")

    def write_baseline() -> dict:
        result = {
            "benchmark": "baseline",
            "unit": "drone-ticks/s (one drone, one 50 ms tick, that simulator's controller and integration substeps included)",
            "machine": args.machine or machine_name(),
            "commit": commit,
            "environment": env,
            "computes": {"ours": baseline.OURS.as_dict(), **{s: baseline.BASELINES[s].computes.as_dict() for s in sims}},
            "ours": ours_rows,
            "rows": rows,
            "ratios": ratios,
        }
        write_result(args.output, "baseline", result)
        return result

    for total in args.total:
        for drones in args.drones:
            worlds = max(1, total // drones)
            # Ours first, then each simulator, in this one process: the ratio's two numbers share
            # the machine's state (load, clocks, thermal) as closely as a run can make them.
            ours = physics.measure(physics.Row("jax", args.airframe, drones, worlds, args.ticks, args.substeps), args.repeats)
            ours_rows.append(ours)
            print(f"ours (jax)  drones/world={drones:3d} worlds={worlds:8d}  {ours['drone_ticks_per_s']:.3e} drone-ticks/s (finite={ours['finite']})", flush=True)
            for sim in sims:
                theirs = baseline.MEASURE[sim](drones, worlds, args.ticks, args.repeats)
                rows.append(theirs)
                q = baseline.ratio(ours, theirs)
                ratios.append(q)
                write_baseline()  # after every pair, as the other benchmarks do
                print(
                    f"{sim:10s}  drones/world={drones:3d} worlds={worlds:8d}  {theirs['drone_ticks_per_s']:.3e} drone-ticks/s on {theirs['device']} "
                    f"(finite={theirs['finite']}); ours/{sim} = {q['ours_over_theirs']:.1f}x",
                    flush=True,
                )
    return write_baseline()


def write_result(output: Path, name: str, result: dict) -> Path:
    output.mkdir(parents=True, exist_ok=True)
    out = output / f"{name}-{result['machine']}.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)
    print(f"wrote {out}")
    return out


def run_env(args: argparse.Namespace) -> dict:
    from . import env as env_bench

    rows = []
    unit = "agent-steps/s (one agent, one 50 ms step: physics, sensing, comms, task, reward, observation, auto-reset)"
    for env_id, physics in itertools.product(_registered_ids(args.ids), _physics(args.physics)):
        for worlds in env_bench.world_counts(env_id, args.worlds, args.total):
            row = env_bench.measure(env_id, worlds, args.ticks, args.repeats, physics, args.trace)
            rows.append(row)
            print(f"{env_id:14s} {physics:5s} agents={row['agents']:2d} worlds={row['worlds']:7d}  {row['agent_steps_per_s']:.3e} agent-steps/s  {row['drone_ticks_per_s']:.3e} drone-ticks/s (compile {row['compile_s']:.1f} s)", flush=True)
            if "trace" in row:
                per_step = "  ".join(f"{k} {v['us_per_call'] / args.ticks:.0f} us/{v['launches_per_call'] / args.ticks:.0f}" for k, v in row["trace"]["stages"].items())
                print(f"      kernels per step: {row['trace']['kernel_us_per_call'] / args.ticks:.0f} us ({per_step})", flush=True)
            _write_rows(args, "env", unit, rows)  # after every row, so a run cut off at its limit keeps what it measured
    return _write_rows(args, "env", unit, rows)


def run_train(args: argparse.Namespace) -> dict:
    from . import train as train_bench

    if args.floors:
        return run_train_floors(args)
    unit = "agent-steps/s of MAPPO training (rollout with the policy, GAE, the epochs of minibatch updates)"
    rows = []
    for env_id, physics in itertools.product(_registered_ids(args.ids), _physics(args.physics)):
        for worlds, rollout_len, minibatches in itertools.product(args.worlds, args.rollout_len, args.minibatches):
            row = train_bench.measure(env_id, worlds, rollout_len, minibatches, args.repeats, args.epochs, physics)
            rows.append(row)
            print(
                f"{env_id:14s} {physics:5s} agents={row['agents']:2d} worlds={worlds:6d} T={rollout_len:3d} epochs={args.epochs} minibatches={minibatches:3d}  "
                f"{row['agent_steps_per_s']:.3e} agent-steps/s  {row['drone_ticks_per_s']:.3e} drone-ticks/s (compile {row['compile_s']:.1f} s)",
                flush=True,
            )
            _write_rows(args, "train", unit, rows)  # after every row, as above
    return _write_rows(args, "train", unit, rows)


def run_train_floors(args: argparse.Namespace) -> dict:
    from . import train as train_bench

    unit = "FLOPs (XLA's count before optimisation) and bytes a fully fused update must move, per MAPPO update"
    rows = []
    for env_id, physics in itertools.product(_registered_ids(args.ids), _physics(args.physics)):
        for worlds, rollout_len, minibatches in itertools.product(args.worlds, args.rollout_len, args.minibatches):
            row = train_bench.floors(env_id, worlds, rollout_len, minibatches, args.epochs, physics)
            rows.append(row)
            print(
                f"{env_id:14s} worlds={worlds:6d} T={rollout_len:3d} epochs={args.epochs} minibatches={minibatches:3d}  "
                f"{row['flops']:.3e} FLOPs  {row['bytes'] / 1e9:.3f} GB an update ({row['flops'] / row['agent_steps']:.3e} FLOPs an agent-step)",
                flush=True,
            )
    return _write_rows(args, "floors-train", unit, rows)


def run_profile(args: argparse.Namespace) -> dict:
    from . import profile

    unit = "ms per call of each part of one env step, vmapped over the worlds; kernels launched per call"
    rows = []
    for env_id in _registered_ids(args.ids):
        for worlds in args.worlds:
            row = profile.measure(env_id, worlds, args.repeats, include_fused=args.fused, include_vmapped=not args.no_vmapped, trace=args.trace)
            rows.append(row)
            parts = "  ".join(f"{k} {v['median_ms']:.3f} ms/{v['kernels']}k" for k, v in row["parts"].items())
            print(f"{env_id:14s} worlds={worlds:7d}  {parts}", flush=True)
            for part, timed in row["parts"].items():
                if "trace" in timed:
                    stages = "  ".join(f"{k} {v['us_per_call'] / 1e3:.3f} ms/{v['launches_per_call']:.0f}" for k, v in timed["trace"]["stages"].items())
                    print(f"  {part} kernels by part: {stages}", flush=True)
            _write_rows(args, "profile", unit, rows)
    return _write_rows(args, "profile", unit, rows)


def _physics(text: str) -> list[str]:
    """The env physics backends named on the command line, checked before anything runs."""
    from ..envs.core import PHYSICS_BACKENDS

    names = [n for n in text.split(",") if n]
    unknown = [n for n in names if n not in PHYSICS_BACKENDS]
    if unknown or not names:
        raise UserError(f"unknown physics backend(s) {unknown or text!r}", field="--physics", fix=f"use a comma list of {', '.join(PHYSICS_BACKENDS)}")
    return names


def _registered_ids(text: str | None) -> list[str]:
    """The ids named on the command line (all registered ids when none), checked."""
    from ..envs.registry import REGISTRY

    ids = [i for i in (text.split(",") if text else sorted(REGISTRY)) if i]
    unknown = [i for i in ids if i not in REGISTRY]
    if unknown:
        raise UserError(f"unknown env id(s) {unknown}", field="--ids", fix=f"use some of {sorted(REGISTRY)}")
    return ids


def _write_rows(args: argparse.Namespace, name: str, unit: str, rows: list[dict]) -> dict:
    from .common import environment_record, git_commit, machine_name

    result = {
        "benchmark": name,
        "unit": unit,
        "machine": args.machine or machine_name(),
        "commit": git_commit(Path.cwd()),
        "environment": environment_record(),
        "rows": rows,
    }
    write_result(args.output, name, result)
    return result


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.bench == "physics":
        run_physics(args)
    elif args.bench == "env":
        run_env(args)
    elif args.bench == "train":
        run_train(args)
    elif args.bench == "baseline":
        run_baseline(args)
    elif args.bench == "profile":
        run_profile(args)
    elif args.bench == "table":
        from .table import update_readme

        print(f"wrote {update_readme(args.dir)}")


if __name__ == "__main__":
    main(sys.argv[1:])
