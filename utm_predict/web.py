"""The daemon's HTTP side: the live traffic page, its event stream, and Prometheus metrics.

    GET /         the page (`web_page.html`): self-contained, no external resources, so it
                  works offline at an airfield
    GET /events   Server-Sent Events: a `cycle` event after every daemon cycle with the
                  aircraft, their predicted samples, the alerts (each active one as its
                  latest event's record, which the page counts down from by the cycle's
                  message time) and the status figures
    GET /metrics  the Prometheus exposition, by prometheus_client

The daemon's loop only hands each cycle's prediction to `LiveView.publish` (a
few array slices, no encoding); each client's thread turns it into JSON. A
client's queue holds CLIENT_QUEUE pictures: one that does not read is dropped
rather than waited for, and at most MAX_CLIENTS are served at once. Metrics are
read under the lock the loop holds while it handles a message.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

import numpy as np
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from utm_predict import geo
from utm_predict.alerts import Sink
from utm_predict.cycle import CycleResult
from utm_predict.stats import Stats

log = logging.getLogger("utm_predict.web")

REQUEST_TIMEOUT_S = 5.0
MAX_CLIENTS = 4
CLIENT_QUEUE = 4
KEEPALIVE_S = 10.0  # an SSE comment line when no cycle comes, so a dead client is noticed
SAMPLE_STEP_S = 5  # predicted samples drawn every 5 s of the lookahead
CLEARED_SHOWN = 8


class MetricsCollector:
    """The daemon's figures (`Stats`, read under the loop's lock) as Prometheus metric families."""

    def __init__(self, stats: Callable[[], Stats], lock: threading.Lock) -> None:
        self.stats, self.lock = stats, lock

    def collect(self):
        with self.lock:
            stats = self.stats()
        yield from _families(stats)


def _families(s: Stats):
    def counter(name, text, samples, labels=()):
        family = CounterMetricFamily(f"utm_predict_{name}", text, labels=list(labels))
        for values, value in samples:
            family.add_metric(list(values), value)
        return family

    def gauge(name, text, samples, labels=()):
        family = GaugeMetricFamily(f"utm_predict_{name}", text, labels=list(labels))
        for values, value in samples:
            family.add_metric(list(values), value)
        return family

    yield counter("messages_total", "MAVLink messages read, by message type.",
                  [((t,), n) for t, n in sorted(s.messages.items())], ["type"])
    yield counter("rejects_total", "Input skipped, by reason.",
                  [((r,), n) for r, n in sorted(s.rejects.items())], ["reason"])
    yield gauge("aircraft_tracked", "Aircraft with a live track.", [((), s.aircraft)])
    yield gauge("track_report_age_seconds", "Message time since each tracked aircraft's last report.",
                [((str(a),), age) for a, age in s.report_ages_s], ["aircraft"])
    yield counter("aircraft_seen_total", "Distinct aircraft tracked since the start.", [((), s.aircraft_seen)])
    yield counter("tracks_fused_total", "Tracks found to be one aircraft heard on two sources, and fused.",
                  [((), s.fusions)])
    yield counter("identity_conflicts_total", "Ids heard from two places at once, each kept as two suspect tracks.",
                  [((), s.identity_conflicts)])
    yield counter("reports_superseded_total",
                  "Reports of a fused track's second source not used while its own source was live.",
                  [((), s.superseded)])
    yield counter("alerts_total", "Alert events written, by event.",
                  [((e,), n) for e, n in s.alert_events.items()], ["event"])
    yield gauge("alerts_active", "Pairs with a raised alert that has not cleared.", [((), s.alerts_active)])
    yield counter("cycles_total", "Prediction cycles run.", [((), s.cycles)])
    yield counter("cycle_overruns_total", "Cycles that took longer than the cycle period.", [((), s.overruns)])
    yield counter("cycles_skipped_total", "Cycles skipped to catch up after an overrun.", [((), s.skipped)])
    yield gauge("cycle_duration_seconds", "Wall time of a cycle over the last 10,000 cycles, by quantile.",
                [(("0.5",), s.cycle_p50_ms / 1000.0), (("0.99",), s.cycle_p99_ms / 1000.0)], ["quantile"])
    yield gauge("message_time_seconds", "Message time of the latest message or tick, Unix s.",
                [((), math.nan if s.now is None else s.now)])
    yield gauge("predictor_info", "The trajectory predictor in use.", [((s.predictor,), 1)], ["predictor"])


def metrics_registry(stats: Callable[[], Stats], lock: threading.Lock) -> CollectorRegistry:
    """A registry holding the daemon's metrics, read under `lock`."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(MetricsCollector(stats, lock))
    return registry


def render_metrics(stats: Callable[[], Stats], lock: threading.Lock | None = None) -> str:
    """The Prometheus text exposition of the daemon's figures."""
    return generate_latest(metrics_registry(stats, lock or threading.Lock())).decode()


def page_status(s: Stats) -> dict:
    """The figures the page's status line shows."""
    return {"aircraft": s.aircraft, "messages": s.messages_total, "rejects": s.rejects_total,
            "alerts_raised": s.alert_events["raised"], "cycle_p50_ms": s.cycle_p50_ms,
            "cycle_p99_ms": s.cycle_p99_ms, "cycle_overruns": s.overruns}


class LiveView(Sink):
    """The latest cycle's picture for the page's clients: an alert sink, for the alert lists, and
    a cycle listener (`publish`). `mode`: "live" or "replay", as the page says."""

    def __init__(self, site: geo.Site, *, mode: str) -> None:
        self.mode = mode
        self.latest: tuple | None = None  # the last picture, for the next client to connect
        self.active: dict[tuple[str, str], dict] = {}
        self.cleared: deque[dict] = deque(maxlen=CLEARED_SHOWN)
        self._clients: list[queue.Queue] = []
        self._guard = threading.Lock()
        self.dropped_clients = 0
        self.site = {"lat": site.lat, "lon": site.lon, "elevation_m": site.elevation_m,
                     "runway_heading_deg": site.runway_heading_deg}

    # Alert sink: the alert lists follow the events.
    def emit(self, event) -> None:
        record = event.to_dict()
        if event.event == "cleared":
            self.active.pop(event.aircraft, None)
            self.cleared.appendleft(record)
        else:
            self.active[event.aircraft] = record

    def publish(self, result: CycleResult, stats: Stats) -> None:
        """The daemon's cycle listener; hands the picture to every client without waiting, and keeps
        it for the next client to connect (a replay's feed may pause, or end, for long)."""
        with self._guard:
            picture = (result.time, result.prediction, list(self.active.values()), list(self.cleared),
                       page_status(stats), stats.predictor)
            self.latest = picture
            for client in list(self._clients):
                try:
                    client.put_nowait(picture)
                except queue.Full:  # it stopped reading: let it go rather than hold the daemon
                    self._clients.remove(client)
                    with contextlib.suppress(queue.Empty):
                        client.get_nowait()
                    client.put_nowait(None)  # its thread ends at this
                    self.dropped_clients += 1
                    log.info("web client dropped: it was not reading")

    def subscribe(self) -> queue.Queue | None:
        """A new client's queue, holding the latest picture already; None when MAX_CLIENTS are served."""
        with self._guard:
            if len(self._clients) >= MAX_CLIENTS:
                return None
            client: queue.Queue = queue.Queue(maxsize=CLIENT_QUEUE)
            if self.latest is not None:
                client.put_nowait(self.latest)
            self._clients.append(client)
            return client

    def unsubscribe(self, client: queue.Queue) -> None:
        with self._guard:
            if client in self._clients:
                self._clients.remove(client)


def picture_json(picture) -> str:
    """One cycle as the page reads it: ENU metres, heights above the site, samples every 5 s."""
    now, prediction, active, cleared, status, predictor = picture
    aircraft = []
    if prediction is not None:
        past = np.round(prediction.past_m, 1)
        samples = np.round(prediction.samples_m[:, :, SAMPLE_STEP_S - 1::SAMPLE_STEP_S, :2], 0)
        for k, aircraft_id in enumerate(prediction.ids):
            aircraft.append({
                "id": str(aircraft_id),
                "class": prediction.class_of[aircraft_id],
                "predictor": prediction.predictor_of[aircraft_id],
                "position": past[k, -1].tolist(),
                "trail": past[k, :, :2].tolist(),
                "samples": samples[k].tolist(),
            })
    return json.dumps({"time": now, "aircraft": aircraft, "alerts": active, "cleared": cleared,
                       "status": status, "predictor": predictor})


class WebServer:
    """Serves the page, its events and /metrics at http://BIND:PORT from daemon threads until close().

    `stats`: the daemon's figures, read under `lock`. Without a `view` it serves /metrics alone
    (`run --metrics-port`); the view must be one of the daemon's sinks and cycle listeners."""

    def __init__(self, stats: Callable[[], Stats], lock: threading.Lock, bind: str, port: int, *,
                 view: LiveView | None = None) -> None:
        self.view = view
        page = view is not None
        registry = metrics_registry(stats, lock)
        page_bytes = resources.files("utm_predict").joinpath("web_page.html").read_bytes() if page else b""
        site_json = json.dumps(view.site) if view else "{}"
        stopping = threading.Event()
        self._stopping = stopping

        class Handler(BaseHTTPRequestHandler):
            timeout = REQUEST_TIMEOUT_S

            def do_GET(self) -> None:
                path = self.path.split("?")[0]
                if path == "/metrics":
                    self._send(200, "text/plain; version=0.0.4; charset=utf-8", generate_latest(registry))
                elif path == "/" and view is not None:
                    self._send(200, "text/html; charset=utf-8", page_bytes.replace(b"__SITE__", site_json.encode()))
                elif path == "/events" and view is not None:
                    self._events()
                else:
                    self.send_error(404, "the page is at /, its events at /events, metrics at /metrics")

            def _send(self, status: int, kind: str, body: bytes) -> None:
                self.send_response(status)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _events(self) -> None:
                client = view.subscribe()
                if client is None:
                    self.send_error(503, f"at most {MAX_CLIENTS} pages at once")
                    return
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "text/event-stream")
                    self.send_header("Cache-Control", "no-store")
                    self.end_headers()
                    # First what the page says it shows ("live" or "replay"), then the latest picture
                    # (already in the client's queue) at once.
                    self.wfile.write(b"event: hello\ndata: " + json.dumps({"mode": view.mode}).encode() + b"\n\n")
                    self.wfile.flush()
                    while not stopping.is_set():
                        try:
                            picture = client.get(timeout=KEEPALIVE_S)
                        except queue.Empty:
                            self.wfile.write(b": idle\n\n")
                            self.wfile.flush()
                            continue
                        if picture is None:
                            return
                        self.wfile.write(b"event: cycle\ndata: " + picture_json(picture).encode() + b"\n\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, TimeoutError):
                    pass  # the page went away
                finally:
                    view.unsubscribe(client)

            def log_message(self, format: str, *args) -> None:
                log.debug("%s %s", self.address_string(), format % args)

        try:
            self._server = ThreadingHTTPServer((bind, port), Handler)
        except OSError as exc:
            raise ValueError(f"cannot serve on {bind}:{port}: {exc.strerror or exc}") from None
        self._server.daemon_threads = True
        self.address = self._server.server_address
        self._thread = threading.Thread(target=self._server.serve_forever, name="web", daemon=True)
        self._thread.start()
        if page:
            log.info("live page at http://%s:%d/ (metrics at /metrics)", *self.address[:2])
        else:
            log.info("metrics at http://%s:%d/metrics", *self.address[:2])

    def close(self) -> None:
        self._stopping.set()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()
