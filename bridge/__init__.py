"""The world outside the bus: recorded sessions (MCAP), the recorder, summaries and
reports, and (as it lands) the MAVLink bridge. May import ``agent``; never the reverse."""

__all__ = ["recorder", "report", "session", "summary"]
