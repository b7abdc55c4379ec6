"""``corral import-tlog``: a MAVLink telemetry log into a Corral session.

A tlog (as MAVProxy, QGroundControl and Mission Planner write it, and pymavlink's
``mavfile.setup_logfile``) is a sequence of ``[8-byte big-endian UNIX time in µs]
[one MAVLink 1 or 2 frame]``. :func:`read_tlog` walks it frame by frame with
pymavlink's decoder, checking every CRC; garbage, a bad CRC or an implausible time
stamp makes it resynchronise one byte further, and a frame cut off at the end of the
file ends the walk. Everything it skipped is counted (:class:`TlogStats`).

:func:`import_tlog` turns each vehicle's positions into the session format: one
follower per MAVLink system id (``V<sysid>`` unless named), state
``x = [east, north, up, v_east, v_north, v_up]`` (m, m/s; ENU, so Foxglove's 3-D panel
shows it upright) from ``LOCAL_POSITION_NED`` where the vehicle sent it, else from
``GLOBAL_POSITION_INT`` about the first fix (flat earth). Samples are resampled to a
common period ``dt_s``: tick k holds each vehicle's newest sample at or before
``t0 + k dt`` if it is at most ``max_age_s`` old (else the vehicle has no record for
that tick). Records are :class:`~agent.wire.Telemetry` with ``u`` empty, ``eta`` equal
to ``x`` (a flight has no observer), graph ``flight``, no weights; stamps are the
tlog's wall-clock times, so the session's clock is ``realtime``. The Foxglove scene
channels are added (:func:`corral.foxglove.add_scene`).

pymavlink message objects never leave this module.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from agent.errors import SessionError
from agent.wire import Telemetry
from corral.foxglove import add_scene
from corral.session import SessionMeta, SessionWriter

__all__ = ["PositionSample", "TlogImport", "TlogStats", "import_tlog", "read_tlog"]

_V1, _V2 = 0xFE, 0xFD
#: tlog stamps outside [2000-01-01, 2100-01-01) are taken for garbage
_MIN_US: Final = 946_684_800 * 1_000_000
_MAX_US: Final = 4_102_444_800 * 1_000_000
_EARTH_R_M: Final = 6_378_137.0
_STATE: Final = ("x_east_m", "y_north_m", "z_up_m", "v_east_m_s", "v_north_m_s", "v_up_m_s")


@dataclass
class TlogStats:
    """What :func:`read_tlog` found: frames decoded, by type; bytes skipped as garbage;
    frames whose CRC (or layout) was bad; a frame cut off at the end."""

    size_bytes: int = 0
    frames: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    garbage_bytes: int = 0
    bad_frames: int = 0
    truncated_tail: bool = False

    def describe(self) -> str:
        return (f"{self.frames} frames decoded, {self.bad_frames} bad frames, "
                f"{self.garbage_bytes} bytes skipped"
                + ("; the last frame is cut off" if self.truncated_tail else ""))


@dataclass(frozen=True, slots=True)
class PositionSample:
    """One position report: tlog time (ns), MAVLink system id, and the ENU state
    (m, m/s) -- relative to the first fix when it came from ``GLOBAL_POSITION_INT``."""

    t_ns: int
    sysid: int
    source: str  # "local" (LOCAL_POSITION_NED) or "global" (GLOBAL_POSITION_INT)
    state: tuple[float, float, float, float, float, float]


def _frame_length(data: bytes, at: int) -> int | None:
    """Length of the MAVLink frame starting at ``at`` (None: not a frame start)."""
    if at + 2 > len(data):
        return None
    magic, n = data[at], data[at + 1]
    if magic == _V1:
        return 6 + n + 2
    if magic == _V2:
        if at + 3 > len(data):
            return None
        signed = data[at + 2] & 0x01
        return 10 + n + 2 + (13 if signed else 0)
    return None


def _frames(data: bytes, stats: TlogStats) -> Iterator[tuple[int, Any]]:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    decoder = mavlink2.MAVLink(None)
    decoder.robust_parsing = True
    pos, size = 0, len(data)
    while pos + 8 < size:
        (t_us,) = struct.unpack_from(">Q", data, pos)
        length = _frame_length(data, pos + 8) if _MIN_US <= t_us < _MAX_US else None
        if length is None:
            stats.garbage_bytes += 1
            pos += 1
            continue
        end = pos + 8 + length
        if end > size:
            stats.truncated_tail = True
            stats.garbage_bytes += size - pos
            return
        try:
            msg = decoder.decode(bytearray(data[pos + 8:end]))
        except Exception:  # pymavlink raises MAVError and struct/index errors alike
            stats.bad_frames += 1
            stats.garbage_bytes += 1
            pos += 1
            continue
        stats.frames += 1
        kind = msg.get_type()
        stats.by_type[kind] = stats.by_type.get(kind, 0) + 1
        yield t_us * 1000, msg
        pos = end


def read_tlog(path: str | os.PathLike[str]) -> tuple[list[PositionSample], TlogStats]:
    """The position samples of every vehicle in a tlog, in file order, and what was
    read. Raises :class:`SessionError` if the file cannot be read."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SessionError(f"{p}: cannot read: {exc.strerror or exc}") from None
    stats = TlogStats(size_bytes=len(data))
    samples: list[PositionSample] = []
    local_seen: set[int] = set()
    origin: dict[int, tuple[float, float, float]] = {}
    for t_ns, msg in _frames(data, stats):
        kind, sysid = msg.get_type(), int(msg.get_srcSystem())
        if kind == "LOCAL_POSITION_NED":
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(v) for v in values):
                continue
            local_seen.add(sysid)
            n, e, d, vn, ve, vd = (float(v) for v in values)
            samples.append(PositionSample(t_ns, sysid, "local", (e, n, -d, ve, vn, -vd)))
        elif kind == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
            lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1000.0
            if not (abs(lat) <= 90 and abs(lon) <= 180):
                continue
            lat0, lon0, alt0 = origin.setdefault(sysid, (lat, lon, alt))
            north = math.radians(lat - lat0) * _EARTH_R_M
            east = math.radians(lon - lon0) * _EARTH_R_M * math.cos(math.radians(lat0))
            samples.append(PositionSample(t_ns, sysid, "global", (
                east, north, alt - alt0, msg.vy / 100.0, msg.vx / 100.0, -msg.vz / 100.0)))
    # a vehicle that reports LOCAL_POSITION_NED is taken from it alone (one frame)
    samples = [s for s in samples if s.source == "local" or s.sysid not in local_seen]
    return samples, stats


@dataclass(frozen=True, slots=True)
class TlogImport:
    """What :func:`import_tlog` wrote."""

    output: Path
    stats: TlogStats
    vehicles: dict[str, int]  # follower id -> sysid
    samples: int
    ticks: int
    records: int
    duration_s: float

    def describe(self) -> str:
        names = ", ".join(f"{n} (sysid {s})" for n, s in self.vehicles.items())
        return (f"wrote {self.output}: {len(self.vehicles)} vehicles ({names}), {self.samples} "
                f"position samples into {self.records} records over {self.ticks} ticks "
                f"({self.duration_s:.1f} s); tlog: {self.stats.describe()}")


def import_tlog(
    path: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    dt_s: float = 0.1,
    max_age_s: float = 1.0,
    swarm: str = "flight",
    names: dict[int, str] | None = None,
) -> TlogImport:
    """Write the flight in the tlog at ``path`` as a session at ``output`` (see the module
    docstring). ``names``: sysid -> follower id. Raises :class:`SessionError` for a file
    with no MAVLink frame or no position message, or a bad ``dt_s``."""
    if not (dt_s > 0 and math.isfinite(dt_s)) or not (max_age_s >= 0):
        raise SessionError(f"import-tlog: expected dt_s > 0 and max_age_s >= 0, found "
                           f"{dt_s!r} and {max_age_s!r}")
    src, dst = Path(path), Path(output)
    samples, stats = read_tlog(src)
    if stats.frames == 0:
        raise SessionError(f"{src}: not a MAVLink telemetry log (no frame with a valid CRC "
                           f"in {stats.size_bytes} bytes)")
    if not samples:
        raise SessionError(f"{src}: no position messages (LOCAL_POSITION_NED or "
                           f"GLOBAL_POSITION_INT) among {stats.frames} frames")
    names = dict(names or {})
    sysids = sorted({s.sysid for s in samples})
    for sysid in names:
        if sysid not in sysids:
            raise SessionError(f"--name {sysid}=…: no vehicle with sysid {sysid} in {src} "
                               f"(found {', '.join(map(str, sysids))})")
    vehicles = {names.get(s, f"V{s}"): s for s in sysids}
    if len(vehicles) != len(sysids):
        raise SessionError("import-tlog: two vehicles were given the same name")
    fid_of = {s: n for n, s in vehicles.items()}
    samples.sort(key=lambda s: s.t_ns)  # stable: file order among equal stamps
    t0 = samples[0].t_ns
    period_ns = round(dt_s * 1e9)
    max_age_ns = round(max_age_s * 1e9)
    last_tick = (samples[-1].t_ns - t0) // period_ns
    meta = SessionMeta(
        swarm=swarm, clock="realtime",
        scenario={"name": f"tlog:{src.name}", "swarm": swarm, "source": "tlog",
                  "dt_s": dt_s, "frame": "ENU", "state": list(_STATE),
                  "vehicles": {n: {"sysid": s} for n, s in vehicles.items()}},
        followers=tuple(vehicles), leaders=(), position=(0, 1, 2), dt_s=dt_s)
    tmp = dst.with_name(dst.name + ".records.part")
    records = 0
    newest: dict[int, PositionSample] = {}
    i = 0
    with SessionWriter(tmp, metadata=meta) as writer:
        for k in range(last_tick + 1):
            t_k = t0 + k * period_ns
            while i < len(samples) and samples[i].t_ns <= t_k:
                newest[samples[i].sysid] = samples[i]
                i += 1
            for sysid in sysids:
                s = newest.get(sysid)
                if s is None or t_k - s.t_ns > max_age_ns:
                    continue
                rec = Telemetry(fid_of[sysid], k, t_k, s.state, (), s.state, "flight", {})
                writer.write_record(swarm, rec)
                records += 1
    try:
        add_scene(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return TlogImport(dst, stats, vehicles, len(samples), last_tick + 1, records,
                      (samples[-1].t_ns - t0) / 1e9)
