"""The command line of recorded sessions: ``corral replay``, ``recover``, ``import-tlog``
and ``foxglove``.

:func:`add_parsers` adds the subcommands to ``corral``'s parser (corral/cli.py). Each
subcommand's ``func(args) -> int`` returns 0 on success and raises
:class:`~agent.errors.CorralError` for bad input (the CLI prints one line ``error: ...``
and exits 2); ``replay --verify`` returns 1 when the recomputed outputs differ from the
recorded ones.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from agent.errors import CorralError

__all__ = ["add_parsers", "cmd_foxglove", "cmd_import_tlog", "cmd_recover", "cmd_replay"]


def _session_path(text: str) -> Path:
    p = Path(text)
    if p.is_dir():
        p = p / "session.mcap"
    if not p.is_file():
        raise CorralError(f"{p}: no such session file")
    return p


def cmd_replay(args: argparse.Namespace) -> int:
    """``corral replay``: publish a session on Zenoh, or ``--verify`` it offline."""
    path = _session_path(args.session)
    if args.set and not args.verify:
        raise CorralError("--set: a what-if needs --verify")
    if args.verify:
        if args.foxglove or args.speed is not None or args.as_fast_as_possible or args.expect:
            raise CorralError("--verify runs offline: it takes no --speed, "
                              "--as-fast-as-possible, --expect or --foxglove")
        from corral.verify import verify

        report = verify(path, list(args.set or []))
        print(report.describe())
        return 0 if report.identical or report.overrides else 1
    speed = None if args.as_fast_as_possible else (1.0 if args.speed is None else args.speed)
    from agent.bus import ZenohBus, zenoh_options_from_args
    from agent.wire import key
    from corral.replay import read_meta, replay

    if args.swarm is not None:
        try:
            key(args.swarm, "topology")
        except ValueError:
            raise CorralError(f"--swarm {args.swarm!r}: not a valid swarm name (a letter, "
                              f"then letters, digits, _ or -)") from None

    meta = read_meta(path)  # the swarm and the position; refuses a file that is no session
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    # Ctrl-C stops the replay between two messages, and the summary is still printed
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_signal) if main else None
    try:
        with ZenohBus(zenoh_options_from_args(args)) as bus:
            if args.foxglove:
                from corral.foxglove import serve_live

                with serve_live(bus, args.swarm or meta.swarm, args.port, host=args.host,
                                position=meta.position) as view:
                    print(f"foxglove: serving {view.url} (Foxglove app: open connection, "
                          f"Foxglove WebSocket)", flush=True)
                    if args.wait_for_client:
                        print("waiting for a Foxglove client to subscribe (Ctrl-C to stop)",
                              flush=True)
                        while not stop.is_set() and not view.wait_any(0.2):
                            pass
                    stats = replay(path, bus, speed=speed, swarm=args.swarm,
                                   expect=tuple(args.expect or ()), stop=stop)
            else:
                stats = replay(path, bus, speed=speed, swarm=args.swarm,
                               expect=tuple(args.expect or ()), stop=stop)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    print(stats.describe())
    if stop.is_set():
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    """``corral recover BROKEN -o FIXED``."""
    from corral.recover import recover

    src = Path(args.broken)
    if not src.is_file():
        raise CorralError(f"{src}: no such file")
    report = recover(src, Path(args.output))
    print(report.describe())
    return 0


def cmd_import_tlog(args: argparse.Namespace) -> int:
    """``corral import-tlog FLIGHT.tlog -o SESSION.mcap``."""
    from agent.wire import key
    from corral.tlog import import_tlog

    names: dict[int, str] = {}
    for item in args.name or []:
        sysid, sep, name = item.partition("=")
        try:
            if not sep:
                raise ValueError
            key("s", "telemetry", name)  # a valid agent id
            names[int(sysid)] = name
        except ValueError:
            raise CorralError(f"--name {item!r}: expected SYSID=ID, e.g. 1=F1") from None
    try:
        key(args.swarm, "topology")
    except ValueError:
        raise CorralError(f"--swarm {args.swarm!r}: not a valid swarm name") from None
    src = Path(args.tlog)
    if not src.is_file():
        raise CorralError(f"{src}: no such file")
    result = import_tlog(src, Path(args.output), dt_s=args.dt, max_age_s=args.max_age,
                         swarm=args.swarm, names=names)
    print(result.describe())
    return 0


def cmd_foxglove(args: argparse.Namespace) -> int:
    """``corral foxglove SESSION [-o OUT]``: add the Foxglove scene channels."""
    from corral.foxglove import add_scene

    path = _session_path(args.session)
    report = add_scene(path, Path(args.output) if args.output else None, args.rate)
    print(report.describe())
    return 0


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, found {text!r}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, found {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535, found {value}")
    return value


def add_parsers(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``replay``, ``recover``, ``import-tlog`` and ``foxglove`` to ``corral``."""
    from agent.bus import add_zenoh_arguments

    p = sub.add_parser("replay", help="publish a recorded session on Zenoh (or --verify it)",
                       description="Publish a session's messages back on Zenoh under their "
                       "recorded keys with their recorded timing, or (--verify) re-run every "
                       "follower's controller against its recorded inputs.")
    p.add_argument("session", help="session.mcap, or a directory holding one")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=_positive, metavar="X",
                      help="session seconds per wall second (default 1)")
    pace.add_argument("--as-fast-as-possible", action="store_true",
                      help="publish without waiting")
    p.add_argument("--swarm", metavar="NAME", help="publish under this swarm name")
    p.add_argument("--expect", action="append", metavar="ID",
                   help="wait for this participant's hello first, e.g. recorder (repeatable)")
    p.add_argument("--verify", action="store_true",
                   help="re-run the controllers against the recorded inputs and compare")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="with --verify: a what-if with this scenario field changed (repeatable)")
    p.add_argument("--foxglove", action="store_true",
                   help="also serve the replay over Foxglove's WebSocket protocol")
    p.add_argument("--host", default="127.0.0.1",
                   help="Foxglove server address (default 127.0.0.1)")
    p.add_argument("--port", type=_port, default=8765, help="Foxglove server port (default 8765)")
    p.add_argument("--wait-for-client", action="store_true",
                   help="with --foxglove: start once a Foxglove client has subscribed")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("recover", help="rebuild a readable MCAP file from a broken one")
    p.add_argument("broken", help="the damaged or cut-off MCAP file")
    p.add_argument("-o", "--output", required=True, metavar="FIXED", help="file to write")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("import-tlog", help="a MAVLink telemetry log into a session")
    p.add_argument("tlog", help="FLIGHT.tlog (MAVProxy, QGroundControl, Mission Planner)")
    p.add_argument("-o", "--output", required=True, metavar="SESSION", help="session.mcap to write")
    p.add_argument("--dt", type=_positive, default=0.1, metavar="S",
                   help="resampling period (default 0.1 s)")
    p.add_argument("--max-age", type=_positive, default=1.0, metavar="S",
                   help="oldest sample a tick may hold (default 1 s)")
    p.add_argument("--swarm", default="flight", help="swarm name of the session (default flight)")
    p.add_argument("--name", action="append", metavar="SYSID=ID",
                   help="follower id of a vehicle (default V<sysid>; repeatable)")
    p.set_defaults(func=cmd_import_tlog)

    p = sub.add_parser("foxglove", help="add Foxglove 3-D scene channels to a session")
    p.add_argument("session", help="session.mcap, or a directory holding one")
    p.add_argument("-o", "--output", metavar="OUT", help="write a copy (default: in place)")
    p.add_argument("--rate", type=_positive, default=20.0, metavar="HZ",
                   help="scenes per session second (default 20)")
    p.set_defaults(func=cmd_foxglove)
