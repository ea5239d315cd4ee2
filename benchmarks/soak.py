"""Soak a live daemon: good traffic mixed with hostile packets over UDP for a while, then check it held up.

Starts `utm-predict run` on a loopback UDP port with its metrics endpoint,
and feeds it for --seconds (default 600):

  good      six ADS-B aircraft circling far apart, a UAV (GLOBAL_POSITION_INT)
            circling, and every ENCOUNTER_PERIOD_S a new head-on pair that
            loses separation ENCOUNTER_LOS_S after it appears
  hostile   random bytes, frames with a broken CRC, impossible values
            (latitude 95°, altitude −20 km, 600 m/s, a 25-bit ICAO address,
            0°/0°), and one ICAO address flooding at 200 Hz

Then checks: the daemon stayed up and exits 0 on SIGINT; every good aircraft
is still tracked (metrics endpoint); every encounter got a raised alert
before its loss of separation, and no other alert was raised; each kind of
impossible value was rejected under its reason; the daemon's resident memory
after the warm-up did not grow. Prints the figures; exits 1 if a check fails.

Run: python benchmarks/soak.py [--seconds 600] [--predictor gmrnet]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from utm_predict import config, geo
from utm_predict.mavlink import encode_adsb_vehicle, encode_global_position_int

CFG = config.load()
SEPARATION_M = CFG.separation.horizontal_m
TICK_S = 0.05
FLOOD_HZ = 200
RANDOM_PER_S = 20
CRC_BROKEN_PER_S = 10
ENCOUNTER_PERIOD_S = 40.0
ENCOUNTER_GAP_M = 2000.0
ENCOUNTER_SPEED_MS = 50.0
ENCOUNTER_REPORTS_S = 30  # then the pair falls silent and its tracks are dropped
ENCOUNTER_SPOTS = 4  # encounters rotate over spots 10 km apart, so a silent pair's last tracks meet no one
CIRCLING = 6
FLOOD_ICAO = 0xF100D5
UAV_SYSTEM_ID = 42
RSS_SAMPLE_S = 2.0
TRACKED_AGE_S = 5.0  # a good aircraft counts as tracked when its track heard it this recently
# Resident memory may settle during the first part of the run (allocator pools, first cycles),
# and at least until the model has run: its first predictions (torch's buffers) come once a
# track has 11 s of history.
WARM_UP_SHARE = 0.25
MIN_WARM_UP_S = 16.0
RSS_GROWTH_LIMIT_KB = 16 * 1024
METRIC = re.compile(r'^(\w+)(?:\{(.*)\})? (\S+)$')


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(port: int) -> dict[str, dict[str, float]]:
    """Metric name → {label value (or "") → value}."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        text = response.read().decode()
    figures: dict[str, dict[str, float]] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, labels, value = METRIC.match(line).groups()
            label = re.search(r'="((?:[^"\\]|\\.)*)"', labels or "")
            figures.setdefault(name, {})[label.group(1) if label else ""] = float(value)
    return figures


def stop(daemon: subprocess.Popen, timeout_s: float) -> None:
    """SIGINT, as an operator stops it; killed if it has not exited within `timeout_s`."""
    if daemon.poll() is None:
        daemon.send_signal(signal.SIGINT)
        try:
            daemon.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()


def _process_figures(pid: int) -> tuple[int, float]:
    """(resident memory kB, CPU seconds) of a process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = int(re.search(r"^VmRSS:\s+(\d+) kB", status, re.M).group(1))
    # Fields after the command name (which may hold spaces): utime and stime are the 12th and 13th.
    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return rss_kb, (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Encounter:
    ids: tuple[str, str]  # sorted
    icao: tuple[int, int]
    start: float  # Unix s of the first report
    north_m: float

    @property
    def los_at(self) -> float:
        return self.start + (ENCOUNTER_GAP_M - SEPARATION_M) / (2 * ENCOUNTER_SPEED_MS)


@dataclass
class SoakResult:
    failures: list[str] = field(default_factory=list)
    figures: dict = field(default_factory=dict)


class Traffic:
    """Every packet of the soak, by the second and by the tick."""

    def __init__(self, frame: geo.LocalFrame, seed: int) -> None:
        self.frame = frame
        self.rng = np.random.default_rng(seed)
        self.encounters: list[Encounter] = []
        self.sent = {"good": 0, "random": 0, "crc_broken": 0, "impossible": 0, "flood": 0}
        self.circling_ids = [f"{0xA10000 + i:06X}" for i in range(CIRCLING)]
        self.uav_id = f"sys{UAV_SYSTEM_ID}"

    def _adsb(self, icao: int, enu, heading_deg: float, speed_ms: float) -> bytes:
        lat, lon, alt = self.frame.to_wgs84(np.asarray(enu, dtype=float))
        return encode_adsb_vehicle(icao, float(lat), float(lon), float(alt), heading_deg=heading_deg % 360.0,
                                   speed_ms=speed_ms, climb_ms=0.0)

    def good(self, elapsed: float, now: float) -> list[bytes]:
        """One report of every good aircraft at `elapsed` s into the soak (Unix time `now`)."""
        packets = []
        for i in range(CIRCLING):
            # Circles of 1.5 km at 60 m/s on a 10 km grid, 300 m apart in altitude.
            centre = np.array([10_000.0 * (i % 3) - 10_000.0, 10_000.0 * (i // 3) + 5_000.0])
            angle = 60.0 / 1500.0 * elapsed + i
            east_north = centre + 1500.0 * np.array([np.cos(angle), np.sin(angle)])
            heading = np.degrees(np.arctan2(-np.sin(angle), np.cos(angle)))  # the circle's tangent, counter-clockwise
            packets.append(self._adsb(0xA10000 + i, [*east_north, 400.0 + 300.0 * i], heading, 60.0))
        angle = 15.0 / 300.0 * elapsed
        east_north = np.array([0.0, -5000.0]) + 300.0 * np.array([np.cos(angle), np.sin(angle)])
        lat, lon, alt = self.frame.to_wgs84(np.array([*east_north, 150.0]))
        velocity = (-15.0 * np.sin(angle), 15.0 * np.cos(angle), 0.0)
        packets.append(encode_global_position_int(UAV_SYSTEM_ID, float(lat), float(lon), float(alt), velocity))

        if elapsed >= len(self.encounters) * ENCOUNTER_PERIOD_S:
            k = len(self.encounters)
            icao = (0xB00000 + 2 * k, 0xB00001 + 2 * k)
            self.encounters.append(Encounter(tuple(sorted(f"{a:06X}" for a in icao)), icao, now,
                                             -20_000.0 - 10_000.0 * (k % ENCOUNTER_SPOTS)))
        latest = self.encounters[-1]
        since = now - latest.start
        if since < ENCOUNTER_REPORTS_S:
            offset = ENCOUNTER_GAP_M / 2 - ENCOUNTER_SPEED_MS * since
            packets.append(self._adsb(latest.icao[0], [-offset, latest.north_m, 620.0], 90.0, ENCOUNTER_SPEED_MS))
            packets.append(self._adsb(latest.icao[1], [offset, latest.north_m, 620.0], 270.0, ENCOUNTER_SPEED_MS))
        self.sent["good"] += len(packets)
        return packets

    def hostile(self) -> list[bytes]:
        """A second's worth of random bytes, broken CRCs and impossible values."""
        packets = [self.rng.bytes(int(self.rng.integers(1, 280))) for _ in range(RANDOM_PER_S)]
        self.sent["random"] += RANDOM_PER_S
        for _ in range(CRC_BROKEN_PER_S):
            frame = bytearray(self._adsb(0xC00000 + int(self.rng.integers(0, 1000)),
                                         [*self.rng.uniform(-5000, 5000, 2), 500.0], 0.0, 40.0))
            frame[int(self.rng.integers(10, len(frame)))] ^= 0xFF
            packets.append(bytes(frame))
        self.sent["crc_broken"] += CRC_BROKEN_PER_S
        impossible = [
            encode_adsb_vehicle(0xC10001, 95.0, -79.9, 800.0),
            encode_adsb_vehicle(0xC10002, 40.78, -79.95, -20_000.0),
            encode_adsb_vehicle(0xC10003, 40.78, -79.95, 800.0, heading_deg=90.0, speed_ms=600.0),
            encode_adsb_vehicle(0x1C10004, 40.78, -79.95, 800.0),
            encode_global_position_int(99, 0.0, 0.0, 0.0),
        ]
        self.sent["impossible"] += len(impossible)
        return packets + impossible

    def flood(self, elapsed: float, count: int) -> list[bytes]:
        """`count` reports of one aircraft flying east at 30 m/s, as a misbehaving transponder repeats them."""
        east = -30_000.0 + 30.0 * elapsed
        packet = self._adsb(FLOOD_ICAO, [east, 30_000.0, 900.0], 90.0, 30.0)
        self.sent["flood"] += count
        return [packet] * count


def run_soak(seconds: float, predictor: str = "gmrnet", seed: int = 0, workdir: Path | None = None,
             report=print) -> SoakResult:
    result = SoakResult()
    workdir = Path(workdir or tempfile.mkdtemp(prefix="utm-soak-"))
    udp_port, metrics_port = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    alerts_path, log_path = workdir / "alerts.jsonl", workdir / "daemon.log"
    command = [str(Path(sys.executable).with_name("utm-predict")), "run", "--connect", f"udpin:127.0.0.1:{udp_port}",
               "--metrics-port", str(metrics_port), "--alerts", str(alerts_path), "--set", f"predictor={predictor}"]
    frame = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
    traffic = Traffic(frame, seed)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rss: list[tuple[float, int]] = []
    with open(log_path, "w") as log_file:
        daemon = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            _wait_for_metrics(daemon, metrics_port)
            start = time.monotonic()
            tick = 0
            next_sample = 0.0
            while (elapsed := time.monotonic() - start) < seconds and daemon.poll() is None:
                packets = traffic.flood(elapsed, FLOOD_HZ // round(1 / TICK_S))
                if tick % round(1 / TICK_S) == 0:
                    packets += traffic.good(elapsed, time.time()) + traffic.hostile()
                for packet in packets:
                    sender.sendto(packet, ("127.0.0.1", udp_port))
                if elapsed >= next_sample:
                    rss.append((elapsed, _process_figures(daemon.pid)[0]))
                    next_sample += RSS_SAMPLE_S
                tick += 1
                time.sleep(max(0.0, start + tick * TICK_S - time.monotonic()))
            if daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited during the soak with status {daemon.returncode} "
                                   f"(log {log_path})")
            time.sleep(0.5)  # the last reports reach a cycle
            metrics = scrape(metrics_port)
            rss.append((time.monotonic() - start, _process_figures(daemon.pid)[0]))
            cpu_s = _process_figures(daemon.pid)[1]
        finally:
            sender.close()
            stop(daemon, timeout_s=30)
    if daemon.returncode != 0:
        result.failures.append(f"the daemon exited with status {daemon.returncode} on SIGINT (log {log_path})")
    _check(result, traffic, metrics, alerts_path, rss, seconds, time.time())
    result.figures.update(seconds=seconds, predictor=predictor, daemon_cpu_s=cpu_s, sent=traffic.sent,
                          workdir=str(workdir))
    _report(result, report)
    return result


def _wait_for_metrics(daemon: subprocess.Popen, port: int, timeout_s: float = 120.0) -> None:
    """Until the endpoint answers, which `run` starts once its UDP socket is bound."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            scrape(port)
            return
        except (urllib.error.URLError, ConnectionError):
            if daemon.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the daemon did not come up (status {daemon.poll()})") from None
            time.sleep(0.2)


def _check(result: SoakResult, traffic: Traffic, metrics: dict, alerts_path: Path, rss: list[tuple[float, int]],
           seconds: float, ended_at: float) -> None:
    failures, figures = result.failures, result.figures
    ages = metrics.get("utm_predict_track_report_age_seconds", {})
    for aircraft in traffic.circling_ids + [traffic.uav_id]:
        if ages.get(aircraft, np.inf) > TRACKED_AGE_S:
            failures.append(f"good aircraft {aircraft} is not tracked (report age {ages.get(aircraft)})")

    events = [json.loads(line) for line in alerts_path.read_text().splitlines()] if alerts_path.exists() else []
    raised = [e for e in events if e["event"] == "raised"]
    encounter_pairs = {e.ids for e in traffic.encounters}
    leads = []
    for encounter in traffic.encounters:
        if encounter.los_at > ended_at - 2.0:
            continue  # its loss of separation came after the feed stopped
        first = min((e["time"] for e in raised if tuple(e["aircraft"]) == encounter.ids), default=None)
        if first is None or first >= encounter.los_at:
            failures.append(f"encounter {encounter.ids[0]}-{encounter.ids[1]}: no alert raised before the loss of "
                            f"separation at {encounter.los_at:.1f} (first raised {first})")
        else:
            leads.append(encounter.los_at - first)
    unexpected = [e for e in raised if tuple(e["aircraft"]) not in encounter_pairs]
    if unexpected:
        failures.append(f"{len(unexpected)} alert(s) raised for pairs that never met, e.g. {unexpected[0]['aircraft']}")

    rejects = metrics.get("utm_predict_rejects_total", {})
    for reason in ("crc", "latitude_out_of_range", "altitude_out_of_range", "speed_out_of_range",
                   "adsb_icao_out_of_range", "null_island"):
        if not rejects.get(reason):
            failures.append(f"no input rejected as {reason}")

    warm_at = max(RSS_SAMPLE_S, MIN_WARM_UP_S, WARM_UP_SHARE * seconds)
    warm_kb = next(kb for t, kb in rss if t >= warm_at) if any(t >= warm_at for t, _ in rss) else rss[-1][1]
    last_kb, max_kb = rss[-1][1], max(kb for _, kb in rss)
    if last_kb - warm_kb > RSS_GROWTH_LIMIT_KB:
        failures.append(f"resident memory grew by {(last_kb - warm_kb) / 1024:.1f} MiB after the warm-up")

    figures.update(
        encounters_checked=len(leads), lead_time_s=(min(leads), float(np.median(leads))) if leads else None,
        alerts_raised=len(raised), unexpected_alerts=len(unexpected),
        messages=metrics.get("utm_predict_messages_total", {}), rejects=rejects,
        aircraft_tracked=metrics.get("utm_predict_aircraft_tracked", {}).get(""),
        cycle_p50_ms=1000 * metrics["utm_predict_cycle_duration_seconds"]["0.5"],
        cycle_p99_ms=1000 * metrics["utm_predict_cycle_duration_seconds"]["0.99"],
        rss_mib={"first": rss[0][1] / 1024, "after_warm_up": warm_kb / 1024, "last": last_kb / 1024,
                 "max": max_kb / 1024, "samples": len(rss)})


def _report(result: SoakResult, report) -> None:
    f = result.figures
    sent = f["sent"]
    report(f"soak {f['seconds']:.0f} s, predictor {f['predictor']}, daemon CPU {f['daemon_cpu_s']:.1f} s "
           f"({100 * f['daemon_cpu_s'] / f['seconds']:.0f} % of one core)")
    report("sent: " + ", ".join(f"{k} {v}" for k, v in sent.items()))
    report("read: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(f["messages"].items())))
    report("rejected: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(f["rejects"].items())))
    lead = f["lead_time_s"]
    report(f"aircraft tracked {f['aircraft_tracked']:.0f}; encounters checked {f['encounters_checked']}, "
           f"lead time min/median {'-' if lead is None else f'{lead[0]:.1f} / {lead[1]:.1f} s'}; "
           f"alerts raised {f['alerts_raised']} ({f['unexpected_alerts']} unexpected)")
    report(f"cycle p50 {f['cycle_p50_ms']:.1f} ms, p99 {f['cycle_p99_ms']:.1f} ms")
    m = f["rss_mib"]
    report(f"RSS MiB: first {m['first']:.1f}, after warm-up {m['after_warm_up']:.1f}, last {m['last']:.1f}, "
           f"max {m['max']:.1f} ({m['samples']} samples)")
    report("PASS" if not result.failures else "FAIL\n  " + "\n  ".join(result.failures))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="how long to feed the daemon (default 600)")
    parser.add_argument("--predictor", default="gmrnet")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, help="where the alerts and the daemon log go (default: a new temp dir)")
    args = parser.parse_args(argv)
    result = run_soak(args.seconds, args.predictor, args.seed, args.workdir)
    return 1 if result.failures else 0


if __name__ == "__main__":
    sys.exit(main())
