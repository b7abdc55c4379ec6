"""Where a running swarm's hub is: one small file per swarm, for ``corral fleet``.

``corral swarm`` writes ``<runtime dir>/<swarm>.json`` (the hub's endpoint, the
children's Zenoh client configuration, the launcher's pid) while it runs and removes it
when it ends; ``corral fleet land|hold|kill|status SCENARIO`` reads it, so an operator's
command reaches the swarm of that name on this machine with no Zenoh flag.

The runtime dir is ``$XDG_RUNTIME_DIR/corral`` where that is set (systemd makes it per
user, mode 0700), else ``<temp dir>/corral-<uid>``; it is created mode 0700 and refused
if another user owns it or others may write to it. A file whose launcher is no longer
running (killed with SIGKILL, a crash) is stale: :func:`find_hub` removes it and says
so. Only the launcher's own file is removed when it ends, and a second launcher of the
same swarm name does not take the first one's file (:func:`register_hub` returns the
running one instead).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

from agent.errors import CorralError

__all__ = ["HubRecord", "find_hub", "register_hub", "runtime_dir"]

_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


@dataclass(frozen=True)
class HubRecord:
    """A running swarm's hub: its Zenoh endpoint and the client config of its children."""

    swarm: str
    endpoint: str
    client_config: str
    pid: int
    out: str


def runtime_dir() -> Path:
    """The per-user directory of hub files (created mode 0700; checked to be private)."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(xdg) / "corral" if xdg and Path(xdg).is_dir() else \
        Path(tempfile.gettempdir()) / f"corral-{os.getuid()}"
    try:
        base.mkdir(mode=0o700, exist_ok=True)
        st = base.stat(follow_symlinks=False)
    except OSError as exc:
        raise CorralError(f"{base}: cannot create the runtime directory: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise CorralError(f"{base}: not a private directory of this user (owner uid "
                          f"{st.st_uid}, mode {stat.S_IMODE(st.st_mode):o}); remove it")
    return base


def _path(swarm: str) -> Path:
    if not _NAME.match(swarm):
        raise CorralError(f"swarm {swarm!r}: not usable as a file name")
    return runtime_dir() / f"{swarm}.json"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process took the pid: not our launcher
        return False
    return True


def _read(path: Path) -> HubRecord | None:
    try:
        obj = json.loads(path.read_text())
        return HubRecord(**{k: obj[k] for k in HubRecord.__dataclass_fields__})
    except (OSError, ValueError, KeyError, TypeError):
        return None


def find_hub(swarm: str, notes: list[str] | None = None) -> HubRecord | None:
    """The running swarm ``swarm``'s hub, or None. A stale file is removed (and said in
    ``notes``)."""
    path = _path(swarm)
    if not path.exists():
        return None
    rec = _read(path)
    if rec is None or not _alive(rec.pid):
        with contextlib.suppress(OSError):
            path.unlink()
        if notes is not None:
            notes.append(f"removed the stale hub file {path} (its corral swarm is gone)")
        return None
    return rec


@contextlib.contextmanager
def register_hub(rec: HubRecord) -> Iterator[HubRecord]:
    """Write ``rec``'s file for the duration of the block (removed after, if still ours).
    Yields the record that ``corral fleet`` will find: ``rec``, or the record of another
    live launcher of the same swarm name, which keeps its file."""
    other = find_hub(rec.swarm)
    if other is not None and other.pid != rec.pid:
        yield other
        return
    path = _path(rec.swarm)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(asdict(rec), indent=2) + "\n")
    os.replace(tmp, path)  # readers see the whole file or none
    try:
        yield rec
    finally:
        mine = _read(path)
        if mine is not None and mine.pid == rec.pid:
            with contextlib.suppress(OSError):
                path.unlink()
