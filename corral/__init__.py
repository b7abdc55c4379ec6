"""Corral's entry point and composition root.

The ``corral`` command (:mod:`corral.cli`, also ``python -m corral``), the swarm launcher
(:mod:`corral.swarm`) and where a running swarm's hub is (:mod:`corral.hubs`), sweeps of
many runs on Dask (:mod:`corral.sweep`), the Zenoh router and certificates for sites
beyond one machine (:mod:`corral.router`), and recorded sessions: the MCAP format
(:mod:`corral.session`), the one scanner every reader of them uses (:mod:`corral.scan`),
the recorder, recovery of cut files, the summary, the verdict and the report, replay and
verify, Foxglove, and MAVLink tlog import. May import every package below it
(``bridge``, ``agent``, ``sim_plant``).
"""

__all__ = ["cli", "hubs", "recorder", "recover", "replay", "report", "router", "scan",
           "session", "summary", "swarm", "sweep", "tlog", "verdict", "verify"]
