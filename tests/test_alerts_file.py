"""The alerts file across a crash: a torn last line is continued on a fresh line, and the alerts an
earlier run left open are closed with `reason: restart` (the sink alone, a replay killed mid-alert,
and a live daemon restarted with no traffic)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from utm_predict import config
from utm_predict.alerts import MAX_LINE_BYTES, AlertManager, JsonlSink
from utm_predict.conflict import Conflict, ConflictSet
from utm_predict.core import AircraftId

ROOT = Path(__file__).resolve().parents[1]
HEAD_ON = ROOT / "replay_logs" / "uas_head_on.tlog"
HEAD_ON_FIRST_MESSAGE = 1_767_225_600.0  # replay_logs/README.md: the uas_* scenes start at T0
CFG = config.load(overrides=["hysteresis.raise_after_s=0"])
T0 = 1_767_225_600.0
FIGURES = ("probability", "time_to_los_s", "earliest_time_to_los_s", "min_horizontal_m", "min_vertical_m",
           "current_los")
DEADLINE_S = 60.0


def _record(event: str, alert_id: str, level: str = "caution", t: float = T0, pair=("A1B2C3", "sys1"),
            **extra) -> str:
    record = {"time": t, "event": event, "level": level, "aircraft": list(pair), "probability": 0.5,
              "time_to_los_s": 30.0, "earliest_time_to_los_s": 25.0, "min_horizontal_m": 100.0,
              "min_vertical_m": 10.0, "predictor": "cv", "current_los": False, "alert_id": alert_id,
              "classes": ["light", "uav"], **extra}
    return json.dumps(record)


def _manager(path: Path) -> AlertManager:
    return AlertManager(CFG.alert_levels, CFG.alert_levels_uas, CFG.hysteresis, [JsonlSink(str(path))])


def _conflict(pair=("A1B2C3", "sys1")) -> ConflictSet:
    aircraft = (AircraftId.from_text(pair[0]), AircraftId.from_text(pair[1]))
    # Meets the default caution level.
    return ConflictSet.of([Conflict(aircraft, (15.0,) * 9, 10, 100.0, 10.0, False, False)])


def _lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8", errors="replace").split("\n")


def test_a_torn_last_line_is_continued_on_a_fresh_line(tmp_path: Path) -> None:
    path = tmp_path / "alerts.jsonl"
    whole = _record("raised", "00000001")
    torn = _record("updated", "00000001", "warning")[:57]  # the power went mid-write
    path.write_text(whole + "\n" + torn)
    manager = _manager(path)
    manager.update(T0 + 10, _conflict(("B00001", "B00002")), lambda a: "cv")
    lines = _lines(path)
    assert lines[:2] == [whole, torn] and lines[-1] == ""
    assert [json.loads(line)["event"] for line in lines[2:-1]] == ["cleared", "raised"]
    manager.close(T0 + 11)


@pytest.mark.parametrize("content", ["", "{}\n", _record("cleared", "00000001") + "\n"])
def test_a_whole_file_is_continued_without_a_blank_line(tmp_path: Path, content: str) -> None:
    path = tmp_path / "alerts.jsonl"
    path.write_text(content)
    manager = _manager(path)
    manager.update(T0, _conflict(), lambda a: "cv")
    manager.close(T0 + 1)
    assert "\n\n" not in path.read_text() and json.loads(_lines(path)[-2])["event"] == "raised"


def test_a_missing_file_is_created(tmp_path: Path) -> None:
    path = tmp_path / "alerts.jsonl"
    manager = _manager(path)
    manager.update(T0, _conflict(), lambda a: "cv")
    manager.close(T0 + 1)
    assert [json.loads(line)["event"] for line in _lines(path)[:-1]] == ["raised"]


def test_open_alerts_are_closed_at_the_first_cycle_before_its_events(tmp_path: Path) -> None:
    path = tmp_path / "alerts.jsonl"
    earlier = [
        _record("raised", "aaaa0001", pair=("A00001", "A00002")),
        json.dumps({"time": T0 + 1, "event": "identity_conflict", "aircraft": ["A00003", "A00003~2"],
                    "apart_m": 900.0}),
        _record("raised", "aaaa0002", pair=("A00001", "A00003"), t=T0 + 2),
        _record("updated", "aaaa0001", "warning", t=T0 + 3, pair=("A00001", "A00002")),
        _record("cleared", "aaaa0002", t=T0 + 4, pair=("A00001", "A00003"), reason="resolved"),
        "",
        _record("raised", "aaaa0003", pair=("sys4", "sys5"), t=T0 + 5),
        # Another pair's alert with the same 32-bit id: its clear is not this one's.
        _record("raised", "aaaa0003", pair=("sys7", "sys8"), t=T0 + 6),
        _record("cleared", "aaaa0003", pair=("sys7", "sys8"), t=T0 + 7, reason="resolved"),
    ]
    path.write_text("\n".join(earlier) + "\n")
    manager = _manager(path)
    restarted_at = T0 + 3600
    TRACKED = {AircraftId.adsb(0xA00001): "cv", AircraftId.adsb(0xA00002): "cv"}
    events = manager.update(restarted_at, _conflict(("A00001", "A00002")), TRACKED)
    manager.update(restarted_at + 1, _conflict(("A00001", "A00002")), TRACKED)
    written = [json.loads(line) for line in _lines(path)[len(earlier):-1]]
    restart, again = written[:2], written[2:]
    assert [(r["alert_id"], r["aircraft"], r["level"]) for r in restart] == [
        ("aaaa0001", ["A00001", "A00002"], "warning"), ("aaaa0003", ["sys4", "sys5"], "caution")]
    for record in restart:
        assert (record["time"], record["event"], record["reason"]) == (restarted_at, "cleared", "restart")
        assert all(record[k] is None for k in FIGURES)
        assert (record["predictor"], record["classes"]) == ("cv", ["light", "uav"])
        assert list(record)[:len(FIGURES) + 7] == list(json.loads(earlier[0]))  # the usual keys, in order
    # This run's own events follow, and are all it returned; nothing is closed twice.
    assert [(r["event"], r["aircraft"]) for r in again] == [("raised", ["A00001", "A00002"])]
    assert [e.to_dict() for e in events] == again
    manager.close(restarted_at + 2)


def test_unreadable_lines_are_skipped(tmp_path: Path) -> None:
    path = tmp_path / "alerts.jsonl"
    torn_raise = _record("raised", "bbbb0002")[:90]
    lines = [
        _record("raised", "bbbb0001"),
        "not json at all",
        '{"alert_id": "bbbb0001", "event": "cleared"',  # torn clear: the alert is still open
        torn_raise + _record("cleared", "bbbb0003"),  # a torn raise with the next record glued to it
        _record("raised", "bbbb0003"),
        "[" * 20_000 + '"alert_id"' + "]" * 20_000,  # nested deeper than the parser recurses
        '["alert_id", "bbbb0001"]',
        json.dumps({"event": "raised", "alert_id": "bbbb0004", "level": "caution", "aircraft": "A00001"}),
        json.dumps({"event": "raised", "alert_id": 5, "level": "caution", "aircraft": ["A", "B"]}),
    ]
    path.write_bytes("\n".join(lines).encode() + b"\n\xff\xfe\"alert_id\"\x80\n")
    manager = _manager(path)
    manager.update(T0 + 100, ConflictSet.of([]), lambda a: "cv")
    closed = [json.loads(line) for line in _lines(path)[len(lines) + 1:-1]]
    assert [(r["alert_id"], r["reason"]) for r in closed] == [("bbbb0001", "restart"), ("bbbb0003", "restart")]
    manager.close(T0 + 101)


def test_an_overlong_line_is_not_read_as_records(tmp_path: Path) -> None:
    """A line longer than any record of ours is read in pieces; none of them is taken for a record."""
    path = tmp_path / "alerts.jsonl"
    hidden = _record("raised", "cccc0001")
    path.write_text("x" * MAX_LINE_BYTES + hidden + "\n" + "y" * (MAX_LINE_BYTES - 1) + "\n" + hidden + "\n")
    manager = _manager(path)
    manager.update(T0 + 100, ConflictSet.of([]), lambda a: "cv")
    closed = [json.loads(line) for line in _lines(path)[3:-1]]
    assert [r["alert_id"] for r in closed] == ["cccc0001"]  # only the whole line's, once
    manager.close(T0 + 101)


def test_a_large_file_is_streamed(tmp_path: Path) -> None:
    """24,000 alert lines (about 8 MB): read in one pass without holding the file in memory."""
    path = tmp_path / "alerts.jsonl"
    with path.open("w") as f:
        for k in range(8000):
            alert_id = f"{k:08x}"
            f.write(_record("raised", alert_id, t=T0 + k) + "\n")
            f.write(_record("updated", alert_id, "warning", t=T0 + k) + "\n")
            if k % 2000:  # every 2000th alert is left open
                f.write(_record("cleared", alert_id, "warning", t=T0 + k + 1, reason="resolved") + "\n")
    size = path.stat().st_size
    tracemalloc.start()
    try:
        sink = JsonlSink(str(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < size / 10
    sink.close_open_alerts(T0 + 10_000)
    sink.close()
    with path.open("rb") as f:
        f.seek(size)
        closed = [json.loads(line) for line in f]
    assert [(r["alert_id"], r["level"], r["reason"]) for r in closed] == [
        (f"{k:08x}", "warning", "restart") for k in (0, 2000, 4000, 6000)]


def _utm_predict(*args: str, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "utm_predict.cli", *args], text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, **popen)


def _wait_for(condition, what: str, process: subprocess.Popen | None = None):
    """Poll `condition` until it returns something true; fail after a generous deadline."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        if process is not None and process.poll() is not None:
            pytest.fail(f"utm-predict exited with {process.returncode} before {what}")
        time.sleep(0.05)
    pytest.fail(f"no {what} within {DEADLINE_S:.0f} s")


def _records(path: Path) -> list[dict]:
    out = []
    for line in _lines(path) if path.exists() else []:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


@pytest.mark.slow
def test_a_replay_killed_mid_alert_is_closed_by_the_next_start(tmp_path: Path) -> None:
    alerts = tmp_path / "alerts.jsonl"
    # Paced, so that the kill falls between the raise (25 s in) and the clear (92 s in).
    killed = _utm_predict("replay", str(HEAD_ON), "--realtime", "--speed", "4", "--set", "predictor=cv",
                          "--alerts", str(alerts), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        raised = _wait_for(lambda: [r for r in _records(alerts) if r["event"] == "raised"], "raised alert", killed)
    finally:
        killed.kill()
        _, err = killed.communicate(timeout=30)
    assert killed.returncode == -signal.SIGKILL, err
    before = _records(alerts)
    assert not any(r["event"] == "cleared" for r in before), "the replay cleared before it was killed"
    with alerts.open("a") as f:
        f.write('{"time": 1767225640.0, "event": "upd')  # and a line torn by the crash
    torn_lines = len(_lines(alerts))

    rerun = subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay", str(HEAD_ON), "--set",
                            "predictor=cv", "--alerts", str(alerts)], capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    after = [json.loads(line) for line in _lines(alerts)[torn_lines:-1]]
    (alert_id,) = {r["alert_id"] for r in raised}
    restart = after[0]
    assert restart == {**before[-1], **{k: None for k in FIGURES}, "time": HEAD_ON_FIRST_MESSAGE,
                       "event": "cleared", "reason": "restart"}
    assert restart["alert_id"] == alert_id
    # The replay's own alert follows, raised and cleared as it resolves.
    assert [(r["event"], r.get("reason")) for r in after[1:]] == [
        ("raised", None), ("updated", None), ("updated", None), ("loss", None), ("updated", None),
        ("cleared", "resolved")]


@pytest.mark.slow
def test_a_live_restart_closes_open_alerts_without_traffic(tmp_path: Path, free_port) -> None:
    """The live daemon's clock runs on receive time without any message: its first cycle closes them."""
    alerts = tmp_path / "alerts.jsonl"
    alerts.write_text(_record("raised", "dddd0001", pair=("A1B2C3", "sys1")) + "\n")
    daemon = _utm_predict("run", "--connect", f"udpin:127.0.0.1:{free_port()}", "--set", "predictor=cv",
                          "--alerts", str(alerts), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        closed = _wait_for(lambda: [r for r in _records(alerts) if r["event"] == "cleared"], "restart clear", daemon)
    finally:
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=30)
    assert daemon.returncode == 0, err
    (record,) = closed
    assert (record["alert_id"], record["aircraft"], record["level"], record["reason"]) == (
        "dddd0001", ["A1B2C3", "sys1"], "caution", "restart")
    assert isinstance(record["time"], float) and all(record[k] is None for k in FIGURES)
    assert "closed 1 alert(s) an earlier run left open" in err
