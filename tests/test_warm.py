"""The warm launcher: a command run through the server behaves as the same command in a fresh process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from mmx_bench import warm
from mmx_bench.config import REPO_ROOT

PY = sys.executable


def serve(sock: Path) -> subprocess.Popen:
    proc = subprocess.Popen([PY, "-m", "mmx_bench.warm", "serve", str(sock)], cwd=REPO_ROOT,
                            env={**os.environ, "PYTHONHASHSEED": "0"}, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("warm: serving"), "the server did not come up"
    return proc


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    sock = tmp_path_factory.mktemp("warm") / "warm.sock"
    proc = serve(sock)
    yield SimpleNamespace(sock=sock, pid=proc.pid)
    proc.terminate()
    assert proc.wait(timeout=30) == 0
    assert not sock.exists(), "the server left its socket behind"


def commands_of(server_pid: int) -> list[int]:
    """The server's running commands: its child processes."""
    children = Path(f"/proc/{server_pid}/task/{server_pid}/children").read_text().split()
    return [int(c) for c in children]


def run(args: list[str], sock: Path | None, **env: str) -> subprocess.CompletedProcess:
    launch = [PY, "-m", "mmx_bench.warm", "run", str(sock)] if sock else []
    return subprocess.run([*launch, PY, "-m", "mmx_bench", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONHASHSEED": "0", **env}, timeout=120)


@pytest.mark.parametrize("args", [["networks"], ["train", "s99", "--profile", "tiny"]])
def test_a_command_through_the_server_prints_and_exits_as_in_a_fresh_process(server, args) -> None:
    warm_run, fresh = run(args, server.sock), run(args, None)
    assert (warm_run.returncode, warm_run.stdout, warm_run.stderr) == (fresh.returncode, fresh.stdout, fresh.stderr)
    assert warm_run.stdout or warm_run.stderr  # the streams really came through


def test_the_environment_and_working_directory_are_the_commands_own(server, tmp_path) -> None:
    (tmp_path / "ds").mkdir()  # a dataset folder (without its manifest) only in the command's directory

    def train(uri: str) -> subprocess.CompletedProcess:
        return subprocess.run([PY, "-m", "mmx_bench.warm", "run", str(server.sock), PY, "-m", "mmx_bench", "train",
                               "s11", "--profile", "tiny", "--data", "ds"], cwd=tmp_path, capture_output=True,
                              text=True, env={**os.environ, "PYTHONHASHSEED": "0", "MLFLOW_TRACKING_URI": uri})

    unreachable = train("http://127.0.0.1:9")
    assert unreachable.returncode == 2 and "127.0.0.1:9" in unreachable.stderr
    here = train(f"sqlite:///{tmp_path}/mlflow.db")
    assert here.returncode == 2 and "ds/manifest.json: missing file" in here.stderr, here.stderr
    assert "warm: running in a fresh process" not in unreachable.stderr + here.stderr


def test_a_startup_variable_that_differs_runs_the_command_in_a_fresh_process(server) -> None:
    proc = run(["networks"], server.sock, PYTHONHASHSEED="1")
    assert proc.returncode == 0 and "lidar_only" in proc.stdout
    assert "warm: running in a fresh process: PYTHONHASHSEED differs" in proc.stderr


def test_without_a_server_the_command_runs_in_a_fresh_process(tmp_path) -> None:
    proc = run(["networks"], tmp_path / "none.sock")
    assert proc.returncode == 0 and "lidar_only" in proc.stdout
    assert "warm: running in a fresh process: no server" in proc.stderr


def test_edited_sources_are_never_served_stale() -> None:
    request = {"argv": [PY, "-m", "mmx_bench", "networks"], "cwd": str(REPO_ROOT),
               "env": {**os.environ, "PYTHONHASHSEED": os.environ.get("PYTHONHASHSEED")}}
    request["env"] = {k: v for k, v in request["env"].items() if v is not None}
    assert warm.refusal(request, started_mtime=warm.sources_mtime()) is None
    assert "sources changed" in warm.refusal(request, started_mtime=0.0)
    other = {**request, "argv": ["/usr/bin/python3", "-m", "mmx_bench", "networks"]}
    assert "another interpreter" in warm.refusal(other, started_mtime=warm.sources_mtime())


def simulate(sock: Path, out: Path) -> subprocess.Popen:
    """A command that runs for a minute or more, through the server at ``sock``: the tiny profile's sizes
    with 20,000 training frames, so that no machine finishes it before the tests stop it (CI's simulated
    the tiny profile's 304 frames in 1.0 s, inside the tests' one-second wait)."""
    return subprocess.Popen([PY, "-m", "mmx_bench.warm", "run", str(sock), PY, "-m", "mmx_bench", "data", "simulate",
                             "--profile", "tiny", "--train", "20000", "--out", str(out)], cwd=REPO_ROOT,
                            env={**os.environ, "PYTHONHASHSEED": "0"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def wait_for_a_command(server_pid: int) -> int:
    deadline = time.time() + 30
    while not commands_of(server_pid) and time.time() < deadline:
        time.sleep(0.05)
    (command,) = commands_of(server_pid)
    return command


def test_a_stopping_server_stops_its_commands_and_reports_how_they_ended(tmp_path) -> None:
    sock = tmp_path / "own.sock"
    own = serve(sock)
    client = simulate(sock, tmp_path / "sim")
    wait_for_a_command(own.pid)
    own.terminate()
    assert client.wait(timeout=30) == -signal.SIGTERM  # the command's end, passed on to the client
    assert own.wait(timeout=30) == 0 and not sock.exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_an_interrupted_client_stops_its_command(server, tmp_path, sig) -> None:
    """Ctrl-C is forwarded and the client ends as the command did (by SIGINT, as a fresh Python process
    does); a client killed outright closes its socket, and the server stops the command."""
    client = simulate(server.sock, tmp_path / "sim")
    command = wait_for_a_command(server.pid)
    time.sleep(1.0)  # into the simulation
    client.send_signal(sig)
    client.wait(timeout=30)
    deadline = time.time() + 30
    while command in commands_of(server.pid) and time.time() < deadline:
        time.sleep(0.05)
    assert command not in commands_of(server.pid), "the command ran on after its client was stopped"
    if sig == signal.SIGINT:
        assert client.returncode == -signal.SIGINT, client.stderr.read()[-2000:]
        assert "KeyboardInterrupt" in client.stderr.read()  # the command's own traceback, as in a fresh process
    assert not (tmp_path / "sim" / "manifest.json").exists()


def test_a_malformed_request_is_refused_and_the_server_serves_on(server) -> None:
    import socket

    for junk in (b"", b"\x00\x00\x00\x05{}", b"\x00\x00\x00\x02[]"):
        with socket.socket(socket.AF_UNIX) as conn:
            conn.connect(str(server.sock))
            conn.sendall(junk)
            conn.shutdown(socket.SHUT_WR)
            conn.recv(4096)
    proc = run(["networks"], server.sock)
    assert proc.returncode == 0 and "lidar_only" in proc.stdout and "fresh process" not in proc.stderr


def test_ddp_through_the_server_starts_its_second_rank_as_a_fresh_command_would(server, tmp_path, tiny_dataset) -> None:
    """Lightning starts rank 1 as `python -m <__main__'s module> ARGS`: the child must look like `-m mmx_bench`."""
    from mmx_bench import tracking

    env = {**os.environ, "PYTHONHASHSEED": "0", "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db",
           "MMX_RUNS_DIR": str(tmp_path / "runs"), "MMX_THREADS": "1"}
    proc = subprocess.run([PY, "-m", "mmx_bench.warm", "run", str(server.sock), PY, "-m", "mmx_bench", "train",
                           "lidar_only", "--profile", "tiny-ddp", "--data", str(tiny_dataset)], cwd=REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "MEMBER: 2/2" in proc.stdout + proc.stderr and "fresh process" not in proc.stderr
    runs = tracking.find_runs(tracking.client(env["MLFLOW_TRACKING_URI"]), "mmx-tiny-ddp", "",
                              ("FINISHED", "RUNNING", "FAILED", "KILLED"))
    assert [(r.info.status, r.data.params["train.strategy"]) for r in runs] == [("FINISHED", "ddp")]
