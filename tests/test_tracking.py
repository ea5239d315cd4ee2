"""Tracks: smoothing, the 1 Hz history a predictor reads, and bad reports that must not corrupt a track."""

from __future__ import annotations

import math

import numpy as np
import pytest

from utm_predict import config
from utm_predict.airspace import AirspaceRules
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.core import Observation
from utm_predict.rejects import Rejects
from utm_predict.tracking import TrackTable

CFG = config.load()
T0 = 1_767_225_600.0
A1B2C3 = AircraftId.adsb(0xA1B2C3)


def _table(max_aircraft: int | None = None) -> tuple[TrackTable, Rejects]:
    rejects = Rejects()
    tracking = CFG.tracking if max_aircraft is None else CFG.tracking.replaced(max_aircraft=max_aircraft)
    return TrackTable(tracking, CFG.identity, AirspaceRules.from_config(CFG), rejects), rejects


def _obs(t: float, position, velocity=None, aircraft_id: AircraftId = A1B2C3) -> Observation:
    v = None if velocity is None else np.asarray(velocity, float)
    return Observation(aircraft_id, T0 + t, np.asarray(position, float), v, "adsb", AircraftClass.UNKNOWN)


START = np.array([-3000.0, 1000.0, 300.0])
VELOCITY = np.array([40.0, -10.0, 2.0])


def _line(t):
    return START + np.multiply.outer(t, VELOCITY)


def test_filter_beats_raw_reports_on_a_noisy_straight_line() -> None:
    table, _ = _table()
    rng = np.random.default_rng(1)
    t = np.arange(120.0) + 0.3
    sigma = [CFG.tracking.measurement_noise_horizontal_m] * 2 + [CFG.tracking.measurement_noise_vertical_m]
    noise = rng.normal(size=(len(t), 3)) * sigma
    filtered = []
    for ti, z in zip(t, _line(t) + noise):
        assert table.update(_obs(ti, z))
        filtered.append(table.track(A1B2C3).position.copy())
    late = slice(20, None)  # after the filter has settled
    raw_rms = np.sqrt(np.mean(noise[late] ** 2))
    filtered_rms = np.sqrt(np.mean((np.array(filtered)[late] - _line(t)[late]) ** 2))
    assert filtered_rms < 0.8 * raw_rms
    np.testing.assert_allclose(table.track(A1B2C3).velocity, VELOCITY, atol=5.0)


def test_snapshot_is_a_complete_one_hertz_history_of_the_line() -> None:
    table, _ = _table()
    for ti in np.arange(15.0) + 0.4:  # reports between whole seconds
        table.update(_obs(ti, _line(ti), VELOCITY))
    now = T0 + 14.7
    snap = table.snapshot(now)
    assert snap.ids == [A1B2C3] and snap.time == now
    assert snap.positions.shape == (1, 11, 3)
    assert snap.complete.tolist() == [True]
    np.testing.assert_allclose(snap.positions[0], _line(14.7 - 10 + np.arange(11)), atol=0.5)
    np.testing.assert_allclose(snap.velocities[0], VELOCITY, atol=0.1)
    assert not snap.airspace.on_ground[0]


def test_young_track_is_incomplete_and_back_extrapolated() -> None:
    table, _ = _table()
    for ti in [0.0, 1.0, 2.0]:
        table.update(_obs(ti, _line(ti), VELOCITY))
    snap = table.snapshot(T0 + 2.0)
    assert snap.complete.tolist() == [False]
    # Seconds before the first report continue the track backwards at its velocity.
    np.testing.assert_allclose(snap.positions[0], _line(np.arange(-8.0, 3.0)), atol=0.5)


def test_history_is_incomplete_for_ten_seconds_after_a_gap() -> None:
    table, _ = _table()
    complete = {}
    for ti in np.arange(40.0):
        if not 20 < ti < 25:  # 5 s of silence
            table.update(_obs(ti, _line(ti), VELOCITY))
        complete[ti] = bool(table.snapshot(T0 + ti).complete[0])
    # Up to 2 s of silence is tolerated; after the gap, 10 s of real history are needed again.
    assert [ti for ti, ok in complete.items() if ok] == [*np.arange(10.0, 23.0), *np.arange(35.0, 40.0)]


def test_silent_track_goes_incomplete_then_is_pruned() -> None:
    table, _ = _table()
    for ti in np.arange(20.0):
        table.update(_obs(ti, _line(ti), VELOCITY))
    assert not table.snapshot(T0 + 25.0).complete[0]  # last 6 s extrapolated
    assert table.prune(T0 + 19 + CFG.tracking.drop_after_s) == []
    assert table.prune(T0 + 19.5 + CFG.tracking.drop_after_s) == [A1B2C3]
    assert len(table) == 0 and len(table.snapshot(T0 + 60.0)) == 0


def test_duplicate_and_out_of_order_reports_are_counted_and_ignored() -> None:
    table, rejects = _table()
    for ti in range(5):
        table.update(_obs(float(ti), _line(ti), VELOCITY))
    before = table.track(A1B2C3).kf.x.copy()
    assert not table.update(_obs(4.0, _line(4), VELOCITY))  # the same report again
    assert not table.update(_obs(2.5, _line(2.5)))
    np.testing.assert_array_equal(table.track(A1B2C3).kf.x, before)
    assert rejects.counts == {"duplicate report": 1, "out-of-order report": 1}


def test_a_report_at_the_same_instant_from_elsewhere_is_judged_by_its_position() -> None:
    """Same time, another place: not a duplicate. 866 m away at once is no jitter; 20 m away is
    another receiver's fix of the same aircraft, and counts."""
    table, rejects = _table()
    for ti in range(5):
        table.update(_obs(float(ti), _line(ti), VELOCITY))
    before = table.track(A1B2C3).kf.x.copy()
    assert not table.update(_obs(4.0, _line(4) + 500.0, VELOCITY))
    np.testing.assert_array_equal(table.track(A1B2C3).kf.x, before)
    assert rejects.counts == {"implausible jump": 1}
    assert table.update(_obs(4.0, _line(4) + [20.0, 0.0, 0.0], VELOCITY))
    assert 0.0 < table.track(A1B2C3).position[0] - _line(4)[0] < 20.0


def test_impossible_jump_is_gated_and_the_track_carries_on() -> None:
    table, rejects = _table()
    for ti in range(10):
        table.update(_obs(float(ti), _line(ti)))
    assert not table.update(_obs(10.0, _line(10) + [1450.0, 0.0, 0.0]))  # 1.45 km in 1 s
    assert not table.update(_obs(11.0, _line(11) + [0.0, 0.0, -20_000.0]))
    assert table.update(_obs(12.0, _line(12)))
    assert rejects.counts["implausible jump"] == 2
    np.testing.assert_allclose(table.track(A1B2C3).position, _line(12), atol=20.0)


def test_a_bad_first_fix_does_not_lock_the_track_out() -> None:
    table, rejects = _table()
    table.update(_obs(0.0, _line(0) + [30_000.0, 0.0, 0.0]))  # first fix 30 km off
    accepted = [table.update(_obs(float(ti), _line(ti))) for ti in range(1, 15)]
    assert not accepted[0] and all(accepted[-5:])
    assert rejects.counts["implausible jump"] == accepted.index(True)
    track = table.track(A1B2C3)
    np.testing.assert_allclose(track.position, _line(14), atol=30.0)
    np.testing.assert_allclose(track.velocity[:2], VELOCITY[:2], atol=5.0)


def test_scattered_outliers_do_not_move_a_good_track() -> None:
    table, rejects = _table()
    rng = np.random.default_rng(3)
    for ti in range(30):
        table.update(_obs(float(ti), _line(ti)))
        # A second source of garbage for the same address, far away and never self-consistent.
        table.update(_obs(ti + 0.5, _line(ti + 0.5) + rng.uniform(5_000, 20_000, 3) * rng.choice([-1, 1], 3)))
    assert rejects.counts["implausible jump"] == 30
    np.testing.assert_allclose(table.track(A1B2C3).position, _line(29), atol=20.0)


def test_non_finite_report_is_rejected() -> None:
    table, rejects = _table()
    assert not table.update(_obs(0.0, [np.nan, 0.0, 0.0]))
    assert len(table) == 0 and rejects.total == 1


def test_velocity_reports_settle_the_velocity_at_once() -> None:
    table, _ = _table()
    table.update(_obs(0.0, _line(0.0), VELOCITY))
    assert np.linalg.norm(table.track(A1B2C3).velocity - VELOCITY) < 1.0


def test_a_fast_aircraft_without_velocity_reports_takes_its_velocity_from_its_first_positions() -> None:
    """190 m/s, reports 2 s apart without velocity: each one is 380 m from where a track at rest expects it."""
    table, rejects = _table()
    fast = np.array([190.0, 0.0, 0.0])
    for ti in (0.0, 2.0):
        assert table.update(_obs(ti, START + ti * fast))
    np.testing.assert_allclose(table.track(A1B2C3).velocity, fast, atol=0.2)
    for ti in (4.0, 6.0):
        assert table.update(_obs(ti, START + ti * fast))
    assert rejects.total == 0
    np.testing.assert_allclose(table.track(A1B2C3).position, START + 6.0 * fast, atol=1.0)


def test_on_ground_needs_both_slow_and_low() -> None:
    table, _ = _table()
    taxi, hover, take_off = AircraftId.adsb(0x7A0001), AircraftId.adsb(0x7A0002), AircraftId.adsb(0x7A0003)
    cases = {taxi: ([0, 0, 2.0], [5.0, 0, 0]), hover: ([0, 0, 120.0], [0.0, 0, 0]),
             take_off: ([0, 0, 5.0], [35.0, 0, 0])}
    for ti in (0.0, 1.0):
        for aircraft_id, (p, v) in cases.items():
            table.update(_obs(ti, np.asarray(p) + ti * np.asarray(v), v, aircraft_id=aircraft_id))
    snap = table.snapshot(T0 + 1.0)
    assert dict(zip(snap.ids, snap.airspace.on_ground.tolist())) == {hover: False, taxi: True, take_off: False}


def test_snapshot_stacks_a_thousand_tracks() -> None:
    table, _ = _table(max_aircraft=1000)
    rng = np.random.default_rng(0)
    start = rng.uniform(-50_000, 50_000, (1000, 3))
    velocity = rng.normal(0, 40, (1000, 3))
    for ti in range(12):
        for k in range(1000):
            table.update(_obs(ti + 0.1 * (k % 10), start[k] + ti * velocity[k], velocity[k],
                              aircraft_id=AircraftId.adsb(k)))
    snap = table.snapshot(T0 + 12.0)
    assert snap.positions.shape == (1000, 11, 3) and snap.complete.all()
    k = snap.ids.index(AircraftId.adsb(0x2A))
    assert snap.positions[k, -1] == pytest.approx(start[42] + (12.0 - 0.2) * velocity[42], abs=1.0)


@pytest.mark.parametrize("source, accuracy_m, splits", [("remote_id", 10.0, True), ("adsb", math.nan, False)],
                         ids=["declared 10 m", "adsb, no accuracy"])
def test_a_split_needs_evidence_beyond_the_accuracy_the_reports_declare(source, accuracy_m, splits) -> None:
    """A second stream 80 m aside at the same instants: two aircraft when the reports declare 10 m
    (95 %), one jittering one under ADS-B's few hundred metres."""
    table, _ = _table()
    for ti in range(12):
        for offset in (0.0, 80.0):
            table.update(Observation(AircraftId.remote_id("1581F5FKD") if source == "remote_id" else A1B2C3, T0 + ti,
                                     _line(ti) + [0.0, offset, 0.0], VELOCITY, source, AircraftClass.UAV,
                                     horizontal_accuracy_m=accuracy_m))
    assert table.identity_conflicts_total == (1 if splits else 0)
    assert len(table) == (2 if splits else 1)
