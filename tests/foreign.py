"""Malformed payloads of every kind a foreign session might publish on a swarm's keys."""

from __future__ import annotations

import json
import random
from collections.abc import Iterator

from agent.wire import Beacon, ClockTick, LeaderState, encode


def _valid(rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    b = Beacon("F1", rng.randrange(1, 9), 3, 30, tuple(rng.uniform(-5, 5) for _ in range(n)),
               tuple(rng.uniform(-5, 5) for _ in range(n)), "event")
    ls = LeaderState("L5", 4, 3, 30, tuple(rng.uniform(-5, 5) for _ in range(n)),
                     tuple(rng.uniform(-5, 5) for _ in range(n)))
    ck = ClockTick(3, 30, "update", {"F1": 2})
    return [("beacon/F1", encode(b)), ("leader/L5", encode(ls)), ("clock", encode(ck))]


def bad_payloads(count: int, n: int = 2, seed: int = 7) -> Iterator[tuple[str, bytes]]:
    """``count`` (key suffix, payload) pairs, none of which may be accepted: malformed
    JSON, truncations, wrong schema version, NaN/inf, wrong dimensions, wrong types,
    a key/agent_id mismatch, oversized payloads. Deterministic for a seed."""
    rng = random.Random(seed)
    for i in range(count):
        suffix, good = rng.choice(_valid(rng, n))
        obj = json.loads(good)
        kind = i % 9
        if kind == 0:
            yield suffix, bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        elif kind == 1:
            yield suffix, good[: rng.randrange(0, len(good) - 1)]
        elif kind == 2:
            obj["schema"] = rng.choice([0, 2, 99, "1", None])
            yield suffix, json.dumps(obj).encode()
        elif kind == 3:
            field = next((f for f in ("eta", "v", "position") if f in obj), None)
            if field is None:
                obj["tick"] = -1
                yield suffix, json.dumps(obj).encode()
                continue
            obj[field][0] = rng.choice(["NaN", "Infinity", "-Infinity"])
            yield suffix, json.dumps(obj).encode().replace(b'"NaN"', b"NaN").replace(
                b'"Infinity"', b"Infinity").replace(b'"-Infinity"', b"-Infinity")
        elif kind == 4:
            field = next((f for f in ("eta", "v", "position") if f in obj), None)
            if field is None:
                obj["phase"] = "sometimes"
            else:
                obj[field] = obj[field] + [1.0] if rng.random() < 0.5 else obj[field][:-1]
            yield suffix, json.dumps(obj).encode()
        elif kind == 5:
            k = rng.choice(sorted(obj))
            obj[k] = rng.choice(["not a thing!", None, True, [[]]])  # a wrong type for any field
            yield suffix, json.dumps(obj).encode()
        elif kind == 6:
            if "agent_id" in obj:
                obj["agent_id"] = "F9" if obj["agent_id"] != "F9" else "F8"
            else:
                obj["seqs"] = [["F1", 2]]
            yield suffix, json.dumps(obj).encode()
        elif kind == 7:
            yield suffix, b"{" + b" " * (70 * 1024) + b"}"
        else:
            yield suffix, rng.choice([b"", b"null", b"[]", b"1", b'"s"', b"{}", b"{\"schema\":1}"])
