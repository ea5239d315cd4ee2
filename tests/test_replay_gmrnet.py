"""Replays of the committed KBTP recordings with the shipped GMR-net model: the alerts a user would see."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from utm_predict import config
from utm_predict.alerts import MemorySink
from utm_predict.daemon import Daemon
from utm_predict.mavlink.source import open_source
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]


def _replay(tlog: str, tmp_path: Path, *overrides: str) -> list[dict]:
    alerts = tmp_path / "alerts.jsonl"
    args = [sys.executable, "-m", "utm_predict.cli", "replay", str(ROOT / "replay_logs" / tlog),
            "--alerts", str(alerts), "--set", "predictor=gmrnet"]
    for item in overrides:
        args += ["--set", item]
    result = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "predictor gmrnet" in result.stdout
    return [json.loads(line) for line in alerts.read_text().splitlines()]


def _alert_active_at(events: list[dict], pair: tuple[str, str], time: float) -> dict | None:
    """The `raised` event of the pair's alert that is live at `time`, if any."""
    live = None
    for event in events:
        if tuple(event["aircraft"]) != pair or event["time"] > time:
            continue
        if event["event"] == "raised":
            live = event
        elif event["event"] == "cleared":
            live = None
    return live


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [(), ("separation.horizontal_m=1852", "separation.vertical_m=152.4")],
                         ids=["default thresholds", "1 nmi / 500 ft"])
def test_departure_through_the_downwind_is_alerted_before_the_loss_of_separation(tmp_path, overrides):
    # replay_logs/README.md: A5D0F6 climbs out through AB2B09's downwind; separation is lost at
    # 1767271253 (frame 45653) at the default thresholds, earlier at the wider ones. Both have
    # two minutes of history, so both are inside the model's domain and GMR-net predicts them.
    events = _replay("encounter_7days4_g146.tlog", tmp_path, *overrides)
    raised = _alert_active_at(events, ("A5D0F6", "AB2B09"), 1767271253)
    assert raised is not None, "no alert live when separation was lost"
    assert raised["predictor"] == "gmrnet"
    assert 1767271253 - raised["time"] >= 20, "raised too late to act on"
    if not overrides:
        # They part vertically after 45665; within 1 nmi / 500 ft they stay until the file ends.
        cleared = [e for e in events if e["event"] == "cleared" and tuple(e["aircraft"]) == ("A5D0F6", "AB2B09")
                   and e["time"] > 1767271253]
        assert cleared, "the alert never cleared after the aircraft separated"


@pytest.mark.slow
def test_parked_and_taxiing_aircraft_raise_no_alert(tmp_path):
    assert _replay("ground_7days1_g104.tlog", tmp_path) == []


def test_extra_alert_settings_on_one_replay_match_separate_replays():
    # The alert-quality benchmark scores many settings on one replay's predictions: each set
    # must alert exactly as a daemon running with it alone would.
    tlog = str(ROOT / "replay_logs" / "encounter_7days1_g24.tlog")
    wide = ["separation.horizontal_m=1852", "separation.vertical_m=152.4", "hysteresis.clear_after_s=5"]
    settings = [config.load(overrides=["predictor=gmrnet"]), config.load(overrides=["predictor=gmrnet", *wide])]

    def replay(cfg, extra=()):
        sinks = [MemorySink() for _ in range(1 + len(extra))]
        daemon = Daemon(cfg, load_predictor("gmrnet"), sinks=[sinks[0]])
        for other, sink in zip(extra, sinks[1:]):
            daemon.cycle.add_alert_settings(other, [sink])
        with open_source(tlog, daemon.rejects, caps=daemon.ingest.caps) as source:
            for t, msg in source:
                daemon.handle(t, msg)
        daemon.finish()
        return [sink.events for sink in sinks]

    together = replay(settings[0], settings[1:])
    alone = [replay(cfg)[0] for cfg in settings]
    assert together == alone
    assert len(together[1]) > len(together[0]) > 0  # the wider volume alerts on more pairs
