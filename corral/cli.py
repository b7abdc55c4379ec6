"""The ``corral`` command line (also ``python -m corral``): the composition root.

Every subcommand is ``main(argv) -> int``: 0 on success, 2 with one line
``error: ...`` on stderr for bad input (never a traceback), 130 on Ctrl-C. Heavy
modules (Zenoh, matplotlib, the MAVLink bridge) are imported inside the subcommands that
need them, so ``corral check`` starts fast.

One module, the command line, though over 400 lines: each subcommand is a short function
that parses, hands over to the module doing the work and maps its errors to the exit
status, and the parser table beside them is the one place every flag is declared (the
recorded-session subcommands are in :mod:`corral.cli_sessions`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agent.errors import CorralError
from agent.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from agent.graph import GraphReport
    from agent.synthesis import Gains

__all__ = ["main"]


def _overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` items, with ``--duration`` as one more (what children are given too)."""
    overrides = list(args.set or [])
    if getattr(args, "duration", None) is not None:
        overrides.append(f"duration_s={args.duration}")
    return overrides


def _load(args: argparse.Namespace) -> Scenario:
    return load_scenario(args.scenario, _overrides(args))


def _preflight(sc: Scenario) -> tuple[dict[str, Gains], dict[str, GraphReport]]:
    """Synthesis and every graph check, before anything runs (bad input: CorralError)."""
    from agent.graph import check_scenario_graphs
    from agent.observer import discretise_observer
    from agent.synthesis import synthesise

    gains = synthesise(sc)
    obs = discretise_observer(sc.S, sc.dt_s)
    return gains, check_scenario_graphs(sc, obs.Phi, obs.Gamma0)


def _err_text(summary: dict[str, object]) -> str:
    """The final containment error for people: undefined when, in the last period, some
    follower had no weighted path from a leader (e.g. variable coupling fades to 0 at close
    range), so W = -L_FF^-1 L_RF does not exist."""
    value = summary.get("containment_error_final")
    if isinstance(value, int | float):
        return f"{value:.3g}"
    return "undefined (no weighted path from a leader for some follower at the end)"


def _fmt(a: np.ndarray) -> str:
    return np.array2string(np.asarray(a), precision=4, suppress_small=True,
                           separator=", ", max_line_width=200).replace("\n", "")


def cmd_check(args: argparse.Namespace) -> int:
    sc = _load(args)
    gains, reports = _preflight(sc)
    print(f"scenario {sc.name!r} ({sc.source}): {len(sc.followers)} followers, "
          f"{len(sc.leaders)} leaders, n = {sc.n}, dt_s = {sc.dt_s:g}, "
          f"duration_s = {sc.duration_s:g}")
    print(f"exosystem S = {_fmt(sc.S)}, eigenvalues {_fmt(np.linalg.eigvals(sc.S))}")
    print(f"coupling {sc.coupling.law}, trigger {sc.trigger.rule} (sigma {sc.trigger.sigma:g}, "
          f"eps0 {sc.trigger.eps0:g}, hold {sc.trigger.hold}), switching "
          f"{sc.topology.switching}, gamma {sc.gamma:g}")
    for fid, g in gains.items():
        src = "LQR" if g.K1_from_lqr else "scenario"
        print(f"  {fid}: U = {_fmt(g.U)}  K1 = {_fmt(g.K1)} ({src})  K2 = {_fmt(g.K2)}  "
              f"margin(A+BK1) = {g.stability_margin:.4g}")
    for name, r in reports.items():
        extra = ""
        if r.observer_margin is not None:
            extra = (f"  min Re eig(L_FF) = {r.lff_eig_min_real:.4g}  observer margin = "
                     f"{r.observer_margin:.4g}  sampled radius = {r.sampled_radius:.6f}")
        print(f"  graph {name}: {len(sc.topology.graphs[name])} edges{extra}")
        for i, fid in enumerate(sc.follower_ids[:20]):
            print(f"    W[{fid}] = {_fmt(r.W[i])}")
    print("ok")
    return 0


def _progress(total: int, enabled: bool) -> tuple[Callable[[int], None] | None, Callable[[], None]]:
    if not enabled:
        return None, lambda: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(TextColumn("sim"), BarColumn(), TextColumn("{task.completed}/{task.total} ticks"),
                    TimeRemainingColumn(), transient=True)
    task = prog.add_task("sim", total=total)
    prog.start()

    def tick(k: int) -> None:
        if k % 50 == 0 or k == total - 1:
            prog.update(task, completed=k + 1)

    return tick, prog.stop


def cmd_sim(args: argparse.Namespace) -> int:
    from agent.engine import Engine
    from corral.session import SessionMeta, SessionWriter
    from corral.summary import write_summary

    sc = _load(args)
    gains, _reports = _preflight(sc)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CorralError(f"--out {out}: cannot create directory: {exc.strerror}") from None
    session = out / "session.mcap"
    meta = SessionMeta(swarm=sc.swarm, clock="sim", scenario=dict(sc.resolved),
                       followers=sc.follower_ids, leaders=sc.leader_ids,
                       position=sc.position, dt_s=sc.dt_s)
    t0 = time.perf_counter()
    tick, stop = _progress(sc.ticks, sys.stderr.isatty() and not args.quiet)
    try:
        with SessionWriter(session, metadata=meta) as writer:
            res = Engine(sc, gains).run(sink=writer.write, progress=tick)
    finally:
        stop()
    wall = time.perf_counter() - t0
    summary = write_summary(session, out / "summary.json")
    if args.report:
        from corral.report import write_report

        write_report(session, out)
    if not args.quiet:
        print(f"{sc.name}: {res.ticks} ticks ({sc.duration_s:g} s simulated) in {wall:.2f} s; "
              f"containment error {_err_text(summary)}; "
              f"{summary['broadcasts_per_follower_per_s']:.3g} broadcasts/follower/s")
        print(f"wrote {session}, {out / 'summary.json'}"
              + (f", {out / 'report.html'}" if args.report else ""))
        print(_verdict_text(summary))
    return 0


def _verdict_text(summary: dict[str, object]) -> str:
    v = summary.get("verdict")
    line = v.get("line") if isinstance(v, dict) else None
    return f"verdict: {line}" if isinstance(line, str) else "verdict: none (no summary)"


def cmd_report(args: argparse.Namespace) -> int:
    from corral.report import write_report
    from corral.summary import write_summary

    target = Path(args.session)
    session = target / "session.mcap" if target.is_dir() else target
    if not session.exists():
        raise CorralError(f"{session}: no such session file")
    out = Path(args.out) if args.out else session.parent
    out.mkdir(parents=True, exist_ok=True)
    summary = write_summary(session, out / "summary.json")
    html = write_report(session, out)
    print(f"wrote {html} ({summary.get('messages_read', '?')} messages read"
          + (", file was truncated" if summary.get("truncated") else "") + ")")
    print(_verdict_text(summary))
    return 0


def _bus(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from agent.bus import ZenohBus, zenoh_options_from_args

    return ZenohBus(zenoh_options_from_args(args))


def _agent_ids(args: argparse.Namespace, sc: Scenario) -> list[str]:
    """``--id A --id B`` and ``--ids A,B``, in that order, checked against the scenario."""
    ids = list(args.id or []) + [a for item in args.ids or [] for a in item.split(",") if a]
    if not ids:
        raise CorralError("expected --id ID (repeatable) or --ids ID,ID,...")
    from agent.host import check_agent_ids

    check_agent_ids(sc, ids)
    return ids


def cmd_agent(args: argparse.Namespace) -> int:
    from agent.runtime import run_host

    sc = _load(args)
    ids = _agent_ids(args, sc)
    plants: dict[str, str] = {}
    for item in args.plant or []:
        fid, sep, uri = item.partition("=") if "=" in item.split(":", 1)[0] else ("", "", item)
        if not sep:  # a bare URI: the plant of the one follower given
            followers = [a for a in ids if a in sc.follower_ids]
            if len(followers) != 1:
                raise CorralError(f"--plant {item!r}: expected FOLLOWER=URI when hosting "
                                  f"{len(followers)} followers")
            fid = followers[0]
        if fid not in ids or fid not in sc.follower_ids:
            raise CorralError(f"--plant {item!r}: {fid} is not a follower given with --id")
        plants[fid] = uri
    uris = {f: plants.get(f) or next(s.plant for s in sc.followers if s.id == f)
            for f in ids if f in sc.follower_ids}
    vehicles = [f for f, uri in uris.items() if uri.startswith("mavlink")]
    if vehicles:  # checked before the bus opens; a vehicle's log
        if args.clock != "realtime":
            raise CorralError(f"{vehicles[0]}: plant {uris[vehicles[0]]!r} runs on the wall "
                              f"clock; use --clock realtime")
        if len(ids) > 1:
            raise CorralError(f"{', '.join(vehicles)}: a follower flying a vehicle runs in a "
                              f"process of its own; host it alone")
        import logging

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if len(ids) > 1:
        print(f"hosting {len(ids)} agents: {' '.join(ids)}", flush=True)
    with _bus(args) as bus:
        stats = run_host(sc, ids, bus, plants, args.clock, args.speed,
                         stop_on_leave=args.on_agent_exit == "stop")
    for a in ids:
        st = stats[a]
        out = f" (taken out: {st.failed})" if st.failed else ""
        print(f"{a}: {st.ticks} periods, {st.broadcasts} broadcasts, "
              f"{st.deadline_misses} deadline misses{out}, {st.rejected} payloads rejected")
    return 1 if any(st.failed for st in stats.values()) else 0


def cmd_clock(args: argparse.Namespace) -> int:
    from agent.runtime import run_clock

    sc = _load(args)
    with _bus(args) as bus:
        t0 = time.perf_counter()
        ticks, rejected, run_s = run_clock(sc, bus, args.clock, tuple(args.expect or ()),
                                           args.speed)
        wall = time.perf_counter() - t0
    print(f"clock: {ticks} periods in {run_s:.3f} s ({ticks / max(run_s, 1e-9):.0f} ticks/s) "
          f"after {wall - run_s:.3f} s waiting for hellos, {rejected} payloads rejected")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    import signal
    import threading

    from corral.recorder import run_recorder
    from corral.session import SessionMeta

    sc = _load(args)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    meta = SessionMeta(swarm=sc.swarm, clock=args.clock, scenario=dict(sc.resolved),
                       followers=sc.follower_ids, leaders=sc.leader_ids,
                       position=sc.position, dt_s=sc.dt_s)
    with _bus(args) as bus:
        stats = run_recorder(bus, Path(args.out), meta, sc.ticks - 1, stop)
    print(f"recorder: {stats.written} messages written, {stats.rejected} rejected")
    return 0


def _swarm_plants(sc: Scenario, items: list[str], clock: str | None) -> tuple[dict[str, str], str]:
    """``--plant ID=URI`` (and ``--plant mavlink-sim``: a simulated vehicle for every
    follower not named otherwise) checked before anything starts; and the clock: realtime
    when any follower flies a vehicle, which runs on the wall clock."""
    from agent.plant import open_plant, scheme_of
    from corral.swarm import MAVLINK_SIM

    plants: dict[str, str] = {}
    every = False
    for item in items:
        if item == MAVLINK_SIM:
            every = True
            continue
        fid, sep, uri = item.partition("=")
        if not sep or fid not in sc.follower_ids:
            raise CorralError(f"--plant {item!r}: expected FOLLOWER=URI with a follower of "
                              f"{sc.source}, or {MAVLINK_SIM}")
        plants[fid] = uri
    for f in sc.followers:
        if every and f.id not in plants:
            plants[f.id] = MAVLINK_SIM
    vehicles = []
    for f in sc.followers:
        uri = plants.get(f.id, f.plant)
        if uri == MAVLINK_SIM or scheme_of(uri).startswith("mavlink"):
            vehicles.append(f.id)
            if f.vehicle is None or f.altitude_m is None:
                raise CorralError(f"--plant {f.id}={uri}: a vehicle needs the scenario's [vehicle] "
                                  f"table and followers.{f.id}.altitude_m ({sc.source})")
            if uri != MAVLINK_SIM:
                open_plant(uri, f, sc.dt_s)  # not entered: a bad URI is an error before
                #                              any process starts, and nothing connects
    if vehicles and clock == "lockstep":
        raise CorralError(f"--clock lockstep: {', '.join(vehicles)} fly vehicles, which run on "
                          f"the wall clock; use --clock realtime")
    return plants, clock or ("realtime" if vehicles else "lockstep")


def _fleet_bus(args: argparse.Namespace, sc: Scenario):  # type: ignore[no-untyped-def]
    """The bus of ``corral fleet``: where the Zenoh flags say; without any, the hub of
    the swarm of that name running on this machine (its runtime file, corral.hubs)."""
    from agent.bus import ZenohBus, ZenohOptions
    from corral.hubs import find_hub, runtime_dir

    if any((args.zenoh_mode, args.zenoh_connect, args.zenoh_listen, args.zenoh_config)):
        return _bus(args)
    notes: list[str] = []
    hub = find_hub(sc.swarm, notes)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    if hub is None:
        raise CorralError(f"no swarm named {sc.swarm!r} is running on this machine (corral "
                          f"swarm writes {runtime_dir() / (sc.swarm + '.json')} while it runs); "
                          f"for a swarm elsewhere give the Zenoh flags, e.g. --connect "
                          f"tcp/HOST:7447")
    cfg = Path(hub.client_config)
    return ZenohBus(ZenohOptions(config_file=cfg) if cfg.is_file()
                    else ZenohOptions(mode="client", connect=(hub.endpoint,)))


def cmd_fleet(args: argparse.Namespace) -> int:
    from bridge.fleet import CommandWatch, StatusWatch, send_commands

    sc = _load(args)
    ids = list(args.id or sc.follower_ids)
    unknown = [i for i in ids if i not in sc.follower_ids]
    if unknown:
        raise CorralError(f"--id {unknown[0]}: not a follower of {sc.source} "
                          f"(followers {', '.join(sc.follower_ids)})")
    if args.action == "status":
        with _fleet_bus(args, sc) as bus, StatusWatch(bus, sc.swarm, ids) as status_watch:
            heard = status_watch.wait(args.timeout)
        now = time.monotonic()
        rows = [("follower", "lifecycle", "vehicle", "last telemetry")]
        rows += [(fid, *heard[fid].row(now)) for fid in ids]
        widths = [max(len(r[c]) for r in rows) for c in range(3)]
        for r in rows:
            print("  ".join(f"{r[c]:<{widths[c]}}" for c in range(3)) + "  " + r[3])
        return 0 if all(heard[f].telemetry_at is not None for f in ids) else 1
    with _fleet_bus(args, sc) as bus, CommandWatch(bus, sc.swarm, ids) as watch:
        send_commands(bus, sc.swarm, ids, args.action)
        silent = watch.wait(args.timeout)
    for fid in ids:
        outcome = ("not acknowledged" if fid in silent else
                   f"refused: {watch.refused[fid]}" if fid in watch.refused else "acknowledged")
        print(f"{fid}: {args.action} {outcome}")
    return 1 if silent or watch.refused else 0


def cmd_swarm(args: argparse.Namespace) -> int:
    from corral.summary import write_summary
    from corral.swarm import run_swarm

    sc = _load(args)
    _preflight(sc)
    plants, clock = _swarm_plants(sc, args.plant or [], args.clock)
    from corral.swarm import layout

    layout(sc, args.hosts)  # a bad --hosts is an error before anything is made
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run_swarm(sc, args.scenario, _overrides(args), out, clock, args.speed, plants,
                    foxglove_port=args.foxglove,
                    progress=sys.stderr.isatty() and not args.quiet,
                    on_agent_exit=args.on_agent_exit, hosts=args.hosts)
    # what the launcher saw that the session could not hold (a failure after the stop)
    late = [{"agent": d.name, "t_s": None, "last_tick": None, "reason": f"at the end: {d.reason}"}
            for d in res.failed]
    summary = write_summary(res.session, out / "summary.json", extra_left=late)
    if args.report:
        from corral.report import write_report

        write_report(res.session, out, extra_left=late)
    if not args.quiet:
        agents = len(sc.followers) + len(sc.leaders)
        where = (f"{agents} agent processes" if all(len(v) == 1 for v in res.hosts.values())
                 else f"{agents} agents on {len(res.hosts)} "
                      f"host{'s' if len(res.hosts) > 1 else ''}")
        ticks = int(summary.get("ticks") or res.ticks)
        rate = ticks / res.run_s if res.run_s > 0 else float("nan")
        print(f"{sc.name}: {ticks} periods ({ticks * sc.dt_s:g} s simulated) over {where} "
              f"in {res.run_s:.2f} s of run: {rate:.0f} periods/s, "
              f"{rate * sc.dt_s:.1f}x real time (start-up {res.startup_s:.1f} s, "
              f"{res.wall_s:.1f} s in all); containment error {_err_text(summary)}; "
              f"{sum(summary.get('broadcasts', {}).values())} broadcasts")
        print(f"wrote {res.session}, {out / 'summary.json'}"
              + (f", {out / 'report.html'}" if args.report else "")
              + f", logs in {out / 'logs'} (hosts.txt: the agents of each host)")
        print(_verdict_text(summary))
    for d in res.failed:
        print(f"error: {d.name} failed: {d.reason} (log: {out / 'logs' / (d.name + '.log')})",
              file=sys.stderr)
    return 1 if res.failed else 0


def cmd_vehicle_sim(argv: list[str]) -> int:
    from sim_plant.vehicle_sim import main as vehicle_main

    return vehicle_main(argv)


def _parser() -> argparse.ArgumentParser:
    from corral.swarm import ON_AGENT_EXIT

    ap = argparse.ArgumentParser(prog="corral", description="Distributed containment control "
                                 "of a swarm (event-triggered observers, variable coupling, "
                                 "switching topology).")
    ap.add_argument("--version", action="version", version=f"corral {_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def scenario_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a scenario field by dotted path (repeatable)")

    p = sub.add_parser("check", help="validate a scenario and print gains, W and margins")
    scenario_args(p)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("sim", help="run the whole swarm in one process; write session.mcap")
    scenario_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--report", action="store_true", help="also write plots and report.html")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("report", help="plots and report.html from a session")
    p.add_argument("session", help="session.mcap, or a directory holding one")
    p.add_argument("--out", metavar="DIR", help="output directory (default: beside the session)")
    p.set_defaults(func=cmd_report)

    def runtime_args(p: argparse.ArgumentParser) -> None:
        from agent.bus import add_zenoh_arguments

        p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                       help="lockstep: periods released by the clock; realtime: wall clock")
        p.add_argument("--speed", type=float, metavar="X",
                       help="realtime: run X times faster than the wall clock; lockstep: "
                            "at most X times faster (default: as fast as possible)")
        add_zenoh_arguments(p)

    p = sub.add_parser("agent", help="run leaders and followers in one OS process (a host)")
    scenario_args(p)
    p.add_argument("--id", action="append", metavar="ID",
                   help="an agent's id in the scenario (repeatable: one process hosts them all)")
    p.add_argument("--ids", action="append", metavar="ID,ID,...",
                   help="agents' ids, comma-separated (with or instead of --id)")
    p.add_argument("--plant", action="append", metavar="[FOLLOWER=]URI",
                   help="plant backend of a hosted follower (default: the scenario's; "
                        "repeatable; FOLLOWER= may be left out when hosting one)")
    p.add_argument("--on-agent-exit", choices=("continue", "stop"), default="continue",
                   help="a hosted agent that fails (its core or plant): it leaves alone and "
                        "the others go on (continue, the default; exit status 1 at the end), "
                        "or this process stops at once (stop; exit status 2)")
    runtime_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("clock", help="drive a distributed swarm (lockstep or realtime)")
    scenario_args(p)
    p.add_argument("--expect", action="append", metavar="ID",
                   help="also wait for this participant's hello (e.g. recorder)")
    runtime_args(p)
    p.set_defaults(func=cmd_clock)

    p = sub.add_parser("record", help="record corral/<swarm>/** to an MCAP session")
    scenario_args(p)
    p.add_argument("--out", required=True, metavar="FILE", help="session.mcap to write")
    runtime_args(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("swarm", help="the agents over Zenoh on their hosts, with clock and recorder")
    scenario_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--report", action="store_true", help="also write plots and report.html")
    p.add_argument("--plant", action="append", metavar="ID=URI",
                   help="plant backend of one follower (repeatable); mavlink-sim: a "
                        "simulated vehicle for every follower not named")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="default: realtime if a follower flies a vehicle, else lockstep")
    p.add_argument("--speed", type=float, metavar="X", help="see corral agent --speed")
    p.add_argument("--hosts", default="auto", metavar="N|auto|per-agent",
                   help="where the agents run: N agent hosts (processes), auto (default: the "
                        "layout measured fastest here) or per-agent (one process per agent, "
                        "as deployed)")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="serve the swarm live to the Foxglove app on ws://127.0.0.1:PORT "
                        "(default 8765; 0: any free port)")
    p.add_argument("--on-agent-exit", choices=ON_AGENT_EXIT, default="continue",
                   help="an agent that exits during the run: the others go on without it "
                        "(continue, the default; exit status 1 at the end if it failed), "
                        "or every agent is stopped (stop)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_swarm)

    p = sub.add_parser("fleet", help="operator command to vehicle followers: land, hold, "
                       "kill, resume; or their status", description="Reaches the swarm of "
                       "the scenario's name that corral swarm runs on this machine; with Zenoh "
                       "flags, goes where they say.")
    p.add_argument("action", choices=("land", "hold", "kill", "resume", "status"))
    scenario_args(p)
    p.add_argument("--id", action="append", metavar="ID", help="follower (default: all)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="wait this long for every follower to acknowledge, or to be heard "
                        "(status) (default 5)")
    from agent.bus import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_fleet)

    from corral.router import add_parsers as router_parsers

    router_parsers(sub)  # corral router, corral certs
    from corral.cli_sessions import add_parsers as session_parsers

    session_parsers(sub)  # corral replay, recover, import-tlog, foxglove
    from corral.cli_sweep import add_parsers as sweep_parsers

    sweep_parsers(sub)  # corral sweep

    sub.add_parser("vehicle-sim", help="a SITL-style MAVLink multirotor simulator",
                   add_help=False)
    return ap


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("corral")
    except PackageNotFoundError:  # run from a source tree that was not installed
        return "unknown (not installed)"


#: what ``corral`` alone prints after the commands: the README's two commands
START_HERE = """\
Start here (in a clone of the repository):
  make demo   # set-up, then the paper's system as a 7-process swarm over Zenoh;
              # prints the verdict and writes out/demo/report.html
  make test   # same set-up, then the whole test suite
`corral COMMAND --help` says more about each command."""


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list[:1] == ["vehicle-sim"]:
        return cmd_vehicle_sim(args_list[1:])
    parser = _parser()
    if not args_list:
        parser.print_help()
        print()
        print(START_HERE)
        return 0
    try:
        args = parser.parse_args(args_list)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code or 0)
    try:
        result: int = args.func(args)
        return result
    except CorralError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
