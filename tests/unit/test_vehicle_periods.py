"""A vehicle follower's periods lock onto its vehicle's positions (agent.realtime)."""

from __future__ import annotations

import random

from agent.realtime import VehiclePeriods

PERIOD = 20_000_000  # 50 Hz


class Vehicle:
    """Positions arriving every period at ``phase`` ns after each due time, with jitter,
    on a simulated clock ``now``: ``await_fresh`` gives the newest unused one that came
    at or after ``after_ns``, or the next one if it comes before the timeout (the clock
    moves to it)."""

    def __init__(self, phase: int, jitter: int, n: int, seed: int = 3) -> None:
        rng = random.Random(seed)
        self.arrivals = [k * PERIOD + phase + rng.randint(-jitter, jitter) for k in range(n)]
        self.used = -1
        self.now = 0

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        unused = range(self.used + 1, len(self.arrivals))
        came = [i for i in unused if after_ns <= self.arrivals[i] <= self.now]
        if came:
            self.used = came[-1]
            return self.arrivals[self.used]
        until = self.now + round(timeout_s * 1e9)
        nxt = [i for i in unused if self.arrivals[i] > self.now and after_ns <= self.arrivals[i]]
        if nxt and self.arrivals[nxt[0]] <= until:
            self.used, self.now = nxt[0], self.arrivals[nxt[0]]
            return self.now
        self.now = until
        return None


def fly(vehicle: Vehicle, periods: VehiclePeriods, n: int) -> list[tuple[int, bool]]:
    """Run n periods as the runtime does; per period, how old the position used was when
    the period ran (ns) and whether it was fresh."""
    out = []
    for k in range(n):
        due = k * PERIOD
        vehicle.now = max(vehicle.now, periods.opens(due))  # sleep until the window opens
        fresh = periods.wait(vehicle, due)  # type: ignore[arg-type]
        age = vehicle.now - vehicle.arrivals[vehicle.used] if vehicle.used >= 0 else 0
        out.append((age, fresh))
        vehicle.now += 500_000  # the period's work
    return out


def locked(phase: int, jitter: int) -> tuple[VehiclePeriods, list[tuple[int, bool]]]:
    vehicle = Vehicle(phase, jitter, 400)
    periods = VehiclePeriods(PERIOD, clock=lambda: vehicle.now)
    return periods, fly(vehicle, periods, 300)[100:]


def test_the_window_centres_on_where_positions_arrive() -> None:
    assert VehiclePeriods(PERIOD).opens(0) == -PERIOD // 2
    periods, tail = locked(phase=7_000_000, jitter=3_000_000)
    assert abs(periods.phase_ns - 7_000_000) < 1_500_000
    assert periods.deadline(0) == periods.phase_ns + PERIOD
    # every period runs on a fresh position, at most the jitter's worth of waiting old
    assert all(fresh for _age, fresh in tail)
    assert max(age for age, _ in tail) == 0  # the period ran when its position came


def test_positions_at_any_phase_are_locked_onto() -> None:
    """Whatever the phase -- half a period from due included, where the first window
    opens and closes and jitter puts two positions in one window and none in the next
    until the window moves -- after locking every period runs on a position that came in
    its window, the moment it came."""
    for phase in range(-PERIOD, 2 * PERIOD, PERIOD // 40):  # every phase, 0.5 ms apart
        for jitter in (0, 2_000_000, 6_000_000):
            _, tail = locked(phase=phase, jitter=jitter)
            assert all(fresh for _age, fresh in tail), (phase, jitter)
            assert max(age for age, _ in tail) == 0, (phase, jitter)


def test_no_position_leaves_the_phase_alone() -> None:
    class Silent:
        def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
            return None

    periods = VehiclePeriods(PERIOD)
    periods.phase_ns = 3_000_000
    assert not periods.wait(Silent(), 0)  # type: ignore[arg-type]
    assert periods.phase_ns == 3_000_000
