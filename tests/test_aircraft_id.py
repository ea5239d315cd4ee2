"""Typed aircraft ids: their text, their order, what reads user text, and ids that look like others."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import cli, config
from utm_predict.alerts import AlertEvent, MemorySink
from utm_predict.core import AircraftId
from utm_predict.daemon import Daemon
from utm_predict.mavlink.collision import CollisionSink
from utm_predict.predict.registry import load_predictor
from utm_predict.tracking import configured_alias
from utm_predict.units import FOOT, KNOT

from head_on import CFG as HEAD_ON_CFG, INTRUDER, REAL, RECEIVER, adsb_packet, decode, intruder_at, real_at
from reports import T0
from uas_scenes import Scene

ADSB = AircraftId.adsb(0xA1B2C3)
UAV = AircraftId.own_uav(7)
UAV_LINK_2 = AircraftId.own_uav(7, link=1)
REMOTE = AircraftId.remote_id("1581F5FKD229400CN")
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("aircraft_id, text", [
    (ADSB, "A1B2C3"), (AircraftId.adsb(0xAB01), "00AB01"), (UAV, "sys7"), (UAV_LINK_2, "sys7@2"),
    (REMOTE, "rid:1581F5FKD229400CN"), (ADSB.twin_of(), "A1B2C3~2"), (UAV_LINK_2.twin_of(), "sys7@2~2"),
    (REMOTE.twin_of(), "rid:1581F5FKD229400CN~2"),
])
def test_each_kind_renders_its_text_and_reads_back_from_it(aircraft_id, text) -> None:
    assert str(aircraft_id) == f"{aircraft_id}" == text
    assert AircraftId.from_text(text) == aircraft_id
    assert not aircraft_id.base.twin
    assert (aircraft_id.base.twin_of() if aircraft_id.twin else aircraft_id.base) == aircraft_id


def test_the_fields_say_what_the_id_is() -> None:
    assert (ADSB.source, ADSB.icao, ADSB.system_id, ADSB.uas_id) == ("adsb", 0xA1B2C3, None, None)
    assert (UAV_LINK_2.source, UAV_LINK_2.system_id, UAV_LINK_2.link) == ("own_uav", 7, 1)
    assert (REMOTE.source, REMOTE.uas_id, REMOTE.icao, REMOTE.system_id) == ("remote_id", "1581F5FKD229400CN",
                                                                             None, None)
    assert ADSB.twin_of().icao == ADSB.icao and ADSB.twin_of().base == ADSB
    with pytest.raises(dataclasses.FrozenInstanceError):
        ADSB.icao = 1
    with pytest.raises(ValueError, match="twin already"):
        ADSB.twin_of().twin_of()
    for fields in ({"source": "adsb", "system_id": 7}, {"source": "own_uav", "system_id": 256},
                   {"source": "remote_id", "uas_id": ""}, {"source": "adsb", "icao": 1 << 24},
                   {"source": "radar", "icao": 1}):
        with pytest.raises(ValueError, match="not an aircraft id"):
            AircraftId(**fields)


def test_user_text_is_read_strictly_and_an_icao_address_in_either_case() -> None:
    assert AircraftId.from_text("a1b2c3") == ADSB
    assert AircraftId.from_text("sys0") == AircraftId.own_uav(0)
    for text in ("", "NOSUCH", "sys07", "sys7@1", "sys7@02", "sys256", "SYS7", "rid:", "A1B2C", "A1B2C3~3", "~2"):
        with pytest.raises(ValueError, match="not an aircraft id"):
            AircraftId.from_text(text)


def test_ids_sort_as_their_text_and_ids_of_one_text_stay_apart() -> None:
    forged = AircraftId.remote_id("a|b~2")  # a UAS id that reads as the twin of another
    twin = AircraftId.remote_id("a|b").twin_of()
    ids = [AircraftId.own_uav(10), UAV, UAV_LINK_2, ADSB.twin_of(), AircraftId.adsb(0xA1B2C4), ADSB,
           AircraftId.remote_id("ab"), forged, twin, AircraftId.remote_id("a|b"), AircraftId.adsb(0x0000FF)]
    assert [str(a) for a in sorted(ids)] == sorted(str(a) for a in ids)
    assert str(forged) == str(twin) and forged != twin and len({forged, twin}) == 2
    assert sorted(ids) == sorted(reversed(ids)) == sorted(ids[3:] + ids[:3])  # a total order: no input order shows


def _remote_id_head_on() -> Scene:
    """Two Remote ID UAS head-on at 130 ft and 20 kt, passing 20 m apart at t = 58 s: one sends "a|b", the
    other "a|b~2", the text of the first one's suspect twin. A third, "sys7@2:x", flies far from both."""
    scene, height, speed = Scene(), 130 * FOOT, 20 * KNOT
    start = 58 * speed
    for t in range(100):
        scene.remote_id(b"\x01\x01\x01\x01\x01\x01", "a|b", t, [-start + speed * t, 0.0, height], [speed, 0.0, 0.0])
        scene.remote_id(b"\x02\x02\x02\x02\x02\x02", "a|b~2", t + 0.2, [start - speed * (t + 0.2), 20.0, height],
                        [-speed, 0.0, 0.0])
        scene.remote_id(b"\x03\x03\x03\x03\x03\x03", "sys7@2:x", t + 0.4, [0.0, 3000.0, height], [0.0, 0.0, 0.0])
    return scene


def test_a_remote_id_named_like_a_twin_is_another_aircraft_and_is_alerted_against_the_one_it_mimics() -> None:
    daemon, events = _remote_id_head_on().replay(load_predictor("cv"))
    ids = sorted(t.aircraft_id for t in daemon.tracks)
    assert ids == [AircraftId.remote_id("a|b"), AircraftId.remote_id("a|b~2"), AircraftId.remote_id("sys7@2:x")]
    assert not any(a.twin for a in ids) and daemon.tracks.identity_conflicts_total == 0
    raised = [e.to_dict() for e in events if e.event == "raised"]
    assert [r["aircraft"] for r in raised] == [["rid:a|b", "rid:a|b~2"]]
    # COLLISION has no source for a Remote ID: such threats are counted, never given another's address.
    sink = CollisionSink(config.load().alert_levels, io.BytesIO(), close_link=False)
    for event in events:
        sink.emit(event)
    assert sink.sent == 0 and sink.unnamed == 2 * len(events)


def test_collision_names_a_twin_by_the_address_it_reports_under() -> None:
    """A forged stream 300 m aside of the real aircraft becomes its twin; each alert's COLLISION messages
    name both threats by ICAO address, the twin by the real aircraft's."""
    out = io.BytesIO()
    memory = MemorySink()
    collision = CollisionSink(HEAD_ON_CFG.alert_levels, out, close_link=False)
    daemon = Daemon(HEAD_ON_CFG, load_predictor("cv"), sinks=[memory, collision])
    for k in range(40):
        for msg in (decode(adsb_packet(REAL, real_at(k) + [0.0, 300.0, 0.0], 90.0, RECEIVER)),
                    decode(adsb_packet(REAL, real_at(k), 90.0, RECEIVER)),
                    decode(adsb_packet(INTRUDER, intruder_at(k), 270.0, RECEIVER))):
            daemon.handle(T0 + k, msg)
    daemon.finish()
    pairs = {e.aircraft for e in memory.events}
    assert (AircraftId.adsb(INTRUDER), AircraftId.adsb(REAL).twin_of()) in pairs
    sent = mavlink.MAVLink(None).parse_buffer(out.getvalue())
    assert len(sent) == collision.sent == 2 * len(memory.events)
    for event, messages in zip(memory.events, zip(sent[0::2], sent[1::2])):
        assert [(m.src, m.id) for m in messages] == [(mavlink.MAV_COLLISION_SRC_ADSB, a.icao) for a in event.aircraft]


def test_collision_names_an_own_uav_on_any_link_by_its_system_id() -> None:
    out = io.BytesIO()
    sink = CollisionSink(config.load().alert_levels, out, close_link=False)
    sink.emit(AlertEvent(T0, "raised", "caution", (ADSB, UAV_LINK_2.twin_of()), 0.5, 20.0, 15.0, 60.0, 10.0, "cv",
                         False, "abc", ("light", "uav")))
    messages = mavlink.MAVLink(None).parse_buffer(out.getvalue())
    assert [(m.src, m.id) for m in messages] == [(mavlink.MAV_COLLISION_SRC_ADSB, 0xA1B2C3),
                                                 (mavlink.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, 7)]


def test_config_pairs_are_read_as_ids_and_text_that_names_no_aircraft_is_refused() -> None:
    mapped = config.load(overrides=["identity.same_aircraft=[[sys1, ae2f02], [sys2@2, rid:1581F5FKD229400XX]]"])
    assert configured_alias(mapped.identity) == {AircraftId.adsb(0xAE2F02): AircraftId.own_uav(1),
                                                 AircraftId.remote_id("1581F5FKD229400XX"): AircraftId.own_uav(2, 1)}
    wrong = config.load(overrides=["identity.same_aircraft=[[sys1, NOSUCH]]"])
    with pytest.raises(ValueError, match="identity.same_aircraft: not an aircraft id: 'NOSUCH'"):
        Daemon(wrong, load_predictor("cv"), [])


def test_plot_refuses_a_pair_that_names_no_aircraft(tmp_path, capsys) -> None:
    assert cli.main(["plot", str(ROOT / "replay_logs" / "uas_head_on.tlog"), "--pair", "sys1,NOSUCH", "--out",
                     str(tmp_path / "plot.png")]) == 2
    assert "not an aircraft id: 'NOSUCH'" in capsys.readouterr().err

