"""One identity, two places: a forger at the same instants cannot take a real aircraft's place, and
multi-receiver jitter never splits an aircraft into twins that alert against each other."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm_predict.alerts import JsonlSink
from utm_predict.core import AircraftId
from utm_predict.daemon import Daemon
from utm_predict.mavlink import TlogWriter
from utm_predict.predict.registry import load_predictor
from utm_predict.tracking import SPLIT_AFTER_S

from head_on import CFG, INTRUDER, LOSS_S, REAL, RECEIVER, adsb_packet, decode, intruder_at, real_at
from reports import T0

ROOT = Path(__file__).resolve().parents[1]


def _encounter(tmp_path: Path, forgery: np.ndarray | None, forger_first: bool = True, seconds: int = 40):
    """The head-on pair, each second at one instant; `forgery`: a second stream under the real
    aircraft's address at `forgery` from it, at the same instants, transmitted over the air and
    relayed by the same receiver. Returns the daemon and its records."""
    alerts = tmp_path / "alerts.jsonl"
    daemon = Daemon(CFG, load_predictor("cv"), sinks=[JsonlSink(str(alerts))])
    for k in range(seconds):
        real = [decode(adsb_packet(REAL, real_at(k), 90.0, RECEIVER))]
        if forgery is not None:
            forged = decode(adsb_packet(REAL, real_at(k) + forgery, 90.0, RECEIVER))
            real = [forged, *real] if forger_first else [*real, forged]
        for msg in [*real, decode(adsb_packet(INTRUDER, intruder_at(k), 270.0, RECEIVER))]:
            daemon.handle(T0 + k, msg)
    daemon.finish()
    return daemon, [json.loads(line) for line in alerts.read_text().splitlines()]


def _first_raised(records: list[dict], pair: list[str]) -> float:
    return min(r["time"] for r in records if r["event"] == "raised" and r["aircraft"] == sorted(pair))


@pytest.fixture(scope="module")
def alone(tmp_path_factory) -> float:
    """When the pair is first alerted with nobody forging."""
    _, records = _encounter(tmp_path_factory.mktemp("alone"), None)
    return _first_raised(records, ["4D2F10", "A1B2C3"])


@pytest.mark.parametrize("forger_first", [True, False], ids=["forger first", "forger second"])
@pytest.mark.parametrize("offset", [(0.0, 300.0, 0.0), (0.0, 0.0, 300.0)], ids=["300 m aside", "300 m above"])
def test_a_forger_at_the_same_instants_cannot_take_the_real_aircraft_s_place(tmp_path, alone, forger_first,
                                                                             offset) -> None:
    """300 m above, a forgery that took the real aircraft's track would hide the conflict (its
    vertical distance to the intruder is beyond the 76 m minimum)."""
    daemon, records = _encounter(tmp_path, np.array(offset), forger_first)
    tracks = {str(t.aircraft_id): t.position for t in daemon.tracks}
    assert sorted(tracks) == ["4D2F10", "A1B2C3", "A1B2C3~2"]
    last = real_at(39)
    (real_id,) = [a for a, p in tracks.items() if a != "4D2F10" and np.linalg.norm(p - last) < 50]
    (forged_id,) = [a for a, p in tracks.items() if np.linalg.norm(p - last - offset) < 50]
    assert {real_id, forged_id} == {"A1B2C3", "A1B2C3~2"}
    assert [r["aircraft"] for r in records if r["event"] == "identity_conflict"] == [["A1B2C3", "A1B2C3~2"]]
    # The real conflict is alerted well before separation is lost: as early as without the forger,
    # but for the split (SPLIT_AFTER_S) the real aircraft may wait out when the forger spoke first.
    raised = _first_raised(records, ["4D2F10", real_id])
    assert raised <= alone + SPLIT_AFTER_S + 1.0 and raised < T0 + LOSS_S - 15
    # The id and its twin never alert against each other.
    assert all(sorted(r["aircraft"]) != ["A1B2C3", "A1B2C3~2"] for r in records if "aircraft" in r
               and r["event"] != "identity_conflict")


def _jittered(rng: np.random.Generator, radius_m: float) -> np.ndarray:
    """A horizontal error uniform over a disc."""
    r, a = radius_m * math.sqrt(rng.uniform()), rng.uniform(0.0, 2 * math.pi)
    return np.array([r * math.cos(a), r * math.sin(a), 0.0])


@pytest.mark.slow
def test_multi_receiver_jitter_never_splits_an_aircraft(tmp_path) -> None:
    """Two receivers report the real aircraft at the same instant (same tlog microsecond), each up to
    300 m off, independently: one aircraft, never twins, alerted against the intruder in time; replayed."""
    rng = np.random.default_rng(7)
    tlog = tmp_path / "jitter.tlog"
    with TlogWriter(tlog) as out:
        for k in range(45):
            for receiver in (200, 201):
                out.write(adsb_packet(REAL, real_at(k) + _jittered(rng, 300.0), 90.0, receiver), T0 + k)
            out.write(adsb_packet(INTRUDER, intruder_at(k), 270.0, 200), T0 + k)
    alerts = tmp_path / "alerts.jsonl"
    done = subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay", str(tlog), "--alerts", str(alerts),
                           "--set", "predictor=cv"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in alerts.read_text().splitlines()]
    assert not [r for r in records if r["event"] == "identity_conflict"]
    assert {tuple(r["aircraft"]) for r in records} == {("4D2F10", "A1B2C3")}
    assert _first_raised(records, ["4D2F10", "A1B2C3"]) < T0 + LOSS_S - 15
    assert "aircraft tracked: 2" in done.stdout


@pytest.mark.parametrize("seed", range(3))
def test_jittered_reports_keep_one_track_near_the_aircraft(seed) -> None:
    """The same jitter through the daemon, second by second: never a twin, every report taken, and
    the track within a fraction of the jitter once it has heard a few of them."""
    rng = np.random.default_rng(seed)
    daemon = Daemon(CFG, load_predictor("cv"), sinks=[])
    errors = []
    for k in range(60):
        for receiver in (200, 201):
            daemon.handle(T0 + k, decode(adsb_packet(REAL, real_at(k) + _jittered(rng, 300.0), 90.0, receiver)))
        assert [str(t.aircraft_id) for t in daemon.tracks] == ["A1B2C3"]
        errors.append(np.linalg.norm(daemon.tracks.track(AircraftId.adsb(0xA1B2C3)).position - real_at(k)))
    assert daemon.rejects.total == 0 and daemon.tracks.identity_conflicts_total == 0
    assert np.sqrt(np.mean(np.square(errors[20:]))) < 100.0
