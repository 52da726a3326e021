"""``python -m defoneos_mava.fly``: fly a trained policy on PX4 vehicles over MAVLink (real PX4
SITL, or ``python -m defoneos_mava.sitl``) through one seeded episode of a scenario: connect,
arm, take off, offboard at 20 Hz, the episode, land and disarm. Telemetry and decisions go to
an MCAP log; ``--compare`` also flies the same seeded episode in the JAX env and reports the
RMS position difference. See docs/px4-sitl.md."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .errors import UserError, exit_on_user_error
from .fileio import atomic_write, unwritable_file_reason


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.fly", description=__doc__)
    p.add_argument("--policy", required=True, help="a stage checkpoint (RUN/stages/<id>.npz), a run folder, an exported .onnx, or 'scripted' (the family's baseline)")
    p.add_argument("--scenario", type=Path, required=True, help="scenarios/scn-*.yaml (a cooperative family: no red force)")
    p.add_argument("--vehicles", type=int, required=True, help="how many vehicles (the scenario's blue force size)")
    p.add_argument("--endpoints", default=None, help="comma-separated udpin:HOST:PORT (default: udpin:127.0.0.1:14540+i, PX4 SITL's offboard ports)")
    p.add_argument("--port-base", type=int, default=14540, help="first offboard port when --endpoints is not given")
    p.add_argument("--seed", type=int, default=0, help="the evaluation seed: episode keys are fold_in(PRNGKey(seed), episode)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--max-seconds", type=float, default=None, help="end the episode after this many seconds (default: the scenario's duration)")
    p.add_argument("--log", type=Path, default=None, help="MCAP flight log (default: runs/fly/<scenario id>-<UTC time>.mcap)")
    p.add_argument("--report", type=Path, default=None, help="also write the summary as JSON here")
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="also write the episode's telemetry in Foxglove's schemas (LocationFix, FrameTransforms, SceneUpdate, Log; see docs/views.md)")
    p.add_argument("--compare", action="store_true", help="fly the same seeded episode in the JAX env and report the RMS position difference")
    p.add_argument("--connect-timeout", type=float, default=30.0, help="wall seconds to wait for every vehicle's heartbeat")
    p.add_argument("--rewards", type=Path, default=None, help="reward registry (default: rewards/registry.yaml)")
    p.add_argument("--tak", metavar="URL", default=None, help="also stream the vehicles' positions as Cursor-on-Target to this TAK server (tcp://HOST:PORT, udp://..., tls://...; docs/views.md)")
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    if args.vehicles < 1:
        raise UserError("must be at least 1", field="--vehicles")
    from .envs.core import TICK_S
    from .mavlink.adapter import FlyConfig, fly, load_policy, reference_episode, rms_position_difference
    from .mavlink.flight_log import FlightLog
    from .mavlink.link import default_endpoints, parse_endpoint
    from .scenario.build import build_env, load_scenario
    from .sim.geo import GeoOrigin

    if args.record is not None:
        _check_record_path(args.record)
    loaded = load_scenario(args.scenario)
    env, params = build_env(loaded, args.rewards)
    if args.endpoints:
        endpoints = [parse_endpoint(t) for t in args.endpoints.split(",") if t.strip()]
        if len(endpoints) != args.vehicles:
            raise UserError(f"{len(endpoints)} endpoints for {args.vehicles} vehicles", field="--endpoints", fix="give one endpoint per vehicle, in instance order")
    else:
        endpoints = default_endpoints(args.vehicles, base=args.port_base)
    policy = load_policy(args.policy, env)
    max_ticks = None if args.max_seconds is None else max(1, round(args.max_seconds / TICK_S))
    config = FlyConfig(endpoints=endpoints, seed=args.seed, episode=args.episode, max_ticks=max_ticks, connect_timeout_s=args.connect_timeout)
    origin = loaded.scenario.origin
    tak = _tak_stream(args.tak, loaded.scenario.id, args.seed, args.episode, args.vehicles)  # before anything flies
    log_path = args.log or Path("runs") / "fly" / f"{loaded.scenario.id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap"
    log = FlightLog(log_path)
    recorder = None
    if args.record is not None:
        from .views.track import TrackRecorder

        recorder = TrackRecorder(env, title=f"{loaded.scenario.id} flight, seed {args.seed} episode {args.episode}", origin=(origin.lat, origin.lon, origin.alt_m))
    result = None
    ok = False
    try:
        log.write("/event", {"text": "start", "scenario": str(loaded.path), "scenario_sha256": loaded.digest, "policy": policy.name, "policy_sha256": policy.digest, "seed": args.seed, "episode": args.episode})
        result = fly(env, params, policy, GeoOrigin(origin.lat, origin.lon, origin.alt_m), config, log, recorder, on_tick=tak)
        summary = {
            "scenario": loaded.scenario.id, "policy": policy.name, "seed": args.seed, "episode": args.episode, "vehicles": args.vehicles,
            "mission": {"success": result.trace.success, "steps": result.trace.steps, "seconds": result.trace.steps * TICK_S, "team_return": result.trace.team_return, "late_decisions": result.trace.late_decisions},
            "log": str(log_path),
        }
        if recorder is not None:
            summary["record"] = str(args.record)
        if args.compare:
            ref = reference_episode(env, params, policy, args.seed, args.episode, max_ticks)
            summary["jax_reference"] = {"success": ref.success, "steps": ref.steps, "team_return": ref.team_return,
                                        "rms_position_difference_m": rms_position_difference(result.trace.positions, ref.positions)}
        log.write("/event", {"text": "summary", **summary})
        ok = True
    finally:
        log.close(keep=True)
        if tak is not None:
            tak.close()
        if not ok:
            print(f"flight log (incomplete flight): {log_path}", file=sys.stderr)
        if recorder is not None and len(recorder):
            # Kept after a failed flight too, like the flight log: that is when it is looked at.
            from .views.foxglove import write_mcap

            flown = result.origin if result is not None and result.origin is not None else None
            write_mcap(recorder.track(origin=(flown.lat, flown.lon, flown.alt) if flown else None), args.record, epoch_ns=recorder.started_wall_ns)  # the episode's clock from its first decision's wall time
            if not ok:
                print(f"Foxglove telemetry (incomplete flight): {args.record}", file=sys.stderr)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.report, (json.dumps(summary, indent=2) + "\n").encode())
    m = summary["mission"]
    line = f"{summary['scenario']}: {'success' if m['success'] else 'no success'} after {m['seconds']:.1f} s on {args.vehicles} vehicle(s); return {m['team_return']:.2f}; log {log_path}"
    if "jax_reference" in summary:
        r = summary["jax_reference"]
        line += f"; JAX episode: {'success' if r['success'] else 'no success'} after {r['steps'] * TICK_S:.1f} s, RMS position difference {r['rms_position_difference_m']:.2f} m"
    print(line)
    return summary


def _check_record_path(path: Path) -> None:
    """Fail before flying, not after landing, when the recording cannot be written."""
    if path.suffix != ".mcap":
        raise UserError("must name an .mcap file", file=path, field="--record")
    reason = unwritable_file_reason(path)
    if reason:
        raise UserError(reason, file=path, field="--record", fix="name a file in a folder you can write to, e.g. flight.mcap")


def _tak_stream(url: str | None, scenario_id: str, seed: int, episode: int, vehicles: int):
    """The live CoT observer for ``fly``'s tick loop, connected now (None without --tak)."""
    if url is None:
        return None
    from .views.cot import CotStream, LiveTicks

    tag = f"fly.{scenario_id}.s{seed}e{episode}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    return LiveTicks(CotStream(url).open(), tag=tag, names=[f"blue-{i}" for i in range(vehicles)], team=["blue"] * vehicles)


if __name__ == "__main__":
    main(sys.argv[1:])
