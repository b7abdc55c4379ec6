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
            p = self.procs.setdefault(int(entry.name), _Proc(_role(cmd)))
            p.cpu_s = cpu
            p.rss_max = max(p.rss_max, rss)

    def summary(self, run_s: float, startup_cpu_s: float = 0.0) -> dict[str, Any]:
        """Per-agent CPU seconds, CPU while running (% of one core over ``run_s``, each
        agent's ``startup_cpu_s`` taken off) and peak RSS, median and max; the clock's and
        the recorder's CPU apart; the CPU of all of them."""
        agents = [p for p in self.procs.values() if p.role == "agent"]
        other = {p.role: p for p in self.procs.values() if p.role != "agent"}
        out: dict[str, Any] = {}
        if agents:
            cpu_s = [p.cpu_s for p in agents]
            cpu = [100 * max(0.0, c - startup_cpu_s) / run_s for c in cpu_s]
            rss = [p.rss_max / 2**20 for p in agents]
            out |= {"agent_cpu_s_median": statistics.median(cpu_s),
                    "agent_cpu_pct_median": statistics.median(cpu), "agent_cpu_pct_max": max(cpu),
                    "agent_rss_mib_median": statistics.median(rss), "agent_rss_mib_max": max(rss)}
        for role in ("clock", "recorder"):
            if role in other:
                out[f"{role}_cpu_s"] = other[role].cpu_s
        out["cpu_s_total"] = sum(p.cpu_s for p in self.procs.values())
        return out


def _role(cmd: str) -> str:
    if re.search(r"agent\.cli agent\b", cmd):
        return "agent"
    if re.search(r"agent\.cli clock\b", cmd):
        return "clock"
    if re.search(r"agent\.cli record\b", cmd):
        return "recorder"
    return "other"
