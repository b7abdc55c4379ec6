"""Encode and validated decode of every wire record kind: ``agent.wire`` (msgspec)
against the codec it replaced, measured in the same run.

Run: ``.venv/bin/python -m bench.bench_codec [--baseline REV] [--number N] [--repeat R]``.
The baseline is ``agent/wire.py`` at git revision ``REV`` (default df04115, the last with
the standard library's ``json`` and hand-written validation), read with ``git show`` and
loaded beside the current module (it imports only ``agent.errors`` and ``agent.vehicle``).
Each codec decodes one sample payload per kind into its own record; then ``R`` repeats of
``N`` calls, the codecs taking turns, time one ``encode`` of that record and one
validated ``decode`` of its bytes (with the scenario's :class:`~agent.wire.Dims` where a
receiver passes them). ``json.loads`` is the standard library's parsing alone, for scale.
Checked first: both codecs read the same JSON from each other's bytes and give back
exactly the record they encoded, and they accept and reject the same payloads (each
sample with a field missing or given a wrong value).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import statistics
import subprocess
import sys
import tempfile
import timeit
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any, Final

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402

from agent import wire  # noqa: E402


def samples() -> dict[str, tuple[dict[str, Any], Any]]:
    """kind -> (a typical record as a JSON object, the Dims field names a receiver checks)."""
    rng = random.Random(7)

    def vec(n: int) -> list[float]:
        return [rng.uniform(-10, 10) for _ in range(n)]

    t, s = {"tick": 1250, "stamp_ns": 12_500_000_000}, {"stamp_ns": 12_500_000_000}
    return {
        "beacon": ({"agent_id": "F3", "seq": 1234, **t, "eta": vec(4), "position": vec(3),
                    "reason": "event"}, {"eta": 4, "position": 3}),
        "leader": ({"agent_id": "L1", "seq": 1251, **t, "v": vec(4), "position": vec(3)},
                   {"eta": 4, "position": 3}),
        "telemetry": ({"agent_id": "F3", **t, "x": vec(6), "u": vec(3), "eta": vec(4),
                       "graph": "G2", "weights": {"F1": 1.5, "F2": 0.75, "L1": 2.0},
                       "deadline_misses": 2}, {"x": 6, "u": 3, "eta": 4}),
        "topology": ({**t, "graph": "G2"}, None),
        "clock": ({**t, "phase": "update", "seqs": {"F1": 12, "F2": 9, "F3": 14, "F4": 8}},
                  None),
        "ack": ({"agent_id": "F3", "tick": 1250, "seq": 14, "phase": "trigger", **s,
                 "deadline_misses": 0}, None),
        "presence": ({"agent_id": "F3", "alive": True, **s}, None),
        "vehicle": ({"agent_id": "F3", **s, "sysid": 3, "autopilot": "ardupilot",
                     "uid": "0012ab34cd56ef78", "lifecycle": "engaged", "mode": "GUIDED",
                     "armed": True, "position_ned_m": vec(3), "velocity_ned_m_s": vec(3),
                     "attitude_rad": vec(3), "battery_v": 15.2, "battery_pct": 81,
                     "link_quality": 0.998, "telemetry_age_s": 0.012}, None),
        "lifecycle": ({"agent_id": "F3", **s, "state": "engaged", "previous": "airborne",
                       "reason": "at 5.0 m"}, None),
        "event": ({"agent_id": "F3", **s, "event": "statustext",
                   "detail": "EKF3 IMU0 is using GPS"}, None),
        "cmd": ({"agent_id": "F3", **s, "action": "land", "source": "operator"}, None),
    }


def baseline(rev: str) -> ModuleType:
    """``agent/wire.py`` at ``rev``, loaded as module ``wire_baseline``."""
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:agent/wire.py"],
                          check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "wire_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("wire_baseline", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["wire_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod


#: a wrong value of every JSON type and of the bounds the records declare
_PROBES: Final = (None, True, 0, -1, 1.5, 2**63, "", "F1\n", "a" * 201, [], ["a"], [1.0] * 3,
                  {}, {"F1": -1.0}, {"1F": 1}, "update", 256, 101, -2)


def same_verdicts(codecs: dict[str, ModuleType]) -> int:
    """Each codec accepts exactly the payloads the other does: each sample with a field
    missing or set to each probe value. Returns the number of payloads compared."""
    n = 0
    for kind, (obj, dims) in samples().items():
        base = {**obj, "schema": 1}
        for field in base:
            variants = [{k: v for k, v in base.items() if k != field}]
            variants += [{**base, field: v} for v in _PROBES]
            for v in variants:
                payload, verdicts = json.dumps(v).encode(), []
                for mod in codecs.values():
                    try:
                        mod.decode(kind, payload, mod.Dims(**dims) if dims else None)
                        verdicts.append(True)
                    except mod.WireError:
                        verdicts.append(False)
                assert len(set(verdicts)) == 1, f"{kind}: {payload!r}: {verdicts}"
                n += 1
    return n


def interleaved_us(fns: dict[str, Callable[[], object]], number: int,
                   repeat: int) -> dict[str, list[float]]:
    """µs per call of each function, ``repeat`` times, the functions taking turns in each
    repeat so that a busy machine slows them alike."""
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            out[name].append(timeit.timeit(fn, number=number) / number * 1e6)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="df04115", metavar="REV")
    ap.add_argument("--number", type=int, default=2_000, metavar="N")
    ap.add_argument("--repeat", type=int, default=15, metavar="R")
    args = ap.parse_args(argv)
    codecs = {"msgspec": wire, "stdlib": baseline(args.baseline)}
    compared = same_verdicts(codecs)
    rows = []
    for kind, (obj, dims) in samples().items():
        src = json.dumps({**obj, "schema": 1}).encode()
        fns: dict[str, Callable[[], object]] = {}
        payloads = {}
        for name, mod in codecs.items():
            d = mod.Dims(**dims) if dims else None
            rec = mod.decode(kind, src, d)
            payload = mod.encode(rec)
            assert mod.decode(kind, payload, d) == rec, f"{name}: {kind} changed"
            payloads[name] = payload
            fns[f"{name} encode"] = lambda mod=mod, rec=rec: mod.encode(rec)
            fns[f"{name} decode"] = lambda mod=mod, k=kind, p=payload, d=d: mod.decode(k, p, d)
        fns["json.loads"] = lambda p=payloads["stdlib"]: json.loads(p)
        assert json.loads(payloads["msgspec"]) == json.loads(payloads["stdlib"]), kind
        for name, mod in codecs.items():  # each reads the other's bytes as its own
            other = payloads["stdlib" if name == "msgspec" else "msgspec"]
            assert mod.encode(mod.decode(kind, other)) == payloads[name], f"{name}: {kind}"
        times = interleaved_us(fns, args.number, args.repeat)
        rows.append((kind, {n: len(p) for n, p in payloads.items()}, times))

    print(f"Python {sys.version.split()[0]}, msgspec {msgspec.__version__}; baseline: "
          f"agent/wire.py at {args.baseline}; µs per call, median (and best) of "
          f"{args.repeat} x {args.number} calls, the codecs taking turns; the same verdict "
          f"on {compared} altered payloads")
    print("| kind | bytes | encode: msgspec / stdlib | validated decode: msgspec / stdlib | "
          "round trip: msgspec / stdlib | speed-up | json.loads alone |")
    print("|---|---|---|---|---|---|---|")
    for kind, size, t in rows:
        med = {n: statistics.median(v) for n, v in t.items()}
        trip = {c: [e + d for e, d in zip(t[f"{c} encode"], t[f"{c} decode"], strict=True)]
                for c in codecs}
        new, old = statistics.median(trip["msgspec"]), statistics.median(trip["stdlib"])
        print(f"| {kind} | {size['msgspec']} | {med['msgspec encode']:.2f} / "
              f"{med['stdlib encode']:.2f} | {med['msgspec decode']:.2f} / "
              f"{med['stdlib decode']:.2f} | {new:.2f} ({min(trip['msgspec']):.2f}) / "
              f"{old:.2f} ({min(trip['stdlib']):.2f}) | {old / new:.1f}× | "
              f"{med['json.loads']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
