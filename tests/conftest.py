"""Shared fixtures: a free loopback port, and a live daemon that is listening before a test sends to it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

# The helper modules beside the tests (uas_scenes, head_on, reports, brute_force_narrow) import by their
# plain names whether pytest is started as `pytest` or as `python -m pytest`, and under any import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))

# A healthy daemon starts in seconds; this only bounds a hung one, and a loaded machine never reaches it.
START_TIMEOUT_S = 300.0


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def free_port():
    """A function giving a loopback port nobody holds: UDP, or TCP with `free_port(socket.SOCK_STREAM)`."""
    return _free_port


class LiveDaemon:
    """A `utm-predict run` process. Its log is read as it comes, so that a full pipe never blocks it."""

    def __init__(self, args: tuple[str, ...]) -> None:
        self.process = subprocess.Popen([sys.executable, "-m", "utm_predict.cli", "run", *args],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._listening = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line)
            if "listening on " in line:  # logged once every link is bound: nothing sent after it is lost
                self._listening.set()
        self._listening.set()  # it exited: wake the waiter, which then reports it

    def wait_listening(self) -> None:
        if not self._listening.wait(START_TIMEOUT_S):
            pytest.fail(f"the daemon did not listen within {START_TIMEOUT_S:.0f} s\n{self.log}")
        if self.process.poll() is not None and not any("listening on " in line for line in self.lines):
            pytest.fail(f"the daemon exited with {self.process.returncode} before listening\n{self.log}")

    @property
    def log(self) -> str:
        return "".join(self.lines)

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> str:
        """Send `sig`, wait for the exit and return the whole log."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
        self.process.wait(timeout_s)
        self._reader.join(timeout_s)
        return self.log


@pytest.fixture
def live_daemon():
    """A function starting `utm-predict run ARGS...` and returning once it listens; a daemon the test
    left running is killed at its end."""
    started: list[LiveDaemon] = []

    def start(*args: str) -> LiveDaemon:
        daemon = LiveDaemon(args)
        started.append(daemon)
        daemon.wait_listening()
        return daemon

    yield start
    for daemon in started:
        if daemon.process.poll() is None:
            daemon.process.kill()
            daemon.process.wait()


@pytest.fixture
def start_cli(tmp_path):
    """A function starting `utm-predict ARGS...` as `name` (its log in tmp_path/NAME.log); whatever the
    test left running is killed at its end."""
    from cli_process import CliProcess
    started: list[CliProcess] = []

    def start(name: str, *args: str) -> CliProcess:
        process = CliProcess(name, list(args), tmp_path / f"{name}.log")
        started.append(process)
        return process

    yield start
    for process in started:
        process.kill()


@pytest.fixture
def nats_server(tmp_path):
    """A real nats-server with JetStream for one test (skips where none is installed)."""
    from nats_server import NatsServer
    server = NatsServer(tmp_path / "nats")
    yield server
    server.close()
