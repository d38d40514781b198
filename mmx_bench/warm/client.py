"""The warm launcher's client: `python -m mmx_bench.warm run SOCKET COMMAND...` (see the package's docstring)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys

from mmx_bench.warm import FORWARDED_SIGNALS, LENGTH


def _run_fresh(argv: list[str], why: str, pending: list[int]) -> None:
    """Become the command itself, as a shell would start it (the signals that came meanwhile delivered)."""
    print(f"warm: running in a fresh process: {why}", file=sys.stderr, flush=True)
    for sig in (*FORWARDED_SIGNALS, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_DFL)
    if pending:
        os.kill(os.getpid(), pending[0])
    os.execvp(argv[0], argv)


def run(path: str, argv: list[str]) -> int:
    """Run ``argv`` in the server at ``path``, or in this process when it cannot; return or die as it did."""
    conn: socket.socket | None = None
    pending: list[int] = []  # signals that came before the command started

    def forward(signum: int, frame: object) -> None:
        if conn is None:
            pending.append(signum)
            return
        with contextlib.suppress(OSError):  # the server has closed the connection: the command ended
            conn.sendall(json.dumps({"signal": signum}).encode() + b"\n")

    for sig in FORWARDED_SIGNALS:
        signal.signal(sig, forward)
    umask = os.umask(0)
    os.umask(umask)
    request = {"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ), "umask": umask}
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(path)
        payload = json.dumps(request).encode()
        socket.send_fds(sock, [LENGTH.pack(len(payload))], [0, 1, 2])
        sock.sendall(payload)
        reader = sock.makefile("r")
        answer = json.loads(reader.readline() or '{"fallback": "the server closed the connection"}')
    except OSError as e:
        answer = {"fallback": f"no server at {path} ({e.strerror or e})"}
    if "fallback" in answer:
        _run_fresh(argv, answer["fallback"], pending)
    conn = sock
    for signum in pending:
        forward(signum, None)
    while "exit" not in answer:  # "started", then the command's end
        line = reader.readline()
        if not line:
            print(f"warm: the server at {path} stopped before the command finished", file=sys.stderr)
            return 1
        answer = json.loads(line)
    code = answer["exit"]
    if code < 0:  # ended by a signal: end this process by the same one, as a shell sees a fresh process end
        signal.signal(-code, signal.SIG_DFL)
        os.kill(os.getpid(), -code)
        return 128 - code
    return code
