"""Encode and validated decode of every wire record kind: ``agent.wire`` (msgspec)
against the codec it replaced, measured in the same run.

Run: ``.venv/bin/python -m bench.bench_codec [--baseline REV] [--number N]``. The
baseline is ``agent/wire.py`` at git revision ``REV`` (default df04115, the last with the
standard library's ``json`` and hand-written validation), read with ``git show`` and
loaded beside the current module (it imports only ``agent.errors`` and ``agent.vehicle``).
Each codec decodes one sample payload per kind into its own record, then the median over
7 repeats of ``N`` calls times one ``encode`` of that record and one validated
``decode`` of its bytes (with the scenario's :class:`~agent.wire.Dims` where a receiver
passes them). A check at start-up asserts that both codecs read the same JSON from each
other's bytes and give back exactly the record they encoded, and that they accept and
reject the same payloads (each sample with a field missing or given a wrong value). ``json.loads`` is the
standard library's parsing alone, for scale.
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


def per_op_us(fn: Callable[[], object], number: int, repeat: int = 7) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="df04115", metavar="REV")
    ap.add_argument("--number", type=int, default=5_000, metavar="N")
    args = ap.parse_args(argv)
    codecs = {"msgspec": wire, "stdlib": baseline(args.baseline)}
    compared = same_verdicts(codecs)
    rows = []
    for kind, (obj, dims) in samples().items():
        src = json.dumps({**obj, "schema": 1}).encode()
        cells: dict[str, tuple[int, float, float]] = {}
        payloads = {}
        for name, mod in codecs.items():
            d = mod.Dims(**dims) if dims else None
            rec = mod.decode(kind, src, d)
            payload = mod.encode(rec)
            assert mod.decode(kind, payload, d) == rec, f"{name}: {kind} changed"
            payloads[name] = payload
            enc = per_op_us(lambda mod=mod, rec=rec: mod.encode(rec), args.number)
            dec = per_op_us(lambda mod=mod, k=kind, p=payload, d=d: mod.decode(k, p, d), args.number)
            cells[name] = (len(payload), enc, dec)
        assert json.loads(payloads["msgspec"]) == json.loads(payloads["stdlib"]), kind
        for name, mod in codecs.items():  # each reads the other's bytes as its own
            other = payloads["stdlib" if name == "msgspec" else "msgspec"]
            assert mod.encode(mod.decode(kind, other)) == payloads[name], f"{name}: {kind}"
        loads = per_op_us(lambda p=payloads["stdlib"]: json.loads(p), args.number)
        rows.append((kind, cells, loads))

    print(f"Python {sys.version.split()[0]}, msgspec {msgspec.__version__}; baseline: "
          f"agent/wire.py at {args.baseline}; median of 7 x {args.number} calls, µs; the "
          f"same verdict on {compared} altered payloads")
    print("| kind | bytes (msgspec / stdlib) | encode: msgspec / stdlib | validated decode: "
          "msgspec / stdlib | round trip speed-up | json.loads alone |")
    print("|---|---|---|---|---|---|")
    for kind, c, loads in rows:
        (nb, ne, nd), (ob, oe, od) = c["msgspec"], c["stdlib"]
        print(f"| {kind} | {nb} / {ob} | {ne:.2f} / {oe:.2f} | {nd:.2f} / {od:.2f} | "
              f"{(oe + od) / (ne + nd):.1f}× | {loads:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
