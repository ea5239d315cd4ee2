"""Low-level UAS traffic through the daemon on real MAVLink messages: the conflicts a UTM monitor exists for.

Each scene is replayed through a `Daemon` with the shipped GMR-net (which
hands UAVs and rotorcraft to constant velocity) and scored against its own
recorded positions with the alert-quality scorer, which uses the same
airspace rules.
"""

from __future__ import annotations

import dataclasses
import logging
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import uas_scenes
from uas_scenes import CFG, T0, Scene
from utm_predict import config
from utm_predict.core import AircraftId
from utm_predict.offline import alert_quality
from utm_predict.daemon import Daemon
from utm_predict.mavlink import TlogWriter, encode_adsb_vehicle
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gmrnet():
    return load_predictor("gmrnet")


def _score(scene: Scene, events, tmp_path: Path, cfg: config.Config = CFG) -> alert_quality.AlertScore:
    return alert_quality.score(cfg, events, scene.write(tmp_path / "scene.tlog"))


def _raised(events) -> list:
    return [e for e in events if e.event == "raised"]


def test_two_low_slow_uavs_head_on_are_alerted_before_they_lose_separation(gmrnet, tmp_path) -> None:
    scene = uas_scenes.two_uavs_head_on(lateral_m=20.0)
    daemon, events = scene.replay(gmrnet)
    (raised,) = _raised(events)
    assert tuple(map(str, raised.aircraft)) == ("sys1", "sys2") and raised.classes == ("uav", "uav")
    assert raised.predictor == "cv"  # GMR-net learnt manned fixed-wing traffic, not UAVs
    result = _score(scene, events, tmp_path)
    (episode,) = result.episodes
    assert result.detected == 1 and episode.lead_time_s >= 10
    assert result.false_alerts == 0


def test_the_uas_minima_are_set_apart_from_the_manned_ones(gmrnet) -> None:
    # 150 m abeam: inside 2000 ft, well outside the 250 ft UAS volume.
    _, events = uas_scenes.two_uavs_head_on(lateral_m=150.0).replay(gmrnet)
    assert _raised(events) == []
    wider = config.load(overrides=["separation_uas.horizontal_m=200"])
    _, events = uas_scenes.two_uavs_head_on(lateral_m=150.0).replay(gmrnet, wider)
    assert len(_raised(events)) == 1


def test_a_hovering_uav_is_alerted_against_a_low_helicopter_passing_it(gmrnet, tmp_path) -> None:
    scene = uas_scenes.hover_under_helicopter()
    _, events = scene.replay(gmrnet)
    (raised,) = _raised(events)
    assert tuple(map(str, raised.aircraft)) == ("A12345", "sys1") and raised.classes == ("rotorcraft", "uav")
    result = _score(scene, events, tmp_path)
    assert result.detected == len(result.episodes) == 1 and result.episodes[0].lead_time_s >= 10


def test_a_uav_and_its_own_adsb_out_are_one_aircraft(gmrnet, tmp_path, caplog) -> None:
    scene = uas_scenes.own_adsb_out()
    with caplog.at_level(logging.INFO, logger="utm_predict.tracking"):
        daemon, events = scene.replay(gmrnet)
    assert events == []
    assert daemon.tracks.fusions == 1 and [str(t.aircraft_id) for t in daemon.tracks] == ["sys1"]
    assert sum("one aircraft" in r.getMessage() for r in caplog.records) == 1
    assert daemon.tracks.superseded[AircraftId.adsb(0xAE2F02)] > 100  # its reports wait while sys1's own link is live
    result = _score(scene, events, tmp_path)
    assert result.episodes == () and result.alerts == ()


def test_a_uav_and_its_own_remote_id_broadcast_are_one_aircraft(gmrnet) -> None:
    daemon, events = uas_scenes.own_remote_id().replay(gmrnet)
    assert events == [] and daemon.tracks.fusions == 1 and [str(t.aircraft_id) for t in daemon.tracks] == ["sys2"]


def test_the_config_can_name_one_aircraft_heard_on_two_sources(gmrnet) -> None:
    mapped = config.load(overrides=["identity.auto_fuse=false", "identity.same_aircraft=[[sys1, AE2F02]]"])
    daemon, events = uas_scenes.own_adsb_out().replay(gmrnet, mapped)
    assert events == [] and daemon.tracks.fusions == 0 and [str(t.aircraft_id) for t in daemon.tracks] == ["sys1"]
    # Without either, the aircraft is in conflict with itself for the whole flight.
    alone = config.load(overrides=["identity.auto_fuse=false"])
    _, events = uas_scenes.own_adsb_out().replay(gmrnet, alone)
    assert [tuple(map(str, e.aircraft)) for e in _raised(events)] == [("AE2F02", "sys1")]


def test_a_uav_converging_on_another_is_never_fused_with_it(gmrnet, tmp_path) -> None:
    """Two UAVs from two sources that meet: they were apart before, so they alert and stay two tracks."""
    scene = uas_scenes.remote_id_converging()
    daemon, events = scene.replay(gmrnet)
    (raised,) = _raised(events)
    assert tuple(map(str, raised.aircraft)) == ("rid:1581F5FKD229400CN", "sys3") and raised.classes == ("uav", "uav")
    assert daemon.tracks.fusions == 0
    result = _score(scene, events, tmp_path)
    assert result.detected == len(result.episodes) == 1 and result.episodes[0].lead_time_s >= 10


def test_landed_uavs_are_on_the_ground_by_their_own_link(gmrnet, tmp_path) -> None:
    scene = uas_scenes.landed_pair_and_a_pass_overhead()
    daemon, events = scene.replay(gmrnet)
    assert events == []
    result = _score(scene, events, tmp_path)
    assert result.episodes == ()
    # Armed beside them, still under a metre and a half: airborne where it stands, yet in conflict with
    # neither parked UAV 10 m and 15 m away (sys6 passes 39.5 m above it, outside the UAS vertical minimum).
    armed = Scene([(t, p, link) for t, p, link in scene.records])
    for t in range(60):
        armed.uav(7, t + 0.3, [-390.0, 200.0, 0.5], [0.0, 0.0, 0.0], armed=True)
    _, events = armed.replay(gmrnet)
    assert events == []


def test_a_uav_the_link_says_is_flying_is_not_on_the_ground_at_any_height(gmrnet) -> None:
    """The old height band made every UAV below 60 m 'on the ground'; two at 3 m converge here."""
    scene = Scene()
    for t in range(60):
        scene.uav(1, t, [-300.0 + 8.0 * t, 0.0, 3.0], [8.0, 0.0, 0.0])
        scene.uav(2, t + 0.5, [300.0 - 8.0 * (t + 0.5), 5.0, 3.0], [-8.0, 0.0, 0.0])
    _, events = scene.replay(gmrnet)
    assert [tuple(map(str, e.aircraft)) for e in _raised(events)] == [("sys1", "sys2")]


def test_icao_address_zero_is_rejected_and_merges_nothing(gmrnet) -> None:
    scene = Scene()
    for t in range(30):
        for east in (-2000.0, 2000.0):
            scene.adsb(0, t + 0.1, [east, 0.0, 300.0], [0.0, 50.0, 0.0], mavlink.ADSB_EMITTER_TYPE_LIGHT)
    daemon, _ = scene.replay(gmrnet)
    assert len(daemon.tracks) == 0 and daemon.rejects.counts["adsb_icao_zero"] == 60


def test_uavs_sharing_a_system_id_on_two_links_are_two_tracks(gmrnet) -> None:
    scene = Scene()
    for t in range(20):
        scene.uav(1, t, [-500.0, 0.0, 40.0], [0.0, 5.0, 0.0], link=0)
        scene.uav(1, t + 0.1, [500.0, 0.0, 40.0], [0.0, -5.0, 0.0], link=1)
    daemon, _ = scene.replay(gmrnet)
    assert sorted(str(t.aircraft_id) for t in daemon.tracks) == ["sys1", "sys1@2"]
    assert daemon.rejects.total == 0


def test_stale_and_impossible_adsb_reports(gmrnet) -> None:
    cfg = config.load()
    daemon = Daemon(cfg, gmrnet, [])
    lat, lon, alt = uas_scenes._wgs84([0.0, 0.0, 300.0])
    parser = mavlink.MAVLink(None)

    def send(t, **kwargs):
        (msg,) = parser.parse_buffer(encode_adsb_vehicle(0xA1B2C3, lat, lon, kwargs.pop("alt", alt), heading_deg=0.0,
                                                         speed_ms=0.0, climb_ms=0.0, **kwargs))
        daemon.handle(T0 + t, msg)

    send(0.0, report_age_s=200)
    assert daemon.rejects.counts["adsb_report_too_old"] == 1 and len(daemon.tracks) == 0
    send(1.0, report_age_s=3)
    assert daemon.tracks.track(AircraftId.adsb(0xA1B2C3)).time == T0 + 1.0 - 3  # placed when the receiver heard it
    send(2.0, alt=0.0)  # 0 m MSL at a 380 m field
    assert daemon.rejects.counts["altitude_below_field"] == 1


@pytest.mark.slow
def test_a_backward_jump_in_a_tlog_is_a_new_recording(tmp_path) -> None:
    """Two recordings in one tlog, the second an hour earlier: both encounters are alerted."""
    path = tmp_path / "two.tlog"
    with TlogWriter(path) as tlog:
        uas_scenes.two_uavs_head_on().write_to(tlog)
        uas_scenes.two_uavs_head_on().write_to(tlog, shift_s=-3600.0)
    alerts = tmp_path / "alerts.jsonl"
    done = subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay", str(path), "--alerts", str(alerts),
                           "--set", "predictor=cv"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    raised = [line for line in alerts.read_text().splitlines() if '"raised"' in line]
    assert len(raised) == 2
    assert "a new recording starts" in done.stderr and "recordings: 2" in done.stdout


def test_the_scorer_and_the_daemon_use_the_same_airspace_rules(gmrnet, tmp_path) -> None:
    """Who is on the ground and which minima apply, per aircraft, as the daemon saw them and as the scorer does."""
    scene = Scene(uas_scenes.landed_pair_and_a_pass_overhead().records
                  + uas_scenes.hover_under_helicopter(seconds=60).records)
    daemon, _ = scene.replay(gmrnet)
    snapshot = daemon.tracks.snapshot(daemon.now)
    truth = alert_quality.read_truth(CFG, scene.write(tmp_path / "scene.tlog"))
    last = {truth.ids[a]: row for row, a in enumerate(truth.aircraft)}  # each aircraft's last second
    for k, aircraft in enumerate(snapshot.ids):
        row = last[str(aircraft)]
        for field in dataclasses.fields(snapshot.airspace):
            assert getattr(snapshot.airspace, field.name)[k] == getattr(truth.state, field.name)[row], \
                (aircraft, field.name)
    assert dict(zip(map(str, snapshot.ids), snapshot.airspace.on_ground.tolist())) == {
        "A12345": False, "sys1": False, "sys4": True, "sys5": True, "sys6": False}
    assert [str(a) for a, parked in zip(snapshot.ids, snapshot.airspace.parked.tolist()) if parked] == ["sys4", "sys5"]
