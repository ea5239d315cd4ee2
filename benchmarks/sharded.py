"""One airspace on 1, 2 and 4 workers: aircraft handled within the cycle, alert latency, NATS load.

The spread layout, live: N aircraft over copies of a busy field 40 km apart (ten to a copy, so
the copies fall in many airspace cells), each pair of them flying one circle in opposite senses
at 50 m/s so that conflicts come and go all the time. Every second each aircraft reports once, as
ADSB_VEHICLE over UDP from its field's receiver, into one `utm-predict gateway`; W `utm-predict
worker`s share the cells, and this script listens on the alert subjects itself.

For each worker count and size it prints, after a warm-up:
- alert latency p50 / p99: from the instant of the cycle an event belongs to (the gateway's
  arrival time of the first report after that second, which sets the cycle off) to its arrival
  here, over every alert event;
- NATS messages a second in and out of the server (its monitoring endpoint's counters);
- whether the workers kept up: latency p99 under the 1 s cycle.
The largest N kept up is the figure "aircraft handled within the 1 s cycle".

Constant velocity predicts (`--predictor`): the shipped model knows only its own site's 5.9 km,
and the copies lie beyond it. The machine's cores are shared by the server, the gateway, the
workers and this script's feed, as they would be on one machine.

`--gateway-only N` measures the gateway alone instead: the CPU time of `gateway --tlog` and of
the server for 40 s of N aircraft's reports, and how many cells a report goes to.

    python benchmarks/sharded.py [--workers 1,2,4] [--sizes 500,1000,2000] [--seconds 50] [--warmup 20]
    python benchmarks/sharded.py --gateway-only 1000
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import nats
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from nats_server import NatsServer  # noqa: E402
from utm_predict import config, geo  # noqa: E402
from utm_predict.cluster import wire  # noqa: E402
from utm_predict.mavlink import TlogWriter, encode_adsb_vehicle  # noqa: E402

TILE_SPACING_M = 40_000.0
PER_FIELD = 10
START_TIME = 1_767_225_600.0
SPEED_MS = 50.0


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SpreadTraffic:
    """N aircraft on circles about their field copies; `packets(t)` is every report of second t."""

    def __init__(self, n: int, frame: geo.LocalFrame, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        field = np.arange(n) // PER_FIELD
        side = int(np.ceil(np.sqrt(field[-1] + 1)))
        self.centre = np.column_stack([field % side * TILE_SPACING_M, field // side * TILE_SPACING_M])
        pair = np.arange(n) // 2
        self.radius = 1000.0 + 400.0 * (pair % (PER_FIELD // 2))
        self.sense = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        self.phase = np.repeat(rng.uniform(0, 2 * np.pi, (n + 1) // 2), 2)[:n]
        self.height = 600.0 + 30.0 * (pair % 3)
        self.receiver = 1 + field % 250
        self.frame = frame
        self.icao = 0x100000 + np.arange(n)

    def packets(self, t: float) -> list[bytes]:
        angle = self.phase + self.sense * SPEED_MS * t / self.radius
        east = self.centre[:, 0] + self.radius * np.cos(angle)
        north = self.centre[:, 1] + self.radius * np.sin(angle)
        lat, lon, alt = self.frame.to_wgs84(np.column_stack([east, north, self.height]))
        # The velocity is the tangent of the circle.
        heading = (np.degrees(np.arctan2(-np.sin(angle) * self.sense, np.cos(angle) * self.sense)) + 360) % 360
        return [encode_adsb_vehicle(int(i), float(la), float(lo), float(al), heading_deg=float(h), speed_ms=SPEED_MS,
                                    climb_ms=0.0, system_id=int(r))
                for i, la, lo, al, h, r in zip(self.icao, lat, lon, alt, heading, self.receiver)]


def feed(traffic: SpreadTraffic, port: int, seconds: float, stop: threading.Event) -> None:
    """Each second's reports, spread over the second in ten bursts, in real time."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        start = time.time()
        for second in range(int(seconds)):
            packets = traffic.packets(float(second))
            for burst in range(10):
                due = start + second + burst / 10
                while (wait := due - time.time()) > 0:
                    time.sleep(wait)
                if stop.is_set():
                    return
                for packet in packets[burst::10]:
                    s.sendto(packet, ("127.0.0.1", port))


async def listen(url: str, latencies: list[float], after: float, stop: threading.Event) -> None:
    client = await nats.connect(url)

    async def on_alert(msg) -> None:
        now = time.time()
        if msg.headers and wire.END_HEADER in msg.headers:
            return
        event_time = json.loads(msg.data)["time"]
        if event_time >= after:
            latencies.append(now - event_time)

    await client.subscribe(wire.alert_subject("*"), cb=on_alert)
    while not stop.is_set():
        await asyncio.sleep(0.2)
    await client.close()


def varz(port: int) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/varz", timeout=5) as response:
        return json.loads(response.read())


def one_run(workers: int, n: int, seconds: float, warmup: float, predictor: str) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        monitor = free_port(socket.SOCK_STREAM)
        server = NatsServer(Path(scratch) / "nats", monitor_port=monitor)
        settings = Path(scratch) / "bench.yaml"
        # Every copy's receiver brings its ten aircraft and a cell's engine may track them all; the
        # copies span hundreds of km, all of it the site's area.
        settings.write_text(f"predictor: {predictor}\ntracking: {{max_aircraft: {max(500, n)}}}\n"
                            "reference: {area_radius_km: 2000}\n"
                            f"rate_caps: {{per_link_per_s: {4 * n + 1000}, new_ids_burst: {max(500, n)}}}\n")
        common = ["--nats", server.url, "--config", str(settings)]
        logs = [open(Path(scratch) / f"w{k}.log", "w") for k in range(workers)]
        procs = [subprocess.Popen([sys.executable, "-m", "utm_predict.cli", "worker", *common, "--name", f"w{k}"],
                                  stdout=subprocess.DEVNULL, stderr=logs[k]) for k in range(workers)]
        port = free_port(socket.SOCK_DGRAM)
        gateway_log = open(Path(scratch) / "gateway.log", "w")
        procs.append(subprocess.Popen([sys.executable, "-m", "utm_predict.cli", "gateway", *common,
                                       "--connect", f"udpin:127.0.0.1:{port}"],
                                      stdout=subprocess.DEVNULL, stderr=gateway_log))
        time.sleep(8)  # the workers and the gateway start (a worker loads its predictor)
        cfg = config.load(settings)
        traffic = SpreadTraffic(n, geo.Site.from_reference(cfg.reference).local_frame())
        stop, latencies = threading.Event(), []
        measured_from = time.time() + warmup
        listener = threading.Thread(target=asyncio.run, args=(listen(server.url, latencies, measured_from, stop),))
        listener.start()
        feeder = threading.Thread(target=feed, args=(traffic, port, seconds, stop))
        feeder.start()
        time.sleep(warmup)
        before, started = varz(monitor), time.time()
        feeder.join()
        time.sleep(3)  # the last cycles' events arrive
        after, ended = varz(monitor), time.time()
        stop.set()
        listener.join()
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        server.close()
        tail = (Path(scratch) / "w0.log").read_text().strip().splitlines()[-2:]
    lat = np.array(latencies) if latencies else np.array([np.nan])
    return {"workers": workers, "aircraft": n, "events": len(latencies),
            "latency_p50_s": float(np.percentile(lat, 50)), "latency_p99_s": float(np.percentile(lat, 99)),
            "nats_in_per_s": (after["in_msgs"] - before["in_msgs"]) / (ended - started),
            "nats_out_per_s": (after["out_msgs"] - before["out_msgs"]) / (ended - started),
            "kept_up": bool(len(latencies) and np.percentile(lat, 99) < 1.0), "worker_log": tail}


def gateway_cost(n: int, seconds: int, predictor: str) -> dict:
    """CPU seconds of `gateway --tlog` and of the server for `seconds` of the layout's reports."""
    with tempfile.TemporaryDirectory() as scratch:
        server = NatsServer(Path(scratch) / "nats")
        settings = Path(scratch) / "bench.yaml"
        settings.write_text(f"predictor: {predictor}\nreference: {{area_radius_km: 2000}}\n"
                            f"rate_caps: {{per_link_per_s: {4 * n + 1000}, new_ids_burst: {max(500, n)}}}\n")
        traffic = SpreadTraffic(n, geo.Site.from_reference(config.load(settings).reference).local_frame())
        recording = Path(scratch) / "spread.tlog"
        with TlogWriter(recording) as tlog:
            for second in range(seconds):
                for k, packet in enumerate(traffic.packets(float(second))):
                    tlog.write(packet, START_TIME + second + k / n)
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        done = subprocess.run([sys.executable, "-m", "utm_predict.cli", "gateway", "--tlog", str(recording),
                               "--nats", server.url, "--config", str(settings)], capture_output=True, text=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        with open(f"/proc/{server.process.pid}/stat") as stat:
            fields = stat.read().split()
        server_s = (int(fields[13]) + int(fields[14])) / os.sysconf("SC_CLK_TCK")
        server.close()
    published = int(done.stderr.rsplit("published ", 1)[1].split()[0])
    gateway_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return {"frames": n * seconds, "published": published, "gateway_cpu_s": gateway_s, "server_cpu_s": server_s}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--sizes", default="500,1000,2000")
    parser.add_argument("--seconds", type=float, default=50.0)
    parser.add_argument("--warmup", type=float, default=20.0)
    parser.add_argument("--predictor", default="cv")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--gateway-only", type=int, metavar="N",
                        help="instead: the gateway's and the server's CPU time for 40 s of N aircraft from a recording")
    args = parser.parse_args()
    if args.gateway_only:
        cost = gateway_cost(args.gateway_only, 40, args.predictor)
        print(f"python benchmarks/sharded.py --gateway-only {args.gateway_only}\n"
              f"{cost['frames']:,} frames published {cost['published']:,} times ("
              f"{cost['published'] / cost['frames']:.2f} cells a frame): gateway {cost['gateway_cpu_s']:.1f} s of CPU "
              f"({cost['gateway_cpu_s'] / cost['frames'] * 1e6:.0f} us a frame), server {cost['server_cpu_s']:.1f} s")
        return 0
    rows = []
    print(f"python benchmarks/sharded.py --workers {args.workers} --sizes {args.sizes} --seconds {args.seconds:g} "
          f"--warmup {args.warmup:g} --predictor {args.predictor}")
    print("| workers | aircraft | alert events | latency p50 / p99 | NATS in / out msgs/s | kept up |")
    print("|---|---|---|---|---|---|")
    for workers in (int(w) for w in args.workers.split(",")):
        for n in (int(s) for s in args.sizes.split(",")):
            row = one_run(workers, n, args.seconds, args.warmup, args.predictor)
            rows.append(row)
            print(f"| {workers} | {n} | {row['events']} | {row['latency_p50_s'] * 1000:.0f} / "
                  f"{row['latency_p99_s'] * 1000:.0f} ms | {row['nats_in_per_s']:,.0f} / {row['nats_out_per_s']:,.0f} | "
                  f"{'yes' if row['kept_up'] else 'no'} |", flush=True)
            for line in row["worker_log"]:
                print(f"    w0: {line}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
