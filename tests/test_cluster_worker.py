"""`utm-predict worker` against a real nats-server: the alerts of a recording split over cells are
the replay's, a killed worker's cells are leased again within the lease time and a scan, and an
envelope that cannot be read is skipped and counted.

The input is published here as the gateway publishes it: each accepted frame, with its time, to
every cell whose halo holds its position (a frame without one to its sender's cells), each new
cell put in the cells bucket and announced, and the end of the recording to every cell."""

from __future__ import annotations

import asyncio
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("nats")
pytest.importorskip("h3")

from nats.js.api import ConsumerConfig, DeliverPolicy  # noqa: E402
from nats.js.errors import KeyNotFoundError, NoKeysError  # noqa: E402

import h3  # noqa: E402
import numpy as np  # noqa: E402

from utm_predict import config, geo  # noqa: E402
from utm_predict.airspace import AirspaceState  # noqa: E402
from utm_predict.alerts import AlertEvent  # noqa: E402
from utm_predict.cluster import bus, wire  # noqa: E402
from utm_predict.cluster.cells import Cells  # noqa: E402
from utm_predict.cluster.worker import CellPublisher, Counts  # noqa: E402
from utm_predict.core import AircraftId  # noqa: E402
from utm_predict.cycle import CyclePrediction, CycleResult  # noqa: E402
from utm_predict.ingest import Ingest  # noqa: E402
from utm_predict.mavlink.source import open_source  # noqa: E402
from utm_predict.rejects import Rejects  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TLOG = ROOT / "replay_logs" / "encounter_7days1_g24.tlog"
# A 3 km halo (traffic no faster than 10 m/s): at KBTP the recording's reports fall in two cells.
SETTINGS = ("predictor=cv", "cluster.max_speed_ms=10")
COMPARED = ("time", "event", "level", "aircraft", "probability", "time_to_los_s")
# Bounds on a hung process only; nothing here is timed but the lease takeover.
WAIT_S = 300.0
TAKEOVER_S = 10.0  # lease_s 5 and the 1 s scan, with room for the server's expiry timer


@pytest.fixture
def start_worker(nats_server, start_cli):
    """A function starting `utm-predict worker` as `name` on the test's server, returning once it is ready."""
    def start(name: str):
        worker = start_cli(name, "worker", "--nats", nats_server.url, "--name", name,
                           *(a for s in SETTINGS for a in ("--set", s)))
        worker.wait_for(f"worker {name} ready")
        return worker

    return start


def _cfg() -> config.Config:
    return config.load(None, list(SETTINGS))


async def _announce(nc, cells_kv, cell: str, known: set[str]) -> None:
    if cell not in known:
        known.add(cell)
        await cells_kv.put(cell, json.dumps({"first": time.time()}).encode())
        await nc.publish(wire.NEW_CELL_SUBJECT, cell.encode())


def route(tlog: Path) -> list[tuple[str, bytes]]:
    """(cell, envelope) of a recording in the order the gateway publishes them, its end included."""
    cfg = _cfg()
    cells = Cells.from_config(cfg)
    routed: list[tuple[str, bytes]] = []
    sender_cells: dict[int, tuple[str, ...]] = {}
    last = None
    # Accepted as `replay` accepts them: the same rate caps.
    with open_source(str(tlog), Rejects(), caps=Ingest(cfg).caps) as source:
        for at, msg in source:
            if msg.get_type() in ("ADSB_VEHICLE", "GLOBAL_POSITION_INT"):
                targets = cells.of(msg.lat / 1e7, msg.lon / 1e7)
                sender_cells[msg.get_srcSystem()] = targets
            else:
                targets = sender_cells.get(msg.get_srcSystem(), ())
            payload = wire.encode(wire.Envelope(wire.Kind.FRAME, at, 0, bytes(msg.get_msgbuf())))
            routed.extend((cell, payload) for cell in targets)
            last = at
    end = wire.encode(wire.Envelope(wire.Kind.END, last))
    return routed + [(cell, end) for cell in sorted({cell for cell, _ in routed})]


async def publish(url: str, routed: list[tuple[str, bytes]]) -> set[str]:
    """Publish envelopes, announcing each cell at its first; the cells they went to."""
    nc, js = await bus.connect(url, "test-gateway")
    cells_kv, _, _ = await bus.ensure(js, _cfg().cluster)
    known: set[str] = set()
    for cell, payload in routed:
        await _announce(nc, cells_kv, cell, known)
        await js.publish(wire.in_subject(cell), payload)
    await nc.drain()
    return known


async def read_alerts(url: str, cells: set[str]) -> list[dict]:
    """Every alert line on the alert stream, once each cell's end marker has come."""
    nc, js = await bus.connect(url, "test-alerts")
    await bus.ensure(js, _cfg().cluster)
    sub = await js.subscribe(wire.alert_subject(">"), stream=wire.ALERT_STREAM, ordered_consumer=True,
                             config=ConsumerConfig(deliver_policy=DeliverPolicy.ALL))
    lines, ended = [], set()
    deadline = time.monotonic() + WAIT_S
    while ended != cells:
        msg = await sub.next_msg(timeout=max(1.0, deadline - time.monotonic()))
        if msg.headers and wire.END_HEADER in msg.headers:
            ended.add(msg.subject.removeprefix(wire.alert_subject("")))
        else:
            lines.append(json.loads(msg.data))
    await nc.drain()
    return lines


async def holders_in(leases) -> dict[str, str]:
    """Cell → the worker holding it now; a lease that lapses between the listing and its read is held by none."""
    try:
        keys = await leases.keys()
    except NoKeysError:
        return {}
    found: dict[str, str] = {}
    for key in keys:
        try:
            found[key] = json.loads((await leases.get(key)).value)["worker"]
        except KeyNotFoundError:
            pass
    return found


async def lease_holders(url: str) -> dict[str, str]:
    nc, js = await bus.connect(url, "test-leases")
    _, leases, _ = await bus.ensure(js, _cfg().cluster)
    holders = await holders_in(leases)
    await nc.drain()
    return holders


def _compared(lines: list[dict]) -> list[tuple]:
    return sorted(tuple(json.dumps(line[k]) for k in COMPARED) for line in lines)


def _replayed(tmp_path: Path) -> list[dict]:
    """The alert lines of `utm-predict replay` of the recording."""
    replayed = tmp_path / "replay.jsonl"
    subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay", str(TLOG), "--alerts", str(replayed),
                    *(a for s in SETTINGS for a in ("--set", s))], cwd=ROOT, check=True, capture_output=True,
                   timeout=WAIT_S)
    lines = [json.loads(line) for line in replayed.read_text().splitlines()]
    assert lines, "the recording raises alerts"
    return lines


async def progress_times(url: str) -> dict[str, float]:
    nc, js = await bus.connect(url, "test-progress")
    _, _, progress = await bus.ensure(js, _cfg().cluster)
    try:
        keys = await progress.keys()
    except NoKeysError:
        keys = []
    times = {key: json.loads((await progress.get(key)).value)["time"] for key in keys}
    await nc.drain()
    return times


@pytest.mark.slow
def test_a_worker_publishes_the_replays_alerts_of_a_recording_over_two_cells(nats_server, start_worker, tmp_path):
    expected = _replayed(tmp_path)
    worker = start_worker("w1")
    cells = asyncio.run(publish(nats_server.url, route(TLOG)))
    assert len(cells) == 2
    published = asyncio.run(read_alerts(nats_server.url, cells))
    assert _compared(published) == _compared(expected)

    assert worker.stop(signal.SIGINT) == 0
    assert "stopped: " in worker.log
    assert asyncio.run(lease_holders(nats_server.url)) == {}, "a stopped worker releases its leases"


@pytest.mark.slow
def test_a_killed_workers_cells_are_leased_again_within_the_lease_and_a_scan(nats_server, start_worker):
    workers = {name: start_worker(name) for name in ("wa", "wb")}

    async def announce() -> set[str]:
        cfg = _cfg()
        nc, js = await bus.connect(nats_server.url, "test-gateway")
        cells_kv, _, _ = await bus.ensure(js, cfg.cluster)
        # Cells around KBTP at the default 17 km halo: three or four of them.
        cells = set(Cells.from_config(config.load(None, [])).of(40.7766, -79.951))
        known: set[str] = set()
        for cell in sorted(cells):
            await _announce(nc, cells_kv, cell, known)
        await nc.drain()
        return cells

    cells = asyncio.run(announce())
    deadline = time.monotonic() + WAIT_S
    while set(holders := asyncio.run(lease_holders(nats_server.url))) != cells:
        assert time.monotonic() < deadline, holders
        time.sleep(0.2)
    assert set(holders.values()) <= set(workers)
    for cell in cells:
        takers = [name for name, w in workers.items() if f"took cell {cell}" in w.log]
        assert takers == [holders[cell]], f"cell {cell} taken by {takers}"

    victim = max(workers, key=lambda name: sum(h == name for h in holders.values()))
    survivor = next(name for name in workers if name != victim)
    orphaned = {cell for cell, holder in holders.items() if holder == victim}
    workers[victim].process.send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    while True:
        holders = asyncio.run(lease_holders(nats_server.url))
        if all(holders.get(cell) == survivor for cell in orphaned):
            break
        assert time.monotonic() - killed_at < WAIT_S, holders
        time.sleep(0.1)
    took_s = time.monotonic() - killed_at
    assert took_s < TAKEOVER_S, f"the killed worker's cells were leased again after {took_s:.1f} s"
    for cell in orphaned:
        workers[survivor].wait_for(f"took cell {cell}")
    assert workers[survivor].stop(signal.SIGINT) == 0


@pytest.mark.slow
def test_an_unreadable_envelope_is_skipped_and_counted_and_the_worker_goes_on(nats_server, start_worker):
    worker = start_worker("w1")
    cell = Cells.from_config(_cfg()).home(40.7766, -79.951)

    async def send() -> None:
        nc, js = await bus.connect(nats_server.url, "test-gateway")
        cells_kv, _, _ = await bus.ensure(js, _cfg().cluster)
        await _announce(nc, cells_kv, cell, set())
        subject = wire.in_subject(cell)
        await js.publish(subject, b"\x00\x01")  # shorter than an envelope's header
        await js.publish(subject, struct.pack("<BdH", 9, 1767252110.0, 0))  # no such kind
        await js.publish(subject, wire.encode(wire.Envelope(wire.Kind.FRAME, 1767252110.0, 0, b"\xfd\x09not mavlink")))
        await js.publish(subject, wire.encode(wire.Envelope(wire.Kind.TICK, 1767252111.0)))
        await js.publish(subject, wire.encode(wire.Envelope(wire.Kind.END, 1767252112.0)))
        await nc.drain()

    asyncio.run(send())
    assert asyncio.run(read_alerts(nats_server.url, {cell})) == []  # its end marker came: it went on
    assert worker.stop(signal.SIGINT) == 0
    assert "stopped: cells held 0, messages 5, skipped 3," in worker.log, worker.log


@pytest.mark.slow
def test_cells_taken_over_midway_publish_each_alert_of_the_replay_once(nats_server, start_worker, tmp_path):
    expected = _replayed(tmp_path)
    routed = route(TLOG)
    half = len(routed) // 2
    first_half_end = wire.decode(routed[half - 1][1]).time

    first = start_worker("wa")
    cells = asyncio.run(publish(nats_server.url, routed[:half]))
    deadline = time.monotonic() + WAIT_S
    # The cycles before the last message published have run and their events are out.
    while True:
        times = asyncio.run(progress_times(nats_server.url))
        if set(times) == cells and all(t >= first_half_end - 2.0 for t in times.values()):
            break
        assert time.monotonic() < deadline, times
        time.sleep(0.2)
    first.process.send_signal(signal.SIGKILL)
    first.process.wait(WAIT_S)

    second = start_worker("wb")
    for cell in cells:
        second.wait_for(f"took cell {cell}: rebuilding")
    asyncio.run(publish(nats_server.url, routed[half:]))
    published = asyncio.run(read_alerts(nats_server.url, cells))
    assert _compared(published) == _compared(expected), "each alert line once: none lost, none twice"
    assert second.stop(signal.SIGINT) == 0
    suppressed = int(second.log.split("suppressed during rebuild ")[-1].split(",")[0])
    assert suppressed > 0, "the events the killed worker had published are not published again"


PAIR = (AircraftId.from_text("A18148"), AircraftId.from_text("A384F6"))


def _event(at: float, kind: str) -> AlertEvent:
    return AlertEvent(at, kind, "warning", PAIR, None, None, None, None, None, "cv", None, "0000", ("light", "light"),
                      "resolved" if kind == "cleared" else None)


def _cycle(at: float, kind: str | None, frame: geo.LocalFrame, points: list[tuple[float, float]] | None) -> CycleResult:
    """A cycle with the pair at `points` (None: neither is tracked any more) and one event of it."""
    events = [] if kind is None else [_event(at, kind)]
    if points is None:
        return CycleResult(time=at, prediction=None, events=events)
    positions = frame.to_enu([p[0] for p in points], [p[1] for p in points], [frame.elevation_m + 300.0] * 2)
    no = np.zeros(2, dtype=bool)
    prediction = CyclePrediction(ids=list(PAIR), positions_m=positions, past_m=np.repeat(positions[:, None], 11, 1),
                                 samples_m=np.repeat(positions[:, None, None], 120, 2),
                                 airspace=AirspaceState(no, no, ~no, no), pending=np.zeros((0, 2), dtype=np.int64),
                                 predictor_of=dict.fromkeys(PAIR, "cv"), class_of=dict.fromkeys(PAIR, "light"))
    return CycleResult(time=at, prediction=prediction, events=events)


def test_an_episode_is_published_by_one_cell_and_passes_on_when_its_owner_no_longer_holds_the_pair() -> None:
    cfg = _cfg()
    cells, frame = Cells.from_config(cfg), geo.Site.from_reference(cfg.reference).local_frame()
    first, second = "842a84dffffffff", "842a845ffffffff"  # neighbours at KBTP
    at_first, at_second = h3.cell_to_latlng(first), h3.cell_to_latlng(second)
    near_first = [(at_first[0], at_first[1] - 0.01), (at_first[0], at_first[1] + 0.01)]
    near_second = [(at_second[0], at_second[1] - 0.01), (at_second[0], at_second[1] + 0.01)]
    publishers = {cell: CellPublisher(cell, cells, frame, Counts(), lambda aircraft: None) for cell in (first, second)}
    # Both engines see the pair: raised near the first cell's centre, then both fly into the second cell.
    cycles = [(100.0, "raised", near_first), (101.0, "updated", near_first), (102.0, "updated", near_second),
              (103.0, None, near_second), (104.0, "cleared", None)]
    for at, kind, points in cycles:
        result = _cycle(at, kind, frame, points)
        for publisher in publishers.values():
            for event in result.events:  # as the cycle gives its sinks the events, then its listeners the result
                publisher.emit(event)
            publisher(result, None)
    sent = {cell: [(o.time, json.loads(o.payload)["event"]) for o in p.take()[0]] for cell, p in publishers.items()}
    assert sent[first] == [(100.0, "raised"), (101.0, "updated")]
    # The second cell owns the episode from the cycle its owner's halo stopped holding both aircraft; the
    # cleared without positions keeps that owner.
    assert sent[second] == [(102.0, "updated"), (104.0, "cleared")]
