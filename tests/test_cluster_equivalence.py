"""One airspace on three workers gives the single daemon's answer: a recording over several cells,
with a conflict whose pair crosses a cell boundary while alerted, published by `gateway --tlog`,
handled by three `worker`s and written by `alerts`, holds exactly the alert lines of `replay`
(only alert_id may differ). All against a real nats-server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

pytest.importorskip("nats")
pytest.importorskip("h3")

from cluster_scenes import spread_crossing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = ("predictor=cv",)
WAIT_S = 300.0  # bounds a hung process only
COMPARED = ("time", "event", "level", "aircraft", "probability", "time_to_los_s", "earliest_time_to_los_s",
            "min_horizontal_m", "min_vertical_m", "predictor", "current_los", "classes", "reason")


def _cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "utm_predict.cli", *args,
                           *(a for s in SETTINGS for a in ("--set", s))],
                          cwd=ROOT, capture_output=True, text=True, timeout=WAIT_S,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, **kwargs)


def _events(path: Path) -> list[tuple]:
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    return sorted(tuple(json.dumps(line.get(k)) for k in COMPARED) for line in lines)


@pytest.mark.slow
def test_three_workers_alert_as_one_replay_of_a_recording_over_several_cells(nats_server, start_cli, tmp_path):
    tlog = spread_crossing().write(tmp_path / "spread_crossing.tlog")
    replayed = tmp_path / "replay.jsonl"
    done = _cli("replay", str(tlog), "--alerts", str(replayed))
    assert done.returncode == 0, done.stderr
    expected = _events(replayed)
    pairs = Counter((json.loads(e[3])[0], json.loads(e[1])) for e in expected)
    assert pairs[("B00001", "raised")] == 1 and len({e[3] for e in expected}) == 10

    workers = [start_cli(f"w{k}", "worker", "--nats", nats_server.url, "--name", f"w{k}",
                         *(a for s in SETTINGS for a in ("--set", s))) for k in range(3)]
    try:
        for worker in workers:
            worker.wait_for(f"worker {worker.name} ready")
        published = _cli("gateway", "--tlog", str(tlog), "--nats", nats_server.url)
        assert published.returncode == 0, published.stderr
        written = tmp_path / "cluster.jsonl"
        consumed = _cli("alerts", "--nats", nats_server.url, "--out", str(written), "--until-ended")
        assert consumed.returncode == 0, consumed.stderr
        holders = [w.name for w in workers if "took cell" in w.log]
        assert len(holders) >= 2, "the cells were shared between the workers"
    finally:
        for worker in workers:
            worker.stop()
    assert _events(written) == expected
