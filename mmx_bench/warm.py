"""A warm launcher: run `mmx-bench` commands in forks of one process that imported torch once.

A tiny stage spends about 10 of its 17-26 s importing torch, Lightning and MLflow, and `make smoke`
runs some sixty such commands. The server imports them once and forks a child per command; `run`
is a LAUNCH prefix that hands the command line, environment, working directory and standard
streams to the server, forwards Ctrl-C and SIGTERM, and exits with the command's status.
`make smoke` does this itself; by hand (`start` serves in the background while its shell lives):

    python -m mmx_bench.warm serve /tmp/mmx.sock &
    make -j2 matrix PROFILE=tiny LAUNCH="python -m mmx_bench.warm run /tmp/mmx.sock"

The child runs the same `mmx_bench.cli.main` a fresh process would; only the imports are shared.
`run` runs the command itself instead when no server answers, when the command is not the
server's interpreter with `-m mmx_bench`, when a variable read at start-up differs (the hash seed,
thread counts), or when the package's sources changed since the server started: setting LAUNCH
never runs stale code or changes a result.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import json
import os
import selectors
import shutil
import signal
import socket
import struct
import sys
import traceback
import warnings
from pathlib import Path

# Read by the interpreter or the native libraries when a process starts, so a child inherits the
# server's values whatever its environment says; a request that differs runs in a fresh process.
STARTUP_VARIABLES = ("PYTHONHASHSEED", "PYTHONPATH", "NPY_DISABLE_CPU_FEATURES", "OMP_NUM_THREADS",
                     "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "CUDA_VISIBLE_DEVICES", "LD_PRELOAD")
FORWARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
PRELOADED = ("lightning.pytorch", "mlflow", "mlflow.store.tracking.sqlalchemy_store", "mmx_bench.cli",
             "mmx_bench.train.stages", "mmx_bench.drive.run", "mmx_bench.robust.run")
PACKAGE_DIR = Path(__file__).resolve().parent
_LENGTH = struct.Struct("!I")


def sources_mtime() -> float:  # the newest of the package's Python sources
    return max(p.stat().st_mtime for p in PACKAGE_DIR.rglob("*.py"))


def preload() -> None:
    """Import what every stage, drive and robustness command imports, and build MLflow's SQL mappers."""
    for name in PRELOADED:
        importlib.import_module(name)
    import sqlalchemy.orm

    sqlalchemy.orm.configure_mappers()  # about a second per process otherwise, at the first query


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


class Server:
    """One listening socket; per request a forked child, its client connection and its pidfd."""

    def __init__(self, path: str, watch: int | None = None) -> None:
        """``watch``: a pid; the server stops when that process exits (``start``'s shell)."""
        preload()
        self.path = path
        self.started_mtime = sources_mtime()
        if os.path.exists(path):
            os.unlink(path)
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        self.listener.listen(16)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, (self.on_connect, None))
        self.children: dict[int, tuple[socket.socket, int]] = {}  # pid -> (client connection, pidfd)
        if watch is not None:
            self.selector.register(os.pidfd_open(watch), selectors.EVENT_READ, (self.on_watched_exit, None))

    def serve_forever(self) -> None:
        """Serve until SIGINT or SIGTERM; then stop the children still running and remove the socket."""

        def stop(signum: int, frame: object) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, stop)
        print(f"warm: serving {self.path} (pid {os.getpid()})", flush=True)
        try:
            while True:
                for key, _ in self.selector.select():
                    handler, arg = key.data
                    handler(key.fileobj, arg)
        except KeyboardInterrupt:
            pass
        finally:
            for pid in self.children:
                _kill(pid, signal.SIGTERM)
            os.unlink(self.path)

    def on_watched_exit(self, pidfd: int, _: None) -> None:
        raise KeyboardInterrupt

    def on_connect(self, listener: socket.socket, _: None) -> None:
        conn, _ = listener.accept()
        self.selector.register(conn, selectors.EVENT_READ, (self.on_request, None))

    def on_request(self, conn: socket.socket, _: None) -> None:
        self.selector.unregister(conn)
        header, fds, _, _ = socket.recv_fds(conn, _LENGTH.size, 3)
        (length,) = _LENGTH.unpack(header)
        payload = b""
        while len(payload) < length:
            payload += conn.recv(length - len(payload))
        request = json.loads(payload)
        why = refusal(request, self.started_mtime)
        if why:
            for fd in fds:
                os.close(fd)
            _send(conn, {"fallback": why})
            conn.close()
            return
        sys.stdout.flush()
        sys.stderr.flush()
        with warnings.catch_warnings():
            # Python 3.12+ warns on fork with threads alive; the ones here (OpenBLAS's pool, jemalloc's
            # background thread) are the libraries' own and survive fork, as in DataLoader workers.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:
            self.become_child(request, fds, conn)
        for fd in fds:
            os.close(fd)
        pidfd = os.pidfd_open(pid)
        self.children[pid] = (conn, pidfd)
        self.selector.register(pidfd, selectors.EVENT_READ, (self.on_child_exit, pid))
        self.selector.register(conn, selectors.EVENT_READ, (self.on_client, pid))
        _send(conn, {"started": pid})

    def on_client(self, conn: socket.socket, pid: int) -> None:
        """A signal the client forwards, or EOF: the client is gone, so its command is stopped."""
        data = conn.recv(4096)
        if not data:
            self.selector.unregister(conn)
            _kill(pid, signal.SIGTERM)
        for line in data.splitlines():
            _kill(pid, json.loads(line)["signal"])

    def on_child_exit(self, pidfd: int, pid: int) -> None:
        conn, _ = self.children.pop(pid)
        self.selector.unregister(pidfd)
        os.close(pidfd)
        _, status = os.waitpid(pid, 0)
        if conn.fileno() in self.selector.get_map():
            self.selector.unregister(conn)
        _send(conn, {"exit": os.waitstatus_to_exitcode(status)})
        conn.close()

    def become_child(self, request: dict, fds: list[int], conn: socket.socket) -> None:
        """In the forked child: become the requested command, then exit with its status."""
        for key in list(self.selector.get_map().values()):  # the server's sockets and pidfds
            if isinstance(key.fileobj, socket.socket):
                key.fileobj.close()
            else:
                os.close(key.fd)
        conn.close()
        for sig in FORWARDED_SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
            os.close(fd)
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        sys.argv = ["mmx-bench", *request["argv"][3:]]
        code = 1
        try:
            from mmx_bench.cli import main

            code = main(request["argv"][3:])
        except SystemExit as e:
            if e.code is None or isinstance(e.code, int):
                code = e.code or 0
            else:  # sys.exit("message")
                print(e.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
        finally:
            # What a normal interpreter exit does (MLflow ends runs, loggers flush); os._exit then
            # keeps the child from unwinding into the server's loop.
            try:
                atexit._run_exitfuncs()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)


def _send(conn: socket.socket, message: dict) -> None:
    with contextlib.suppress(OSError):  # the client is gone
        conn.sendall(json.dumps(message).encode() + b"\n")


def _kill(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, sig)


def run(path: str, argv: list[str]) -> int:
    """Run `argv` in the server at `path`, or in this process when the server cannot; its exit status."""
    request = {"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ)}
    try:
        conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        conn.connect(path)
        payload = json.dumps(request).encode()
        socket.send_fds(conn, [_LENGTH.pack(len(payload))], [0, 1, 2])
        conn.sendall(payload)
        reader = conn.makefile("r")
        answer = json.loads(reader.readline() or '{"fallback": "the server closed the connection"}')
    except OSError as e:
        answer = {"fallback": f"no server at {path} ({e.strerror or e})"}
    if "fallback" in answer:
        print(f"warm: running in a fresh process: {answer['fallback']}", file=sys.stderr, flush=True)
        os.execvp(argv[0], argv)

    def forward(signum: int, frame: object) -> None:
        conn.sendall(json.dumps({"signal": signum}).encode() + b"\n")

    for sig in FORWARDED_SIGNALS:
        signal.signal(sig, forward)
    code = json.loads(reader.readline() or '{"exit": 1}')["exit"]  # no answer: the server died
    return 128 - code if code < 0 else code  # killed by a signal: the shell's 128 + N


def start(path: str) -> int:
    """Serve ``path`` from a background process for as long as the calling shell lives; return once
    it listens. If it cannot (an old kernel, a socket path over 107 bytes), say so and return 0: the
    commands then run in fresh processes."""
    shell = os.getppid()
    ready_r, ready_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the server, detached from the terminal's signals; its log beside the socket
        os.close(ready_r)
        os.setsid()
        log = os.open(f"{path}.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        for fd in (1, 2):
            os.dup2(log, fd)
        os.close(log)
        code = 1
        try:
            server = Server(path, watch=shell)
            os.write(ready_w, b"1")
            os.close(ready_w)
            server.serve_forever()
            code = 0
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stderr.flush()
            os._exit(code)
    os.close(ready_w)
    if os.read(ready_r, 1):
        print(f"warm: serving {path} (pid {pid}) while process {shell} runs", flush=True)
    else:
        print(f"warm: no server (see {path}.log); commands run in fresh processes", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) >= 2 and args[0] == "serve":
        Server(args[1]).serve_forever()
        return 0
    if len(args) >= 2 and args[0] == "start":
        return start(args[1])
    if len(args) >= 3 and args[0] == "run":
        return run(args[1], args[2:])
    print("usage: python -m mmx_bench.warm serve SOCKET | start SOCKET | run SOCKET COMMAND...", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
