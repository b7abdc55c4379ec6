"""Corral's controller and its runtime.

Modules (each lists its public names in ``__all__``): ``scenario`` (load and validate),
``synthesis`` (regulator equation, gains), ``graph`` (Laplacians, Lemma 2.1 checks),
``coupling``, ``trigger``, ``observer``, ``topology``, ``engine`` (the in-process swarm),
``core`` (one agent's controller), ``batch`` (a host's followers' cores, vectorised),
``wire`` (records and keys), ``bus`` (Zenoh and in-memory buses), ``plant`` (plant
backends by URI scheme, found through entry points), ``runtime`` (agents and the clock on
a bus), ``host`` (several agents in one process, each as itself), ``inbox`` (what bus
callbacks hand to a process's loop), ``lockstep`` and ``realtime`` (the two clocks'
protocols), ``safety`` (the safety filter: a barrier QP on each follower's command),
``metrics``, ``generate``, ``errors``, ``overrides`` (``--set KEY=VALUE``), ``vehicle``
(the vehicle vocabulary and the scenario's ``[vehicle]`` table).
Imports ``sim_plant`` only, in any form.
"""

__all__ = [
    "batch", "bus", "core", "coupling", "engine", "errors", "generate", "graph", "host", "inbox",
    "lockstep", "metrics", "observer", "overrides", "plant", "realtime", "runtime", "safety",
    "scenario", "synthesis", "topology", "trigger", "vehicle", "wire",
]
