"""A bench function of this checkout run against earlier code, for a baseline measured in
the same run: ``--baseline DIR`` names a checkout of that code (``git archive COMMIT | tar
-x -C DIR``, or ``git worktree add DIR COMMIT``), run with this venv's interpreter and DIR
first on the path.

Rows that start processes (``corral record``, ``corral replay``) run DIR's CLI directly
(cwd and ``PYTHONPATH`` DIR, see :func:`env`). Rows measured in this process call
:func:`call_in`: a child process with DIR's packages imports the bench module *file* of
this checkout (so that the measuring code is the same on both sides) and runs one of its
functions, which returns a JSON-able value.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Final

ROOT: Final = Path(__file__).resolve().parent.parent

_CHILD: Final = r"""
import importlib.util, json, sys
code, module_file, func, args = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
sys.path.insert(0, code)
import bench  # the baseline's; what it lacks of this checkout's bench comes from here
bench.__path__.append(str(__import__("pathlib").Path(module_file).parent))
spec = importlib.util.spec_from_file_location("_bench_here", module_file)
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
print("\n" + json.dumps(getattr(module, func)(*args)))
"""


def env(code: Path) -> dict[str, str]:
    """The environment of a child running the checkout ``code`` (this one, or a
    baseline's first on the path; the same interpreter and packages)."""
    out = dict(os.environ, PYTHONUNBUFFERED="1")
    if code.resolve() != ROOT:
        out["PYTHONPATH"] = str(code)
    return out


def call_in(code: Path, module_file: Path, func: str, *args: Any,
            timeout_s: float = 600.0) -> Any:
    """``func(*args)`` of the bench module at ``module_file``, in a child process whose
    ``agent``/``corral`` packages are those of the checkout ``code``; its return value."""
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(code), str(module_file), func,
                           json.dumps(args)], cwd=code, env=env(code), capture_output=True,
                          text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"{func} on {code} exited with {proc.returncode}: "
                           f"{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.rstrip().rsplit("\n", 1)[-1])


def check(code: Path) -> Path:
    """``code`` if it looks like a Corral checkout; raises SystemExit otherwise."""
    if not (code / "corral" / "recorder.py").is_file():
        raise SystemExit(f"--baseline {code}: not a Corral checkout (no corral/recorder.py)")
    return code.resolve()
