"""Event triggers: when a follower broadcasts its observer state.

Checked once per control period, on the follower's own information only:

* ``e_i = ||eta_hat_i - eta_i||``: the error of the follower's own last broadcast as its
  neighbours hold it (``eta_hat_i`` is the broadcast value under ``zoh`` hold, the
  broadcast value propagated by ``expm(S t)`` under ``model`` hold);
* ``z_hat_i = sum_j a_ij (eta_hat_j - eta_hat_i) + sum_k b_ki (v_k - eta_hat_i)``, the
  observer's coupling term built from received values only (the one it used over the
  last period, held or propagated like the hats).

Rules: ``periodic`` (every period), ``relative`` (``e > sigma ||z_hat||``; the paper's
eqs. 16-18 as far as they can be implemented), ``mixed`` (``e > sigma ||z_hat|| + eps0``,
the absolute floor excludes chattering). A heartbeat goes out after ``max_silence_s``
without a broadcast, so a lost message is eventually repaired; it counts as a broadcast.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.scenario import TriggerSpec
from agent.wire import Reason

__all__ = ["NONE", "REASONS", "decide", "silence_ticks"]

NONE, INITIAL, EVENT, PERIODIC, HEARTBEAT = 0, 1, 2, 3, 4
#: reason code -> Beacon.reason
REASONS: dict[int, Reason] = {INITIAL: "initial", EVENT: "event", PERIODIC: "periodic", HEARTBEAT: "heartbeat"}


def silence_ticks(spec: TriggerSpec, dt_s: float) -> int | None:
    """Periods without a broadcast after which a heartbeat goes out (None: never)."""
    if spec.max_silence_s is None:
        return None
    return max(1, math.ceil(spec.max_silence_s / dt_s - 1e-9))


def decide(
    tick: int,
    err: NDArray[np.float64],
    z_norm: NDArray[np.float64],
    since: NDArray[np.int64],
    spec: TriggerSpec,
    silence: int | None,
) -> NDArray[np.int8]:
    """Reason codes (NONE: no broadcast) for followers with broadcast errors ``err``,
    coupling-term norms ``z_norm`` and ``since`` periods since their last broadcast.
    All arrays have shape (p,)."""
    p = err.shape[0]
    if tick == 0:
        return np.full(p, INITIAL, dtype=np.int8)
    if spec.rule == "periodic":
        return np.full(p, PERIODIC, dtype=np.int8)
    threshold = spec.sigma * z_norm
    if spec.rule == "mixed":
        threshold = threshold + spec.eps0
    out = np.where(err > threshold, EVENT, NONE).astype(np.int8)
    if silence is not None:
        out[(out == NONE) & (since >= silence)] = HEARTBEAT
    return out
