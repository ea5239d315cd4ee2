"""Eviction cannot be bought: forged ids, parked by the hundred or new every second, never take a
real aircraft's place in a full track table, and a real head-on pair is still alerted on time."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable

import numpy as np
import pytest

from utm_predict import config
from utm_predict.alerts import JsonlSink
from utm_predict.daemon import Daemon
from utm_predict.mavlink import encode_adsb_vehicle
from utm_predict.predict.registry import load_predictor
from head_on import FRAME, INTRUDER, LOSS_S, REAL, RECEIVER, adsb_packet, decode, intruder_at, real_at
from reports import T0

CFG = config.load(overrides=["predictor=cv"])
SECONDS = 40
INTRUDER_FROM_S = 6  # the intruder is first heard while the table is full
# The encounter is 8 km north of the threshold, farther out than any forged id.
OUT = np.array([0.0, 8000.0, 0.0])
# Forged ids come from this many transmitters (system ids): none of them is over any rate cap.
FORGERS = 60


def _run(tmp_path, flood: Callable[[int], Iterable[tuple[float, bytes]]]):
    """The head-on pair out of the field (the intruder heard from INTRUDER_FROM_S on) and the packets
    of `flood(second)`. Returns the daemon, the pair's first alert time and whether both were tracked
    every second they were heard."""
    alerts = tmp_path / "alerts.jsonl"
    daemon = Daemon(CFG, load_predictor("cv"), sinks=[JsonlSink(str(alerts))])
    tracked = True
    for k in range(SECONDS):
        daemon.handle(T0 + k, decode(adsb_packet(REAL, OUT + real_at(k), 90.0, RECEIVER)))
        if k >= INTRUDER_FROM_S:
            daemon.handle(T0 + k, decode(adsb_packet(INTRUDER, OUT + intruder_at(k), 270.0, RECEIVER)))
        for time, packet in flood(k):
            daemon.handle(time, decode(packet))
        heard = {"A1B2C3", "4D2F10"} if k >= INTRUDER_FROM_S else {"A1B2C3"}
        tracked = tracked and heard <= {str(t.aircraft_id) for t in daemon.tracks}
    daemon.finish()
    raised = [r["time"] for r in map(json.loads, alerts.read_text().splitlines())
              if r["event"] == "raised" and r["aircraft"] == ["4D2F10", "A1B2C3"]]
    return daemon, min(raised, default=math.inf), tracked


def _forged(first_icao: int, where: np.ndarray, headings_deg: np.ndarray, speeds_ms: np.ndarray) -> list[bytes]:
    """ADSB_VEHICLE packets of consecutive addresses at (N, 3) ENU `where`, spread over the forgers."""
    lat, lon, alt = FRAME.to_wgs84(where)
    return [encode_adsb_vehicle(first_icao + n, float(lat[n]), float(lon[n]), float(alt[n]),
                                heading_deg=float(headings_deg[n]), speed_ms=float(speeds_ms[n]), climb_ms=0.0,
                                system_id=100 + n % FORGERS) for n in range(len(where))]


@pytest.fixture(scope="module")
def alone(tmp_path_factory) -> float:
    """When the pair is first alerted with no forged ids."""
    _, raised, _ = _run(tmp_path_factory.mktemp("alone"), lambda k: ())
    return raised


def test_600_forged_ids_parked_near_the_reference_evict_no_real_aircraft(tmp_path, alone) -> None:
    """From the 3rd second on, 600 ids parked within 1 km of the threshold, each once a second (600
    messages a second from 60 transmitters), against a table of 500."""
    assert CFG.tracking.max_aircraft == 500
    rng = np.random.default_rng(1)
    parked = np.column_stack([rng.uniform(-1000.0, 1000.0, (600, 2)), np.zeros(600)])
    packets = _forged(0xF00000, parked, np.zeros(600), np.zeros(600))

    def flood(k: int):
        return [(T0 + k + 0.5 + n / 2000.0, packet) for n, packet in enumerate(packets)] if k >= 2 else []

    daemon, raised, tracked = _run(tmp_path, flood)
    assert tracked and raised <= alone + 1.0 and raised < T0 + LOSS_S - 15
    # The table stayed full of parked ids, which only ever took each other's places.
    assert len(daemon.tracks) == 500 and daemon.rejects.counts["track table full: lower-priority track dropped"] > 0


def test_333_new_ids_a_second_around_the_field_evict_no_real_aircraft(tmp_path, alone) -> None:
    """From the 2nd second on, 333 new ids a second, each heard once, airborne and moving anywhere
    within 5 km of the threshold (from 60 transmitters, under 10 new ids a second each), against a
    table of 500."""
    rng = np.random.default_rng(2)

    def flood(k: int):
        if k < 1:
            return []
        where = np.column_stack([rng.uniform(-5000.0, 5000.0, (333, 2)), rng.uniform(300.0, 1500.0, 333)])
        packets = _forged(0xE00000 + 333 * k, where, rng.uniform(0.0, 360.0, 333), rng.uniform(30.0, 80.0, 333))
        return [(T0 + k + 0.5 + n / 1000.0, packet) for n, packet in enumerate(packets)]

    daemon, raised, tracked = _run(tmp_path, flood)
    assert tracked and raised <= alone + 1.0 and raised < T0 + LOSS_S - 15
    assert daemon.rejects.counts["track table full: lower-priority track dropped"] > 0


def test_a_new_track_is_judged_on_the_ground_as_the_cycle_judges_it() -> None:
    """A full table ranks a newcomer by `AirspaceRules.on_ground`, the cycle by `state`: one rule 2."""
    from itertools import product

    from utm_predict.airspace import AirspaceRules
    from utm_predict.core import AircraftClass

    rules = AirspaceRules.from_config(CFG)
    cases = list(product(AircraftClass, [0.0, 30.0, 59.0, 61.0, 500.0], [math.nan, 0.0, 0.4, 0.9, 5.0, 14.0, 16.0],
                         [False, True], [math.nan, 0.5, 1.0, 2.0], [False, True], [False, True]))
    state = rules.state([c[0] for c in cases], *(np.array([c[i] for c in cases]) for i in range(1, 7)))
    assert [rules.on_ground(*c) for c in cases] == state.on_ground.tolist()
