"""``corral recover``: a readable MCAP file rebuilt from what survives of a broken one.

A recorder killed with SIGKILL leaves a file without its summary section and footer,
often ending in the middle of a chunk. :func:`recover` reads it with
:class:`corral.scan.RawScan` (every record of every chunk whose CRC checks, up to the
first record that cannot be parsed) and writes what survived to a new, complete file
with :class:`corral.session.RawWriter`: the same metadata, schemas, channels and
messages in the same order.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from agent.errors import SessionError
from corral.scan import RawMetadata, RawScan, ScanStatus
from corral.session import RawWriter

__all__ = ["RecoverReport", "recover"]


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What :func:`recover` read from the broken file and wrote to the new one."""

    source: Path
    output: Path
    status: ScanStatus
    metadata: int
    messages: int

    def describe(self) -> str:
        return (f"recovered {self.messages} messages and {self.metadata} metadata records "
                f"from {self.source} into {self.output} ({self.status.describe()})")


def recover(source: str | os.PathLike[str], output: str | os.PathLike[str]) -> RecoverReport:
    """Rebuild a readable MCAP file at ``output`` from what survives of ``source``.

    Every metadata record and every message of every complete chunk is copied, in file
    order. Raises :class:`SessionError` if ``source`` is not MCAP, cannot be read, or is
    ``output`` itself; the output is not created then.
    """
    src, dst = Path(source), Path(output)
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise SessionError(f"{dst}: the output would overwrite the file being recovered")
    scan = RawScan(src)
    items = iter(scan)
    first = next(items, None)  # a SessionError here comes before the output exists
    tmp = dst.with_name(dst.name + ".part")
    n_meta = 0
    with RawWriter(tmp, profile=scan.status.profile, library="corral recover") as writer:
        for item in ([first] if first is not None else []):
            n_meta += isinstance(item, RawMetadata)
            writer.write(item)
        for item in items:
            n_meta += isinstance(item, RawMetadata)
            writer.write(item)
    try:
        os.replace(tmp, dst)
    except OSError as exc:
        raise SessionError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return RecoverReport(src, dst, scan.status, n_meta, writer.n_messages)
