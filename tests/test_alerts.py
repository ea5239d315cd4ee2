"""Alert lifecycle: one raise per episode, level changes, hysteresis, and the JSON-lines record."""

from __future__ import annotations

import gc
import json
import logging

import pytest

from utm_predict import config
from utm_predict.alerts import AlertManager, JsonlSink, LogSink, MemorySink
from utm_predict.conflict import Conflict, ConflictSet
from utm_predict.core import AircraftId

# Pinned, so the lifecycle is tested whatever the shipped defaults:
# caution p ≥ 0.2 within 120 s, warning p ≥ 0.5 within 60 s; clear below 0.1 for 5 s.
PINNED = ("[{name: caution, min_probability: 0.2, max_time_to_los_s: 120}, "
          "{name: warning, min_probability: 0.5, max_time_to_los_s: 60}]")
LEVELS = [f"alert_levels={PINNED}", f"alert_levels_uas={PINNED}"]
HYSTERESIS = ["hysteresis.clear_probability_factor=0.5", "hysteresis.clear_after_s=5", "hysteresis.raise_after_s=0"]
CFG = config.load(overrides=[*LEVELS, *HYSTERESIS])
T0 = 1_767_225_600.0
A1B2C3, SYS1 = PAIR = (AircraftId.adsb(0xA1B2C3), AircraftId.own_uav(1))


SAMPLE_PAIRS = 10_000


def _record(p: float, t_los: float = 40.0, pair=PAIR, current: bool = False, uas: bool = False) -> Conflict:
    """A share p of the sample pairs first losing separation at t_los (judged on the UAS minima if `uas`)."""
    losing = SAMPLE_PAIRS if current else round(p * SAMPLE_PAIRS)
    return Conflict(pair, (0.0 if current else t_los,) * losing, SAMPLE_PAIRS, 140.24, 12.46, current, uas)


def _conflict(p: float, t_los: float = 40.0, pair=PAIR, current: bool = False, uas: bool = False) -> ConflictSet:
    """That pair alone."""
    return ConflictSet.of([_record(p, t_los, pair, current, uas)])


NONE = ConflictSet.of([])


def _manager(*sinks) -> AlertManager:
    return AlertManager(CFG.alert_levels, CFG.alert_levels_uas, CFG.hysteresis, list(sinks))


def _run(manager: AlertManager, probabilities, predictor_of=None, t_los: float = 40.0):
    """Feed one conflict per second (None: the pair is absent), its loss `t_los` away at the first and
    coming a second nearer each second, as predicted; (second, event, level) of each event."""
    out = []
    for k, p in enumerate(probabilities):
        conflicts = NONE if p is None else _conflict(p, t_los - k)
        for e in manager.update(T0 + k, conflicts, predictor_of or {A1B2C3: "gmrnet", SYS1: "gmrnet"}):
            out.append((k, e.event, e.level))
    return out


def test_raise_update_clear_lifecycle() -> None:
    events = _run(_manager(), [0.1, 0.3, 0.3, 0.8, 0.8, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, None])
    assert events == [(1, "raised", "caution"), (3, "updated", "warning"), (10, "cleared", "warning")]


def test_probability_hovering_at_the_threshold_does_not_flap() -> None:
    hovering = [0.21, 0.19, 0.22, 0.18, 0.2, 0.17, 0.23, 0.16, 0.19, 0.21] * 3
    assert _run(_manager(), hovering) == [(0, "raised", "caution")]


def test_brief_dropouts_do_not_clear_an_alert() -> None:
    seq = [0.6, None, None, 0.6, 0.05, 0.05, 0.05, 0.6, None, None, None, None]
    assert _run(_manager(), seq) == [(0, "raised", "warning")]


def test_level_falls_only_after_holding_below() -> None:
    seq = [0.6, 0.45, 0.55, 0.45, 0.45, 0.45, 0.45, 0.45, 0.45]
    assert _run(_manager(), seq) == [(0, "raised", "warning"), (8, "updated", "caution")]


def test_time_to_loss_decides_the_level() -> None:
    assert _run(_manager(), [0.9], t_los=90.0) == [(0, "raised", "caution")]  # warning needs ≤ 60 s
    assert _run(_manager(), [0.9], t_los=130.0) == []


def test_current_loss_is_the_most_severe_level() -> None:
    manager = _manager()
    raised, loss = manager.update(T0, _conflict(0.01, current=True), lambda a: "cv")
    assert (raised.event, raised.level, raised.current_los, raised.time_to_los_s) == ("raised", "warning", True, 0.0)
    assert (loss.event, loss.level, loss.time_to_los_s, loss.probability) == ("loss", "warning", 0.0, 1.0)


def test_each_episode_gets_its_own_stable_id() -> None:
    def ids():
        sink = MemorySink()
        manager = _manager(sink)
        _run(manager, [0.6] + [None] * 6 + [0.6])
        return [e.alert_id for e in sink.events]

    first = ids()
    assert len(first) == 3 and first[0] == first[1] != first[2]  # raised, cleared; raised again
    assert ids() == first  # a replay of the same input gives the same ids


def test_mixed_predictors_are_named_together() -> None:
    (event,) = _manager().update(T0, _conflict(0.7), {A1B2C3: "gmrnet", SYS1: "cv"})
    assert event.predictor == "cv+gmrnet"


def test_jsonl_record_has_the_documented_keys_in_order(tmp_path) -> None:
    path = tmp_path / "alerts.jsonl"
    path.write_text('{"earlier": "run"}\n')
    manager = _manager(JsonlSink(str(path)))
    manager.update(T0 + 12.0, _conflict(0.64127, 37.0), {A1B2C3: "gmrnet", SYS1: "gmrnet"})
    # Written and flushed before close: a crash now would lose nothing.
    lines = path.read_text().splitlines()
    assert lines[0] == '{"earlier": "run"}' and len(lines) == 2
    record = json.loads(lines[1])
    assert list(record) == ["time", "event", "level", "aircraft", "probability", "time_to_los_s",
                            "earliest_time_to_los_s", "min_horizontal_m", "min_vertical_m", "predictor",
                            "current_los", "alert_id", "classes"]
    assert record == {"time": T0 + 12.0, "event": "raised", "level": "warning", "aircraft": ["A1B2C3", "sys1"],
                      "probability": 0.641, "time_to_los_s": 37.0, "earliest_time_to_los_s": 37.0,
                      "min_horizontal_m": 140.2, "min_vertical_m": 12.5, "predictor": "gmrnet",
                      "current_los": False, "alert_id": record["alert_id"], "classes": ["unknown", "unknown"]}
    assert len(record["alert_id"]) == 8
    manager.close(T0 + 13.0)


def _clear_reason(tracked_at_clear: dict) -> str:
    """Raise at once, then no conflict for the hold time while `tracked_at_clear` are the tracked aircraft."""
    manager = _manager()
    manager.update(T0, _conflict(0.7), {A1B2C3: "cv", SYS1: "cv"})
    events = [e for k in range(1, 7) for e in manager.update(T0 + k, NONE, tracked_at_clear)]
    (cleared,) = events
    assert cleared.event == "cleared"
    return cleared.to_dict()["reason"]


def test_cleared_events_say_why() -> None:
    assert _clear_reason({A1B2C3: "cv", SYS1: "cv"}) == "resolved"
    assert _clear_reason({A1B2C3: "cv"}) == "aircraft lost"
    assert _clear_reason({}) == "aircraft lost"  # fewer than two aircraft: the daemon predicts nothing
    manager = _manager()
    manager.update(T0, _conflict(0.7), lambda a: "cv")
    (cleared,) = manager.clear_all(T0 + 1)
    assert cleared.to_dict()["reason"] == "new recording"


def test_only_cleared_records_carry_a_reason() -> None:
    sink = MemorySink()
    _run(_manager(sink), [0.7] + [None] * 6)
    assert [("reason" in e.to_dict(), e.event) for e in sink.events] == [(False, "raised"), (True, "cleared")]


def test_jsonl_to_stdout(capsys) -> None:
    manager = _manager(JsonlSink("-"))
    manager.update(T0, _conflict(0.3), lambda a: "cv")
    manager.close(T0 + 1)
    assert json.loads(capsys.readouterr().out)["event"] == "raised"


def test_log_sink_warns_on_raise_and_informs_on_clear(caplog) -> None:
    manager = _manager(LogSink(logging.getLogger("test.alerts")))
    with caplog.at_level(logging.INFO, logger="test.alerts"):
        _run(manager, [0.7] + [None] * 6)
    assert [r.levelname for r in caplog.records] == ["WARNING", "INFO"]
    assert "A1B2C3" in caplog.records[0].getMessage() and "raised" in caplog.records[0].getMessage()


def test_close_flushes_sinks() -> None:
    sink = MemorySink()
    manager = _manager(sink)
    _run(manager, [0.7])
    manager.close(T0 + 1)
    assert sink.closed and len(sink.events) == 1


def test_levels_are_required() -> None:
    with pytest.raises(ValueError):
        AlertManager((), (), CFG.hysteresis, [])


def _confirming_manager(seconds: float) -> AlertManager:
    cfg = config.load(overrides=[*LEVELS, *HYSTERESIS, f"hysteresis.raise_after_s={seconds}"])
    return AlertManager(cfg.alert_levels, cfg.alert_levels_uas, cfg.hysteresis, [])


def test_raise_waits_for_the_conflict_to_persist() -> None:
    # A one-cycle blip is not raised; a conflict that persists 3 s is, with its level of that moment.
    assert _run(_confirming_manager(3), [0.3, None, 0.3, 0.3, 0.6, 0.6, 0.6]) == [(5, "raised", "warning")]
    # The wait restarts after a cycle without a qualifying conflict.
    assert _run(_confirming_manager(2), [0.3, 0.3, 0.1, 0.3, 0.3, 0.3]) == [(5, "raised", "caution")]


def test_a_loss_of_separation_now_is_raised_without_waiting() -> None:
    manager = _confirming_manager(10)
    events = manager.update(T0, _conflict(1.0, current=True), {A1B2C3: "cv", SYS1: "cv"})
    assert [(e.event, e.level, e.current_los) for e in events] == [("raised", "warning", True),
                                                                    ("loss", "warning", True)]


TRACKED = {A1B2C3: "cv", SYS1: "cv"}


def _feed(manager: AlertManager, conflicts) -> list:
    """One cycle a second of the given conflicts (None: no conflict); every event."""
    return [e for k, c in enumerate(conflicts) for e in manager.update(T0 + k, NONE if c is None else c, TRACKED)]


def test_a_time_to_loss_that_does_not_count_down_is_updated_once_it_is_5_s_off() -> None:
    # The pair does not close as its raise predicted: the figure stays at 40 s while the raise's
    # count-down goes 39, 38, ...; 5 s off, the alert reports the figure again.
    events = _feed(_manager(), [_conflict(0.3, 40.0)] * 12)
    assert [(e.time - T0, e.event, e.time_to_los_s) for e in events] == [
        (0, "raised", 40.0), (5, "updated", 40.0), (10, "updated", 40.0)]


def test_a_jump_of_the_time_to_loss_under_5_s_is_not_reported_and_one_of_5_s_is() -> None:
    events = _feed(_manager(), [_conflict(0.3, 40.0), _conflict(0.3, 39.0 + 4.9), _conflict(0.3, 38.0 - 5.0)])
    assert [(e.time - T0, e.event, e.time_to_los_s) for e in events] == [(0, "raised", 40.0), (2, "updated", 33.0)]


def test_separation_lost_again_within_one_alert_is_a_second_loss() -> None:
    now = _conflict(1.0, current=True)
    events = _feed(_manager(), [now, now, _conflict(0.6, 3.0), now, now])
    assert [(e.time - T0, e.event, e.current_los, e.time_to_los_s) for e in events] == [
        (0, "raised", True, 0.0), (0, "loss", True, 0.0), (2, "updated", False, 3.0), (3, "loss", True, 0.0)]


def test_an_alert_held_at_its_level_by_the_hysteresis_sends_no_figures_until_it_falls() -> None:
    # At warning, then the pair meets only caution, its loss 10 s later than counted: warning is
    # held for the 5 s hold with no figures of its own (no probability 0 or stale time), then falls
    # to caution with the pair as it is.
    events = _feed(_manager(), [_conflict(0.6, 40.0)] + [_conflict(0.3, 50.0 - k) for k in range(7)])
    assert [(e.time - T0, e.event, e.level, e.probability, e.time_to_los_s) for e in events] == [
        (0, "raised", "warning", 0.6, 40.0), (6, "updated", "caution", 0.3, 45.0)]


def test_a_cleared_alert_has_no_time_figures_and_the_pair_s_probability_if_still_predicted() -> None:
    events = _feed(_manager(), [_conflict(0.6, 40.0)] + [_conflict(0.05, 30.0)] * 6)
    cleared = events[-1]
    assert (cleared.event, cleared.reason) == ("cleared", "resolved")
    assert (cleared.probability, cleared.time_to_los_s, cleared.earliest_time_to_los_s) == (0.05, None, None)
    assert (cleared.min_horizontal_m, cleared.current_los) == (140.24, False)
    manager = _manager()
    _feed(manager, [_conflict(0.6, 40.0)])
    (cleared,) = manager.clear_all(T0 + 1)
    assert (cleared.probability, cleared.time_to_los_s, cleared.min_horizontal_m, cleared.current_los) == (
        None, None, None, None)


def test_a_pair_on_the_uas_minima_is_judged_with_the_uas_levels() -> None:
    uas_levels = config.load(overrides=[LEVELS[0], "alert_levels_uas=[{name: caution, min_probability: 0.2, "
                                        "max_time_to_los_s: 30}, {name: warning, min_probability: 0.5, "
                                        "max_time_to_los_s: 10}]"]).alert_levels_uas
    manager = AlertManager(CFG.alert_levels, uas_levels, CFG.hysteresis, [])
    assert manager.levels_of(_conflict(0.9, 40.0)).tolist() == [1]
    assert manager.levels_of(_conflict(0.9, 40.0, uas=True)).tolist() == [-1]
    assert manager.levels_of(_conflict(0.9, 20.0, uas=True)).tolist() == [0]
    # Its clearing threshold is the UAS first level's too: 0.2 x 0.5 within 30 s, and a loss 40 s
    # away is beyond that horizon (the manned one, 120 s, would hold the alert).
    events = _feed(manager, [_conflict(0.9, 20.0, uas=True)] + [_conflict(0.9, 40.0, uas=True)] * 6)
    assert [(e.time - T0, e.event, e.level, e.probability) for e in events] == [
        (0, "raised", "caution", 0.9), (6, "cleared", "caution", 0.0)]


def test_both_level_sets_must_name_the_same_levels() -> None:
    with pytest.raises(ValueError, match="same levels"):
        AlertManager(CFG.alert_levels, CFG.alert_levels[:1], CFG.hysteresis, [])


def test_pairs_alerting_in_the_same_cycles_each_get_the_events_they_would_alone() -> None:
    """One cycle's decisions are taken over all its pairs at once; no pair's events depend on another's."""
    pairs = [(AircraftId.adsb(0xA00000 + k), AircraftId.own_uav(k + 1)) for k in range(5)]
    shares = [[0.3, 0.6, 0.6, None, None, None, None, None, None, 0.3],
              [0.6, 0.45, 0.45, 0.45, 0.45, 0.45, 0.45, 0.45, 0.45, 0.45],
              [None, 0.3, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.6, 0.6],
              [1.0, 1.0, 0.6, 1.0, None, 0.6, 0.6, 0.6, 0.6, 0.6],
              [0.21, 0.19, 0.22, 0.18, 0.2, 0.17, 0.23, 0.16, 0.19, 0.21]]
    tracked = {a: "cv" for pair in pairs for a in pair}

    def cycles(chosen: list[int]) -> list[ConflictSet]:
        return [ConflictSet.of([_record(shares[k][t], 40.0 - 3 * t, pairs[k], current=shares[k][t] == 1.0)
                                for k in chosen if shares[k][t] is not None]) for t in range(10)]

    together, alone, kinds = _manager(), [_manager() for _ in pairs], set()
    for t, conflicts in enumerate(cycles(list(range(len(pairs))))):
        expected = [e for k in range(len(pairs)) for e in alone[k].update(T0 + t, cycles([k])[t], tracked)]
        assert together.update(T0 + t, conflicts, tracked) == expected
        kinds |= {e.event for e in expected}
    assert kinds == {"raised", "updated", "loss", "cleared"}
    assert together.active == {pair: level for manager in alone for pair, level in manager.active.items()}


def test_a_cycle_s_events_come_in_pair_order_whatever_order_the_aircraft_were_first_seen_in() -> None:
    """The pair seen first sorts between two seen later; it clears in the cycle they are raised in,
    no longer in conflict (its aircraft are in none of that cycle's conflicts)."""
    a, b, c, d, e, f = (AircraftId.adsb(0xA00000 + k) for k in range(6))
    tracked = {x: "cv" for x in (a, b, c, d, e, f)}
    manager = _manager()
    manager.update(T0, ConflictSet.of([_record(0.7, pair=(c, d))]), tracked)
    assert all(manager.update(T0 + k, NONE, tracked) == [] for k in range(1, 6))
    events = manager.update(T0 + 6, ConflictSet.of([_record(0.7, pair=(e, f)), _record(0.7, pair=(a, b))]), tracked)
    assert [(ev.event, ev.aircraft) for ev in events] == [("raised", (a, b)), ("cleared", (c, d)), ("raised", (e, f))]


def test_clearing_every_alert_at_once_clears_them_in_pair_order() -> None:
    a, b, e, f = (AircraftId.adsb(0xA00000 + k) for k in (0, 1, 4, 5))
    tracked = {x: "cv" for x in (a, b, e, f)}
    manager = _manager()
    (raised_later,) = manager.update(T0, ConflictSet.of([_record(0.7, pair=(e, f))]), tracked)
    (raised_first,) = manager.update(T0 + 1, ConflictSet.of([_record(0.7, 39.0, pair=(e, f)),
                                                             _record(0.7, pair=(a, b))]), tracked)
    cleared = manager.clear_all(T0 + 2)
    assert [(ev.aircraft, ev.alert_id, ev.reason) for ev in cleared] == [
        ((a, b), raised_first.alert_id, "new recording"), ((e, f), raised_later.alert_id, "new recording")]
    assert manager.active == {}


@pytest.mark.parametrize("enabled", [True, False])
def test_an_update_leaves_the_garbage_collector_as_it_found_it(enabled: bool) -> None:
    """Building a cycle's events holds the collector off; a program that turned it off keeps it off."""
    was = gc.isenabled()
    try:
        gc.enable() if enabled else gc.disable()
        events = _run(_manager(), [0.7, 0.7, None, None, None, None, None, None])
        assert [kind for _, kind, _ in events] == ["raised", "cleared"]
        assert gc.isenabled() == enabled
    finally:
        gc.enable() if was else gc.disable()
