"""A tlog whose message time jumps back for good holds a new recording: replayed on, not dropped."""

import logging

import pytest

from utm_predict.mavlink.source import TlogSource
from utm_predict.mavlink.tlog import TlogWriter, encode_adsb_vehicle
from utm_predict.rejects import Rejects

T0 = 1767225600.0
LOGGER = "utm_predict.mavlink.source"


def write_tlog(path, times: list[float]) -> None:
    """One ADSB_VEHICLE record per time, ICAO address 1, 2, … in file order."""
    with TlogWriter(path) as out:
        for i, t in enumerate(times):
            out.write(encode_adsb_vehicle(i + 1, 40.78 + i * 1e-4, -79.95, 600.0, seq=i), t)


def replay(path) -> tuple[list[tuple[float, int]], TlogSource, Rejects]:
    rejects = Rejects()
    with TlogSource(path, rejects) as source:
        got = [(t, msg.ICAO_address) for t, msg in source]
    return got, source, rejects


def jump_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and "a new recording starts" in r.getMessage()]


def test_second_recording_an_hour_earlier_is_replayed_whole(tmp_path, caplog):
    times = [T0 + i for i in range(10)] + [T0 - 3600 + i for i in range(10)]
    path = tmp_path / "two.tlog"
    write_tlog(path, times)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        got, source, rejects = replay(path)
    assert got == [(t, i + 1) for i, t in enumerate(times)]
    assert source.new_recordings == 1
    assert rejects.total == 0
    (warning,) = jump_warnings(caplog)
    assert "two.tlog" in warning and "3609.0 s" in warning and "record 11" in warning


def test_every_jump_back_is_a_recording_and_small_reordering_is_kept(tmp_path, caplog):
    first = [T0, T0 + 1, T0 + 0.5, T0 + 2]  # 0.5 s back: records of several links interleaving
    second = [T0 - 3600, T0 - 3599, T0 - 3599.5]
    third = [T0 - 7200, T0 - 7199]
    times = first + second + third
    write_tlog(tmp_path / "three.tlog", times)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        got, source, rejects = replay(tmp_path / "three.tlog")
    assert [t for t, _ in got] == times
    assert source.new_recordings == 2 and len(jump_warnings(caplog)) == 2
    assert rejects.total == 0


@pytest.mark.parametrize("corrupt_at", [4, 14])  # in the first recording, and in the second
def test_one_corrupt_far_future_time_is_still_skipped(tmp_path, corrupt_at):
    times = [T0 + i for i in range(10)] + [T0 - 3600 + i for i in range(10)]
    times[corrupt_at] = T0 + 86400 * 365
    write_tlog(tmp_path / "a.tlog", times)
    got, source, rejects = replay(tmp_path / "a.tlog")
    assert [icao for _, icao in got] == [i + 1 for i in range(20) if i != corrupt_at]
    assert source.new_recordings == 1
    assert rejects.counts == {"time_jump": 1}


def test_one_corrupt_past_time_is_skipped_not_a_recording(tmp_path, caplog):
    times = [T0, T0 + 1, T0 + 2, 0.0, T0 + 3, T0 + 4]
    write_tlog(tmp_path / "a.tlog", times)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        got, source, rejects = replay(tmp_path / "a.tlog")
    assert [icao for _, icao in got] == [1, 2, 3, 5, 6]
    assert source.new_recordings == 0 and not jump_warnings(caplog)
    assert rejects.counts == {"time_backwards": 1}


def test_a_last_record_back_in_time_is_a_recording(tmp_path):
    # Nothing after it contradicts it: the file may have been cut after a new recording's first record.
    write_tlog(tmp_path / "a.tlog", [T0, T0 + 1, T0 - 3600])
    got, source, rejects = replay(tmp_path / "a.tlog")
    assert [icao for _, icao in got] == [1, 2, 3]
    assert source.new_recordings == 1 and rejects.total == 0
