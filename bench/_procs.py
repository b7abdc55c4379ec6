"""Measuring helpers of the bench modules: a process's CPU (:func:`cpu_s`), percentiles
(:func:`pct`), and the CPU and memory of a swarm's processes sampled from /proc while
it runs (:class:`ProcSampler`).

A swarm's children all carry its output directory on their command line (the Zenoh
configuration path), which is how :class:`ProcSampler` finds them. Every 0.2 s it reads
each one's utime + stime and resident set size; the last reading of a process that
exits between two samples is what it is charged with (at most 0.2 s of CPU unseen).
"""

from __future__ import annotations

import os
import re
import statistics
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds process ``pid`` (all its threads) has used so far."""
    return _stat_cpu_s((Path("/proc") / str(pid) / "stat").read_text())


def _stat_cpu_s(stat: str) -> float:
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * _TICK_S


def pct(sorted_xs: Sequence[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ascending ``sorted_xs``, by rank; NaN if empty."""
    return sorted_xs[int(q * (len(sorted_xs) - 1))] if sorted_xs else float("nan")


@dataclass
class _Proc:
    role: str
    agents: int = 0  # hosted (an agent process)
    cpu_s: float = 0.0
    rss_max: int = 0


@dataclass
class ProcSampler:
    """Sample the processes whose command line contains ``marker`` until closed."""

    marker: str
    period_s: float = 0.2
    procs: dict[int, _Proc] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="proc-sampler", daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.period_s)

    def sample(self) -> None:
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                if self.marker not in cmd:
                    continue
                cpu = _stat_cpu_s((entry / "stat").read_text())
                rss = int((entry / "statm").read_text().split()[1]) * _PAGE
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
            p = self.procs.setdefault(int(entry.name), _Proc(_role(cmd), _agents(cmd)))
            p.cpu_s = cpu
            p.rss_max = max(p.rss_max, rss)

    def summary(self, run_s: float, startup_cpu_s: float = 0.0) -> dict[str, Any]:
        """Of the agent processes (hosts): CPU while running (% of one core over
        ``run_s``, ``startup_cpu_s`` of each taken off) and peak RSS, median and max, and
        per hosted agent (a host's figure over its agents); the clock's, the recorder's
        and the launcher's (with the embedded hub) CPU apart; the CPU of all of them."""
        hosts = [p for p in self.procs.values() if p.role == "agent"]
        other = {p.role: p for p in self.procs.values() if p.role != "agent"}
        out: dict[str, Any] = {}
        if hosts:
            cpu_s = [p.cpu_s for p in hosts]
            cpu = [100 * max(0.0, c - startup_cpu_s) / run_s for c in cpu_s]
            rss = [p.rss_max / 2**20 for p in hosts]
            per = [r / max(1, p.agents) for r, p in zip(rss, hosts, strict=True)]
            out |= {"host_cpu_s_median": statistics.median(cpu_s),
                    "host_cpu_pct_median": statistics.median(cpu), "host_cpu_pct_max": max(cpu),
                    "host_rss_mib_median": statistics.median(rss), "host_rss_mib_max": max(rss),
                    "rss_mib_per_agent": statistics.median(per),
                    "cpu_pct_per_agent": statistics.median(
                        c / max(1, p.agents) for c, p in zip(cpu, hosts, strict=True))}
        for role in ("clock", "recorder", "launcher"):
            if role in other:
                out[f"{role}_cpu_s"] = other[role].cpu_s
        out["cpu_s_total"] = sum(p.cpu_s for p in self.procs.values())
        return out


def _role(cmd: str) -> str:
    for role, word in (("agent", "agent"), ("clock", "clock"), ("recorder", "record"),
                       ("launcher", "swarm")):
        if re.search(rf"corral {word}\b", cmd):
            return role
    return "other"


def _agents(cmd: str) -> int:
    """How many agents a ``corral agent`` command line hosts (``--id``, ``--ids=A,B``)."""
    ids = re.findall(r"--ids[= ](\S+)", cmd)
    return len(re.findall(r"--id (\S+)", cmd)) + sum(len(i.split(",")) for i in ids)
