"""Help, a config error and a cv-only replay start without torch: only a learnt model imports it.
Numba, too, loads only once two aircraft are compared."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TLOG = "replay_logs/uas_head_on.tlog"
# The command runs in a fresh interpreter, in-process there, so that sys.modules can be read after it.
PROBE = """
import sys
from utm_predict import cli
try:
    status = cli.main(sys.argv[1:])
except SystemExit as exit:
    status = exit.code
print(f"exit {status} torch {'torch' in sys.modules} numba {'numba' in sys.modules}")
"""


@pytest.mark.slow
@pytest.mark.parametrize(("args", "status", "numba"), [
    (["--help"], 0, False),
    (["run", "--help"], 0, False),
    (["worker", "--help"], 0, False),
    (["replay", TLOG, "--set", "samples=-1"], 2, False),
    (["replay", TLOG, "--set", "predictor=cv", "--alerts", "-"], 0, True),
], ids=["help", "run-help", "worker-help", "config-error", "cv-replay"])
def test_the_command_imports_no_torch(args: list[str], status: int, numba: bool) -> None:
    done = subprocess.run([sys.executable, "-c", PROBE, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.stdout.splitlines()[-1] == f"exit {status} torch False numba {numba}", done.stderr


@pytest.mark.slow
def test_a_replay_runs_where_no_compiled_code_can_be_cached() -> None:
    """Numba finds no cache location it may use here, so the narrow phase is compiled in memory."""
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "IPythonCacheLocator"}
    done = subprocess.run([sys.executable, "-c", PROBE, "replay", TLOG, "--set", "predictor=cv", "--alerts", "-"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert done.stdout.splitlines()[-1] == "exit 0 torch False numba True", done.stderr
    assert "alerts: raised 1," in done.stderr, done.stderr


@pytest.mark.slow
@pytest.mark.parametrize("args", [["--help"], ["run", "--help"], ["gateway", "--help"], ["alerts", "--help"],
                                  ["worker", "--help"], ["replay", TLOG, "--set", "predictor=cv", "--alerts", "-"]],
                         ids=["help", "run-help", "gateway-help", "alerts-help", "worker-help", "cv-replay"])
def test_only_the_cluster_commands_import_nats(args: list[str]) -> None:
    """The cluster's NATS client is loaded only by a cluster command that runs."""
    probe = PROBE.replace("torch {'torch' in sys.modules} numba {'numba' in sys.modules}",
                          "nats {'nats' in sys.modules}")
    done = subprocess.run([sys.executable, "-c", probe, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.stdout.splitlines()[-1] == "exit 0 nats False", done.stderr
