"""A `utm-predict` command as a subprocess, its log in a file (a full pipe never blocks it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Bounds a hung process only; a healthy one logs what is waited for in seconds.
WAIT_S = 300.0


class CliProcess:
    def __init__(self, name: str, args: list[str], log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "w")
        self.process = subprocess.Popen([sys.executable, "-m", "utm_predict.cli", *args], cwd=ROOT,
                                        stdout=subprocess.DEVNULL, stderr=self._log,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})

    @property
    def log(self) -> str:
        return self.log_path.read_text()

    def wait_for(self, text: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while text not in self.log:
            assert self.process.poll() is None, f"{self.name} exited\n{self.log}"
            assert time.monotonic() < deadline, f"{self.name} never logged {text!r}\n{self.log}"
            time.sleep(0.1)

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Send `sig` (if still running) and wait: the exit status."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
        code = self.process.wait(WAIT_S)
        self._log.close()
        return code

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
