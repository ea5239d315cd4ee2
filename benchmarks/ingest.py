"""Ingest throughput against pymavlink's parser, and a live daemon under a 20,000 messages/s flood.

Prints figures; it does not pass or fail. Two parts:

  throughput  In this process, on the same datagrams (one packet each, as UDP
              delivers them), best of --repeats: (a) pymavlink's parser alone,
              MAVLink(None).parse_buffer per datagram with robust parsing;
              (b) the ingest alone, the daemon's path per datagram without the
              cycle: the link reader's framing and caps (LinkSource._packets;
              the link is unsigned, as by default), pymavlink decode of what they admit
              (LinkSource._decode), then Ingest.receive per message on message
              time. Both are private methods of LinkSource, called on a real
              one bound to a loopback port that is never read: no public call
              reaches them without a socket. Two mixes over --seconds of
              message time: the background (--aircraft ADS-B aircraft at 2 Hz
              under one receiver system id, four UAVs' GLOBAL_POSITION_INT at
              5 Hz and HEARTBEAT at 1 Hz), and the same with --flood-rate
              ADSB_VEHICLE/s from another system id for --flood-seconds. Then
              the time of each step per message, to show where the limit is.
  live        `utm-predict run` on a loopback UDP port (GMR-net, metrics port),
              fed in real time: the background at 1 Hz and a head-on pair
              (4 km apart, closing at 100 m/s at 1000 m MSL) whose loss of
              separation comes at a known time; run twice, without and with
              the flood from a separate process for --flood-seconds covering
              the pair's approach. Reports the pair's first alert against its
              loss of separation, the delay the flood caused, the rejects by
              reason and the cycle time from /metrics.

Figures go to benchmarks/results/ingest.txt and ingest.json (a part not run
keeps its earlier figures there).

Run: python benchmarks/ingest.py [--skip-live | --flood] [--seconds 180] [--aircraft 100]
     [--flood-rate 20000] [--flood-seconds 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import multiprocessing
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.ingest import Ingest
from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.source import MAX_DATAGRAMS_PER_READ, LinkSource
from utm_predict.mavlink.tlog import encode_adsb_vehicle, encode_global_position_int, encode_heartbeat
from utm_predict.rejects import Rejects
from utm_predict.tracking import TrackTable

from soak import _free_port, scrape, stop  # the live daemon's ports, metrics and stop, as the soak has them

RESULTS = Path(__file__).resolve().parent / "results"
# The whole daemon's rate before the ingest was rebuilt (issue 18).
EARLIER_DAEMON_MESSAGES_PER_S = 800.0
T0 = 1_767_225_600.0

# Background: concentric circles, every aircraft of a circle at that circle's speed in the same
# direction, so that none ever comes nearer another than the circles' spacing (radially) or its
# neighbours' on the circle. Neighbours on a circle alternate between a low and a high altitude,
# and neighbouring circles fly other altitudes than each other, all 350 m or more clear of the
# pair's 1000 m MSL: predicted climbs and descents (GMR-net learnt them) bridge none of the gaps
# within an alert's horizon. All inside GMR-net's domain (5.9 km, 6000 ft).
CIRCLES = ((1200.0, 40.0), (2400.0, 50.0), (3600.0, 60.0), (4800.0, 70.0))  # (radius m, speed m/s)
ALTITUDES_MSL_M = ((500.0, 1450.0), (650.0, 1650.0))  # by circle parity, then alternately along it
RECEIVER_SYSTEM_ID = 1
UAV_SYSTEM_IDS = (11, 12, 13, 14)
UAV_CENTRES_M = ((7000.0, 0.0), (0.0, 7000.0), (-7000.0, 0.0), (0.0, -7000.0))
UAV_ORBIT_M, UAV_SPEED_MS, UAV_HEIGHT_M = 150.0, 10.0, 120.0
UAV_POSITION_HZ, HEARTBEAT_HZ = 5.0, 1.0
ADSB_HZ_THROUGHPUT, ADSB_HZ_LIVE = 2.0, 1.0

# The head-on pair: loss of separation when the gap closes to the horizontal minimum.
PAIR_ICAO = (0xAB1001, 0xAB1002)
PAIR_GAP_M, PAIR_SPEED_MS, PAIR_ALT_MSL_M, PAIR_NORTH_M = 4000.0, 50.0, 1000.0, 1000.0

# The flood: forged addresses far from everyone, one packet per address per second of flight
# repeated within that second, as a misbehaving repeater sends them.
FLOOD_SYSTEM_ID = 200
FLOOD_ADDRESSES = 16
FLOOD_NORTH_M, FLOOD_SPEED_MS, FLOOD_ALT_MSL_M = 25_000.0, 50.0, 900.0

# Live run timeline, seconds after the daemon is ready: the background first (GMR-net needs
# 11 s of history), the flood, the pair appearing inside it, a tail after the flood.
FLOOD_START_S = 30.0
PAIR_AFTER_FLOOD_S = 10.0
PAIR_AFTER_LOS_S = 5.0
TAIL_S = 10.0
SEND_TICK_S = 0.01
SCRAPE_S = 1.0
# The reasons a flood could cost others: the caps (the flooder's own), and the drops after them.
WATCHED_REJECTS = ("rate cap: sender", "rate cap: link", "kernel receive buffer overflow", "input_overflow")


class Sky:
    """Where the background aircraft and UAVs are at a time (seconds from the start)."""

    def __init__(self, n_aircraft: int) -> None:
        radii = np.array([r for r, _ in CIRCLES])
        # Aircraft per circle in proportion to its length: one spacing along every circle.
        counts = np.floor(n_aircraft * radii / radii.sum()).astype(int)
        counts[: n_aircraft - counts.sum()] += 1
        radius, speed, phase, alt = [], [], [], []
        for circle, ((r, v), count) in enumerate(zip(CIRCLES, counts)):
            for k in range(count):
                radius.append(r)
                speed.append(v)
                phase.append(2 * math.pi * k / count + 0.5 * circle)
                alt.append(ALTITUDES_MSL_M[circle % 2][k % 2])
        self.radius, self.speed = np.array(radius), np.array(speed)
        self.phase, self.alt_msl = np.array(phase), np.array(alt)
        self.omega = self.speed / self.radius
        self.icao = 0xA00000 + np.arange(n_aircraft)

    def aircraft(self, t, index=slice(None)):
        """(east, north, alt MSL, heading deg, speed m/s) of aircraft `index` at times `t` (broadcast)."""
        angle = self.phase[index] + self.omega[index] * t
        east, north = self.radius[index] * np.cos(angle), self.radius[index] * np.sin(angle)
        v_east = -self.radius[index] * self.omega[index] * np.sin(angle)
        v_north = self.radius[index] * self.omega[index] * np.cos(angle)
        heading = np.degrees(np.arctan2(v_east, v_north)) % 360.0
        return east, north, np.broadcast_to(self.alt_msl[index], np.shape(angle)), heading, self.speed[index]

    @staticmethod
    def uav(k: int, t: float) -> tuple[float, float, tuple[float, float, float]]:
        """(east, north, velocity ENU) of UAV `k` at `t`."""
        omega = UAV_SPEED_MS / UAV_ORBIT_M
        angle = omega * t + k
        centre = UAV_CENTRES_M[k]
        velocity = (-UAV_SPEED_MS * math.sin(angle), UAV_SPEED_MS * math.cos(angle), 0.0)
        return centre[0] + UAV_ORBIT_M * math.cos(angle), centre[1] + UAV_ORBIT_M * math.sin(angle), velocity


class Packer:
    """MAVLink packets of the traffic in the site's frame."""

    def __init__(self, frame: geo.LocalFrame) -> None:
        self.frame = frame

    def adsb(self, icao: int, east: float, north: float, alt_msl: float, heading: float, speed: float,
             system_id: int = RECEIVER_SYSTEM_ID) -> bytes:
        lat, lon, _ = self.frame.to_wgs84(np.array([east, north, 0.0]))
        return encode_adsb_vehicle(int(icao), float(lat), float(lon), float(alt_msl), heading_deg=float(heading),
                                   speed_ms=float(speed), climb_ms=0.0,
                                   emitter_type=mavlink.ADSB_EMITTER_TYPE_LIGHT, system_id=system_id)

    def uav(self, k: int, t: float) -> bytes:
        east, north, velocity = Sky.uav(k, t)
        lat, lon, _ = self.frame.to_wgs84(np.array([east, north, 0.0]))
        return encode_global_position_int(UAV_SYSTEM_IDS[k], float(lat), float(lon),
                                          self.frame.elevation_m + UAV_HEIGHT_M, velocity,
                                          relative_alt_m=UAV_HEIGHT_M, time_boot_s=100.0 + t)

    def flood_seconds(self, seconds: int) -> list[list[bytes]]:
        """Per second of the flood, one packet of each forged address."""
        out = []
        for s in range(seconds):
            out.append([self.adsb(0xF10000 + k, -30_000.0 + FLOOD_SPEED_MS * s, FLOOD_NORTH_M + 1000.0 * k,
                                  FLOOD_ALT_MSL_M, 90.0, FLOOD_SPEED_MS, system_id=FLOOD_SYSTEM_ID)
                        for k in range(FLOOD_ADDRESSES)])
        return out


# ---------------------------------------------------------------- part 1: throughput in one process

@dataclass
class Mix:
    name: str
    times: list[float]  # message (receive) time of each datagram, Unix s, ascending
    datagrams: list[bytes]
    seconds: float


def background_mix(sky: Sky, packer: Packer, seconds: float) -> tuple[list[float], list[bytes]]:
    """The background at ADSB_HZ_THROUGHPUT, each aircraft at its own phase within the period."""
    n = len(sky.icao)
    period = 1.0 / ADSB_HZ_THROUGHPUT
    times, datagrams = [], []
    ticks = np.arange(0.0, seconds, period)
    for i in range(n):
        t = ticks + period * i / n
        east, north, alt, heading, speed = sky.aircraft(t, i)
        lat, lon, _ = packer.frame.to_wgs84(np.stack([east, north, np.zeros_like(t)], axis=-1))
        for j in range(len(t)):
            times.append(float(T0 + t[j]))  # a Python float, as a receive time is: numpy scalars are slower
            datagrams.append(encode_adsb_vehicle(int(sky.icao[i]), float(lat[j]), float(lon[j]), float(alt[j]),
                                                 heading_deg=float(heading[j]), speed_ms=float(speed),
                                                 climb_ms=0.0, emitter_type=mavlink.ADSB_EMITTER_TYPE_LIGHT,
                                                 system_id=RECEIVER_SYSTEM_ID, seq=j))
    for k, system_id in enumerate(UAV_SYSTEM_IDS):
        for t in (np.arange(0.0, seconds, 1.0 / UAV_POSITION_HZ) + 0.013 * k).tolist():
            times.append(T0 + t)
            datagrams.append(packer.uav(k, t))
        for t in (np.arange(0.0, seconds, 1.0 / HEARTBEAT_HZ) + 0.021 * k).tolist():
            times.append(T0 + t)
            datagrams.append(encode_heartbeat(system_id, armed=True))
    return times, datagrams


def build_mixes(n_aircraft: int, seconds: float, flood_rate: float, flood_seconds: float,
                frame: geo.LocalFrame) -> list[Mix]:
    sky, packer = Sky(n_aircraft), Packer(frame)
    times, datagrams = background_mix(sky, packer, seconds)
    order = np.argsort(times, kind="stable")
    background = Mix("background", [times[i] for i in order], [datagrams[i] for i in order], seconds)
    # The flood in the middle of the same traffic.
    start = (seconds - flood_seconds) / 2
    pool = packer.flood_seconds(math.ceil(flood_seconds))
    count = int(flood_rate * flood_seconds)
    flood_t = start + np.arange(count) / flood_rate
    flood = [pool[int(t - start)][k % FLOOD_ADDRESSES] for k, t in enumerate(flood_t)]
    all_t = np.concatenate([np.array(times), T0 + flood_t])
    all_d = datagrams + flood
    order = np.argsort(all_t, kind="stable")
    flooded = Mix(f"background + {flood_rate:,.0f}/s flood for {flood_seconds:g} s", all_t[order].tolist(),
                  [all_d[i] for i in order], seconds)
    return [background, flooded]


class Timer:
    """Wall and CPU seconds of a stretch of work, after a garbage collection. On a shared machine
    the CPU time is the steadier: it leaves out the time this process waited for a core.

    `pause_gc`: no collections meanwhile. A step timed alone keeps every object it makes for
    the next step, which would make the collector scan more and more of them: a cost of the
    measurement, not of the step (the daemon's path lets each message go)."""

    def __init__(self, pause_gc: bool = False) -> None:
        self.pause_gc = pause_gc

    def __enter__(self) -> "Timer":
        gc.collect()
        if self.pause_gc:
            gc.disable()
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu
        gc.enable()


def run_parser(mix: Mix) -> tuple[Timer, int]:
    """(its timer, messages parsed): pymavlink's parser on each datagram."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    parse = parser.parse_buffer
    parsed = 0
    with Timer() as timer:
        for datagram in mix.datagrams:
            msgs = parse(datagram)
            if msgs:
                parsed += len(msgs)
    return timer, parsed


def open_link(ingest: Ingest) -> LinkSource:
    """A live link with the ingest's caps, as `run` opens it; bound on loopback, never read."""
    return LinkSource("udpin:127.0.0.1:0", ingest.rejects, caps=ingest.caps.link(0))


def new_ingest(cfg: config.Config) -> Ingest:
    ingest = Ingest(cfg)
    ingest.link_sources = Ingest.link_policy(cfg)
    return ingest


def run_ingest(mix: Mix, cfg: config.Config) -> tuple[Timer, Ingest]:
    """(its timer, the ingest after): the daemon's per-datagram path with no cycle.

    Refusals are gathered per read of MAX_DATAGRAMS_PER_READ datagrams and moved to the
    rejects, as the reader thread and the iterating thread do."""
    ingest = new_ingest(cfg)
    link = open_link(ingest)
    packets_of, decode, receive = link._packets, link._decode, ingest.receive
    starts_recording, refused_counts, rejects = ingest.starts_recording, link.refused, ingest.rejects
    refused: dict[str, list] = {}
    try:
        with Timer() as timer:
            for n, (t, datagram) in enumerate(zip(mix.times, mix.datagrams), 1):
                packets = packets_of(datagram, t, refused)
                if packets:
                    starts_recording(t)
                    for msg in decode(packets):
                        receive(t, msg, 0)
                if n % MAX_DATAGRAMS_PER_READ == 0 and refused:
                    refused_counts.merge(refused)
                    refused = {}
                    refused_counts.drain(rejects)
            refused_counts.merge(refused)
            refused_counts.drain(rejects)
    finally:
        link.close()
    return timer, ingest


def split_steps(mix: Mix, cfg: config.Config) -> tuple[dict[str, float], dict[str, int]]:
    """(CPU seconds of each step run alone over the whole mix, without garbage collections; the counts
    of what each step handled)."""
    ingest = new_ingest(cfg)
    link = open_link(ingest)
    try:
        refused: dict[str, list] = {}
        with Timer(pause_gc=True) as framing:
            admitted = [(t, p) for t, d in zip(mix.times, mix.datagrams) if (p := link._packets(d, t, refused))]
        with Timer(pause_gc=True) as decoding:
            messages = [(t, m) for t, packets in admitted for m in link._decode(packets)]
    finally:
        link.close()
    with Timer(pause_gc=True) as receiving:
        for t, msg in messages:
            ingest.receive(t, msg, 0)
    decoder = Decoder.from_config(cfg, Rejects())
    with Timer(pause_gc=True) as observing:
        observations = [obs for t, msg in messages if (obs := decoder.decode(msg, t, 0)) is not None]
    tracks = TrackTable(cfg.tracking, cfg.identity, ingest.rules, Rejects())
    with Timer(pause_gc=True) as tracking:
        for obs in observations:
            tracks.update(obs)
    seconds = {"framing_caps": framing.cpu, "decode": decoding.cpu, "receive": receiving.cpu,
               "observation": observing.cpu, "track_update": tracking.cpu}
    counts = {"datagrams": len(mix.datagrams), "admitted packets": len(admitted), "messages": len(messages),
              "observations": len(observations)}
    return seconds, counts


def throughput(args, cfg: config.Config, report=print) -> dict:
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    mixes = build_mixes(args.aircraft, args.seconds, args.flood_rate, args.flood_seconds, frame)
    out = {"repeats": args.repeats, "aircraft": args.aircraft, "seconds": args.seconds, "mixes": []}
    for mix in mixes:
        runs = {"parser": [], "ingest": [], "steps": []}
        for _ in range(args.repeats):  # interleaved, so that a noisy spell hits each alike
            timer, parsed = run_parser(mix)
            runs["parser"].append((timer.wall, timer.cpu))
            timer, ingest = run_ingest(mix, cfg)
            runs["ingest"].append((timer.wall, timer.cpu))
            seconds, counts = split_steps(mix, cfg)
            runs["steps"].append(seconds)
        n = len(mix.datagrams)
        best = {k: min(s[k] for s in runs["steps"]) for k in runs["steps"][0]}
        rates = {kind: {"cpu": n / min(c for _, c in runs[kind]), "wall": n / min(w for w, _ in runs[kind])}
                 for kind in ("parser", "ingest")}
        per_item = {"framing_caps": "datagrams", "decode": "admitted packets", "receive": "messages",
                    "observation": "messages", "track_update": "observations"}
        entry = {
            "mix": mix.name, "datagrams": n, "message_seconds": mix.seconds, "parsed": parsed,
            "messages_per_s": rates,
            "runs_s": {kind: runs[kind] for kind in ("parser", "ingest")},
            "ingest_over_parser": rates["ingest"]["cpu"] / rates["parser"]["cpu"],
            "ingest_over_earlier_daemon": rates["ingest"]["cpu"] / EARLIER_DAEMON_MESSAGES_PER_S,
            "steps_us_per_datagram": {k: 1e6 * v / n for k, v in best.items()},
            "steps_us_per_item": {k: 1e6 * v / max(1, counts[per_item[k]]) for k, v in best.items()},
            "counts": counts, "tracks": len(ingest.tracks),
            "rejects": dict(sorted(ingest.rejects.counts.items())),
            "messages_by_type": dict(ingest.messages.most_common()),
        }
        out["mixes"].append(entry)
        for line in render_mix(entry):
            report(line)
    return out


def render_mix(e: dict) -> list[str]:
    rates, runs = e["messages_per_s"], e["runs_s"]
    step = e["steps_us_per_datagram"]
    item = e["steps_us_per_item"]
    rest = step["receive"] - step["observation"] - step["track_update"]

    def line(kind: str, label: str) -> str:
        return (f"  {label:<17}{rates[kind]['cpu']:>10,.0f} messages/s of CPU time, {rates[kind]['wall']:>10,.0f} "
                f"of wall time (runs, CPU s: " + ", ".join(f"{c:.2f}" for _, c in runs[kind]) + ")")

    return [
        f"mix: {e['mix']}: {e['datagrams']:,} datagrams over {e['message_seconds']:g} s of message time "
        f"({e['parsed']:,} messages parsed)",
        line("parser", "pymavlink parser"),
        line("ingest", "ingest"),
        f"  ingest / parser  {e['ingest_over_parser']:.2f} (target >= 0.5)",
        f"  ingest / {EARLIER_DAEMON_MESSAGES_PER_S:.0f}/s   {e['ingest_over_earlier_daemon']:.1f} (target >= 10)",
        "  steps each run alone over the mix (no garbage collections), us of CPU per offered datagram: "
        f"framing+caps {step['framing_caps']:.2f}, decode {step['decode']:.2f}, Ingest.receive {step['receive']:.2f} "
        f"(of which decode to Observation {step['observation']:.2f} and track update {step['track_update']:.2f} "
        f"alone; the other {rest:.2f} is the ingest's bookkeeping and the cost of running the two in one loop)",
        f"  steps alone, us of CPU per item handled: framing+caps {item['framing_caps']:.2f} per datagram, "
        f"decode {item['decode']:.2f} per admitted packet, Ingest.receive {item['receive']:.2f} per message "
        f"(decode to Observation {item['observation']:.2f} per message, track update "
        f"{item['track_update']:.2f} per Observation)",
        "  counts: " + ", ".join(f"{k} {v:,}" for k, v in e["counts"].items()) + f"; tracks {e['tracks']}",
        "  rejects: " + (", ".join(f"{k} {v:,}" for k, v in e["rejects"].items()) or "none"),
    ]


# ---------------------------------------------------------------- part 2: a live daemon under a flood

def _wait_for_metrics(daemon: subprocess.Popen, port: int, timeout_s: float = 180.0) -> float:
    """Seconds until the endpoint answers, which `run` starts once its UDP socket is bound."""
    started = time.monotonic()
    while True:
        try:
            scrape(port)
            return time.monotonic() - started
        except (urllib.error.URLError, ConnectionError):
            if daemon.poll() is not None or time.monotonic() - started > timeout_s:
                raise RuntimeError(f"the daemon did not come up (status {daemon.poll()})") from None
            time.sleep(0.2)


def _cpu_seconds(pid: int) -> float:
    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")


def flooder(port: int, per_second: list[list[bytes]], rate: float, start_at: float, duration: float,
            sent) -> None:
    """Send `rate` datagrams a second from `start_at` (Unix s) for `duration`, in a process of its own."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    address = ("127.0.0.1", port)
    time.sleep(max(0.0, start_at - time.time()))
    count = 0
    while (elapsed := time.time() - start_at) < duration:
        due = int(elapsed * rate)
        packets = per_second[min(int(elapsed), len(per_second) - 1)]
        while count < due:
            try:
                sock.sendto(packets[count % len(packets)], address)
            except OSError:  # the loopback's own buffer full for a moment: the datagram is lost like any
                pass
            count += 1
        time.sleep(0.001)
    sent.value = count
    sock.close()


class Feeder(threading.Thread):
    """The background at ADSB_HZ_LIVE, the UAVs and the head-on pair, paced in real time."""

    def __init__(self, port: int, sky: Sky, packer: Packer, start: float, pair_start: float, pair_end: float,
                 end: float) -> None:
        super().__init__(name="feeder", daemon=True)
        self.address = ("127.0.0.1", port)
        self.sky, self.packer = sky, packer
        self.start_at, self.pair_start, self.pair_end, self.end = start, pair_start, pair_end, end
        self.sent = {"background": 0, "pair": 0, "GLOBAL_POSITION_INT": 0, "HEARTBEAT": 0}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def _send(self, packet: bytes, kind: str) -> None:
        self.sock.sendto(packet, self.address)
        self.sent[kind] += 1

    def run(self) -> None:
        n = len(self.sky.icao)
        next_adsb = self.start_at + np.arange(n) / (n * ADSB_HZ_LIVE)
        next_uav = [self.start_at + 0.013 * k for k in range(len(UAV_SYSTEM_IDS))]
        next_heartbeat = [self.start_at + 0.021 * k for k in range(len(UAV_SYSTEM_IDS))]
        next_pair = self.pair_start
        while (now := time.time()) < self.end:
            for i in np.flatnonzero(next_adsb <= now):
                east, north, alt, heading, speed = self.sky.aircraft(now - self.start_at, i)
                self._send(self.packer.adsb(self.sky.icao[i], east, north, alt, heading, speed), "background")
                next_adsb[i] += 1.0 / ADSB_HZ_LIVE
            for k, system_id in enumerate(UAV_SYSTEM_IDS):
                if next_uav[k] <= now:
                    self._send(self.packer.uav(k, now - self.start_at), "GLOBAL_POSITION_INT")
                    next_uav[k] += 1.0 / UAV_POSITION_HZ
                if next_heartbeat[k] <= now:
                    self._send(encode_heartbeat(system_id, armed=True), "HEARTBEAT")
                    next_heartbeat[k] += 1.0 / HEARTBEAT_HZ
            if next_pair <= now < self.pair_end:
                offset = PAIR_GAP_M / 2 - PAIR_SPEED_MS * (now - self.pair_start)
                self._send(self.packer.adsb(PAIR_ICAO[0], -offset, PAIR_NORTH_M, PAIR_ALT_MSL_M, 90.0,
                                            PAIR_SPEED_MS), "pair")
                self._send(self.packer.adsb(PAIR_ICAO[1], offset, PAIR_NORTH_M, PAIR_ALT_MSL_M, 270.0,
                                            PAIR_SPEED_MS), "pair")
                next_pair += 1.0
            time.sleep(SEND_TICK_S)
        self.sock.close()


def live_run(args, cfg: config.Config, flood: bool, workdir: Path, report=print) -> dict:
    tag = "flood" if flood else "no_flood"
    udp_port, metrics_port = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    alerts_path, log_path = workdir / f"alerts_{tag}.jsonl", workdir / f"daemon_{tag}.log"
    command = [str(Path(sys.executable).with_name("utm-predict")), "run", "--connect", f"udpin:127.0.0.1:{udp_port}",
               "--set", f"predictor={args.predictor}", "--alerts", str(alerts_path),
               "--metrics-port", str(metrics_port)]
    frame = geo.Site.from_reference(cfg.reference).local_frame()
    sky, packer = Sky(args.aircraft), Packer(frame)
    pair_ids = sorted(f"{a:06X}" for a in PAIR_ICAO)
    separation_m = cfg.separation.horizontal_m
    pair_los_s = FLOOD_START_S + PAIR_AFTER_FLOOD_S + (PAIR_GAP_M - separation_m) / (2 * PAIR_SPEED_MS)
    feed_s = max(FLOOD_START_S + args.flood_seconds, pair_los_s + PAIR_AFTER_LOS_S) + TAIL_S
    pool = packer.flood_seconds(math.ceil(args.flood_seconds)) if flood else None
    samples = []
    with open(log_path, "w") as log_file:
        daemon = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        flood_process = None
        try:
            startup_s = _wait_for_metrics(daemon, metrics_port)
            start = time.time() + 0.5
            flood_start = start + FLOOD_START_S
            pair_start = flood_start + PAIR_AFTER_FLOOD_S
            los_at = start + pair_los_s
            if flood:
                spawn = multiprocessing.get_context("spawn")
                flood_sent = spawn.Value("q", 0)
                flood_process = spawn.Process(target=flooder, name="flooder", daemon=True,
                                              args=(udp_port, pool, args.flood_rate, flood_start,
                                                    args.flood_seconds, flood_sent))
                flood_process.start()
            feeder = Feeder(udp_port, sky, packer, start, pair_start, los_at + PAIR_AFTER_LOS_S, start + feed_s)
            cpu_before = _cpu_seconds(daemon.pid)
            feeder.start()
            while feeder.is_alive() and daemon.poll() is None:
                time.sleep(SCRAPE_S)
                m = scrape(metrics_port)
                ages = m.get("utm_predict_track_report_age_seconds", {})
                samples.append((time.time() - start, [ages.get(a) for a in pair_ids],
                                m.get("utm_predict_aircraft_tracked", {}).get("", 0.0)))
            feeder.join()
            if flood_process is not None:
                flood_process.join(timeout=30)
            if daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited during the run with status {daemon.returncode} (log {log_path})")
            time.sleep(1.5)  # the last reports reach a cycle
            metrics = scrape(metrics_port)
            cpu_s = _cpu_seconds(daemon.pid) - cpu_before
        finally:
            if flood_process is not None and flood_process.is_alive():
                flood_process.terminate()
            stop(daemon, timeout_s=60)
    events = [json.loads(line) for line in alerts_path.read_text().splitlines()] if alerts_path.exists() else []
    raised = [e for e in events if e.get("event") == "raised"]
    first = min((e["time"] for e in raised if e["aircraft"] == pair_ids), default=None)
    pair_window = [(t, a) for t, a, _ in samples if pair_start - start + 2.0 <= t <= los_at - start]
    pair_max_age = max((max(x for x in a if x is not None) for _, a in pair_window if any(x is not None for x in a)),
                       default=None)
    pair_missing = sum(1 for _, a in pair_window if any(x is None for x in a))
    in_flood = [n for t, _, n in samples if FLOOD_START_S + 2.0 <= t <= FLOOD_START_S + args.flood_seconds]
    result = {
        "flood": flood, "command": " ".join(["utm-predict", *command[1:]]).replace(str(workdir), "WORKDIR"), "startup_s": startup_s, "feed_s": feed_s,
        "flood_rate": args.flood_rate if flood else 0, "flood_seconds": args.flood_seconds if flood else 0,
        "flood_sent": flood_sent.value if flood else 0,
        "flood_window_s": [FLOOD_START_S, FLOOD_START_S + args.flood_seconds] if flood else None,
        "pair_appears_s": pair_start - start, "pair_los_s": los_at - start,
        "first_alert_minus_los_s": None if first is None else first - los_at,
        "other_alerts_raised": sum(1 for e in raised if e["aircraft"] != pair_ids),
        "pair_max_report_age_s": pair_max_age, "pair_scrapes_untracked": pair_missing,
        "min_aircraft_tracked_in_flood_window": int(min(in_flood)) if in_flood else None,
        "sent": feeder.sent, "daemon_cpu_s": cpu_s,
        "messages": metrics.get("utm_predict_messages_total", {}),
        "rejects": metrics.get("utm_predict_rejects_total", {}),
        "cycles": metrics.get("utm_predict_cycles_total", {}).get(""),
        "cycle_overruns": metrics.get("utm_predict_cycle_overruns_total", {}).get(""),
        "cycles_skipped": metrics.get("utm_predict_cycles_skipped_total", {}).get(""),
        "cycle_p50_ms": 1000 * metrics["utm_predict_cycle_duration_seconds"]["0.5"],
        "cycle_p99_ms": 1000 * metrics["utm_predict_cycle_duration_seconds"]["0.99"],
        "exit_status": daemon.returncode, "log": str(log_path),
    }
    for line in render_live(result):
        report(line)
    return result


def render_live(r: dict) -> list[str]:
    lead = r["first_alert_minus_los_s"]
    sent = r["sent"]
    flood = (f"{r['flood_sent']:,} flood datagrams sent in {r['flood_seconds']:g} s "
             f"({r['flood_sent'] / r['flood_seconds']:,.0f}/s) over {r['flood_window_s'][0]:g}-{r['flood_window_s'][1]:g} s"
             if r["flood"] else "no flood")
    return [
        f"live run, {flood}; feed {r['feed_s']:g} s after a {r['startup_s']:.1f} s start-up",
        f"  sent: background ADS-B {sent['background']:,}, pair {sent['pair']:,}, UAV GLOBAL_POSITION_INT "
        f"{sent['GLOBAL_POSITION_INT']:,} (read {r['messages'].get('GLOBAL_POSITION_INT', 0):,.0f}), "
        f"HEARTBEAT {sent['HEARTBEAT']:,} (read {r['messages'].get('HEARTBEAT', 0):,.0f})",
        f"  pair appears at {r['pair_appears_s']:.1f} s, loses separation at {r['pair_los_s']:.1f} s; first alert "
        + ("never" if lead is None else f"{-lead:.1f} s before" if lead <= 0 else f"{lead:.1f} s after")
        + f"; other alerts raised {r['other_alerts_raised']}",
        "  pair's longest report age seen before its loss of separation "
        + ("-" if r["pair_max_report_age_s"] is None else f"{r['pair_max_report_age_s']:.1f} s")
        + f" ({r['pair_scrapes_untracked']} scrapes with one of them untracked); fewest aircraft tracked in the "
          f"flood window {r['min_aircraft_tracked_in_flood_window'] or 0:.0f}",
        "  read: " + ", ".join(f"{k} {v:,.0f}" for k, v in sorted(r["messages"].items())),
        "  rejected: " + ", ".join(f"{k} {v:,.0f}" for k, v in sorted({**dict.fromkeys(WATCHED_REJECTS, 0),
                                                                         **r["rejects"]}.items())),
        f"  cycles {r['cycles']:.0f}, p50 {r['cycle_p50_ms']:.1f} ms, p99 {r['cycle_p99_ms']:.1f} ms, "
        f"overruns {r['cycle_overruns']:.0f}, skipped {r['cycles_skipped']:.0f}; daemon CPU {r['daemon_cpu_s']:.1f} s "
        f"over the feed; exit status {r['exit_status']}",
    ]


def live(args, cfg: config.Config, report=print) -> dict:
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="utm-ingest-"))
    workdir.mkdir(parents=True, exist_ok=True)
    runs = [live_run(args, cfg, flood, workdir, report) for flood in (False, True)]
    quiet, flooded = (r["first_alert_minus_los_s"] for r in runs)
    delay = None if quiet is None or flooded is None else flooded - quiet
    report("flood delay of the pair's first alert: "
           + ("-" if delay is None else f"{delay:+.1f} s") + " (target <= 2 s)")
    return {"runs": runs, "flood_delay_s": delay, "workdir": str(workdir)}


# ---------------------------------------------------------------- results

def render(results: dict) -> str:
    lines = []
    for part, title in (("throughput", "Throughput in one process"), ("live", "Live daemon under a flood")):
        if part not in results:
            continue
        r = results[part]
        lines += [f"## {title}", f"command: {r['command']}", f"machine: {r['machine']}"]
        if part == "throughput":
            lines.append(f"best of {r['repeats']} runs each, {r['aircraft']} ADS-B aircraft")
            for mix in r["mixes"]:
                lines += render_mix(mix)
        else:
            for run in r["runs"]:
                lines += render_live(run)
                lines.append(f"  daemon: {run['command']}")
            delay = r["flood_delay_s"]
            lines.append("flood delay of the pair's first alert: "
                         + ("-" if delay is None else f"{delay:+.1f} s") + " (target <= 2 s)")
        lines.append("")
    return "\n".join(lines)


def machine() -> str:
    return (f"{platform.machine()}, {os.cpu_count()} CPUs (shared with other work while it ran), "
            f"Python {platform.python_version()}, pymavlink {metadata.version('pymavlink')}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=180.0, help="message time of the throughput mixes")
    parser.add_argument("--aircraft", type=int, default=100, help="background ADS-B aircraft")
    parser.add_argument("--flood-rate", type=float, default=20_000.0, help="flood datagrams a second")
    parser.add_argument("--flood-seconds", type=float, default=60.0, help="how long the flood lasts")
    parser.add_argument("--repeats", type=int, default=5, help="throughput runs of each kind; the best counts")
    parser.add_argument("--predictor", default="gmrnet", help="the live daemon's predictor")
    parser.add_argument("--workdir", type=Path, help="live runs' alerts and logs (default: a new temp dir)")
    parts = parser.add_mutually_exclusive_group()
    parts.add_argument("--skip-live", action="store_true", help="the throughput part only")
    parts.add_argument("--flood", action="store_true", help="the live flood part only")
    parser.add_argument("--results", type=Path, default=RESULTS / "ingest.json",
                        help="the JSON figures (the .txt beside it)")
    args = parser.parse_args(argv)
    if args.flood_seconds > args.seconds:
        parser.error("--flood-seconds must not exceed --seconds")
    cfg = config.load()
    command = "python benchmarks/ingest.py " + " ".join(sys.argv[1:] if argv is None else argv)
    results = json.loads(args.results.read_text()) if args.results.exists() else {}
    if not args.flood:
        results["throughput"] = {"command": command, "machine": machine(), **throughput(args, cfg)}
        _save(results, args.results)
    if not args.skip_live:
        results["live"] = {"command": command, "machine": machine(), **live(args, cfg)}
        _save(results, args.results)
    return 0


def _save(results: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1) + "\n")
    path.with_suffix(".txt").write_text(render(results))


if __name__ == "__main__":
    sys.exit(main())
