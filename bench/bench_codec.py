"""Encode + decode time of wire records with stdlib json, orjson and msgpack.

Run: ``.venv/bin/python bench/bench_codec.py`` (orjson and msgpack are measured only
where installed; they are not dependencies of Corral). Prints, per record and codec,
the median time of one encode and of one decode in microseconds, with and without
the validation that ``agent.wire`` does on every decode, and the payload size.

Every codec here round-trips floats exactly (shortest repr, or float64 bits for
msgpack); the check at start-up asserts it on the records measured.
"""

from __future__ import annotations

import json
import random
import statistics
import sys
import timeit
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.wire import Beacon, Dims, Record, Telemetry, decode, encode, to_obj


@dataclass(frozen=True)
class Codec:
    name: str
    dumps: Callable[[Any], bytes]
    loads: Callable[[bytes], Any]


def codecs() -> list[Codec]:
    # json.dumps with any non-default argument builds a new JSONEncoder on every call,
    # as agent.wire.encode does today; one encoder made once is the same output.
    encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
    found = [Codec("json (stdlib)",
                   lambda o: json.dumps(o, separators=(",", ":"), allow_nan=False).encode(),
                   json.loads),
             Codec("json, 1 encoder", lambda o: encoder.encode(o).encode(), json.loads)]
    try:
        import orjson
    except ImportError:
        print("orjson not installed: skipped", file=sys.stderr)
    else:
        found.append(Codec("orjson", orjson.dumps, orjson.loads))
    try:
        import msgpack  # type: ignore[import-untyped]
    except ImportError:
        print("msgpack not installed: skipped", file=sys.stderr)
    else:
        found.append(Codec("msgpack", lambda o: msgpack.packb(o, use_bin_type=True),
                           lambda b: msgpack.unpackb(b, raw=False)))
    return found


def sample_records() -> list[tuple[str, Record, Dims]]:
    rng = random.Random(7)

    def vec(n: int) -> tuple[float, ...]:
        return tuple(rng.uniform(-10, 10) for _ in range(n))

    beacon = Beacon("F3", 1234, 1250, 12_500_000_000, vec(4), vec(3), "event")
    telemetry = Telemetry("F3", 1250, 12_500_000_000, vec(6), vec(3), vec(4), "G2",
                          (("F1", 1.5), ("F2", 0.75), ("L1", 2.0)), deadline_misses=2)
    return [("Beacon", beacon, Dims(eta=4, position=3)),
            ("Telemetry", telemetry, Dims(x=6, u=3, eta=4))]


def per_op_us(fn: Callable[[], object], number: int, repeat: int = 7) -> float:
    runs = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(runs) / number * 1e6


def measure(label: str, rec: Record, dims: Dims, codec: Codec, number: int) -> tuple[Any, ...]:
    cls: Any = type(rec)
    payload = codec.dumps(to_obj(rec))
    assert cls.from_obj(codec.loads(payload), dims) == rec, f"{codec.name}: {label} changed"
    enc = per_op_us(lambda: codec.dumps(to_obj(rec)), number)
    loads = per_op_us(lambda: codec.loads(payload), number)
    dec = per_op_us(lambda: cls.from_obj(codec.loads(payload), dims), number)
    return (label, codec.name, len(payload), enc, loads, dec, enc + dec)


def measure_wire(label: str, rec: Record, dims: Dims, number: int) -> tuple[Any, ...]:
    payload = encode(rec)
    enc = per_op_us(lambda: encode(rec), number)
    dec = per_op_us(lambda: decode(rec.kind, payload, dims), number)
    return (label, "agent.wire", len(payload), enc, float("nan"), dec, enc + dec)


def main() -> int:
    number = 5_000
    rows = []
    for label, rec, dims in sample_records():
        rows += [measure(label, rec, dims, codec, number) for codec in codecs()]
        rows.append(measure_wire(label, rec, dims, number))

    header = ("record", "codec", "bytes", "encode µs", "loads µs", "decode+check µs",
              "round trip µs")
    widths = (10, 15, 6, 10, 9, 16, 14)
    print(f"Python {sys.version.split()[0]}, median of 7 x {number} runs per cell")
    print("  ".join(h.rjust(w) if i > 1 else h.ljust(w) for i, (h, w) in
                    enumerate(zip(header, widths, strict=True))))
    for row in rows:
        cells = [row[0].ljust(widths[0]), row[1].ljust(widths[1]), str(row[2]).rjust(widths[2])]
        cells += [("-" if v != v else f"{v:.2f}").rjust(w)
                  for v, w in zip(row[3:], widths[3:], strict=True)]
        print("  ".join(cells))
    print("encode = to_obj + dumps; loads = parsing only; decode+check = loads + from_obj "
          "validation (what a receiver pays)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
