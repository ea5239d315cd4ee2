"""Reuse of an aircraft's last GMR-net prediction between cycles, through the daemon's tracker and cycle."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from utm_predict import config
from utm_predict.core import AircraftClass, AircraftId, Observation
from utm_predict.cycle import is_due, rota_phase, scenes, shifted
from utm_predict.daemon import Daemon
from utm_predict.predict.base import PastBatch
from utm_predict.predict.registry import load_predictor

START = 1_767_225_600.0
HISTORY_S = 12  # seconds of reports before the first cycle: the 11 s the model needs
NEWCOMER_FROM_S = 15


def _daemon(every: int, *overrides: str) -> Daemon:
    cfg = config.load(overrides=["predictor=gmrnet", f"prediction.repredict_every={every}",
                                 "prediction.stray_sigmas=3", *overrides])
    return Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[])


class Traffic:
    """Aircraft on straight lines over KBTP at pattern altitude, reported once a second."""

    def __init__(self) -> None:
        self.start: dict[AircraftId, np.ndarray] = {}
        self.velocity: dict[AircraftId, np.ndarray] = {}

    def add(self, icao: int, east_m: float, north_m: float, heading_deg: float) -> AircraftId:
        aircraft = AircraftId.adsb(icao)
        heading = np.radians(heading_deg)
        self.start[aircraft] = np.array([east_m, north_m, 300.0])
        self.velocity[aircraft] = 40.0 * np.array([np.sin(heading), np.cos(heading), 0.0])
        return aircraft

    def turn(self, aircraft: AircraftId, second: int, by_deg: float) -> None:
        """From `second` on, fly `by_deg` to the right of the old heading."""
        position = self.start[aircraft] + second * self.velocity[aircraft]
        c, s = np.cos(np.radians(by_deg)), np.sin(np.radians(by_deg))
        v = self.velocity[aircraft]
        self.velocity[aircraft] = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], 0.0])
        self.start[aircraft] = position - second * self.velocity[aircraft]

    def report(self, daemon: Daemon, second: int) -> None:
        for aircraft in self.start:
            position = self.start[aircraft] + second * self.velocity[aircraft]
            daemon.tracks.update(Observation(aircraft, START + second - 0.5, position, self.velocity[aircraft],
                                             "adsb", AircraftClass.UNKNOWN))


def _cycle(daemon: Daemon, traffic: Traffic, second: int):
    traffic.report(daemon, second)
    return daemon.cycle.predict(daemon.ingest.snapshot(START + second), daemon.ingest.wind_ms)


def _pair(traffic: Traffic) -> list[AircraftId]:
    return [traffic.add(0xA00001, -1500.0, 0.0, 90.0), traffic.add(0xA00002, -1500.0, 1000.0, 90.0)]


def _first_reuse_second(ids: list[AircraftId], every: int) -> int:
    """The first second after the first prediction (at HISTORY_S - 1) at which none of `ids` is due."""
    phases = np.array([rota_phase(a) for a in ids])
    return next(s for s in range(HISTORY_S, HISTORY_S - 1 + every) if not is_due(START + s, 1.0, phases, every).any())


class ModelSpy:
    """Records what the cycle hands the model's scene interface, passing every call on to it."""

    def __init__(self, daemon: Daemon) -> None:
        self.own: list[np.ndarray] = []  # features made, per call
        self.members: list[tuple[PastBatch, np.ndarray, np.ndarray]] = []  # (batch, features, wanted) per call
        predictor = daemon.cycle.predictor
        own_features, predict_members = predictor.own_features, predictor.predict_members

        def recorded_own(batch):
            self.own.append(own_features(batch))
            return self.own[-1]

        def recorded_members(batch, own, wanted, n_samples, rng):
            self.members.append((batch, own.copy(), wanted.copy()))
            return predict_members(batch, own, wanted, n_samples, rng)

        predictor.own_features, predictor.predict_members = recorded_own, recorded_members


def test_one_cycle_rota_is_the_fresh_prediction():
    daemon, traffic = _daemon(1), Traffic()
    _pair(traffic)
    for second in range(HISTORY_S):
        traffic.report(daemon, second)
    snapshot = daemon.ingest.snapshot(START + HISTORY_S - 1)
    served = daemon.cycle.predict(snapshot, daemon.ingest.wind_ms)
    assert daemon.cycle.reuse is None

    past_km = daemon.cycle.frame_map.to_model(snapshot.positions)
    wind = np.zeros((len(snapshot.ids), past_km.shape[1], 2))
    fresh, used = daemon.cycle.predictor.predict(PastBatch(past_km, wind, scenes(past_km[:, -1])), snapshot.complete,
                                                 snapshot.classes, daemon.cfg.samples,
                                                 np.random.default_rng(daemon.cfg.seed))
    assert used == ["gmrnet", "gmrnet"]
    np.testing.assert_array_equal(served.samples_m, daemon.cycle.frame_map.to_enu(fresh))


def _to_the_cycle_before_a_reuse(every: int = 4):
    """A pair flown up to and through its first prediction, the cycle just before one where both are
    reused: (daemon, traffic, the pair's ids, the reused cycle's second, the first prediction, a spy on
    the model)."""
    daemon, traffic = _daemon(every), Traffic()
    ids = _pair(traffic)
    spy = ModelSpy(daemon)
    reuse_at = _first_reuse_second(ids, every)
    for second in range(reuse_at - 1):
        traffic.report(daemon, second)
    first = _cycle(daemon, traffic, reuse_at - 1)  # predicted afresh
    return daemon, traffic, ids, reuse_at, first, spy


def test_straight_flying_aircraft_are_served_their_last_prediction_between_due_cycles():
    daemon, traffic, ids, reuse_at, before, spy = _to_the_cycle_before_a_reuse()
    after = _cycle(daemon, traffic, reuse_at)
    reuse = daemon.cycle.reuse
    assert (reuse.aircraft_predicted, reuse.aircraft_reused) == (2, 2)
    assert len(spy.members) == 1  # nothing went through the network the second time
    assert after.predictor_of == {ids[0]: "gmrnet", ids[1]: "gmrnet"}
    # The same futures one second on: the last one's second point is now the first.
    np.testing.assert_allclose(after.samples_m[:, :, :-1], before.samples_m[:, :, 1:], atol=1e-6)
    # And they still start where the aircraft are.
    start_m = np.linalg.norm(after.samples_m[:, :, 0].mean(axis=1) - after.positions_m, axis=-1)
    assert np.all(start_m < 60.0)


def test_a_turning_aircraft_strays_and_alone_is_predicted_afresh_attending_to_its_neighbour():
    daemon, traffic, ids, reuse_at, _, spy = _to_the_cycle_before_a_reuse()
    traffic.turn(ids[1], reuse_at - 1, 90.0)  # a hard break to the right, in the second before a reused cycle
    after = _cycle(daemon, traffic, reuse_at)
    reuse = daemon.cycle.reuse
    assert (reuse.aircraft_predicted, reuse.aircraft_reused) == (3, 1)
    # The fresh prediction follows the new heading (south) within the first ten seconds.
    heading_south = after.samples_m[1, :, 9].mean(axis=0) - after.positions_m[1]
    assert heading_south[1] < -100.0
    # Only the turning aircraft's features were made anew; it attended to its neighbour through the
    # features the neighbour's standing prediction was made with.
    assert [len(f) for f in spy.own] == [2, 1]
    batch, own, wanted = spy.members[-1]
    assert wanted.tolist() == [False, True] and len(batch) == 2
    np.testing.assert_array_equal(own[0], spy.own[0][0])
    np.testing.assert_array_equal(own[1], spy.own[1][0])


def test_a_newcomer_is_predicted_afresh_and_the_others_keep_their_predictions():
    every = 4
    daemon, traffic = _daemon(every), Traffic()
    ids = _pair(traffic)
    spy = ModelSpy(daemon)
    newcomer = AircraftId.adsb(0xA00003)
    served = []  # per cycle: the newcomer's predictor, and which aircraft were predicted afresh
    for second in range(NEWCOMER_FROM_S + HISTORY_S + 2 * every):
        if second == NEWCOMER_FROM_S:  # first heard now: predicted by cv until it has 11 s of history
            traffic.add(0xA00003, -1500.0, -1000.0, 90.0)
        if second < HISTORY_S - 1:
            traffic.report(daemon, second)
            continue
        calls = len(spy.members)
        prediction = _cycle(daemon, traffic, second)
        fresh = set()
        if len(spy.members) > calls:
            batch, _, wanted = spy.members[-1]
            fresh = {a for a, w in zip(sorted(prediction.predictor_of), wanted) if w}
        served.append((second, prediction.predictor_of.get(newcomer), fresh))
    joined = [i for i, (_, used, _) in enumerate(served) if used == "gmrnet"][0]
    assert served[joined - 1][1] == "cv"
    second, _, fresh = served[joined]
    due = {a for a in ids if is_due(START + second, 1.0, np.array([rota_phase(a)]), every)[0]}
    assert fresh == {newcomer} | due  # the pair's standing predictions were not thrown away


def test_phase_is_the_same_in_every_process():
    code = ("from utm_predict.core import AircraftId; from utm_predict.cycle import rota_phase; "
            "print(rota_phase(AircraftId.adsb(0xA00001)))")
    phases = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={"PYTHONHASHSEED": seed}).stdout.strip() for seed in ("1", "2")}
    assert phases == {str(rota_phase(AircraftId.adsb(0xA00001)))}


def test_rota_depends_on_the_traffic_alone():
    # Without strays (whose test reads the samples) the cycles an aircraft is predicted at follow from
    # its id alone, whatever the sampling seed: its due cycles.
    every = 3
    runs = []
    for seed in (0, 7):
        daemon, traffic = _daemon(every, f"seed={seed}", "prediction.stray_sigmas=1000000000"), Traffic()
        ids = _pair(traffic)
        for second in range(HISTORY_S - 1):
            traffic.report(daemon, second)
        _cycle(daemon, traffic, HISTORY_S - 1)
        fresh = []
        for second in range(HISTORY_S, HISTORY_S + 9):
            before = daemon.cycle.reuse.aircraft_predicted
            _cycle(daemon, traffic, second)
            fresh.append(daemon.cycle.reuse.aircraft_predicted - before)
        runs.append(fresh)
    seconds = START + np.arange(HISTORY_S, HISTORY_S + 9)
    due = sum(is_due(seconds, 1.0, np.array([rota_phase(a)]), every).astype(int) for a in ids)
    assert runs[0] == runs[1] == due.tolist()


def test_shift_extends_the_last_seconds_with_the_final_velocity():
    t = np.arange(1, 121, dtype=float)
    line = np.stack([t, 2 * t, np.zeros_like(t)], axis=-1)[None, None]  # one sample, 1 and 2 km/s
    moved = shifted(line, np.array([3]))
    np.testing.assert_allclose(moved[0, 0], np.stack([t + 3, 2 * (t + 3), np.zeros_like(t)], axis=-1))


@pytest.mark.parametrize("every", [0, 5])
def test_rota_length_outside_one_to_four_is_refused(every):
    with pytest.raises(ValueError, match="repredict_every"):
        config.load(overrides=[f"prediction.repredict_every={every}"])
