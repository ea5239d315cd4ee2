"""The gateway and the alert consumer against a real nats-server: a recording and a live UDP link
(hostile input included) into UTM_IN by cell, and the alert stream into a file across a crash."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config
from utm_predict.cluster import bus, wire
from utm_predict.cluster.alerts_out import AlertFile
from utm_predict.cluster.cells import Cells
from utm_predict.cluster.routing import MAX_WAITING_SENDERS
from utm_predict.mavlink.remote_id import transmitter
from utm_predict.mavlink.signing import link_signing
from utm_predict.mavlink.tlog import read_tlog
from utm_predict.rejects import Rejects

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "replay_logs" / "uas_remote_id_converging.tlog"
CLI = [sys.executable, "-m", "utm_predict.cli"]


def _read_in(url: str) -> dict[str, list[wire.Envelope]]:
    """Every envelope of UTM_IN, by cell, in stream order."""
    async def read() -> dict[str, list[wire.Envelope]]:
        client, js = await bus.connect(url, "test-reader")
        by_cell: dict[str, list[wire.Envelope]] = defaultdict(list)
        subscription = await js.pull_subscribe(wire.in_subject("*"), durable=f"reader{time.monotonic_ns()}",
                                               stream=wire.IN_STREAM)
        while True:
            try:
                messages = await subscription.fetch(1000, timeout=1.0)
            except asyncio.TimeoutError:
                break
            for msg in messages:
                by_cell[msg.subject.removeprefix(wire.in_subject(""))].append(wire.decode(msg.data))
                await msg.ack()
        await client.close()
        return by_cell
    return asyncio.run(read())


def _frames(envelopes: list[wire.Envelope]) -> list[wire.Envelope]:
    return [e for e in envelopes if e.kind == wire.Kind.FRAME]


@pytest.mark.slow
def test_a_recording_reaches_every_cell_of_each_frame_with_its_time_and_ends_everywhere(nats_server) -> None:
    done = subprocess.run([*CLI, "gateway", "--tlog", str(RECORDING), "--nats", nats_server.url],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    by_cell = _read_in(nats_server.url)
    cells = Cells.from_config(config.load())
    records = list(read_tlog(RECORDING, Rejects()))
    where: dict[bytes, set[str]] = defaultdict(set)
    for cell, envelopes in by_cell.items():
        for envelope in _frames(envelopes):
            where[envelope.frame].add(cell)
    sender_cells: dict[tuple, set[str]] = defaultdict(set)
    for recorded, msg in records:
        if msg.get_type() == "GLOBAL_POSITION_INT":
            expected = set(cells.of(msg.lat * 1e-7, msg.lon * 1e-7))
            sender_cells[("mavlink", msg.get_srcSystem())] |= expected
        elif msg.get_type() == "OPEN_DRONE_ID_LOCATION":
            expected = set(cells.of(msg.latitude * 1e-7, msg.longitude * 1e-7))
            sender_cells[transmitter(msg)] |= expected
        else:
            continue
        assert where[bytes(msg.get_msgbuf())] == expected
        for cell in expected:
            assert any(e.time == recorded and e.frame == bytes(msg.get_msgbuf()) for e in by_cell[cell])
    assert by_cell, "published to some cell"
    last_time = records[-1][0]
    for cell, envelopes in by_cell.items():
        assert envelopes[-1] == wire.Envelope(wire.Kind.END, last_time), cell
    # A heartbeat goes with its vehicle, a basic id with its transmitter: to its cells, before its first location.
    for recorded, msg in records:
        frame = bytes(msg.get_msgbuf())
        if msg.get_type() == "HEARTBEAT":
            assert where[frame] and where[frame] <= sender_cells[("mavlink", msg.get_srcSystem())]
        elif msg.get_type() == "OPEN_DRONE_ID_BASIC_ID":
            assert where[frame] and where[frame] <= sender_cells[transmitter(msg)]
    for cell, envelopes in by_cell.items():
        kinds = [mavlink.MAVLink(None).decode(bytearray(e.frame)).get_type() for e in _frames(envelopes)]
        if "OPEN_DRONE_ID_LOCATION" in kinds:
            assert kinds.index("OPEN_DRONE_ID_BASIC_ID") < kinds.index("OPEN_DRONE_ID_LOCATION")


@pytest.mark.slow
def test_a_file_without_mavlink_is_refused_in_one_line(nats_server, tmp_path) -> None:
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    done = subprocess.run([*CLI, "gateway", "--tlog", str(empty), "--nats", nats_server.url],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == f"utm-predict: no MAVLink in {empty}"


def _position(packer: mavlink.MAVLink, lat_e7: int) -> bytes:
    return bytes(mavlink.MAVLink_global_position_int_message(0, lat_e7, -799_592_370, 700_000, 320_000, 100, 0, 0, 0)
                 .pack(packer))


@pytest.mark.slow
def test_a_live_link_takes_hostile_input_counts_it_and_goes_on(nats_server, free_port, tmp_path) -> None:
    open_port, signed_port = free_port(), free_port()
    key_file = tmp_path / "link.key"
    key_file.write_text("correct horse battery staple\n")
    key_file.chmod(0o600)
    settings = tmp_path / "settings.yaml"
    signed_url = f"udpin:127.0.0.1:{signed_port}"
    settings.write_text(f'links:\n  "{signed_url}": {{signing_key: "{key_file}", require_signed: true}}\n'
                        "rate_caps: {per_link_per_s: 100000, per_sender_per_s: 100000}\n")
    gateway = subprocess.Popen([*CLI, "gateway", "--connect", f"udpin:127.0.0.1:{open_port}", "--connect", signed_url,
                                "--config", str(settings), "--nats", nats_server.url],
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        for line in gateway.stderr:
            if "listening on" in line:
                break
        packer = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        forger = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            def send(packet: bytes, port: int = open_port) -> None:
                udp.sendto(packet, ("127.0.0.1", port))
            send(b"\x00garbage\xfd\x01not a packet")
            send(bytes(mavlink.MAVLink_adsb_vehicle_message(
                0xABCDEF, 2_000_000_000, -799_592_370, 0, 800_000, 0, 5000, 0, b"FORGED", 0, 1,
                mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE, 0).pack(forger)))
            for n in range(MAX_WAITING_SENDERS + 500):  # new Remote ID transmitters, none with a position
                send(bytes(mavlink.MAVLink_open_drone_id_basic_id_message(
                    0, 0, n.to_bytes(4, "big") + bytes(16), 1, 2, b"SN%06d" % n + bytes(12)).pack(forger)))
                if n % 100 == 0:
                    time.sleep(0.05)  # within the kernel's receive buffer
            send(_position(packer, 407_745_480), signed_port)  # unsigned on a link that requires signing
            send(bytes(mavlink.MAVLink_heartbeat_message(2, 3, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3)
                       .pack(packer)))
            send(_position(packer, 407_745_480))
            signed = mavlink.MAVLink(None, srcSystem=8, srcComponent=1)
            signed.signing = link_signing(config.load(settings).links[signed_url].signing_key, link_id=1)
            send(_position(signed, 407_745_480), signed_port)
            time.sleep(3.0)
    finally:
        gateway.send_signal(signal.SIGINT)
        log = gateway.communicate(timeout=60)[1]
    assert gateway.returncode == 0, log
    stopped = next(line for line in log.splitlines() if "stopped:" in line)
    for reason in ("bad_data", "latitude_out_of_range", "unsigned packet"):
        assert reason in stopped, stopped
    waiting = int(stopped.split("senders without a position ")[1].split(",")[0])
    # The flood filled the bound; the vehicle's heartbeat took a place and left it with its first position.
    assert waiting == MAX_WAITING_SENDERS - 1, stopped
    by_cell = _read_in(nats_server.url)
    home = Cells.from_config(config.load()).of(40.774548, -79.959237)
    assert sorted(by_cell) == sorted(home)
    for cell in home:
        frames = [mavlink.MAVLink(None).decode(bytearray(e.frame)) for e in _frames(by_cell[cell])]
        assert [(m.get_type(), m.get_srcSystem()) for m in frames] == [
            ("HEARTBEAT", 7), ("GLOBAL_POSITION_INT", 7), ("GLOBAL_POSITION_INT", 8)]
        assert [e.link for e in _frames(by_cell[cell])] == [0, 0, 1]
        assert any(e.kind == wire.Kind.TICK for e in by_cell[cell]), "a quiet cell is ticked"


async def _publish_alerts(url: str, lines: list[bytes], cells: tuple[str, ...]) -> None:
    client, js = await bus.connect(url, "test-workers")
    cells_bucket, _, _ = await bus.ensure(js, config.load().cluster)
    for cell in cells:
        await cells_bucket.put(cell, b'{"first_time": 0}')
    for n, line in enumerate(lines):
        await js.publish(wire.alert_subject(cells[n % len(cells)]), line, headers={wire.MSG_ID_HEADER: f"event-{n}"})
    for cell in cells:
        await js.publish(wire.alert_subject(cell), b"", headers={wire.END_HEADER: "1767225700.0"})
    await client.close()


def _alert(n: int) -> bytes:
    return json.dumps({"time": 1767225600 + n, "event": "raised", "aircraft": ["A1", f"A{n + 2}"]}).encode()


@pytest.mark.slow
def test_the_alert_file_survives_a_crash_with_no_line_lost_or_doubled(nats_server, tmp_path) -> None:
    lines = [_alert(n) for n in range(1000)]
    hostile = [b"not json", b"[1, 2]"]
    cells = ("842a107ffffffff", "842a103ffffffff")
    asyncio.run(_publish_alerts(nats_server.url, lines[:500] + hostile + lines[500:], cells))
    out = tmp_path / "alerts.jsonl"
    first = subprocess.Popen([*CLI, "alerts", "--nats", nats_server.url, "--out", str(out)],
                             stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not out.exists() or len(out.read_bytes().splitlines()) < 50):
        time.sleep(0.01)
    first.send_signal(signal.SIGKILL)
    first.wait(30)
    written = out.read_bytes().splitlines()
    assert 50 <= len(written) < 500, "killed mid-way, before the hostile messages"
    # Killed anywhere: maybe after a line was written and before its ack, which the restart then must not double.
    done = subprocess.run([*CLI, "alerts", "--nats", nats_server.url, "--out", str(out), "--until-ended"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.read_bytes().splitlines() == lines
    assert "2 messages skipped as not one JSON object" in done.stderr


def test_a_line_cut_short_by_a_crash_is_removed_before_writing_on(tmp_path) -> None:
    out = tmp_path / "alerts.jsonl"
    out.write_bytes(_alert(0) + b"\n" + _alert(1)[:9])
    alerts = AlertFile(out)
    alerts.add(_alert(0).decode())  # the last whole line, delivered again: not written twice
    alerts.add(_alert(1).decode())
    alerts.sync()
    alerts.close()
    assert out.read_bytes().splitlines() == [_alert(0), _alert(1)]


def test_a_batch_written_but_not_acked_is_not_written_twice(tmp_path) -> None:
    """A crash after a batch's lines reached the file and before its ack: the batch comes again from
    its first line, and only the lines after what the file holds are written."""
    out = tmp_path / "alerts.jsonl"
    out.write_bytes(b"".join(_alert(n) + b"\n" for n in range(5)))  # 0-1 acked, 2-4 written unacked
    alerts = AlertFile(out)
    for n in range(2, 8):
        alerts.add(_alert(n).decode())
    alerts.sync()
    alerts.close()
    assert out.read_bytes().splitlines() == [_alert(n) for n in range(8)]
