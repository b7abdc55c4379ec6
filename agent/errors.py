"""One error tree for Corral, rooted in :class:`CorralError`.

The CLI turns any CorralError into one line ``error: ...`` and exit status 2.
Messages say what was expected and what was found, and name the file, the
follower or the graph concerned.
"""

from __future__ import annotations

__all__ = [
    "CorralError",
    "GraphError",
    "PlantError",
    "SafetyError",
    "ScenarioError",
    "SessionError",
    "SynthesisError",
    "WireError",
]


class CorralError(Exception):
    """Root of every error Corral raises on purpose."""


class ScenarioError(CorralError, ValueError):
    """A scenario file is malformed: unknown key, wrong shape, bad value."""


class SynthesisError(CorralError, ValueError):
    """Controller synthesis failed: unsolvable regulator equation, non-stabilising K1."""


class GraphError(CorralError, ValueError):
    """A communication graph violates Assumption 2.3 / Lemma 2.1 of the paper."""


class WireError(CorralError, ValueError):
    """A bus record is malformed, out of range, or of another schema version."""


class PlantError(CorralError, RuntimeError):
    """A plant backend failed: unknown URI scheme, non-finite state, lost link."""


class SafetyError(CorralError, ValueError):
    """The safety filter was given parameters or arrays it cannot use (shapes, signs)."""


class SessionError(CorralError, OSError):
    """A recorded session cannot be read or written."""
