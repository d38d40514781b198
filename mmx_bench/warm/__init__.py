"""A warm launcher: run `mmx-bench` commands in forks of one process that imported torch once.

A tiny stage spends about 10 of its 17-26 s importing torch, Lightning and MLflow, and `make smoke`
runs some sixty such commands. The server (`server.py`) imports them once and forks a child per
command; the client (`client.py`) is a LAUNCH prefix that hands the command line, environment,
umask, working directory and standard streams to the server, forwards Ctrl-C and SIGTERM, and
exits as the command did. `make smoke` does this itself; by hand (`start` serves in the
background for as long as its shell lives):

    python -m mmx_bench.warm serve /tmp/mmx.sock &
    make -j2 matrix PROFILE=tiny LAUNCH="python -m mmx_bench.warm run /tmp/mmx.sock"

The child runs the same `mmx_bench.cli.main` a fresh `python -m mmx_bench` would; only the imports
are shared. The client runs the command itself instead when no server answers, when the command
is not the server's interpreter with `-m mmx_bench`, when a variable read at start-up differs (the
hash seed, thread counts, ...), or when the package's sources changed since the server started:
setting LAUNCH never runs stale code or changes a result.

The protocol, one Unix-socket connection per command: the client sends a 4-byte length with its
three standard file descriptors, then the JSON request; the server answers JSON lines,
``{"started": pid}`` or ``{"fallback": why}``, later ``{"exit": code}`` (negative: the signal that
ended it); the client sends ``{"signal": n}`` lines to forward signals.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import struct
import sys
from pathlib import Path

# Read by the interpreter or the native libraries when a process starts (or by a library on import),
# so a child has the server's values whatever its environment says: a request that differs runs fresh.
STARTUP_VARIABLES = ("PYTHONHASHSEED", "PYTHONPATH", "PYTHONWARNINGS", "PYTHONUNBUFFERED", "PYTHONIOENCODING",
                     "PYTHONDONTWRITEBYTECODE", "LANG", "LC_ALL", "NPY_DISABLE_CPU_FEATURES", "OMP_NUM_THREADS",
                     "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "CUDA_VISIBLE_DEVICES", "LD_PRELOAD", "TORCH_LOGS",
                     "MLFLOW_CONFIGURE_LOGGING", "MLFLOW_LOGGING_LEVEL")
FORWARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
PACKAGE_DIR = Path(__file__).resolve().parents[1]
LENGTH = struct.Struct("!I")


def sources_mtime() -> float:
    """The newest modification time of the package's Python sources (a file that vanishes is skipped)."""
    times = [0.0]
    for p in PACKAGE_DIR.rglob("*.py"):
        with contextlib.suppress(OSError):
            times.append(p.stat().st_mtime)
    return max(times)


def refusal(request: dict, started_mtime: float) -> str | None:
    """Why this server must not run the request (it then runs in a fresh process), or None."""
    argv = request["argv"]
    if len(argv) < 3 or argv[1:3] != ["-m", "mmx_bench"]:
        return "not a `python -m mmx_bench` command"
    env = request["env"]
    # A virtual environment's python is a symlink to the base interpreter: compare the paths as given.
    python = argv[0] if os.sep in argv[0] else shutil.which(argv[0], path=env.get("PATH")) or argv[0]
    if os.path.normpath(os.path.join(request["cwd"], python)) != os.path.normpath(sys.executable):
        return f"another interpreter ({argv[0]}, the server runs {sys.executable})"
    for name in STARTUP_VARIABLES:
        if env.get(name) != os.environ.get(name):
            return f"{name} differs from the server's"
    if sources_mtime() > started_mtime:
        return "mmx_bench's sources changed since the server started; restart it"
    return None
