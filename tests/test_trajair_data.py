"""TrajAir loading: 1 Hz runs, file merging, windows and neighbours, on real scenes cut small.

Fixtures (cut from the KBTP TrajAir data, Patrikar et al. 2022):
- trajair_mini/7days1/test: group 11 of 7days1/test, frames 9900-10250 (three
  aircraft; one flight split over three files), and groups 2 and 4 (too short
  for a window).
- trajair_scene2_original_cut.txt: the same frames of the dataset's original
  multi-aircraft layout of test scene 2, for an independent reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from utm_predict.offline.trajair import WINDOW_FRAMES, concatenate, load_windows, read_rows, windows_from_rows

FIXTURES = Path(__file__).parent / "fixtures"
MINI = FIXTURES / "trajair_mini"
ORIGINAL = FIXTURES / "trajair_scene2_original_cut.txt"
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "trajair"


def reference_windows(original: np.ndarray, stride: int) -> dict[tuple[int, int], np.ndarray]:
    """Plain-loop reading of the original layout: step over the scene's frames from its first,
    keep an aircraft present in all 131 frames. (aircraft, start frame) → rows of that window."""
    frames = np.unique(original[:, 0])
    out = {}
    for i in range(0, len(frames) - WINDOW_FRAMES + 1, stride):
        span = frames[i:i + WINDOW_FRAMES]
        rows = original[(original[:, 0] >= span[0]) & (original[:, 0] <= span[-1])]
        for aircraft in np.unique(rows[:, 1]):
            mine = rows[rows[:, 1] == aircraft]
            if len(mine) == WINDOW_FRAMES:
                out[(int(aircraft), int(span[0]))] = mine[np.argsort(mine[:, 0])]
    return out


def test_rows_merge_split_flight_and_sort():
    rows = read_rows(MINI, "7days1", "test")
    assert rows.shape[1] == 8
    flight = rows[(rows[:, 0] == 11) & (rows[:, 2] == 11322591)]
    # Three files (11_0_1 … 11_0_3) join into one gap-free 1 Hz track.
    assert flight[0, 1] == 9900 and flight[-1, 1] == 10250
    assert np.all(np.diff(flight[:, 1]) == 1)
    order = np.lexsort((rows[:, 1], rows[:, 2], rows[:, 0]))
    assert np.array_equal(order, np.arange(len(rows)))


@pytest.mark.parametrize("stride", [10, 1])
def test_windows_match_original_layout(stride):
    windows = load_windows(MINI, "7days1", "test", stride)
    reference = reference_windows(np.loadtxt(ORIGINAL), stride)
    keys = list(zip(windows.aircraft.tolist(), windows.start_frame.tolist()))
    assert sorted(keys) == sorted(reference)
    for i, key in enumerate(keys):
        truth = reference[key]
        track = np.concatenate([windows.past[i], windows.future[i]])
        assert np.array_equal(track[:, :2], truth[:, 2:4])
        # 7days1's altitude was smoothed after the original release (up to 44 m).
        assert np.abs(track[:, 2] - truth[:, 4]).max() < 0.05
        assert np.array_equal(windows.wind[i], truth[:11, 5:7])


def test_neighbours_share_a_scene():
    windows = load_windows(MINI, "7days1", "test", 10)
    assert np.all(np.diff(windows.scene) >= 0)
    for s in np.unique(windows.scene):
        members = windows.scene == s
        assert len(np.unique(windows.start_frame[members])) == 1
        assert len(np.unique(windows.aircraft[members])) == members.sum()
    # At frame 9910 all three aircraft have a whole window and fly together.
    at = windows.start_frame == 9910
    assert sorted(windows.aircraft[at]) == [10532852, 10866934, 11322591]
    assert len(np.unique(windows.scene[at])) == 1


def test_stride_counts_from_group_first_frame():
    windows = load_windows(MINI, "7days1", "test", 10)
    assert np.all((windows.start_frame - 9900) % 10 == 0)
    # Groups 2 and 4 (frames 3166-3676) hold under 131 frames each: no window.
    assert windows.start_frame.min() >= 9900


def test_gap_breaks_a_run():
    rows = read_rows(MINI, "7days1", "test")
    flight = (rows[:, 0] == 11) & (rows[:, 2] == 11322591)
    holed = rows[~(flight & (rows[:, 1] == 10000))]
    windows = windows_from_rows(holed, stride=1)
    starts = windows.start_frame[windows.aircraft == 11322591]
    # 9900-9999 is too short for a window; after the missing frame 10000 a new run starts.
    assert np.array_equal(starts, np.arange(10001, 10250 - WINDOW_FRAMES + 2))


def test_concatenate_keeps_scenes_apart():
    windows = load_windows(MINI, "7days1", "test", 10)
    both = concatenate([windows, windows])
    assert len(both) == 2 * len(windows)
    assert len(np.unique(both.scene)) == 2 * len(np.unique(windows.scene))


def test_bad_names_and_folders():
    with pytest.raises(ValueError, match="subset"):
        load_windows(MINI, "8days", "test")
    with pytest.raises(ValueError, match="split"):
        load_windows(MINI, "7days1", "val")
    with pytest.raises(FileNotFoundError):
        load_windows(MINI, "7days2", "test")


def test_malformed_file_names_its_path(tmp_path):
    folder = tmp_path / "7days1" / "test"
    folder.mkdir(parents=True)
    (folder / "1_0_0_fled.txt").write_text("1 2 3 4 5 6 7\n8 9 10\n")
    with pytest.raises(ValueError, match="1_0_0_fled.txt"):
        read_rows(tmp_path, "7days1", "test")


@pytest.mark.skipif(not SHARED.is_dir(), reason="TrajAir data not present")
def test_paper_window_counts():
    counts = [len(load_windows(SHARED, s, "test", 10)) for s in ("7days1", "7days2", "7days3", "7days4")]
    assert counts == [7143, 2932, 1936, 3225]


@pytest.mark.skipif(not SHARED.is_dir(), reason="TrajAir data not present")
@pytest.mark.parametrize("subset", ["7days2", "7days4"])
def test_validation_is_a_fixed_fifth_of_train_held_out_by_whole_groups(subset: str) -> None:
    train, fit, validation = (read_rows(SHARED, subset, part) for part in ("train", "fit", "validation"))
    assert len(fit) + len(validation) == len(train)
    fit_groups, validation_groups = set(fit[:, 0]), set(validation[:, 0])
    assert not fit_groups & validation_groups and fit_groups | validation_groups == set(train[:, 0])
    assert 0.15 < len(validation) / len(train) < 0.25
    # Two separate stretches of the week, each a run of consecutive groups.
    groups = np.unique(train[:, 0])
    held = np.isin(groups, list(validation_groups))
    assert np.count_nonzero(np.diff(held.astype(int)) == 1) == 2
    # Fixed: the same part on every read, windows included.
    assert np.array_equal(read_rows(SHARED, subset, "validation"), validation)
    windows = [len(load_windows(SHARED, subset, part)) for part in ("train", "fit", "validation")]
    assert windows[1] + windows[2] == windows[0]


def test_an_unknown_split_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown split"):
        read_rows(MINI, "7days1", "check")
