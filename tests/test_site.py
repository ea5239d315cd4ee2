"""Your airfield: the site from the config, models that know their site, recording and training on recordings."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from pymavlink import mavutil

from utm_predict import cli, config, geo
from utm_predict.daemon import Daemon
from utm_predict.mavlink.record import TlogRecorder
from utm_predict.mavlink.source import open_source
from utm_predict.mavlink.tlog import encode_adsb_vehicle
from utm_predict.offline.relocate import relocate_tlog
from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict.domain import TRAJAIR_KBTP_CARD, ModelCard
from utm_predict.predict.gmr import GMRPredictor
from utm_predict.predict.registry import load_predictor, shipped_checkpoint
from utm_predict.rejects import Rejects

ROOT = Path(__file__).resolve().parents[1]
REPLAY_LOGS = ROOT / "replay_logs"
KBTP_RECORDINGS = sorted(REPLAY_LOGS.glob("encounter_*.tlog")) + sorted(REPLAY_LOGS.glob("ground_*.tlog"))
# Another runway at another latitude: a 20 km move north-east and runway 14 instead of 08.
ELSEWHERE = geo.Site(40.95, -79.78, 380.4, 140.0)


def _site_overrides(site: geo.Site) -> list[str]:
    return [f"reference.lat={site.lat}", f"reference.lon={site.lon}", f"reference.elevation_m={site.elevation_m}",
            f"reference.runway_heading_deg={site.runway_heading_deg}"]


def test_the_default_site_is_the_trajair_frame_of_the_shipped_models() -> None:
    site = geo.Site.from_reference(config.load().reference)
    assert site.distance_m(geo.KBTP_SITE) < 0.01
    assert abs(site.runway_heading_deg - geo.KBTP_RUNWAY_FRAME.bearing_deg) < 1e-3
    # The thresholds of KBTP's runway 26 lie on the x axis, 1.47 km along it.
    x, y, _ = site.runway_frame().from_wgs84(*geo.KBTP_RWY26, 0.0)
    assert abs(y) < 0.001 and 1.4 < x < 1.5


def test_a_configured_runway_frame_follows_its_heading_and_round_trips() -> None:
    frame = ELSEWHERE.runway_frame()
    local = ELSEWHERE.local_frame()
    heading = np.radians(ELSEWHERE.runway_heading_deg)
    along = np.array([1000 * np.sin(heading), 1000 * np.cos(heading), 0.0])  # 1 km along the runway
    left = np.array([-1000 * np.cos(heading), 1000 * np.sin(heading), 0.0])  # 1 km to its left
    model = frame.from_wgs84(*local.to_wgs84(np.stack([along, left])))
    np.testing.assert_allclose(model[:, :2], [[1.0, 0.0], [0.0, 1.0]], atol=1e-3)
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-8, 8, (100, 2)), rng.uniform(0.3, 2.0, 100)])
    lat, lon, alt = frame.to_wgs84(points)
    np.testing.assert_allclose(frame.from_wgs84(lat, lon, alt), points, atol=1e-4)  # 10 cm


def test_a_bad_runway_heading_is_a_config_error_naming_the_key() -> None:
    with pytest.raises(config.ConfigError, match="reference.runway_heading_deg"):
        config.load(overrides=["reference.runway_heading_deg=400"])


@pytest.fixture(scope="module")
def gmr_elsewhere(tmp_path_factory) -> Path:
    """The shipped gmr's mixture with the card of a model trained at ELSEWHERE."""
    model = GMRPredictor.load(shipped_checkpoint("gmr.pt"))
    model.card = ModelCard(ELSEWHERE, TRAJAIR_KBTP_CARD.domain)
    path = tmp_path_factory.mktemp("models") / "elsewhere.pt"
    model.save(path)
    return path


def test_a_model_runs_at_its_own_site_and_falls_back_to_cv_elsewhere(gmr_elsewhere, caplog) -> None:
    model = load_predictor("gmr", gmr_elsewhere)
    at_home = Daemon(config.load(overrides=_site_overrides(ELSEWHERE)), model, sinks=[])
    assert at_home.cycle.predictor.name == "gmr"
    # Within the tolerance (a reference on the other threshold of the same runway) it still applies.
    near = replace(ELSEWHERE, lat=ELSEWHERE.lat + 0.01)
    assert Daemon(config.load(overrides=_site_overrides(near)), model, sinks=[]).cycle.predictor.name == "gmr"
    with caplog.at_level(logging.WARNING, logger="utm_predict.cycle"):
        at_kbtp = Daemon(config.load(), model, sinks=[])
    assert at_kbtp.cycle.predictor.name == "cv"
    message = next(r.getMessage() for r in caplog.records if "another site" in r.getMessage())
    assert "40.950000, -79.780000" in message and "40.774548, -79.959237" in message


def test_model_info_prints_the_card_of_the_shipped_models_and_of_a_file(gmr_elsewhere, capsys) -> None:
    assert cli.main(["model-info"]) == 0
    shipped = capsys.readouterr().out
    assert "gmrnet.pt" in shipped and "gmr.pt" in shipped
    assert shipped.count("site        40.774548, -79.959237, elevation 380.4 m, runway heading 71.90° true") == 2
    assert "TrajAir 7days1, 7days2, 7days3, 7days4" in shipped
    assert cli.main(["model-info", "--checkpoint", str(gmr_elsewhere)]) == 0
    assert "site        40.950000, -79.780000" in capsys.readouterr().out
    assert cli.main(["model-info", "--checkpoint", str(gmr_elsewhere.with_name("missing.pt"))]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_a_version_1_checkpoint_reads_as_trained_on_trajair_at_kbtp(gmr_elsewhere, tmp_path) -> None:
    payload = torch.load(gmr_elsewhere, weights_only=True)
    payload["version"] = 1
    del payload["card"]
    old = tmp_path / "v1.pt"
    torch.save(payload, old)
    assert ckpt.load(old).card == TRAJAIR_KBTP_CARD
    payload["version"] = 2
    torch.save(payload, old)
    with pytest.raises(ckpt.CheckpointError, match="lacks card"):
        ckpt.load(old)


def test_the_recorder_rotates_hourly_and_never_overwrites(tmp_path) -> None:
    start = 1_767_225_600.0 + 3598  # two seconds before 01:00 UTC
    packets = [encode_adsb_vehicle(0xA00001 + i, 40.77, -79.95, 800.0, seq=i) for i in range(4)]
    recorder = TlogRecorder(tmp_path)
    for i, packet in enumerate(packets):
        recorder.write(start + i, _parsed(packet))
    recorder.close()
    assert [p.name for p in recorder.files] == ["20260101T0000Z.tlog", "20260101T0100Z.tlog"]
    again = TlogRecorder(tmp_path)  # a restart within the hour
    again.write(start + 10, _parsed(packets[0]))
    again.close()
    assert again.files[0].name == "20260101T0100Z_1.tlog"
    times = [t for f in sorted(tmp_path.glob("*.tlog")) for t, _ in open_source(str(f), Rejects())]
    assert times == [start, start + 1, start + 2, start + 3, start + 10]


FULL_DISK_SCRIPT = """
import logging, resource, signal, sys
from pymavlink import mavutil
from utm_predict.mavlink.record import TlogRecorder
from utm_predict.mavlink.tlog import encode_adsb_vehicle
logging.basicConfig(stream=sys.stderr)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # no file may grow past 4 KiB: a full disk
recorder = TlogRecorder(sys.argv[1])
parser = mavutil.mavlink.MAVLink(None)
for i in range(600):
    packet = encode_adsb_vehicle(0xA00001, 40.77, -79.95, 800.0, seq=i % 256)
    recorder.write(1767225600.0 + i, parser.decode(bytearray(packet)))
recorder.close()
print(recorder.records, recorder.failed_writes, len(recorder.files))
"""


@pytest.mark.slow
def test_a_full_disk_pauses_recording_with_one_log_line_and_keeps_going(tmp_path) -> None:
    done = subprocess.run([sys.executable, "-c", FULL_DISK_SCRIPT, str(tmp_path)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    records, failed, files = map(int, done.stdout.split())
    pauses = done.stderr.count("recording paused")
    # 600 s of messages: a pause of 60 s after each failure, a fresh file after each pause.
    assert records > 0 and failed > 0 and records + failed == 600
    assert 2 <= pauses <= 10 and files == pauses
    # What was written before each failure is intact and readable.
    recorded = sum(1 for f in sorted(tmp_path.glob("*.tlog")) for _ in open_source(str(f), Rejects()))
    assert 0 < recorded <= records


def _parsed(packet: bytes):
    parser = mavutil.mavlink.MAVLink(None)
    return parser.decode(bytearray(packet))


def _send_head_on(link, frame: geo.LocalFrame, elapsed: float, speed: float = 100.0, gap: float = 3000.0) -> None:
    for icao, sign in ((0xA1B2C3, 1.0), (0x4D2F10, -1.0)):
        east = sign * (-gap / 2 + speed * elapsed)
        lat, lon, _ = frame.to_wgs84(np.array([east, 0.0, 0.0]))
        link.mav.adsb_vehicle_send(icao, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0, 1_000_000,
                                   9000 if sign > 0 else 27000, int(speed * 100), 0, b"TEST", 1, 1,
                                   mavutil.mavlink.ADSB_FLAGS_VALID_COORDS | mavutil.mavlink.ADSB_FLAGS_VALID_ALTITUDE
                                   | mavutil.mavlink.ADSB_FLAGS_VALID_HEADING
                                   | mavutil.mavlink.ADSB_FLAGS_VALID_VELOCITY, 1200)


@pytest.mark.slow
def test_run_record_writes_what_replay_reads_and_survives_sigterm(tmp_path, free_port) -> None:
    """A live run over real UDP with --record, stopped by SIGTERM; replaying the recording raises the same alert."""
    cfg = config.load()
    port = free_port()
    live_alerts, replay_alerts, record = tmp_path / "live.jsonl", tmp_path / "replay.jsonl", tmp_path / "rec"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "run", "--connect", f"udpin:127.0.0.1:{port}", "--record",
         str(record), "--alerts", str(live_alerts), "--set", "predictor=cv"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    sent = 0
    early = []
    try:
        while not any("listening on" in line for line in early):  # its socket is bound: nothing sent is lost
            early.append(daemon.stderr.readline())
            assert early[-1], "the daemon stopped before listening"
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < 13.0:  # inside 1 nmi after 11.5 s
            _send_head_on(link, geo.Site.from_reference(cfg.reference).local_frame(), elapsed)
            sent += 2
            time.sleep(0.25)
        time.sleep(0.5)
    finally:
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=30)
        link.close()
    err = "".join(early) + err
    assert daemon.returncode == 0, err
    recorded = sorted(record.glob("*.tlog"))
    received = int(re.search(r"messages read: (\d+)", err).group(1))
    assert received == sent
    assert recorded and f"recorded {received} messages" in err, err[-1500:]
    assert sum(1 for f in recorded for _ in open_source(str(f), Rejects())) == received
    # A run across the hour writes two files: one recording, replayed as one stream.
    whole = tmp_path / "whole.tlog"
    whole.write_bytes(b"".join(path.read_bytes() for path in recorded))
    assert cli.main(["replay", str(whole), "--alerts", str(replay_alerts), "--set", "predictor=cv"]) == 0
    live = [json.loads(line) for line in live_alerts.read_text().splitlines() if '"raised"' in line]
    replayed = [json.loads(line) for line in replay_alerts.read_text().splitlines() if '"raised"' in line]
    assert [a["aircraft"] for a in live] == [a["aircraft"] for a in replayed] == [["4D2F10", "A1B2C3"]]
    assert abs(live[0]["time"] - replayed[0]["time"]) <= 1.0


def test_a_tiny_tlogs_training_run_gives_a_model_of_its_site_that_the_daemon_uses(tmp_path, capsys, caplog) -> None:
    """gmr and a fine-tuned gmrnet from the committed KBTP recordings, moved to another site."""
    moved = tmp_path / "moved"
    moved.mkdir()
    for path in KBTP_RECORDINGS:
        _move_recording(path, moved / path.name, geo.KBTP_SITE, ELSEWHERE)
    site_file = tmp_path / "site.yaml"
    site_file.write_text("reference:\n" + "".join(f"  {k}: {v}\n" for k, v in ELSEWHERE.to_dict().items()))
    out = tmp_path / "site_gmr.pt"
    assert cli.main(["train", "--predictor", "gmr", "--tlogs", str(moved), "--config", str(site_file),
                     "--stride", "1", "--out", str(out), "--option", "components=3"]) == 0
    card = ckpt.load(out).card
    assert card.site == ELSEWHERE
    assert 3.0 < card.domain.radius_km < 6.0  # the recordings' traffic, measured in the new frame
    net_out = tmp_path / "site_gmrnet.pt"
    assert cli.main(["train", "--predictor", "gmrnet", "--tlogs", str(moved), "--config", str(site_file),
                     "--stride", "1", "--out", str(net_out), "--init-from", str(shipped_checkpoint("gmrnet.pt")),
                     "--option", "epochs=1", "--option", "trajair1_epochs=0", "--option", "components=3"]) == 0
    assert ckpt.load(net_out).data["init_from"] == "gmrnet.pt"
    # The state files that would resume an interrupted run are gone once the checkpoint is written.
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(net_out.name)] == [net_out.name]
    capsys.readouterr()
    alerts = tmp_path / "alerts.jsonl"
    encounter = moved / "encounter_7days1_g24.tlog"
    caplog.set_level(logging.INFO, logger="utm_predict.daemon")
    assert cli.main(["replay", str(encounter), "--config", str(site_file), "--set", f"checkpoint={net_out}",
                     "--alerts", str(alerts)]) == 0
    assert (f"starting: the gmrnet predictor from {net_out.name}, its card's site {ELSEWHERE.describe()}"
            in caplog.messages)
    raised = [json.loads(line) for line in alerts.read_text().splitlines() if '"raised"' in line]
    # The daemon at the new site takes the model trained there (cv only for an aircraft outside its domain).
    assert raised and "gmrnet" in {a["predictor"] for a in raised}
    assert all("gmrnet" in a["predictor"] for a in raised)
    with pytest.raises(SystemExit):  # --data and --tlogs are one or the other
        cli.main(["train", "--predictor", "gmr", "--tlogs", str(moved), "--data", "x", "--out", str(out)])


def _move_recording(source: Path, target: Path, old: geo.Site, new: geo.Site) -> None:
    assert relocate_tlog(source, target, old, new) > 0


def test_the_site_files_in_config_load_and_kbtp_is_the_default() -> None:
    assert config.load(ROOT / "config" / "kbtp.yaml") == config.load()
    example = config.load(ROOT / "config" / "example-site.yaml")
    assert geo.Site.from_reference(example.reference).distance_m(geo.KBTP_SITE) > 1e6


TRAJAIR = ROOT.parent / "shared" / "data" / "trajair"


@pytest.mark.skipif(not (TRAJAIR / "7days2").is_dir(), reason="TrajAir data not present")
def test_windows_built_from_a_tlog_are_the_trajair_windows_of_the_same_traffic(tmp_path) -> None:
    """TrajAir groups written to a tlog and read back through decoding and tracking: the same windows,
    within the Kalman filter's smoothing, with the data's wind."""
    from utm_predict.offline import recorded, training, trajair, trajair_tlog

    rows = trajair.read_rows(TRAJAIR, "7days2", "validation")
    groups = [int(g) for g in np.unique(rows[:, 0])[:8]]
    tlog = tmp_path / "groups.tlog"
    trajair_tlog.convert(TRAJAIR, "7days2", "validation", tlog, groups=groups)
    built, traffic = recorded.load_tlog_windows([tlog], config.load(), training.MODEL_CLASSES, stride=1)
    truth = trajair.windows_from_rows(rows[np.isin(rows[:, 0], groups)], stride=1)
    index = lambda w: {(int(a), int(f)): i for i, (a, f) in enumerate(zip(w.aircraft, w.start_frame))}
    built_index, truth_index = index(built), index(truth)
    common = sorted(built_index.keys() & truth_index.keys())
    assert len(common) >= 0.98 * len(truth)
    b, t = np.array([built_index[k] for k in common]), np.array([truth_index[k] for k in common])
    track = lambda w, i: np.concatenate([w.past[i], w.future[i]], axis=1)
    error_m = np.linalg.norm(track(built, b) - track(truth, t), axis=-1) * 1000
    assert np.median(error_m) < 6.0 and np.percentile(error_m, 95) < 25.0
    # The wind written as WIND messages comes back, a second late only where it changes.
    assert np.mean(np.abs(built.wind[b] - truth.wind[t]).max(axis=-1) < 0.06) > 0.99
