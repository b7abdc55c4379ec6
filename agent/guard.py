"""The safety filter as a follower runs it: the scenario's ``[safety]`` table made into
:class:`~agent.safety.SafetyParams`, the follower's plant model as the filter's
one-period map, the others' ``pose/<id>`` records as its neighbours (docs/safety.md).

:func:`guard_setup` reads the scenario once; :class:`Guard` is one follower's (a core's),
:class:`HostGuard` an agent host's followers', :func:`swarm_poses` and
:func:`filter_swarm` the engine's whole-swarm call. Both give each
follower the same rows in the same order -- the others in the scenario's order, each with
the pose of the newest pose period, aged by whole periods -- so a lockstep swarm equals
``corral sim``. Pose periods are every ``round(1 / (rate_hz dt_s))`` periods from 0.

The model: first order (``u`` drives the velocity, or any plant given by its matrices,
whose position one period on is ``C A_d x + C B_d u``: drift ``C A_d x − p``, gain
``C B_d``), or second order when the scenario's ``[vehicle]`` says ``u`` is an
acceleration; a vehicle's input limits and geofence are rows of the same QP. A pose's
velocity is the model's, ``C (A x + B u)`` with the command last held.

Not thread-safe: one loop owns a :class:`Guard` (its core's).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.safety import Fence, Neighbours, SafetyParams, filter_batch, filter_command, gram_of
from agent.scenario import FollowerSpec, Scenario
from agent.topology import stamp_ns
from agent.wire import Pose, SafetyAction
from sim_plant.linear import zoh_discretise

__all__ = ["Guard", "GuardSetup", "HostGuard", "filter_swarm", "guard_setup", "swarm_poses"]

Arr = NDArray[np.float64]

#: the NED names of the position axes, per index of the vehicle's state map
_AXES = ("north", "east", "down")


@dataclass(frozen=True)
class GuardSetup:
    """What every follower's filter shares: ``params``, ``every`` (periods between poses),
    the others' ``speed_max_m_s`` and ``accel_max_m_s2``, and for second order the indices
    of ``x`` that are the position's velocity (``vel_idx``); ``command_gain`` (d, m) or
    None: a vehicle's velocity setpoints, tracked perfectly (``dt`` where input j is the
    velocity of position axis a), instead of the plant matrices' map."""

    params: SafetyParams
    every: int
    speed_max_m_s: float
    accel_max_m_s2: float
    vel_idx: tuple[int, ...] | None
    command_gain: Arr | None = None
    #: velocity setpoints: the indices of ``x`` that are the position's velocity and the
    #: vehicle's response time (``safety.response_s``): the filter keeps apart the points
    #: ``p + response_s · v`` (docs/safety.md, "Vehicles: the look-ahead")
    look_idx: tuple[int, ...] | None = None
    response_s: float = 0.0


def guard_setup(sc: Scenario) -> GuardSetup | None:
    """The filter's parameters for ``sc`` (None: ``safety.enabled`` is false)."""
    s = sc.safety
    if not s.enabled:
        return None
    every = max(1, round(1.0 / (s.rate_hz * sc.dt_s)))
    v = sc.vehicle
    order, lo, hi, vmax, fence, vel_idx = 1, None, None, None, None, None
    accel, command_gain, look_idx = math.inf, None, None
    if v is not None:
        axes = [v.state[i] for i in sc.position]
        acc = v.input_kind == "acceleration"
        limits = v.max_acceleration_m_s2 if acc else v.max_velocity_m_s
        lim = [limits[_AXES.index(c[2:])] for c in v.input]
        lo, hi = tuple(-x for x in lim), tuple(lim)
        accel = min(v.max_acceleration_m_s2[_AXES.index(a)] for a in axes if a in _AXES)
        if acc and all(f"v_{a}" in v.state for a in axes):
            order, vel_idx = 2, tuple(v.state.index(f"v_{a}") for a in axes)
            vmax = tuple(v.max_velocity_m_s[_AXES.index(a)] for a in axes)
        elif not acc:
            # a velocity setpoint: the autopilot's loop, not the model's lag, moves it;
            # braking is then the zero setpoint
            command_gain = np.array([[sc.dt_s if c == f"v_{a}" else 0.0 for c in v.input]
                                     for a in axes])
            if all(f"v_{a}" in v.state for a in axes):
                look_idx = tuple(v.state.index(f"v_{a}") for a in axes)
        g = v.geofence
        if g.shape == "box":
            bounds = {"north": g.north_m, "east": g.east_m}
            lo_m = tuple(bounds.get(a, (-math.inf, math.inf))[0] for a in axes)
            hi_m = tuple(bounds.get(a, (-math.inf, math.inf))[1] for a in axes)
            fence = Fence(lo_m, hi_m, margin_m=g.margin_m)
        elif g.shape == "cylinder" and axes[:2] == ["north", "east"]:
            fence = Fence((-math.inf,) * len(axes), (math.inf,) * len(axes),
                          center_m=g.center_m, radius_m=g.radius_m, margin_m=g.margin_m)
    params = SafetyParams(s.d_safe_m, s.radius_m, s.alpha, s.pose_timeout_s, sc.dt_s,
                          order=order, u_lo=lo, u_hi=hi, v_max_m_s=vmax, fence=fence)
    return GuardSetup(params, every, s.speed_max_m_s, accel, vel_idx, command_gain, look_idx,
                      s.response_s)


def _maps(sc: Scenario, f: FollowerSpec) -> tuple[Arr, Arr, Arr, Arr]:
    """``A_d``, ``B_d`` (zero-order hold, as the engine's plants) and ``C A``, ``C B``."""
    Ad, Bd = zoh_discretise(f.A, f.B, sc.dt_s)
    pos = list(sc.position)
    return Ad, Bd, np.asarray(f.A)[pos], np.asarray(f.B)[pos]


class Guard:
    """Follower ``fid``'s filter: the poses it heard, its own pose, its filtered command."""

    def __init__(self, sc: Scenario, setup: GuardSetup, fid: str, epoch_ns: int = 0) -> None:
        self.sc, self.setup, self.id, self.epoch_ns = sc, setup, fid, epoch_ns
        spec = next(f for f in sc.followers if f.id == fid)
        self.Ad, self.Bd, self.CA, self.CB = _maps(sc, spec)
        self.pos = np.array(sc.position, dtype=np.int64)
        self.gain = self.Bd[self.pos]  # (d, m); a vehicle's: see :meth:`fly_vehicle`
        self.reach = tuple(gram_of(self.gain[None])[0].ravel().tolist())
        self.others = [f for f in sc.follower_ids if f != fid]  # the scenario's order
        self.poses: dict[str, Pose] = {}
        self.u_held: Arr = np.zeros(spec.B.shape[1])
        #: a vehicle on the wall clock: poses are stamped when measured, and aged by the
        #: wall clock at this speed (a late follower's pose of an old period may be fresh);
        #: None: by whole periods (engine, lockstep, model plants)
        self.wall_speed: float | None = None
        self.setpoints = False  # a vehicle's velocity setpoints (fly_vehicle)
        #: velocity setpoints: how far ahead (s) positions are taken, ``p + look_s · v``
        self.look_s = 0.0
        #: a vehicle: when its newest state was measured (wall ns; None: when read)
        self.measured_ns: int | None = None

    def fly_vehicle(self, speed: float) -> None:
        """This follower's plant is a vehicle on the wall clock (at ``speed``): its poses
        are stamped when measured and aged by the wall clock, and it is filtered as the
        scenario's ``[vehicle]`` commands it (:meth:`use_setpoints`, as every follower on
        the wall clock). In ``corral sim`` and lockstep a follower keeps its plant's exact
        one-period map."""
        self.wall_speed = speed
        self.use_setpoints()

    def use_setpoints(self) -> None:
        """If ``u`` is velocity setpoints (the ``[vehicle]`` table), filter it as such:
        the autopilot's loop, not the model's lag, moves the vehicle, and its brake is
        the zero setpoint."""
        if self.setup.command_gain is not None:
            self.setpoints = True
            self.gain = self.setup.command_gain
            self.reach = tuple(gram_of(self.gain[None])[0].ravel().tolist())
            if self.setup.look_idx is not None:
                self.look_s = self.setup.response_s

    def measured(self, wall_ns: int | None) -> None:
        """A vehicle's state, read now, is its telemetry that arrived at ``wall_ns`` (None:
        not known): its poses are stamped then, and its own position is taken ahead by its
        age as well (late telemetry on a loaded machine: docs/safety.md)."""
        self.measured_ns = wall_ns

    def _own_age_s(self) -> float:
        """How old (scenario s) the vehicle's state is: 0 unless :meth:`measured` said."""
        if self.measured_ns is None or self.wall_speed is None:
            return 0.0
        return max(0, time.time_ns() - self.measured_ns) * self.wall_speed / 1e9

    def pose(self, k: int, x: Arr) -> Pose | None:
        """Period ``k``'s pose record (at ``t_k``, before the period's command; on the wall
        clock, stamped now), if ``k`` is a pose period."""
        if k % self.setup.every:
            return None
        x = np.asarray(x, dtype=np.float64)
        stamp = (self.epoch_ns + stamp_ns(k, self.sc.dt_s) if self.wall_speed is None
                 else self.measured_ns if self.measured_ns is not None else time.time_ns())
        vel = (np.einsum("pdn,pn->pd", self.CA[None], x[None])  # the engine's, batch of one
               + np.einsum("pdm,pm->pd", self.CB[None], self.u_held[None]))[0]
        return Pose(self.id, k, stamp, tuple(x[self.pos].tolist()),
                    tuple(vel.tolist()), self.reach, tuple(self._drift(x).tolist()))

    def _drift(self, x: Arr) -> Arr:
        """``C A_d x − p``: the engine's einsum, batch of one (the same bits)."""
        out: Arr = np.einsum("pij,pj->pi", self.Ad[None], x[None])[0, self.pos] - x[self.pos]
        return out

    def hear(self, p: Pose) -> None:
        """A neighbour's pose (the newest by tick is kept)."""
        old = self.poses.get(p.agent_id)
        if p.agent_id != self.id and (old is None or p.tick >= old.tick):
            self.poses[p.agent_id] = p

    def forget(self, agent_id: str) -> None:
        """A neighbour that left (landed, shut down) is no obstacle."""
        self.poses.pop(agent_id, None)

    def neighbours(self, k: int, ahead: Arr | None = None) -> Neighbours:
        """The others' poses held at period ``k``, aged by whole periods. ``ahead`` (d,):
        this follower's look-ahead ``look · v`` (velocity setpoints): each neighbour is
        then two rows, where it will be (``p_j + look_s v_j``, against this follower's
        point ahead) and where it is (``p_j``, against this follower's position: the
        same row shifted by ``ahead``)."""
        d = len(self.pos)
        known = [self.poses[o] for o in self.others if o in self.poses]
        if not known:
            return Neighbours.none(d)
        st, n = self.setup, len(known)
        if self.wall_speed is None:
            age = np.array([max(0, k - p.tick) * self.sc.dt_s for p in known])
        else:
            now = time.time_ns()
            age = np.array([max(0, now - p.stamp_ns) * self.wall_speed / 1e9 for p in known])
        # a reach not said: taken to be this follower's own (an even split)
        gram = np.array([p.reach if len(p.reach) == d * d else self.reach
                         for p in known]).reshape(n, d, d)
        drift = (np.array([p.drift for p in known]).reshape(n, d)
                 if all(len(p.drift) == d for p in known) else None)
        position, velocity = np.array([p.position for p in known]), np.array([p.velocity
                                                                               for p in known])
        if ahead is not None:  # where each will be, and where each is
            position = np.concatenate([position + self.look_s * velocity, position + ahead])
            velocity, age, gram = (np.concatenate([velocity, velocity]),
                                   np.concatenate([age, age]), np.concatenate([gram, gram]))
            drift = None if drift is None else np.concatenate([drift, drift])
            n *= 2
        return Neighbours(position, velocity, age,
                          np.full(n, st.speed_max_m_s), np.full(n, st.accel_max_m_s2),
                          np.ones(n, dtype=bool), gram, drift)

    def filter(self, k: int, x: Arr, u: Arr) -> tuple[Arr, SafetyAction | None]:
        """Period ``k``'s command ``u`` (m,) filtered, and the record of what the filter
        did (None: it let ``u`` through)."""
        x = np.asarray(x, dtype=np.float64)
        p = x[self.pos]
        st = self.setup
        if st.params.order == 2:
            assert st.vel_idx is not None
            out = filter_command(st.params, p, u, self.neighbours(k), velocity=x[list(st.vel_idx)])
        elif self.setpoints:
            ahead = None
            if self.look_s:
                assert st.look_idx is not None
                # the position now (the state's age on), and where the setpoints take it
                v = x[list(st.look_idx)]
                ahead = self.look_s * v
                p = p + self._own_age_s() * v + ahead
            out = filter_command(st.params, p, u, self.neighbours(k, ahead),
                                 gain=_or_none(self.gain))
        else:
            out = filter_command(st.params, p, u, self.neighbours(k), drift=self._drift(x),
                                 gain=self.gain)
        self.u_held = out.u
        if not out.active:
            return out.u, None
        return out.u, SafetyAction(self.id, k, self.epoch_ns + stamp_ns(k, self.sc.dt_s),
                                   tuple(np.asarray(u, dtype=np.float64).tolist()),
                                   out.infeasible)


class HostGuard:
    """The filter of an agent host's followers ``ids`` (the rows of its
    :class:`~agent.batch.FollowerBatch`, in that order), on every follower's newest pose:
    one table in the scenario's order, the hosted followers' rows made here, the others'
    heard. With every follower hosted and known it makes the engine's one call
    (:func:`filter_swarm`); else each follower's :func:`~agent.safety.filter_command` as
    its :class:`Guard` alone would (the same bits). ``wall_speed``: on the wall clock (the
    realtime clock's speed-up), the hosted followers' poses are stamped at their period's
    wall time, ``epoch + k dt / speed``, and a pose heard from elsewhere is aged by the wall
    clock, ``(now − stamp) · speed``, as a vehicle follower's :class:`Guard` ages it; the
    hosted followers' own are exact and aged by whole periods, as in lockstep. None: every
    pose by whole periods (lockstep). Not thread-safe: its batch's loop."""

    def __init__(self, sc: Scenario, setup: GuardSetup, ids: list[str], epoch_ns: int = 0,
                 start_tick: int = 0, wall_speed: float | None = None) -> None:
        self.sc, self.setup, self.ids = sc, setup, ids
        self.epoch_ns, self.start_tick, self.wall_speed = epoch_ns, start_tick, wall_speed
        specs = {f.id: f for f in sc.followers}
        self.m = [specs[f].B.shape[1] for f in ids]
        p, n, d, m_max = len(ids), sc.n, len(sc.position), max(self.m, default=1)
        self.pos = np.array(sc.position, dtype=np.int64)
        self.Ad, self.Bd = np.zeros((p, n, n)), np.zeros((p, n, m_max))
        self.CA, self.CB = np.zeros((p, d, n)), np.zeros((p, d, m_max))
        for i, f in enumerate(ids):
            Ad, Bd, CA, CB = _maps(sc, specs[f])
            self.Ad[i], self.Bd[i, :, :self.m[i]], self.CA[i], self.CB[i, :, :self.m[i]] = \
                Ad, Bd, CA, CB
        self.gram = gram_of(self.Bd[:, self.pos, :])
        self.u_held: Arr = np.zeros((p, m_max))
        self.row = {f: i for i, f in enumerate(sc.follower_ids)}  # of the table
        self.mine: NDArray[np.int64] = np.array([self.row[f] for f in ids], dtype=np.int64)
        N = len(sc.follower_ids)
        self.everyone = p == N  # no follower elsewhere
        self.tick: NDArray[np.int64] = np.zeros(N, dtype=np.int64)
        self.stamp: NDArray[np.int64] = np.zeros(N, dtype=np.int64)  # of each newest pose
        #: the table's rows of followers elsewhere (aged by the wall clock if wall_speed)
        self.remote = np.ones(N, dtype=bool)
        self.remote[self.mine] = False
        self.ppos, self.pvel, self.drift = (np.zeros((N, d)) for _ in range(3))
        self.pgram: Arr = np.zeros((N, d, d))
        self.known = np.zeros(N, dtype=bool)
        self.said = np.ones((N, 2), dtype=bool)  # reach, drift given (a foreign pose may not)
        self.posed = -1  # the period of the hosted followers' newest poses

    def poses(self, k: int, x: Arr, live: NDArray[np.bool_], active: NDArray[np.bool_]
              ) -> list[Pose]:
        """Period k's poses of the hosted followers ``live`` (x (p, n): their states at
        ``t_k``; a velocity is the model's with the command held last), if k is a pose
        period or the first and they are not made yet: kept, and returned to publish. An
        ``active`` follower not ``live`` (its state unread) is not known."""
        if (k % self.setup.every and k != self.start_tick) or self.posed == k:
            return []
        self.posed = k
        ppos = x[:, self.pos]
        pvel = (np.einsum("pdn,pn->pd", self.CA, x)
                + np.einsum("pdm,pm->pd", self.CB, self.u_held))
        pdrift = np.einsum("pij,pj->pi", self.Ad, x)[:, self.pos] - ppos
        r = self.mine[live]
        self.tick[r], self.ppos[r], self.pvel[r] = k, ppos[live], pvel[live]
        self.drift[r], self.pgram[r], self.said[r] = pdrift[live], self.gram[live], True
        self.known[r] = True
        self.known[self.mine[active & ~live]] = False
        ts = self._stamp(k)
        self.stamp[r] = ts
        return [Pose(self.ids[i], k, ts, tuple(ppos[i].tolist()), tuple(pvel[i].tolist()),
                     tuple(self.gram[i].ravel().tolist()), tuple(pdrift[i].tolist()))
                for i in np.flatnonzero(live).tolist()]

    def _stamp(self, k: int) -> int:
        """Period k's wall time (wall clock), or its time in the run (lockstep)."""
        if self.wall_speed is None:
            return self.epoch_ns + stamp_ns(k, self.sc.dt_s)
        return self.epoch_ns + round(k * self.sc.dt_s * 1e9 / self.wall_speed)

    def hear(self, p: Pose) -> None:
        """A pose of a follower hosted elsewhere (an older one than that held: ignored)."""
        r = self.row.get(p.agent_id)
        if r is None or (self.known[r] and p.tick < self.tick[r]):
            return
        d = len(self.pos)
        self.tick[r], self.ppos[r], self.pvel[r] = p.tick, p.position, p.velocity
        self.stamp[r] = p.stamp_ns
        self.said[r] = len(p.reach) == d * d, len(p.drift) == d
        if self.said[r, 0]:
            self.pgram[r] = np.reshape(p.reach, (d, d))
        if self.said[r, 1]:
            self.drift[r] = p.drift
        self.known[r] = True

    def forget(self, agent_id: str) -> None:
        """A follower that left is no obstacle (a restarted one: its poses from its join)."""
        if (r := self.row.get(agent_id)) is not None:
            self.known[r] = False

    def filter(self, k: int, x: Arr, u: Arr, active: NDArray[np.bool_]
               ) -> tuple[Arr, list[Pose | SafetyAction]]:
        """Period k's commands ``u`` (p, m_max) of the ``active`` hosted followers
        filtered (x (p, n): their states), and the period's records: the poses, unless
        :meth:`poses` made them before, and a :class:`~agent.wire.SafetyAction` for each
        follower whose command the filter changed."""
        g = self.setup
        records: list[Pose | SafetyAction] = list(self.poses(k, x, active, active))
        if self.everyone and active.all() and self.known.all():
            r = self.mine
            poses = swarm_poses(g, k, self.tick[r], self.ppos[r], self.pvel[r], self.pgram[r],
                                self.drift[r], self.sc.dt_s)
            safe, changed, braked = filter_swarm(g, x, u, self.Ad, self.Bd, self.pos, poses)
        else:
            safe, changed, braked = self._each(k, x, u, active)
        ts = self.epoch_ns + stamp_ns(k, self.sc.dt_s)
        records += [SafetyAction(self.ids[i], k, ts, tuple(u[i, :self.m[i]].tolist()),
                                 bool(braked[i])) for i in np.flatnonzero(changed).tolist()]
        self.u_held = safe
        return safe, records

    def _each(self, k: int, x: Arr, u: Arr, active: NDArray[np.bool_]
              ) -> tuple[Arr, NDArray[np.bool_], NDArray[np.bool_]]:
        """Each active follower's call on the others' poses in the scenario's order, as
        :meth:`Guard.neighbours` and :meth:`Guard.filter` make it."""
        g, st, d, p = self.setup, self.setup.params, len(self.pos), len(self.ids)
        safe = u.copy()
        changed, braked = np.zeros(p, dtype=bool), np.zeros(p, dtype=bool)
        drift = np.einsum("pij,pj->pi", self.Ad, x)[:, self.pos] - x[:, self.pos]
        for i in np.flatnonzero(active).tolist():
            sel = np.flatnonzero(self.known)
            sel = sel[sel != self.mine[i]]
            nb, n = Neighbours.none(d), len(sel)
            if n:
                age = np.maximum(0, k - self.tick[sel]) * self.sc.dt_s
                if self.wall_speed is not None and self.remote[sel].any():
                    far = self.remote[sel]  # heard from elsewhere: as old as the wall says
                    wall = np.maximum(0, time.time_ns() - self.stamp[sel]) * self.wall_speed / 1e9
                    age = np.where(far, wall, age)
                gram = np.where(self.said[sel, 0, None, None], self.pgram[sel], self.gram[i])
                nb = Neighbours(self.ppos[sel], self.pvel[sel], age, np.full(n, g.speed_max_m_s),
                                np.full(n, g.accel_max_m_s2), np.ones(n, dtype=bool), gram,
                                self.drift[sel] if self.said[sel, 1].all() else None)
            m, xi = self.m[i], x[i]
            if st.order == 2:
                assert g.vel_idx is not None
                out = filter_command(st, xi[self.pos], u[i, :m], nb, velocity=xi[list(g.vel_idx)])
            else:
                out = filter_command(st, xi[self.pos], u[i, :m], nb, drift=drift[i],
                                     gain=self.Bd[i][self.pos][:, :m])
            safe[i, :m], changed[i], braked[i] = out.u, out.active, out.infeasible
        return safe, changed, braked


def _or_none(gain: Arr) -> Arr | None:
    """None for ``dt I`` (the filter's velocity-command default, whose brake is zero)."""
    d, m = gain.shape
    return None if d == m and np.array_equal(gain, gain[0, 0] * np.eye(d)) else gain


def swarm_poses(setup: GuardSetup, k: int, tick: NDArray[np.int64], position: Arr,
                velocity: Arr, gram: Arr, drift: Arr, dt_s: float) -> Neighbours:
    """Every follower's last pose as the others hold it at period ``k``: ``tick`` (P,) of
    each one's newest pose, its ``position``, ``velocity`` and ``drift`` (P, d), ``gram``
    (P, d, d)."""
    P = tick.shape[0]
    age = np.maximum(0, k - tick) * dt_s
    return Neighbours(position, velocity, age, np.full(P, setup.speed_max_m_s),
                      np.full(P, setup.accel_max_m_s2), np.ones(P, dtype=bool), gram, drift)


def filter_swarm(setup: GuardSetup, x: Arr, u: Arr, Ad: Arr, Bd: Arr, pos: NDArray[np.int64],
                 poses: Neighbours) -> tuple[Arr, NDArray[np.bool_], NDArray[np.bool_]]:
    """The engine's call: every follower's ``u`` (P, m) filtered against the others'
    ``poses``, with its plant's one-period map (``Ad`` (P, n, n), ``Bd`` (P, n, m)).
    Returns ``u``, ``active`` and ``infeasible`` (P,)."""
    p = x[:, pos]
    if setup.params.order == 2:
        assert setup.vel_idx is not None
        res = filter_batch(setup.params, p, u, velocity=x[:, list(setup.vel_idx)], poses=poses)
    else:
        drift = np.einsum("pij,pj->pi", Ad, x)[:, pos] - p
        res = filter_batch(setup.params, p, u, drift=drift, gain=Bd[:, pos, :], poses=poses)
    return res.u, res.active, res.infeasible
