"""The warm launcher's server: `serve` in the foreground, `start` in the background (see the package's docstring)."""

from __future__ import annotations

import atexit
import contextlib
import importlib
import importlib.util
import json
import os
import selectors
import signal
import socket
import struct
import sys
import time
import traceback
import warnings

from mmx_bench.warm import FORWARDED_SIGNALS, LENGTH, refusal, sources_mtime

PRELOADED = ("lightning.pytorch", "mlflow", "mlflow.store.tracking.sqlalchemy_store", "mmx_bench.cli",
             "mmx_bench.train.stages", "mmx_bench.drive.run", "mmx_bench.robust.run", "mmx_bench.report.commands",
             "mmx_bench.report.figures", "mmx_bench.report.page", "mmx_bench.models")
STOP_WAIT_S = 10.0  # how long a stopping server waits for its commands after SIGTERM, before SIGKILL


def preload() -> None:
    """Import what the stage, drive, robustness and table commands import, and build MLflow's SQL mappers."""
    for name in PRELOADED:
        importlib.import_module(name)
    import sqlalchemy.orm

    sqlalchemy.orm.configure_mappers()  # about a second per process otherwise, at the first query


class Server:
    """One listening socket; per command a forked child, its client connection and its pidfd."""

    def __init__(self, path: str, watch: int | None = None) -> None:
        """``watch``: a pid; the server stops when that process exits (``start``'s shell)."""
        self.started_mtime = sources_mtime()  # before the imports: an edit during them is seen
        preload()
        self.path = path
        with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX) as probe:
            probe.connect(path)
            raise SystemExit(f"warm: a server already listens at {path}")
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # a stale socket
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        self.listener.listen(16)
        self.inode = os.stat(path).st_ino
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ, (self.on_connect, None))
        self.children: dict[int, tuple[socket.socket, int]] = {}  # pid -> (client connection, pidfd)
        self.partial: dict[int, bytes] = {}  # pid -> an unfinished signal line from its client
        if watch is not None:
            self.selector.register(os.pidfd_open(watch), selectors.EVENT_READ, (self.on_watched_exit, None))

    def serve_forever(self) -> None:
        """Serve until SIGINT, SIGTERM or the watched process's exit; then stop the commands still running."""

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
            self.stop_children()
            with contextlib.suppress(OSError):
                if os.stat(self.path).st_ino == self.inode:  # not a newer server's socket
                    os.unlink(self.path)

    def stop_children(self) -> None:
        """SIGTERM to every running command, SIGKILL to any still running after STOP_WAIT_S; each client
        gets its command's exit status."""
        for pid in self.children:
            _kill(pid, signal.SIGTERM)
        waiting = selectors.DefaultSelector()
        for pid, (_, pidfd) in self.children.items():
            waiting.register(pidfd, selectors.EVENT_READ, pid)
        done: set[int] = set()
        deadline = time.monotonic() + STOP_WAIT_S
        while len(done) < len(self.children) and time.monotonic() < deadline:
            for key, _ in waiting.select(max(deadline - time.monotonic(), 0.0)):
                done.add(key.data)
                waiting.unregister(key.fileobj)
        waiting.close()
        for pid in list(self.children):
            if pid not in done:
                _kill(pid, signal.SIGKILL)
            self.on_child_exit(self.children[pid][1], pid)

    def on_watched_exit(self, pidfd: int, _: None) -> None:
        raise KeyboardInterrupt

    def on_connect(self, listener: socket.socket, _: None) -> None:
        conn, _ = listener.accept()
        self.selector.register(conn, selectors.EVENT_READ, (self.on_request, None))

    def on_request(self, conn: socket.socket, _: None) -> None:
        self.selector.unregister(conn)
        fds: list[int] = []
        try:
            conn.settimeout(5.0)  # a client that stalls mid-request must not stall the others
            header, fds, _, _ = socket.recv_fds(conn, LENGTH.size, 3)
            (length,) = LENGTH.unpack(header)
            payload = b""
            while len(payload) < length:
                chunk = conn.recv(length - len(payload))
                if not chunk:
                    raise ConnectionError("the client hung up mid-request")
                payload += chunk
            request = json.loads(payload)
            conn.settimeout(None)
            why = refusal(request, self.started_mtime) or (None if len(fds) == 3 else "no standard streams")
        except (OSError, ValueError, KeyError, TypeError, struct.error) as e:
            why = f"a malformed request ({e})"
        if why:
            for fd in fds:
                os.close(fd)
            _send(conn, {"fallback": why})
            conn.close()
            return
        self.fork_child(request, fds, conn)

    def fork_child(self, request: dict, fds: list[int], conn: socket.socket) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        # Signals wait until the child has its own handlers (a SIGTERM meant for the child must not run
        # the server's handler in it) and until the parent has recorded the child.
        signal.pthread_sigmask(signal.SIG_BLOCK, FORWARDED_SIGNALS)
        try:
            with warnings.catch_warnings():
                # Python 3.12+ warns on fork with threads alive; the ones here (OpenBLAS's pool, jemalloc's
                # background thread) are the libraries' own and survive fork, as in DataLoader workers.
                warnings.simplefilter("ignore", DeprecationWarning)
                pid = os.fork()
            if pid == 0:
                try:
                    self.become_child(request, fds, conn)
                except BaseException:
                    traceback.print_exc()
                finally:
                    os._exit(1)  # whatever happened, never back into the server's loop
            for fd in fds:
                os.close(fd)
            pidfd = os.pidfd_open(pid)  # the child may have exited already: the pidfd then reads at once
            self.children[pid] = (conn, pidfd)
            self.selector.register(pidfd, selectors.EVENT_READ, (self.on_child_exit, pid))
            self.selector.register(conn, selectors.EVENT_READ, (self.on_client, pid))
            _send(conn, {"started": pid})
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, FORWARDED_SIGNALS)

    def on_client(self, conn: socket.socket, pid: int) -> None:
        """Signals the client forwards, or EOF: the client is gone, so its command is stopped."""
        data = b""
        with contextlib.suppress(OSError):
            data = conn.recv(4096)
        if not data:
            self.selector.unregister(conn)
            _kill(pid, signal.SIGTERM)
            return
        *lines, self.partial[pid] = (self.partial.get(pid, b"") + data).split(b"\n")
        for line in lines:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                _kill(pid, int(json.loads(line)["signal"]))

    def on_child_exit(self, pidfd: int, pid: int) -> None:
        conn, _ = self.children.pop(pid)
        self.partial.pop(pid, None)
        self.selector.unregister(pidfd)
        os.close(pidfd)
        _, status = os.waitpid(pid, 0)
        if conn.fileno() in self.selector.get_map():
            self.selector.unregister(conn)
        _send(conn, {"exit": os.waitstatus_to_exitcode(status)})
        conn.close()

    def become_child(self, request: dict, fds: list[int], conn: socket.socket) -> None:
        """In the forked child: become the requested command as a fresh `python -m mmx_bench` would be."""
        signal.signal(signal.SIGINT, signal.default_int_handler)  # KeyboardInterrupt, as in a fresh process
        for sig in FORWARDED_SIGNALS[1:]:
            signal.signal(sig, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, FORWARDED_SIGNALS)  # blocked since before the fork
        for key in list(self.selector.get_map().values()):  # the server's sockets and pidfds
            if isinstance(key.fileobj, socket.socket):
                key.fileobj.close()
            else:
                os.close(key.fd)
        self.selector.close()
        for other, _ in self.children.values():
            other.close()
        conn.close()
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
            os.close(fd)
        os.chdir(request["cwd"])
        os.umask(request.get("umask", 0o022))
        os.environ.clear()
        os.environ.update(request["env"])
        # As `python -m mmx_bench` sets them: Lightning's DDP launcher restarts `-m __main__.__spec__.name`.
        spec = importlib.util.find_spec("mmx_bench.__main__")
        sys.modules["__main__"].__spec__ = spec
        sys.argv = [spec.origin, *request["argv"][3:]]
        sys.path[0] = request["cwd"]
        _run_as_main(request["argv"][3:])


def _run_as_main(args: list[str]) -> None:
    """``mmx_bench.cli.main(args)``, then what interpreter exit does (atexit: MLflow ends its runs), and
    exit with the status a fresh process would have (an uncaught Ctrl-C: killed by SIGINT)."""
    code, interrupted = 1, False
    try:
        from mmx_bench.cli import main

        code = main(args)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:  # sys.exit("message")
            print(e.code, file=sys.stderr)
    except KeyboardInterrupt:
        traceback.print_exc()
        interrupted = True
    except BaseException:
        traceback.print_exc()
    finally:
        with contextlib.suppress(BaseException):
            atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(BaseException):
                stream.flush()
        if interrupted:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        os._exit(code)


def _send(conn: socket.socket, message: dict) -> None:
    with contextlib.suppress(OSError):  # the client is gone
        conn.sendall(json.dumps(message).encode() + b"\n")


def _kill(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, sig)


def start(path: str) -> int:
    """Serve ``path`` from a background process for as long as the calling shell lives; return once it
    listens. If it cannot (an old kernel, a socket path over 107 bytes), say so and return 0: the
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
