"""A worker killed mid-feed loses nothing: the whole cluster (gateway on a live UDP link, three
workers, the alert consumer) against a real nats-server, fed in real time.

Three fields 60 km apart (`cluster_scenes.FIELDS_KM`), their traffic in seven cells. Each field
has a pair of light aircraft head-on from the start, raised within seconds and losing separation
after the kill, and a pair of UAVs that hover 800 m apart until `CLOSE_AT_S`, then fly head-on and
lose separation more than 30 s later. The worker holding the cell that owns the first field's UAV
pair is killed at about `CLOSE_AT_S`, once an alert of its cells is written: its cells are leased
again within the lease and a scan, the UAV conflict is raised before its loss, and every alert
published before the kill is in the file once."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nats")
pytest.importorskip("h3")

from nats.js.api import ConsumerConfig, DeliverPolicy  # noqa: E402
from nats.js.errors import NoKeysError  # noqa: E402

from cluster_scenes import FIELDS_KM, LIGHT  # noqa: E402
from test_cluster_worker import holders_in  # noqa: E402
from uas_scenes import FRAME, T0, Scene  # noqa: E402
from utm_predict import config  # noqa: E402
from utm_predict.cluster import bus, wire  # noqa: E402
from utm_predict.cluster.alerts_out import DEFAULT_DURABLE  # noqa: E402
from utm_predict.cluster.cells import Cells  # noqa: E402

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
WORKERS = ("wa", "wb", "wc")
FIELDS = FIELDS_KM[:3]
CLOSE_AT_S = 20.0  # the UAV pairs start closing; the kill comes once the victim has raised an alert
UAV_GAP_M, UAV_SPEED_MS, UAV_LATERAL_M = 800.0, 10.0, 15.0
# The light pair meets 100 m north of the UAVs (and 560 m above them), so that both pairs belong to one
# cell: the light pair's alert, raised at once, is the victim's before the UAVs close.
LIGHT_NORTH_M = -700.0
SECONDS = 80  # the feed's length; the test stops it once the UAV loss is written
TAKEOVER_S = 10.0  # lease_s 5 and the 1 s scan, with room for the server's expiry timer
MIN_NOTICE_S = 30.0  # the UAV loss comes at least this long after the kill
# Bounds on a hung process only; nothing here is timed but the takeover.
IN_FEED_S = 60.0  # what the test waits for during the feed comes well within this
LATE_S = 30.0  # how long after its scheduled time an alert line may take to reach the file

# The horizontal distance of the UAV pair falls under the UAS minimum this long after it starts closing.
UAV_LOSS_AFTER_S = (UAV_GAP_M - np.sqrt(config.load().separation_uas.horizontal_m ** 2 - UAV_LATERAL_M ** 2)) / (
    2 * UAV_SPEED_MS)


def _key(line: dict) -> tuple:
    """What makes an alert event one event (its alert_id may differ between two workers' runs)."""
    return line["time"], line["event"], line["level"], tuple(line["aircraft"])


def scene() -> Scene:
    """Per field: light aircraft ICAO A000(2k+1)/(2k+2) head-on at 50 m/s from 4 km (loss after 34 s);
    UAVs sys(2k+1)/sys(2k+2) hovering at 40 m, closing at 2 x 10 m/s from `CLOSE_AT_S`."""
    built = Scene()
    for k, (east_km, north_km) in enumerate(FIELDS):
        centre = np.array([east_km * 1000, north_km * 1000, 0.0])
        for t in range(SECONDS):
            built.adsb(0xA00001 + 2 * k, t + 0.1, centre + [-2000 + 50 * t, LIGHT_NORTH_M, 600], [50, 0, 0], LIGHT)
            built.adsb(0xA00002 + 2 * k, t + 0.3, centre + [2000 - 50 * t, LIGHT_NORTH_M, 600], [-50, 0, 0], LIGHT)
            flown = UAV_SPEED_MS * max(0.0, t - CLOSE_AT_S)
            speed = UAV_SPEED_MS if t >= CLOSE_AT_S else 0.0
            built.uav(1 + 2 * k, t + 0.5, centre + [-UAV_GAP_M / 2 + flown, -800, 40], [speed, 0, 0])
            built.uav(2 + 2 * k, t + 0.7, centre + [UAV_GAP_M / 2 - flown, -800 + UAV_LATERAL_M, 40], [-speed, 0, 0])
    return built


class Cluster:
    """The test's own view of the server: leases, cells, the alert stream, the consumer's backlog."""

    def __init__(self, url: str) -> None:
        self.loop = asyncio.new_event_loop()
        self.client, self.js = self._run(bus.connect(url, "test-observer"))
        self.cells_kv, self.leases, _ = self._run(bus.ensure(self.js, config.load().cluster))

    def _run(self, coroutine):
        return self.loop.run_until_complete(coroutine)

    def holders(self) -> dict[str, str]:
        return self._run(holders_in(self.leases))

    def known_cells(self) -> set[str]:
        async def read() -> set[str]:
            try:
                return set(await self.cells_kv.keys())
            except NoKeysError:
                return set()
        return self._run(read())

    def alerts(self) -> list[tuple[str, str]]:
        """(cell, line) of every message on the alert stream now, in stream order."""
        async def read() -> list[tuple[str, str]]:
            last = (await self.js.stream_info(wire.ALERT_STREAM)).state.last_seq
            found: list[tuple[str, str]] = []
            if not last:
                return found
            sub = await self.js.subscribe(wire.alert_subject("*"), stream=wire.ALERT_STREAM, ordered_consumer=True,
                                          config=ConsumerConfig(deliver_policy=DeliverPolicy.ALL))
            while True:
                msg = await sub.next_msg(timeout=10)
                if not (msg.headers and wire.END_HEADER in msg.headers):
                    found.append((msg.subject.removeprefix(wire.alert_subject("")), msg.data.decode()))
                if msg.metadata.sequence.stream >= last:
                    break
            await sub.unsubscribe()
            return found
        return self._run(read())

    def consumer_backlog(self) -> int:
        info = self._run(self.js.consumer_info(wire.ALERT_STREAM, DEFAULT_DURABLE))
        return info.num_pending + info.num_ack_pending

    def close(self) -> None:
        self._run(self.client.close())
        self.loop.close()


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _find(lines: list[str], event: str, aircraft: list[str]) -> dict | None:
    return next((line for line in map(json.loads, lines) if line["event"] == event and line["aircraft"] == aircraft),
                None)


class Feed(threading.Thread):
    """The scene over UDP on the wall clock: each packet sent at its second after `started_at`."""

    def __init__(self, port: int, records: list[tuple[float, bytes, int]]) -> None:
        super().__init__(daemon=True)
        self.port, self.records = port, records
        self.halt = threading.Event()
        self.started_at = time.time()

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            for at, packet, _ in self.records:
                if self.halt.wait(max(0.0, self.started_at + (at - T0) - time.time())):
                    return
                udp.sendto(packet, ("127.0.0.1", self.port))

    def elapsed(self) -> float:
        return time.time() - self.started_at


def _wait_until(condition, what: str, timeout_s: float, interval_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        assert time.monotonic() < deadline, f"never happened within {timeout_s:.0f} s: {what}"
        time.sleep(interval_s)
    return value


def test_a_killed_workers_cells_go_on_with_no_alert_lost_or_doubled(nats_server, start_cli, free_port, tmp_path):
    cells = Cells.from_config(config.load())
    lats, lons, _ = FRAME.to_wgs84(np.array([[-UAV_GAP_M / 2, -800.0, 40.0],
                                             [UAV_GAP_M / 2, -800.0 + UAV_LATERAL_M, 40.0]]))
    uav_cell = cells.owner(float(lats[0]), float(lons[0]), float(lats[1]), float(lons[1]))  # the first field's
    light_lats, light_lons, _ = FRAME.to_wgs84(np.array([[-2000.0, LIGHT_NORTH_M, 600.0], [2000.0, LIGHT_NORTH_M, 600.0]]))
    assert cells.owner(float(light_lats[0]), float(light_lons[0]), float(light_lats[1]), float(light_lons[1])) == uav_cell
    port = free_port()
    out = tmp_path / "alerts.jsonl"
    workers = {name: start_cli(name, "worker", "--nats", nats_server.url, "--name", name, "--set", "predictor=cv")
               for name in WORKERS}
    gateway = start_cli("gateway", "gateway", "--connect", f"udpin:127.0.0.1:{port}", "--nats", nats_server.url)
    consumer = start_cli("alerts", "alerts", "--nats", nats_server.url, "--out", str(out))
    for name, worker in workers.items():
        worker.wait_for(f"worker {name} ready")
    gateway.wait_for("listening on")
    consumer.wait_for("writing the alerts")
    cluster = Cluster(nats_server.url)
    victim = None
    feed = Feed(port, scene().sorted())
    try:
        feed.start()

        def all_leased() -> dict[str, str] | None:
            known, holders = cluster.known_cells(), cluster.holders()
            return holders if feed.elapsed() >= 2.0 and uav_cell in known and set(holders) == known else None
        holders = _wait_until(all_leased, "every cell of the scene leased", IN_FEED_S)
        assert len(holders) >= 3 and set(holders.values()) <= set(WORKERS), holders
        victim = holders[uav_cell]
        orphaned = {cell for cell, holder in holders.items() if holder == victim}
        uav_pair = ["sys1", "sys2"]

        def raised_by_victim() -> bool:
            on_stream = {line for cell, line in cluster.alerts() if cell in orphaned and '"raised"' in line}
            return bool(on_stream & set(_lines(out)))
        _wait_until(raised_by_victim, "an alert of the victim's cells raised and written", IN_FEED_S)
        _wait_until(lambda: feed.elapsed() >= CLOSE_AT_S, "the UAVs closing", IN_FEED_S)
        holders = cluster.holders()
        assert set(holders) == cluster.known_cells() and holders[uav_cell] == victim, holders
        orphaned = {cell for cell, holder in holders.items() if holder == victim}

        workers[victim].process.send_signal(signal.SIGKILL)
        killed_at = time.time()
        workers[victim].process.wait(60)
        written_before = _lines(out)
        published_before = [line for _, line in cluster.alerts()]
        uav_loss_at = feed.started_at + CLOSE_AT_S + UAV_LOSS_AFTER_S
        assert uav_loss_at - killed_at >= MIN_NOTICE_S, "the kill came too late for the scene"

        survivors = set(WORKERS) - {victim}
        _wait_until(lambda: all(cluster.holders().get(cell) in survivors for cell in orphaned),
                    "the killed worker's cells leased again", IN_FEED_S, interval_s=0.1)
        takeover_s = time.time() - killed_at
        assert takeover_s < TAKEOVER_S, f"the killed worker's cells were leased again after {takeover_s:.1f} s"

        raised_seen_at = None
        while (loss := _find(_lines(out), "loss", uav_pair)) is None:
            if raised_seen_at is None and _find(_lines(out), "raised", uav_pair) is not None:
                raised_seen_at = time.time()
            assert time.time() < uav_loss_at + LATE_S, f"no loss of {uav_pair} written\n" + "\n".join(
                w.log[-3000:] for w in workers.values())
            time.sleep(0.2)
        feed.halt.set()
        final_before_stop = _lines(out)
        raised = _find(final_before_stop, "raised", uav_pair)
        assert raised is not None and raised_seen_at is not None, "the UAV conflict raised before its loss"
        assert raised["time"] < loss["time"] and raised_seen_at < loss["time"], (raised, loss, raised_seen_at)
        order = [json.loads(line) for line in final_before_stop]
        assert order.index(raised) < order.index(loss), "the loss line follows the raised one"
    finally:
        feed.halt.set()
        feed.join(10)
        codes = {"gateway": gateway.stop()}
        codes |= {name: worker.stop() for name, worker in workers.items() if name != victim}
        caught_up = time.monotonic() + IN_FEED_S
        while cluster.consumer_backlog() and time.monotonic() < caught_up:
            time.sleep(0.2)
        codes["alerts"] = consumer.stop()
        published = [line for _, line in cluster.alerts()]
        cluster.close()
    assert all(code == 0 for code in codes.values()), codes
    assert time.monotonic() < caught_up, "the consumer never caught up with the alert stream"

    final = _lines(out)
    keys = [_key(json.loads(line)) for line in final]
    assert len(keys) == len(set(keys)), "an alert event written twice"
    for line in set(written_before) | set(published_before):
        assert final.count(line) == 1, f"published before the kill, not in the file once: {line}"
    assert len(final) == len(set(final)) and set(final) == set(published), "the file is the alert stream, each once"
    print(f"\nvictim {victim} held {sorted(orphaned)}; leased again {takeover_s:.1f} s after the kill; "
          f"the UAV conflict raised {loss['time'] - raised['time']:.1f} s before its loss "
          f"(written {loss['time'] - raised_seen_at:.1f} s before), {len(final)} lines, "
          f"{len(published_before)} published before the kill")
