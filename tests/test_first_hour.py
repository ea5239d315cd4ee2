"""What a new user meets first: a wrong file given, training on recordings far apart, the start-up line."""

from __future__ import annotations

import logging
import random
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20.ardupilotmega import ADSB_EMITTER_TYPE_LIGHT

from utm_predict import cli
from utm_predict.mavlink import TlogWriter, encode_adsb_vehicle

T0 = 1_700_000_000.0


def _write_tlog(path: Path, seconds: int = 5) -> Path:
    with TlogWriter(path) as writer:
        for second in range(seconds):
            writer.write(encode_adsb_vehicle(0xA00001, 40.0 + 1e-4 * second, -80.0, 500.0, heading_deg=0.0,
                                             speed_ms=11.0, climb_ms=0.0), T0 + second)
    return path


def _replay(tlog: Path, tmp_path: Path) -> int:
    return cli.main(["replay", str(tlog), "--alerts", str(tmp_path / "alerts.jsonl"), "--set", "predictor=cv"])


@pytest.mark.parametrize("content", [random.Random(7).randbytes(20_000), b""], ids=["random bytes", "empty"])
def test_a_file_with_no_mavlink_is_refused_in_one_line(tmp_path, capsys, content) -> None:
    wrong = tmp_path / "photo.tlog"
    wrong.write_bytes(content)
    assert _replay(wrong, tmp_path) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"utm-predict: no MAVLink in {wrong}"
    assert not (tmp_path / "alerts.jsonl").exists()


def test_a_good_tlog_with_garbage_after_it_still_replays(tmp_path, capsys) -> None:
    tlog = _write_tlog(tmp_path / "good.tlog")
    with open(tlog, "ab") as file:
        file.write(random.Random(8).randbytes(500))
    assert _replay(tlog, tmp_path) == 0
    out = capsys.readouterr().out
    assert "messages read: 5 " in out


def _write_flight(path: Path, start: float, icao: int, seconds: int = 150) -> Path:
    with TlogWriter(path) as writer:
        for second in range(seconds):
            # About 50 m/s east of KBTP's runway 08, a light aircraft as the shipped models know.
            writer.write(encode_adsb_vehicle(icao, 40.78, -79.96 + 6e-4 * second, 700.0, heading_deg=90.0,
                                             speed_ms=50.0, climb_ms=0.0, emitter_type=ADSB_EMITTER_TYPE_LIGHT),
                         start + second)
    return path


def test_recordings_months_apart_give_the_windows_of_the_same_recordings_back_to_back(tmp_path, monkeypatch):
    from utm_predict import config
    from utm_predict.offline import recorded, training

    samples = 0
    sample = recorded._RowBuilder._sample

    def counted(builder, second):
        nonlocal samples
        samples += 1
        # A gap stepped second by second would run here for minutes: fail at once instead.
        assert samples < 10_000, "a gap is stepped second by second"
        sample(builder, second)

    monkeypatch.setattr(recorded._RowBuilder, "_sample", counted)
    first = _write_flight(tmp_path / "a.tlog", T0, 0xA00001)

    def windows(gap_s: float, name: str):
        nonlocal samples
        samples = 0
        second = _write_flight(tmp_path / name, T0 + 150 + gap_s, 0xA00002)
        built, _ = recorded.load_tlog_windows([first, second], config.load(), training.MODEL_CLASSES, stride=10)
        return built, samples

    near, near_samples = windows(60.0, "b_near.tlog")
    far, far_samples = windows(90 * 86400 + 60.0, "b_far.tlog")
    assert len(near.past) > 0 and set(near.aircraft) == {0xA00001, 0xA00002}
    assert far_samples == near_samples
    for field in ("past", "future", "wind", "scene", "aircraft", "start_frame"):
        np.testing.assert_array_equal(getattr(far, field), getattr(near, field))


def test_the_start_up_line_names_the_checkpoint_file_and_its_cards_site(tmp_path, caplog) -> None:
    from utm_predict import geo

    caplog.set_level(logging.INFO, logger="utm_predict.daemon")
    assert cli.main(["replay", str(_write_tlog(tmp_path / "a.tlog")), "--alerts", str(tmp_path / "alerts.jsonl"),
                     "--set", "predictor=gmr"]) == 0
    started = [r.getMessage() for r in caplog.records if r.getMessage().startswith("starting: the gmr predictor")]
    assert started == [f"starting: the gmr predictor from gmr.pt (shipped), its card's site {geo.KBTP_SITE.describe()}"]


def test_plot_gives_each_separation_its_axis_shades_the_loss_and_names_the_alerts_predictor() -> None:
    from matplotlib.patches import Rectangle

    from utm_predict import config
    from utm_predict.core import AircraftId
    from utm_predict.offline import encounter_plot

    cfg = config.load(overrides=["predictor=cv"])
    encounter = Path(__file__).resolve().parents[1] / "replay_logs" / "encounter_7days1_g24.tlog"
    fig, line = encounter_plot.draw(cfg, encounter, (AircraftId.adsb(0xA18148), AircraftId.adsb(0xA384F6)))
    plan, horizontal, vertical = fig.axes  # no twin axis
    assert horizontal.get_ylabel() == "horizontal separation, m" and vertical.get_ylabel() == "vertical separation, m"
    assert "(cv)" in horizontal.get_title() and "(first alert)" in line
    # The replay log's README: separation lost for five seconds from the `loss` event on, shaded on both timelines.
    for axis in (horizontal, vertical):
        spans = [p for p in axis.patches if isinstance(p, Rectangle)]
        loss = [line.get_xdata()[0] for line in axis.get_lines() if line.get_color() == "darkred"]
        assert len(spans) == 1 and len(loss) == 1
        assert abs(spans[0].get_x() - loss[0]) <= 1 and 4 <= spans[0].get_width() <= 6


def test_the_window_minimum_follows_the_components_asked_for(tmp_path, capsys) -> None:
    from utm_predict.offline import training

    tlog = _write_flight(tmp_path / "short.tlog", T0, 0xA00001, seconds=300)

    def train(*options: str) -> int:
        return cli.main(["train", "--predictor", "gmr", "--tlogs", str(tlog), "--out", str(tmp_path / "gmr.pt"),
                         *[a for o in options for a in ("--option", o)]])

    assert train() == 2  # the shipped model's 200 components need 1000 windows
    err = capsys.readouterr().err
    assert f"{200 * training.WINDOWS_PER_COMPONENT} are needed for components=200" in err
    assert "--option components=" in err and not (tmp_path / "gmr.pt").exists()
    assert train("components=5") == 2
    assert f"{5 * training.WINDOWS_PER_COMPONENT} are needed for components=5" in capsys.readouterr().err
    assert train("components=2") == 0 and (tmp_path / "gmr.pt").is_file()


def test_a_mixture_of_components_each_holding_one_vector_is_refused() -> None:
    from utm_predict.predict.mixture import fit_gaussian_mixture

    z = np.random.default_rng(0).normal(size=(8, 3))
    with pytest.raises(ValueError, match="degenerate: 8 of its 8 components hold less than 2 of the 8"):
        fit_gaussian_mixture(z, 8, progress=False)


def test_init_from_gmrnet_names_the_shipped_model_from_any_folder(tmp_path, monkeypatch) -> None:
    from utm_predict.predict.registry import NETWORK_FILE, shipped_checkpoint

    monkeypatch.chdir(tmp_path)

    def init_from(value: str) -> str:
        return cli.build_parser().parse_args(["train", "--predictor", "gmrnet", "--tlogs", "a.tlog", "--out", "b.pt",
                                              "--init-from", value]).init_from

    shipped = Path(init_from("gmrnet"))
    assert shipped.is_absolute() and shipped == shipped_checkpoint(NETWORK_FILE) and shipped.is_file()
    assert init_from("./gmrnet") == "./gmrnet"  # a file of that name is still reachable


def test_a_model_card_names_the_classes_its_training_traffic_held(tmp_path) -> None:
    """A light aircraft and a UAV recorded together: the UAV is not trained on, and the card names
    the light class alone, not every class a model may learn."""
    from utm_predict.core import AircraftClass
    from utm_predict.mavlink import encode_global_position_int
    from utm_predict.offline import training
    from utm_predict.predict import checkpoint as ckpt

    tlog = tmp_path / "light_and_uav.tlog"
    with TlogWriter(tlog) as writer:
        for second in range(300):
            writer.write(encode_adsb_vehicle(0xA00001, 40.78, -79.96 + 6e-4 * second, 700.0, heading_deg=90.0,
                                             speed_ms=50.0, climb_ms=0.0, emitter_type=ADSB_EMITTER_TYPE_LIGHT),
                         T0 + second)
            writer.write(encode_global_position_int(1, 40.77, -79.95 + 1e-4 * second, 450.0, (8.5, 0.0, 0.0),
                                                    relative_alt_m=70.0, time_boot_s=second), T0 + second)
    assert AircraftClass.LIGHT in training.MODEL_CLASSES and len(training.MODEL_CLASSES) > 1
    assert cli.main(["train", "--predictor", "gmr", "--tlogs", str(tlog), "--option", "components=2",
                     "--out", str(tmp_path / "gmr.pt")]) == 0
    assert ckpt.load(tmp_path / "gmr.pt").card.domain.classes == {AircraftClass.LIGHT}
