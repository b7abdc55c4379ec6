"""How tests/data/*.mcap were made, with the wire codec of df04115 (before msgspec).

Run once, at that commit: ``.venv/bin/python tests/data/make_sessions.py /tmp/wire-rec``
after recording ``/tmp/wire-rec/{sim,lock,quad}`` with

    corral sim scenarios/paper.toml --duration 0.3 --out /tmp/wire-rec/sim
    corral swarm scenarios/paper.toml --clock lockstep --duration 0.2 --out /tmp/wire-rec/lock
    corral swarm scenarios/quad-swarm.toml --plant mavlink-sim --duration 1 --out /tmp/wire-rec/quad

``sim`` and ``lock`` are copied as recorded. ``quad`` (124 KB, most of it vehicle
records from the vehicles' start-up) is rewritten message by message, bytes unchanged,
keeping every message but nine of each ten vehicle records. ``every-kind`` is written
with SessionWriter and holds each of the eleven record kinds, edge values included.
Kept in git as the record of how the files were made; it needs the old API to run.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from mcap.reader import make_reader

from agent.wire import (
    Ack,
    Beacon,
    ClockTick,
    Command,
    LeaderState,
    Lifecycle,
    Presence,
    Telemetry,
    TopologyEvent,
    VehicleEvent,
    VehicleState,
    encode,
)
from corral.session import SessionMeta, SessionWriter

HERE = Path(__file__).resolve().parent


def trim_quad(src: Path, dst: Path) -> None:
    with open(src, "rb") as f:
        reader = make_reader(f)
        meta = next(m for m in reader.iter_metadata() if m.name == "corral")
        smeta = SessionMeta.from_metadata(dict(meta.metadata), str(src))
        kinds = {"corral." + c.__name__: c.kind for c in (
            Ack, Beacon, ClockTick, Command, LeaderState, Lifecycle, Presence, Telemetry,
            TopologyEvent, VehicleEvent, VehicleState)}
        seen: dict[str, int] = {}
        with SessionWriter(dst, metadata=smeta, chunk_size=1 << 20) as out:
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                kind = kinds[schema.name]
                seen[channel.topic] = n = seen.get(channel.topic, -1) + 1
                if kind == "vehicle" and n % 10:
                    continue
                out.write(channel.topic, kind, msg.log_time, msg.data)


def every_kind(dst: Path) -> None:
    meta = SessionMeta(swarm="s1", clock="lockstep", scenario={"name": "every-kind"},
                       followers=("F1", "F2"), leaders=("L1",), position=(0, 1), dt_s=0.05)
    tiny, huge = 5e-324, 1.7976931348623157e308
    recs = [
        Presence("F1", True, 0),
        Ack("F1", 0, 0, "hello", stamp_ns=0, deadline_misses=0),
        ClockTick(0, 0, "trigger"),
        TopologyEvent(0, 0, "G-1"),
        Beacon("F1", 0, 0, 0, (0.5, -0.0, tiny, -huge), (1.0, 2.0), "initial"),
        LeaderState("L1", 0, 0, 0, (1 / 3, 1e-7, 1e16, -2.5), (0.0, 0.0)),
        Telemetry("F1", 0, 0, (0.1, 0.2, 0.3, 0.4), (-1.5, 2.25), (0.0, 1e-300, 3.0, 4.0),
                  "G-1", (("F2", 1.5), ("L1", 0.0)), deadline_misses=3),
        Telemetry("F2", 0, 0, (1.0,), (), (2.0,), "", ()),
        ClockTick(1, 50_000_000, "update", (("F1", 1), ("F2", 0))),
        ClockTick(2, 100_000_000, "start"),
        Ack("F2", 1, 7, "trigger", stamp_ns=50_000_000, deadline_misses=2**63 - 1),
        VehicleState("F1", 60_000_000, 1, "ardupilot", "00ab12cd", "engaged", "GUIDED", True,
                     (1.0, -2.0, -3.0), (0.1, 0.0, -0.2), (0.01, -0.02, 3.1),
                     battery_v=12.6, battery_pct=87, link_quality=0.95, telemetry_age_s=0.12),
        VehicleState("F2", 60_000_000, 255, "px4", "", "connecting", "", False,
                     (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        Lifecycle("F1", 61_000_000, "landing", "engaged", reason="operator: land"),
        Lifecycle("F2", 61_000_000, "armed", "ready"),
        VehicleEvent("F1", 62_000_000, "fence", "stopped at the geofence, 2.0 m inside"),
        VehicleEvent("F2", 62_000_000, "statustext", "EKF3 IMU0 is using GPS \u00e9\u00e8 \"q\" \\"),
        Command("F1", 63_000_000, "land"),
        Command("F2", 63_000_000, "kill", source="ops-2"),
        Command("F2", 63_000_001, "hold", source=""),
        Ack("F1", 2, 1, "done", stamp_ns=100_000_000),
        ClockTick(3, 150_000_000, "stop"),
        Presence("F1", False, 150_000_000),
    ]
    with SessionWriter(dst, metadata=meta, chunk_size=1 << 20) as out:
        for rec in recs:
            if isinstance(rec, Presence):  # recorded on the liveliness key, as corral record does
                out.write(f"corral/s1/alive/{rec.agent_id}", rec.kind, rec.stamp_ns, encode(rec))
            else:
                out.write_record("s1", rec)


def main(rec_dir: str) -> None:
    root = Path(rec_dir)
    shutil.copyfile(root / "sim" / "session.mcap", HERE / "paper-sim.mcap")
    shutil.copyfile(root / "lock" / "session.mcap", HERE / "paper-lockstep.mcap")
    trim_quad(root / "quad" / "session.mcap", HERE / "quad-realtime.mcap")
    every_kind(HERE / "every-kind.mcap")


if __name__ == "__main__":
    main(sys.argv[1])
