"""Overload is visible and bounded: a full track table, and a live daemon whose cycles overrun."""

from __future__ import annotations

from utm_predict import config, geo
from utm_predict.core import AircraftId
from utm_predict.daemon import Daemon
from utm_predict.web import render_metrics as render
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.predict.registry import load_predictor

from reports import T0, adsb


def test_a_full_track_table_keeps_confirmed_airborne_aircraft_whatever_their_distance(caplog) -> None:
    """Three places: two aircraft flying far out and one parked at the field, all heard for 4 s."""
    cfg = config.load(overrides=["tracking.max_aircraft=3", "predictor=cv"])
    daemon = Daemon(cfg, ConstantVelocityPredictor(), sinks=[])
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    for k in range(5):
        daemon.handle(T0 + k, adsb(frame, 0xA00001, 20_000.0 + 50.0 * k, 0.0))
        daemon.handle(T0 + k, adsb(frame, 0xA00002, -30_000.0 + 50.0 * k, 9000.0))
        daemon.handle(T0 + k, adsb(frame, 0xA00003, 100.0, 0.0, speed_ms=0.0, alt_m=0.0))
    # A new aircraft near the reference takes the parked one's place, not a far one's.
    daemon.handle(T0 + 4.5, adsb(frame, 0xA00004, 500.0, 0.0))
    assert sorted(str(t.aircraft_id) for t in daemon.tracks) == ["A00001", "A00002", "A00004"]
    assert daemon.rejects.counts["track table full: lower-priority track dropped"] == 1
    # A parked newcomer outranks nothing left; once A00004 is confirmed, no newcomer gets in.
    daemon.handle(T0 + 4.6, adsb(frame, 0xA00005, 0.0, 0.0, speed_ms=0.0, alt_m=0.0))
    for k in range(5, 9):
        for icao, east, north in ((0xA00001, 20_000.0, 0.0), (0xA00002, -30_000.0, 9000.0), (0xA00004, 275.0, 0.0)):
            daemon.handle(T0 + k, adsb(frame, icao, east + 50.0 * k, north))
    assert daemon.rejects.total == 2  # every report of the tracked aircraft was taken
    daemon.handle(T0 + 8.5, adsb(frame, 0xA00006, 300.0, 0.0))
    assert sorted(str(t.aircraft_id) for t in daemon.tracks) == ["A00001", "A00002", "A00004"]
    assert daemon.rejects.counts["track table full"] == 2
    assert daemon.rejects.counts["track table full: lower-priority track dropped"] == 1
    assert sum("track table full" in r.getMessage() for r in caplog.records) == 2  # one line per reason


def test_a_live_daemon_whose_cycles_overrun_skips_to_the_clock_and_still_alerts() -> None:
    """Cycles longer than the period (0.1 ms here, so that every real cycle overruns) and a source
    clock 3 s ahead of the reports: the cycles in between are skipped, the reports still reach the
    tracks, and the head-on pair is still alerted before it loses separation."""
    cfg = config.load(overrides=["cycle_s=0.0001", "hysteresis.raise_after_s=0"])
    clock_ahead_s = 3.0
    latest = [T0]
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[], clock=lambda: latest[0] + clock_ahead_s)
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    gap, speed = 4000.0, 50.0  # 1 nmi apart after (4000 - 1852) / 100 = 21.5 s
    raised_at = None
    for k in range(25):
        latest[0] = T0 + k
        for icao, sign in ((0xA1B2C3, 1.0), (0x4D2F10, -1.0)):
            daemon.handle(latest[0], adsb(frame, icao, sign * (-gap / 2 + speed * k), 0.0,
                                           heading_deg=90.0 if sign > 0 else 270.0, speed_ms=speed))
        if raised_at is None and daemon.cycle.pipeline.events["raised"]:
            raised_at = k
    stats = daemon.times
    assert stats.overruns >= stats.count - 1 > 0  # all but the first, which had one aircraft and nothing to do
    assert stats.skipped > 0 and stats.count < 25  # not one cycle per second of reports, let alone per 0.1 ms
    assert daemon.tracks.track(AircraftId.adsb(0xA1B2C3)).time == T0 + 24  # every report reached its track
    assert raised_at is not None and raised_at < 21.5
    assert "cycle overruns" in daemon.stats().status_line(1.0)
    metrics = render(daemon.stats)
    assert f"utm_predict_cycle_overruns_total {float(stats.overruns)}" in metrics
    assert "utm_predict_cycles_skipped_total" in metrics
