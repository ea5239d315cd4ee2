"""TrajAir rows → ADSB_VEHICLE tlog → Observations, checked against the runway-frame truth."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from utm_predict import geo
from utm_predict.core import AircraftId
from utm_predict.offline.trajair import read_rows
from utm_predict.mavlink import Decoder, open_source
from utm_predict.offline.trajair_tlog import convert
from utm_predict.rejects import Rejects

FIXTURE = Path(__file__).parent / "fixtures" / "mavlink_trajair"  # 7days1 test group 24, frames 26720-26800
REPLAY_LOGS = Path(__file__).parent.parent / "replay_logs"
FRAME = geo.LocalFrame(40.774548, -79.959237, 380.4)
T0 = 1767225600.0


def decode_all(path, rejects=None):
    rejects = rejects if rejects is not None else Rejects()
    decoder = Decoder(FRAME, rejects)
    with open_source(str(path), rejects) as source:
        pairs = [(msg, decoder.decode(msg, t)) for t, msg in source]
    return [obs for _, obs in pairs if obs is not None], [msg for msg, _ in pairs]


def to_runway_km(position_enu):
    return geo.KBTP_RUNWAY_FRAME.from_wgs84(*FRAME.to_wgs84(position_enu))


def test_positions_match_the_runway_frame_truth(tmp_path):
    summary = convert(FIXTURE, "7days1", "test", tmp_path / "a.tlog")
    assert "142 ADSB_VEHICLE from 2 aircraft" in summary
    rejects = Rejects()
    observations, messages = decode_all(tmp_path / "a.tlog", rejects)
    assert rejects.total == 0 and len(observations) == 142
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in messages)
    times = [o.time for o in observations]
    assert times == sorted(times)

    rows = read_rows(FIXTURE, "7days1", "test")
    truth = {(AircraftId.adsb(int(r[2])), T0 + r[1]): r[3:6] for r in rows}
    assert set(truth) == {(o.aircraft_id, o.time) for o in observations}
    got = np.array([to_runway_km(o.position) for o in observations])
    want = np.array([truth[o.aircraft_id, o.time] for o in observations])
    assert np.abs(got - want).max() * 1000 < 1.0


def test_velocity_is_the_central_difference(tmp_path):
    convert(FIXTURE, "7days1", "test", tmp_path / "a.tlog")
    observations, _ = decode_all(tmp_path / "a.tlog")
    track = [o for o in observations if str(o.aircraft_id) == "A18148"]
    positions = np.array([o.position for o in track])
    central = (positions[2:] - positions[:-2]) / 2.0
    velocities = np.array([o.velocity for o in track[1:-1]])
    # Speed and course are rounded to cm/s and 0.01°.
    np.testing.assert_allclose(velocities, central, atol=0.05)
    # At the run's ends the difference is one-sided.
    np.testing.assert_allclose(track[0].velocity, positions[1] - positions[0], atol=0.05)


def test_missing_altitude_is_written_without_its_flag(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(FIXTURE, data)
    path = data / "7days1" / "test" / "24_6_0_fled.txt"
    rows = np.loadtxt(path)
    rows[10, 4] = 0.0  # z = 0 marks a missing altitude in TrajAir
    np.savetxt(path, rows)
    convert(data, "7days1", "test", tmp_path / "a.tlog")
    rejects = Rejects()
    observations, _ = decode_all(tmp_path / "a.tlog", rejects)
    assert rejects.counts == {"adsb_altitude_not_valid": 1}
    assert len(observations) == 141
    # Its neighbours still have a velocity, from their other side.
    missing_time = T0 + rows[10, 0]
    neighbours = [o for o in observations if str(o.aircraft_id) == "A384F6" and abs(o.time - missing_time) == 1]
    assert len(neighbours) == 2 and all(o.velocity is not None for o in neighbours)


def test_frame_window_keeps_central_differences_at_its_edges(tmp_path):
    convert(FIXTURE, "7days1", "test", tmp_path / "all.tlog")
    summary = convert(FIXTURE, "7days1", "test", tmp_path / "cut.tlog", groups=[24], frames=(26750, 26760))
    assert "frames 26750-26760" in summary
    full = {(o.aircraft_id, o.time): o for o in decode_all(tmp_path / "all.tlog")[0]}
    cut = decode_all(tmp_path / "cut.tlog")[0]
    assert {o.time - T0 for o in cut} == set(range(26750, 26761))
    for o in cut:
        np.testing.assert_array_equal(o.velocity, full[o.aircraft_id, o.time].velocity)


def test_groups_that_overlap_in_frames_go_on_different_days(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(FIXTURE, data)
    folder = data / "7days1" / "test"
    shutil.copy(folder / "24_6_0_fled.txt", folder / "25_0_0_fled.txt")
    convert(data, "7days1", "test", tmp_path / "a.tlog")
    observations, _ = decode_all(tmp_path / "a.tlog")
    later = {o.time for o in observations if o.time >= T0 + 86400}
    assert len(later) == 61 and min(later) == T0 + 86400 + 26740


def test_unknown_group_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no file group 99"):
        convert(FIXTURE, "7days1", "test", tmp_path / "a.tlog", groups=[99])


def closest_airborne_approach(path):
    """(horizontal m, vertical m, time, ids) of the closest pair inside both separation minima, both airborne."""
    observations, _ = decode_all(path)
    best = None
    by_time = {}
    for o in observations:
        by_time.setdefault(o.time, []).append(o)
    for t, group in by_time.items():
        for i, a in enumerate(group):
            for b in group[i + 1:]:
                horizontal = float(np.hypot(*(a.position[:2] - b.position[:2])))
                vertical = float(abs(a.position[2] - b.position[2]))
                airborne = min(a.position[2], b.position[2]) > 150.0  # well above the 380 m field
                if airborne and horizontal < 609.6 and vertical < 76.2 and (best is None or horizontal < best[0]):
                    best = (horizontal, vertical, t, {str(a.aircraft_id), str(b.aircraft_id)})
    return best


@pytest.mark.parametrize("name, pair, frame", [
    ("encounter_7days1_g24.tlog", {"A18148", "A384F6"}, 26750),
    ("encounter_7days4_g146.tlog", {"A5D0F6", "AB2B09"}, 45654),
])
def test_replay_logs_hold_the_encounters_their_readme_names(name, pair, frame):
    path = REPLAY_LOGS / name
    if not path.exists():
        pytest.skip(f"{path} not present")
    horizontal, vertical, t, ids = closest_airborne_approach(path)
    assert ids == pair and t == T0 + frame
    assert horizontal < 609.6 and vertical < 76.2
