"""One simulated vehicle per follower, for ``corral swarm ... --plant mavlink-sim``.

``python -m bridge._mavlink_sims SCENARIO --port F1=5761 ... [--speedup X]`` runs a
:class:`sim_plant.vehicle_sim.Fleet` (the same simulator as ``corral vehicle-sim``), one
vehicle per follower named, each on its own TCP port on 127.0.0.1 with sysid = its rank
(1, 2, ...), and each placed after its follower: its home is the follower's ``x0`` position
in the swarm frame (``vehicle.origin`` + north/east; frame "local": the origin itself).
Each vehicle responds as its personality's real autopilot does (the fitted tracking model,
:mod:`sim_plant._tracking`); ``--tracking ideal`` gives instead the follower's own model
(a first-order lag with ``A[v, v] = -1/tau``). Prints one line per vehicle, then runs
until SIGINT or SIGTERM (exit 0); bad input: one line ``error: ...`` and exit 2.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from collections.abc import Sequence

from agent.errors import CorralError
from agent.scenario import FollowerSpec, load_scenario
from bridge._mavlink_control import EARTH_RADIUS_M
from sim_plant.multirotor import MultirotorParams
from sim_plant.vehicle_sim import Endpoint, Fleet, Geo, SimConfig

__all__ = ["main", "sim_config"]

HOME_ALT_M = 584.0  # CMAC, ArduPilot SITL's default home altitude


def sim_config(spec: FollowerSpec, sysid: int, port: int, speedup: float, ekf_delay_s: float,
               personality: str, tracking: str | None = None) -> SimConfig:
    """The simulator of one follower's vehicle (see the module docstring)."""
    vehicle = spec.vehicle
    if vehicle is None:
        raise CorralError(f"{spec.id}: mavlink-sim needs the scenario's [vehicle] table")
    state = list(vehicle.state)
    x0 = spec.x0.tolist()
    north = x0[state.index("north")] if "north" in state else 0.0
    east = x0[state.index("east")] if "east" in state else 0.0
    origin = vehicle.origin if vehicle.frame == "gps" and vehicle.origin else (-35.363261, 149.165230)
    if vehicle.frame == "local":
        north, east = 0.0, 0.0
    lat = origin[0] + math.degrees(north / EARTH_RADIUS_M)
    lon = origin[1] + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(origin[0]))))
    tau = 0.3
    if "v_north" in state:
        i = state.index("v_north")
        a = float(spec.A[i, i])
        if a < 0:
            tau = min(max(-1.0 / a, 0.05), 5.0)
    return SimConfig(sysid=sysid, listen=(Endpoint("tcp", "127.0.0.1", port),), speedup=speedup,
                     home=Geo(lat, lon, HOME_ALT_M), ekf_delay_s=ekf_delay_s,
                     personality=personality, model=MultirotorParams(tau_xy_s=tau),
                     tracking=tracking, push=())


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bridge._mavlink_sims")
    p.add_argument("scenario")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--port", action="append", default=[], metavar="ID=PORT", required=True)
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--ekf-delay", type=float, default=2.0)
    p.add_argument("--personality", choices=("arducopter", "px4"), default="arducopter")
    p.add_argument("--tracking", choices=("ideal", "arducopter", "px4-sih"),
                   help="default: the personality's fitted model")
    ns = p.parse_args(argv)
    try:
        sc = load_scenario(ns.scenario, ns.set)
        configs = []
        for item in ns.port:
            fid, _sep, port_text = item.partition("=")
            spec = next((f for f in sc.followers if f.id == fid), None)
            if spec is None or not port_text.isdigit():
                raise CorralError(f"--port {item!r}: expected FOLLOWER=PORT")
            sysid = sc.follower_ids.index(fid) + 1
            configs.append(sim_config(spec, sysid, int(port_text), ns.speedup, ns.ekf_delay,
                                      ns.personality, ns.tracking))
        stop = threading.Event()
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, lambda *_: stop.set())
        with Fleet(configs) as fleet:
            for item, sim in zip(ns.port, fleet.sims, strict=True):
                print(f"vehicle-sim: {item.partition('=')[0]} sysid {sim.sysid} listening on "
                      f"{sim.address}", flush=True)
            while not stop.wait(0.5):
                for sim in fleet.sims:
                    sim.snapshot()  # a crashed simulator loop surfaces here
    except CorralError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # SimConfigError, SimStateError: one line, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
