"""Summary and report from synthetic sessions: 3 leaders rotating, 4 followers
converging exponentially to their containment targets, written with SessionWriter."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from agent import metrics
from agent.wire import (
    Beacon,
    LeaderState,
    Presence,
    Telemetry,
    TopologyEvent,
    VehicleEvent,
    encode,
    key,
)
from corral.report import write_report
from corral.session import SessionMeta, SessionWriter, read_session
from corral.summary import load_series, summarize, write_summary

DT = 0.01
FOLLOWERS = ("F1", "F2", "F3", "F4")
LEADERS = ("L1", "L2", "L3")
WEIGHTS: dict[str, dict[str, float]] = {
    "F1": {"L1": 1.0, "L2": 1.0},
    "F2": {"F1": 1.0, "L3": 2.0},
    "F3": {"F2": 1.0, "L1": 1.0},
    "F4": {"F3": 1.0, "F1": 0.5},
}
EVENT_TICKS = {"F1": (0, 3, 10, 30, 100), "F2": (0, 50), "F3": (0,), "F4": ()}


def _leaders(t: float) -> np.ndarray:
    """(3, 4): position (2) and velocity (2) of leaders on a circle of radius 2."""
    w = 0.5
    phase = w * t + np.array([0.0, 2.0, 4.0]) * math.pi / 3
    pos = 2.0 * np.stack([np.cos(phase), np.sin(phase)], axis=1)
    vel = 2.0 * w * np.stack([-np.sin(phase), np.cos(phase)], axis=1)
    return np.hstack([pos, vel])


def make_session(
    path: Path,
    ticks: int = 300,
    rate: float = 3.0,
    drift: float = 0.0,
    chunk_size: int = 64 * 1024,
    extra_x: int = 0,
    leave: tuple[str, int] | None = None,
) -> Path:
    """Followers at ``target + exp(-rate t) e0 + drift t``; eta converges twice as fast."""
    a, b = metrics.weight_matrices(WEIGHTS, FOLLOWERS, LEADERS)
    w = metrics.containment_target(a, b)
    e0 = np.array([[4.0, 0.0, 0, 0], [0.0, 5.0, 0, 0], [-4.0, -4.0, 0, 0], [6.0, 6.0, 0, 0]])
    meta = SessionMeta(
        swarm="demo", clock="sim", scenario={"name": "synthetic", "dt_s": DT},
        followers=FOLLOWERS, leaders=LEADERS, position=(0, 1), dt_s=DT,
    )
    seq = dict.fromkeys(FOLLOWERS, 0)
    with SessionWriter(path, metadata=meta, chunk_size=chunk_size) as out:
        for k in range(ticks):
            t = k * DT
            stamp = round(t * 1e9)
            graph = "g1" if k < ticks // 2 else "g2"
            if k in (0, ticks // 2):
                out.write_record("demo", TopologyEvent(tick=k, stamp_ns=stamp, graph=graph))
            v = _leaders(t)
            for j, name in enumerate(LEADERS):
                out.write_record("demo", LeaderState(
                    agent_id=name, seq=k, tick=k, stamp_ns=stamp,
                    v=tuple(v[j]), position=tuple(v[j, :2]),
                ))
            target = w @ v
            x = target + math.exp(-rate * t) * e0 + drift * t
            eta = target + math.exp(-2 * rate * t) * e0
            if leave is not None and k == leave[1] + 1:  # as corral swarm records a loss
                out.write(key("demo", "alive", leave[0]), "presence", stamp,
                          encode(Presence(leave[0], False, stamp)))
                out.write_record("demo", VehicleEvent(leave[0], stamp, "exit",
                                                      "exited with code 2: lost"))
            for i, name in enumerate(FOLLOWERS):
                if leave is not None and name == leave[0] and k > leave[1]:
                    continue
                out.write_record("demo", Telemetry(
                    agent_id=name, tick=k, stamp_ns=stamp, x=(*x[i], *[0.5] * extra_x), u=(0.1 * i, -0.1),
                    eta=tuple(eta[i]), graph=graph, weights=dict(WEIGHTS[name]),
                ))
                if k in EVENT_TICKS[name]:
                    out.write_record("demo", Beacon(
                        agent_id=name, seq=seq[name], tick=k, stamp_ns=stamp,
                        eta=tuple(eta[i]), position=tuple(eta[i, :2]),
                        reason="initial" if k == 0 else "event",
                    ))
                    seq[name] += 1
    return path


@pytest.fixture(scope="module")
def session_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_session(tmp_path_factory.mktemp("s") / "run.mcap")


def _strict_json(text: str) -> object:
    def reject(name: str) -> float:
        raise AssertionError(f"{name} in JSON")

    return json.loads(text, parse_constant=reject)


def test_series_aligns_ticks_and_shapes(session_path: Path) -> None:
    series = load_series(read_session(session_path))
    assert series.x.shape == (300, 4, 4) and series.v.shape == (300, 3, 4)
    assert series.u.shape == (300, 4, 2)
    assert np.allclose(series.t, np.arange(300) * DT)
    assert series.graphs[0] == "g1" and series.graphs[-1] == "g2"
    assert np.allclose(series.w.sum(axis=2), 1.0)
    assert series.n_incomplete_ticks == 0


def test_summary_of_converging_run(session_path: Path) -> None:
    s = summarize(session_path)
    assert s["scenario"] == "synthetic" and s["clock"] == "sim"
    assert s["ticks"] == 300 and s["duration_s"] == pytest.approx(3.0)
    assert s["containment_error_final"] == pytest.approx(math.exp(-3 * 2.99) * np.linalg.norm(
        [4, 5, 4, 4, 6, 6]), rel=1e-6)
    assert s["containment_error_final"] < 1e-2
    for f in FOLLOWERS:
        assert s["hull_distance_x"][f]["final"] == 0.0
        assert s["hull_distance_eta"][f]["max_last_third"] == 0.0
    assert 0.0 < s["settle_time_s"]["eta"] < s["settle_time_s"]["x"] < 3.0
    assert s["broadcasts"] == {f: len(EVENT_TICKS[f]) for f in FOLLOWERS}
    assert s["periodic_broadcasts_equivalent"] == 300
    assert s["broadcasts_per_follower_per_s"] == pytest.approx(8 / (4 * 3.0))
    assert s["min_inter_event_s"]["F1"] == pytest.approx(3 * DT)
    assert s["min_inter_event_s"]["F3"] is None
    assert s["graphs_used"] == ["g1", "g2"] and s["topology_switches"] == 2
    assert s["min_pairwise_distance"] > 0
    assert s["messages_read"] == 300 * 7 + 8 + 2 and s["truncated"] is False
    assert s["parameters"] == {"name": "synthetic", "dt_s": DT}


def test_state_larger_than_exosystem_compares_positions(tmp_path: Path) -> None:
    s = summarize(make_session(tmp_path / "big.mcap", ticks=50, extra_x=2))
    dt_end = 49 * DT
    assert s["containment_error_final"] == pytest.approx(
        math.exp(-3 * dt_end) * math.sqrt(145.0), rel=1e-6)


def test_iae_matches_rectangle_rule(session_path: Path) -> None:
    series = load_series(read_session(session_path))
    err = series.containment_errors("x")
    assert summarize(session_path)["iae"] == pytest.approx(err.sum() * DT)


def test_never_settling_run_has_null_settle_time(tmp_path: Path) -> None:
    s = summarize(make_session(tmp_path / "drift.mcap", ticks=100, rate=0.0, drift=1.0))
    assert s["settle_time_s"]["x"] is None
    assert s["hull_distance_x"]["F4"]["final"] > 0


def test_summary_json_has_no_nan(tmp_path: Path) -> None:
    path = make_session(tmp_path / "short.mcap", ticks=1)
    write_summary(path, tmp_path / "summary.json")
    s = _strict_json((tmp_path / "summary.json").read_text())
    assert isinstance(s, dict) and s["ticks"] == 1 and s["iae"] is not None


def test_summary_of_session_without_ticks(tmp_path: Path) -> None:
    path = make_session(tmp_path / "empty.mcap", ticks=0)
    write_summary(path, tmp_path / "summary.json")
    s = _strict_json((tmp_path / "summary.json").read_text())
    assert isinstance(s, dict)
    assert s["ticks"] == 0 and s["containment_error_final"] is None
    assert s["settle_time_s"] == {"x": None, "eta": None}


def test_summary_of_truncated_session(tmp_path: Path) -> None:
    path = make_session(tmp_path / "cut.mcap", ticks=300, chunk_size=4096)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    s = summarize(path)
    assert s["truncated"] is True and 0 < s["ticks"] < 300
    assert s["ticks_incomplete"] <= 1


def test_report_writes_html_and_figures(session_path: Path, tmp_path: Path) -> None:
    page = write_report(session_path, tmp_path / "report")
    text = page.read_text()
    images = re.findall(r'<img src="([^"]+)"', text)
    assert {"states.png", "observer_errors.png", "events.png", "hull_distance.png",
            "graphs.png", "plane.png"} <= set(images)
    for name in images:
        assert (page.parent / name).stat().st_size > 1000
    assert "containment_error_final" in text and "synthetic" in text


def test_report_of_session_without_ticks(tmp_path: Path) -> None:
    page = write_report(make_session(tmp_path / "empty.mcap", ticks=0), tmp_path / "r")
    assert "nothing to plot" in page.read_text()


def test_verdict_of_converging_run(session_path: Path) -> None:
    v = summarize(session_path)["verdict"]
    assert v["ok"] is True and v["contained"] is True and v["reasons"] == []
    assert v["line"].startswith("Contained: all 4 followers end inside the leaders' hull")
    assert v["tolerance"] == pytest.approx(0.01 * 2 * math.sqrt(3), rel=1e-6)  # circle r=2


def test_verdict_says_why_when_the_states_lag_the_observers(tmp_path: Path) -> None:
    s = summarize(make_session(tmp_path / "drift.mcap", drift=1.0))
    v = s["verdict"]
    assert v["ok"] is False and v["contained"] is False
    worst = max(FOLLOWERS, key=lambda f: s["hull_distance_x"][f]["final"])
    assert v["line"].startswith(f"Not contained: {worst} ends "
                                f"{s['hull_distance_x'][worst]['final']:.2g} outside the hull")
    assert "its observer is inside the hull but its state has not caught up" in v["line"]


def test_a_follower_that_left_is_listed_and_not_waited_for(tmp_path: Path) -> None:
    s = summarize(make_session(tmp_path / "left.mcap", leave=("F4", 149)))
    assert s["ticks"] == 300 and s["ticks_incomplete"] == 0  # the others' periods count
    assert s["left"] == [{"agent": "F4", "t_s": pytest.approx(1.5), "last_tick": 149,
                          "reason": "exited with code 2: lost"}]
    assert s["hull_distance_x"]["F4"]["max_last_third"] is None
    assert s["hull_distance_x"]["F1"]["final"] == 0.0
    assert s["containment_error_final"] is not None  # W of the three still there
    v = s["verdict"]
    assert v["ok"] is False and v["contained"] is True
    assert v["line"].startswith("Contained, but F4 left the run at 1.5 s: exited with code 2")
    assert "the 3 other followers end inside the leaders' hull" in v["line"]


@pytest.mark.parametrize("p", [4, 33, 200])
def test_min_pairwise_equals_every_pair(p: int) -> None:
    """The least pairwise distance, small swarms from every pair and large ones from each
    tick's nearest pair, is the least over every pair of every tick, gone followers (NaN)
    left out; a tick with one follower left has no pair."""
    from corral.summary import _min_pairwise, nearest_pair

    rng = np.random.default_rng(p)
    pos = rng.normal(size=(40, p, 2)) * 10.0
    pos[3, 1] = np.nan  # one follower gone at tick 3
    pos[7, 1:] = np.nan  # one follower left at tick 7
    pos[9, 2] = pos[9, 0] + [1e-6, 0.0]  # the closest pair, at tick 9

    class Positions:
        def positions(self, _which: str) -> np.ndarray:
            return pos

    ii, jj = np.triu_indices(p, k=1)
    every = np.linalg.norm(pos[:, ii] - pos[:, jj], axis=2)
    assert _min_pairwise(Positions()) == pytest.approx(every[np.isfinite(every)].min(), rel=1e-9)
    near = nearest_pair(Positions())  # the report's line: each tick's closest two
    some = np.isfinite(every).any(axis=1)
    np.testing.assert_allclose(near[some], np.nanmin(every[some], axis=1), rtol=1e-9)
    assert np.isnan(near[~some]).all()
    pos[:, 1:] = np.nan
    assert _min_pairwise(Positions()) is None
