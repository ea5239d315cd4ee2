"""Prometheus text metrics of a live daemon, served over HTTP at GET /metrics.

One stdlib HTTP server in a daemon thread. It reads the daemon's counters
under the lock that the daemon loop holds while it handles a message, so a
scrape never sees a dictionary in the middle of a change. Requests are served
one at a time with a socket timeout: a stuck client delays a scrape, it cannot
pile up threads.
"""

from __future__ import annotations

import logging
import math
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

log = logging.getLogger("utm_predict.metrics")

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
REQUEST_TIMEOUT_S = 5.0


def _label(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _number(value: float) -> str:
    if math.isnan(value):
        return "NaN"
    return repr(float(value)) if isinstance(value, float) else str(value)


def render(daemon) -> str:
    """The daemon's figures in the Prometheus text exposition format."""
    out: list[str] = []

    def family(name: str, kind: str, text: str, samples) -> None:
        """samples: (labels dict, value) pairs."""
        out.append(f"# HELP utm_predict_{name} {text}")
        out.append(f"# TYPE utm_predict_{name} {kind}")
        for labels, value in samples:
            inner = ",".join(f'{k}="{_label(v)}"' for k, v in labels.items())
            out.append(f"utm_predict_{name}{{{inner}}} {_number(value)}" if inner
                       else f"utm_predict_{name} {_number(value)}")

    now = daemon.now
    family("messages_total", "counter", "MAVLink messages read, by message type.",
           [({"type": t}, n) for t, n in sorted(daemon.messages.items())])
    family("rejects_total", "counter", "Input skipped, by reason.",
           [({"reason": r}, n) for r, n in sorted(daemon.rejects.counts.items())])
    family("aircraft_tracked", "gauge", "Aircraft with a live track.", [({}, len(daemon.tracks))])
    family("track_report_age_seconds", "gauge", "Message time since each tracked aircraft's last report.",
           [({"aircraft": t.aircraft_id}, now - t.time) for t in sorted(daemon.tracks, key=lambda t: t.aircraft_id)])
    family("aircraft_seen_total", "counter", "Distinct aircraft tracked since the start.",
           [({}, len(daemon.aircraft_seen))])
    family("tracks_fused_total", "counter", "Tracks found to be one aircraft heard on two sources, and fused.",
           [({}, daemon.tracks.fusions)])
    family("reports_superseded_total", "counter",
           "Reports of a fused track's second source not used while its own source was live.",
           [({}, sum(daemon.tracks.superseded.values()))])
    family("alerts_total", "counter", "Alert events written, by event.",
           [({"event": e}, daemon.events[e]) for e in ("raised", "updated", "cleared")])
    family("alerts_active", "gauge", "Pairs with a raised alert that has not cleared.",
           [({}, len(daemon.alerts.active))])
    family("cycles_total", "counter", "Prediction cycles run.", [({}, daemon.cycle_stats.count)])
    family("cycle_overruns_total", "counter", "Cycles that took longer than the cycle period.",
           [({}, daemon.cycle_stats.overruns)])
    family("cycles_skipped_total", "counter", "Cycles skipped to catch up after an overrun.",
           [({}, daemon.cycle_stats.skipped)])
    family("cycle_duration_seconds", "gauge", "Wall time of a cycle over the last 10,000 cycles, by quantile.",
           [({"quantile": q}, daemon.cycle_stats.percentile_ms(100 * q) / 1000.0) for q in (0.5, 0.99)])
    family("message_time_seconds", "gauge", "Message time of the latest message or tick, Unix s.",
           [({}, math.nan if now is None else now)])
    family("predictor_info", "gauge", "The trajectory predictor in use.", [({"predictor": daemon.predictor.name}, 1)])
    return "\n".join(out) + "\n"


class MetricsServer:
    """Serves render(daemon) at http://BIND:PORT/metrics from a daemon thread until close()."""

    def __init__(self, daemon, lock: threading.Lock, bind: str, port: int) -> None:
        class Handler(BaseHTTPRequestHandler):
            timeout = REQUEST_TIMEOUT_S

            def do_GET(self) -> None:
                if self.path.split("?")[0] != "/metrics":
                    self.send_error(404, "metrics are at /metrics")
                    return
                with lock:
                    body = render(daemon).encode()
                self.send_response(200)
                self.send_header("Content-Type", CONTENT_TYPE)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args) -> None:
                log.debug("%s %s", self.address_string(), format % args)

        try:
            self._server = HTTPServer((bind, port), Handler)
        except OSError as exc:
            raise ValueError(f"cannot serve metrics on {bind}:{port}: {exc.strerror or exc}") from None
        self.address = self._server.server_address
        self._thread = threading.Thread(target=self._server.serve_forever, name="metrics", daemon=True)
        self._thread.start()
        log.info("metrics at http://%s:%d/metrics", *self.address[:2])

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()
