"""The paper swarm in realtime across three hosts: a ground station (router, clock,
recorder) and two vehicles' companion computers (v1: L5 L6 F1 F2; v2: L7 F3 F4), each
host a network namespace joined to the ground station by its own veth pair, every
process a Zenoh client of the router (``deploy/zenoh/client.json5``,
``deploy/zenoh/router.json5``, endpoints by --listen/--connect).

As in ``test_swarm_realtime.py`` the graph is fixed (G1): with the scheduled switching
the paper's followers do not settle in the hull even in ``corral sim``, so there would
be no containment to reach. A probe (a Zenoh client too) records the age on arrival of
every beacon and leader state and every liveliness change it sees.

Numbers measured on the 2-core CI machine are in docs/deploy.md ("Measured").
"""

from __future__ import annotations

import itertools
import json
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from agent.wire import Telemetry
from corral.router import LEASE_MS
from corral.session import read_session
from corral.summary import summarize
from tests.conftest import PAPER, ROOT
from tests.integration.netns import (
    HELPER,
    PLACEMENT,
    ROUTER,
    Hosts,
    Procs,
    finish_swarm,
    left_at_ns,
    start_swarm,
    unavailable,
)

pytestmark = pytest.mark.slow

# the paper as printed: on the wall clock a pose a period old is unbounded for its plants,
# which have no speed limit, and the filter brakes (docs/safety.md)
FIXED = ["topology.switching=fixed", "safety.enabled=false"]
CLIENT = ROOT / "deploy" / "zenoh" / "client.json5"
ROUTER_CFG = ROOT / "deploy" / "zenoh" / "router.json5"
V2 = sorted(a for a, h in PLACEMENT.items() if h == "v2")
FOLLOWERS = ("F1", "F2", "F3", "F4")
MAX_SILENCE_S = 1.0  # scenarios/paper.toml [trigger] max_silence_s


@pytest.fixture(scope="module", autouse=True)
def _can_run() -> None:
    reason = unavailable(need_nft=True)
    if reason:
        pytest.skip(reason)


@dataclass
class Run:
    summary: dict[str, Any]
    probe: dict[str, Any]
    logs: dict[str, str]
    session: Path
    cut_ns: int = 0
    restored_ns: int = 0


@dataclass
class Swarm:
    """One realtime run of the paper scenario on the three hosts."""

    hosts: Hosts
    procs: Procs
    out: Path

    def start(self, probe_host: str) -> None:
        h = self.hosts
        listen = [a for v in h.hosts for a in ("--listen", f"tcp/{h.hub_address(v)}:7447")]
        self.procs.start("router", h.hub, [*ROUTER, "--config", str(ROUTER_CFG), *listen])
        self.procs.wait_line("router", "router: ready", 30)
        self.connect = {v: f"tcp/{h.hub_address(v)}:7447" for v in h.hosts}
        self.connect[h.hub] = self.connect[h.hosts[0]]
        self.procs.start("probe", probe_host, [*HELPER, "probe", "--config", str(CLIENT),
                                               "--connect", self.connect[probe_host],
                                               "--out", str(self.out / "probe.json")])
        self.procs.wait_line("probe", "probe: ready", 30)

    def run(self) -> None:
        config = {n: CLIENT for n in [*PLACEMENT, "clock", "recorder"]}
        start_swarm(self.procs, PAPER, FIXED, self.out / "session.mcap", config, self.connect)

    def finish(self) -> Run:
        codes = finish_swarm(self.procs, 120)
        assert all(c == 0 for c in codes.values()), codes  # no process died
        # the probe stops at the clock's stop, unless a link loss took that from it
        probe = self.procs.procs["probe"].popen
        if probe.poll() is None:
            probe.send_signal(signal.SIGINT)
        self.procs.wait_exit(["probe"], 20)
        session = self.out / "session.mcap"
        return Run(summarize(session), json.loads((self.out / "probe.json").read_text()),
                   {n: p.text() for n, p in self.procs.procs.items()}, session)


@pytest.fixture
def swarm(tmp_path: Path) -> Iterator[Swarm]:
    with Hosts("gs", ("v1", "v2")) as hosts, Procs(hosts, tmp_path / "logs") as procs:
        yield Swarm(hosts, procs, tmp_path)


def _assert_contained(s: dict[str, Any], max_error: float) -> None:
    assert s["clock"] == "realtime"
    for fid in FOLLOWERS:
        assert s["hull_distance_eta"][fid]["final"] < 1e-3, (fid, s["hull_distance_eta"])
        assert s["hull_distance_x"][fid]["final"] < 0.1, (fid, s["hull_distance_x"])
    assert s["containment_error_final"] < max_error, s["containment_error_final"]


def _telemetry(session: Path, fid: str) -> list[Telemetry]:
    return [r for _t, kind, _s, r in read_session(session).messages
            if kind == "telemetry" and isinstance(r, Telemetry) and r.agent_id == fid]


def _report(name: str, run: Run) -> None:
    ages = {a: b["age_ms"] for a, b in run.probe["beacons"].items()}
    print(f"\n{name}: containment_error_final {run.summary['containment_error_final']:.4g}; "
          f"ticks {run.summary['ticks']}; deadline misses {run.summary['deadline_misses']}; "
          f"beacon age at the probe (ms) {json.dumps(ages)}; leader age (ms) "
          f"{json.dumps(run.probe.get('leaders', {}))}")


def test_three_hosts_reach_containment(swarm: Swarm) -> None:
    swarm.start(probe_host="v2")
    swarm.run()
    run = swarm.finish()
    _report("lossless", run)
    _assert_contained(run.summary, 0.2)  # loopback realtime: the same bound
    assert run.summary["ticks"] >= 1400
    # a healthy link loses nothing but what a starved CPU makes the queues drop
    for fid in FOLLOWERS:
        lost, sent = _lost(run, fid), max(run.probe["beacons"][fid]["seqs"])
        print(f"{fid}: {lost} of {sent} beacons not heard on v2")
        assert lost <= 0.05 * sent, (fid, lost, sent)  # measured 0-0.8 %


def _lost(run: Run, sender: str) -> int:
    """How many of ``sender``'s beacons the probe never heard (gaps in the numbers)."""
    seqs = run.probe["beacons"][sender]["seqs"]
    return sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)


def _longest_silence_s(run: Run, sender: str) -> float:
    arrivals = [r for _s, r in run.probe["beacons"][sender]["arrivals"]]
    return max((b - a for a, b in itertools.pairwise(arrivals)), default=0) / 1e9


def test_twenty_percent_loss_on_one_host(swarm: Swarm) -> None:
    swarm.start(probe_host="v2")  # the probe listens from the lossy host
    swarm.run()
    # the loss starts with the run, once every agent is connected: at 20 % a Zenoh
    # handshake can outlast the client's 5 s connect timeout, after which a client exits
    # (docs/deploy.md) -- the start-up is not what this test is about
    swarm.procs.wait_line("probe", r"probe: F1 tick \d+ ", 60)
    swarm.hosts.loss("v2", 20)
    assert "numgen random mod 100 < 20" in swarm.hosts.ruleset("v2")
    run = swarm.finish()
    _report("20% loss on v2", run)
    # containment by hull distance; the error against W v grows with the delays (TCP
    # retransmissions of 0.2 s and more, held by the ZOH hold model; measured 0.18 to
    # 0.71 where lossless runs give 0.03-0.04)
    _assert_contained(run.summary, 1.5)
    for fid in FOLLOWERS:
        # TCP's throughput collapses at 20 % loss; the realtime streams for v2 are then
        # dropped (deploy/zenoh qos "realtime-streams") rather than blocking the router:
        # beacons are lost, and the sender's next event or heartbeat (max_silence_s)
        # repairs what its receivers hold. Silence is bounded by the heartbeat (two of
        # which may be dropped in a row), plus a lease should the link close meanwhile.
        silence = _longest_silence_s(run, fid)
        print(f"{fid}: {_lost(run, fid)} of {max(run.probe['beacons'][fid]['seqs'])} beacons "
              f"not heard on v2; longest silence {silence:.3f} s")
        # measured 0.7-5.6 s: TCP back-off can hold several heartbeats in a row; what
        # must hold is that every sender keeps being heard again, to the end of the run
        assert silence < 8.0, (fid, silence)
    last = {fid: run.probe["beacons"][fid]["arrivals"][-1][1] for fid in FOLLOWERS}
    for fid in FOLLOWERS:
        assert max(last.values()) - last[fid] < (LEASE_MS / 1000 + 2 * MAX_SILENCE_S) * 1e9, (
            f"{fid} not heard on v2 near the end of the run")


def test_cut_link_is_detected_and_rejoined(swarm: Swarm) -> None:
    swarm.start(probe_host="v1")
    swarm.run()
    swarm.procs.wait_line("probe", r"probe: F1 tick 500 ", 60)  # t = 5 s, contained
    cut_ns = time.time_ns()
    swarm.hosts.loss("v2", 100)
    try:
        # the cut lasts 3 s; waiting on v1's view of it (one of v2's agents gone) is the
        # synchronisation: v1's router reports the first of v2's links to expire
        swarm.procs.wait_line("F1", rf"({'|'.join(V2)}) left \(liveliness\)",
                              3.0 * LEASE_MS / 1000)
        while time.time_ns() < cut_ns + 3_000_000_000:
            time.sleep(0.02)  # the cut's length is the test input, not a synchronisation
    finally:
        swarm.hosts.loss("v2", 0)
    restored_ns = time.time_ns()
    run = swarm.finish()
    _report("3 s cut of v2", run)
    # detected through liveliness, within the lease (1.5-2 s) + slack. On v2 every
    # client's own lease expires: each agent sees all the others go. On v1 the router
    # reports the first of v2's links to expire; it may report the others only once
    # they are back, while it waits on their full queues to tell them of the first
    # (docs/deploy.md, "Congestion"): every one is seen gone before it is seen back.
    def detected(log: str, who: str) -> float | None:
        during = [t for t in left_at_ns(log, who) if cut_ns <= t <= restored_ns]
        return (during[0] - cut_ns) / 1e9 if during else None

    on_v2 = {a: detected(run.logs["F3"], a) for a in ("F1", "F2", "L5", "clock")}
    on_v1 = {a: detected(run.logs["F1"], a) for a in V2}
    print(f"seen gone (s after the cut) on v2: {on_v2}; on v1: {on_v1}")
    assert all(d is not None and 1.0 <= d <= 3.0 for d in on_v2.values()), on_v2
    assert any(d is not None and 1.0 <= d <= 3.0 for d in on_v1.values()), on_v1
    for agent in V2:
        gone = [t for t in left_at_ns(run.logs["F1"], agent) if t >= cut_ns]
        back = [t for who, up, t in run.probe["alive"] if who == agent and up and t > cut_ns]
        assert gone and back and gone[0] <= back[0] + 50_000_000, (agent, gone, back)
    # rejoined: the probe (on v1) sees v2 alive again soon after the link is back; like
    # the leaves, v1's router may report only some of v2's tokens (docs/deploy.md), so
    # the proof for every agent is in what it does next (F4 heard again, F3 ran on)
    seen_back = {}
    for agent in V2:
        back = [t for who, up, t in run.probe["alive"] if who == agent and up and t > restored_ns]
        seen_back[agent] = (back[0] - restored_ns) / 1e9 if back else None
    print(f"seen back (s after the restore) on v1: {seen_back}")
    assert any(d is not None and d < 5.0 for d in seen_back.values()), seen_back
    # F1 (v1) hears F4 (v2) in G1: F4 drops out of its weights during the cut, and is
    # back once F4's next beacon (event or heartbeat) arrives
    f1 = _telemetry(run.session, "F1")
    f4_gone = [t for t in left_at_ns(run.logs["F1"], "F4") if cut_ns <= t <= restored_ns]
    if f4_gone:  # v1 may hear of F4's link only when it is back (see above)
        isolated = [t for t in f1 if f4_gone[0] + 100_000_000 < t.stamp_ns < restored_ns]
        assert all("F4" not in dict(t.weights) for t in isolated)
    assert "F4" in dict(f1[-1].weights)
    # F3 ran on through the cut and published again after it
    assert _telemetry(run.session, "F3")[-1].tick == 1499
    _assert_contained(run.summary, 0.5)
