"""``python -m defoneos_mava.replay RUN_DIR --episode N``: fly an audited gate episode again and
compare its trajectory digest with the signed record (exit 0 equal, 1 different). ``--czml FILE``
also writes the episode as CZML and ``--viewer DIR`` a folder that plays it offline (docs/views.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import UserError, exit_on_user_error


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.replay", description=__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episode", type=int, required=True, help="evaluation episode index within the gate attempt")
    p.add_argument("--stage", default=None, help="stage id (default: the last stage with a gate record)")
    p.add_argument("--attempt", type=int, default=None, help="gate attempt, 1-based (default: the stage's last)")
    p.add_argument("--key", type=Path, default=None, help="the audit public key to pin (default: the key the log names)")
    p.add_argument("--alone", action="store_true", help="also re-simulate the episode by itself and report whether it matches")
    p.add_argument("--czml", type=Path, default=None, help="also write the episode as a CZML document (docs/views.md)")
    p.add_argument("--viewer", type=Path, default=None, help="also make a folder that plays the episode's CZML offline (needs scripts/viewer)")
    p.add_argument("--tak", metavar="URL", default=None, help="instead, stream the episode's tracks as Cursor-on-Target to this TAK server (tcp://HOST:PORT, udp://..., tls://...; docs/views.md)")
    p.add_argument("--tak-rate", type=float, default=1.0, help="with --tak: playback speed, times real time (default 1)")
    p.add_argument("--tak-every", type=int, default=1, help="with --tak: send every K-th tick (ticks are 0.05 s; default 1, every tick); crashes and the last tick are always sent")
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    from .audit import load_public_key
    from .curriculum.replay import replay_episode

    key = load_public_key(args.key) if args.key else None
    if args.tak:
        if args.czml is not None or args.viewer is not None or args.alone:
            raise UserError("streams the episode instead of checking it: it goes without --czml, --viewer and --alone", field="--tak", fix="run the replay twice")
        sys.exit(_stream_to_tak(args, key))
    _check_view_outputs(args)  # before the replay, so a bad path costs nothing
    r = replay_episode(args.run_dir, args.episode, stage=args.stage, attempt=args.attempt, alone=args.alone, public_key=key)
    verdict = "MATCH" if r.matches else "MISMATCH"
    print(f"{verdict}: {r.stage} gate attempt {r.attempt} episode {r.episode}: recorded {r.recorded}, replayed {r.replayed} "
          f"(return {r.recorded_return:.4f} recorded, {r.replayed_return:.4f} replayed)")
    if r.alone is not None:
        print(f"alone: {r.alone} ({'bit-identical' if r.alone == r.recorded else 'differs from the batched run in the last bits, see docs/audit.md'})")
    _write_views(args, key)
    sys.exit(0 if r.matches else 1)


def _check_view_outputs(args) -> None:
    if args.czml is not None:
        from .views.czml import check_output_file

        check_output_file(args.czml)
    if args.viewer is not None:
        from .views.viewer import check_dist, check_output_dir, default_dist

        check_output_dir(args.viewer)
        check_dist(default_dist())


def _write_views(args, key) -> None:
    """The episode's CZML (and its viewer folder), written whether or not the digest matched:
    a mismatched episode is the one an operator most wants to look at."""
    if args.czml is None and args.viewer is None:
        return
    from .curriculum.replay import replay_track
    from .views.czml import track_to_czml, write_czml

    track = replay_track(args.run_dir, args.episode, stage=args.stage, attempt=args.attempt, public_key=key)
    text = write_czml(args.czml, track) if args.czml is not None else track_to_czml(track)
    if args.czml is not None:
        print(f"czml: {args.czml} ({track.drones} drones, {track.ticks} ticks, {len(track.events)} events)")
    if args.viewer is not None:
        from .views.viewer import serve_hint, write_viewer

        print(serve_hint(args.viewer, write_viewer(args.viewer, text)))


def _stream_to_tak(args: argparse.Namespace, key) -> int:
    """Connect first (an unreachable server fails before the replay's compile), then replay the
    episode as a Track and stream it in (scaled) real time."""
    from .curriculum.replay import replay_track
    from .views.cot import CotStream, stream_track

    if not args.tak_rate > 0:
        raise UserError(f"must be positive, not {args.tak_rate:g}", field="--tak-rate")
    if args.tak_every < 1:
        raise UserError(f"must be at least 1, not {args.tak_every}", field="--tak-every")
    stream = CotStream(args.tak).open()
    try:
        track = replay_track(args.run_dir, args.episode, stage=args.stage, attempt=args.attempt, public_key=key)
        print(f"streaming {track.title} ({track.drones} drones, {track.t[-1] - track.t[0]:.1f} s at {args.tak_rate:g}x) to {args.tak}", flush=True)
        sent = stream_track(track, stream, tag=f"{args.run_dir.resolve().name}.{track.title}", rate=args.tak_rate, every=args.tak_every)
    finally:
        stream.close()
    print(f"sent {sent} CoT events to {args.tak}")
    return 0


if __name__ == "__main__":
    main(sys.argv[1:])
