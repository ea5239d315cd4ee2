"""The live page in a real browser: the daemon replays a recording with --web-port, headless Chromium
shows its aircraft and alerts, the page keeps updating, counts the time to loss down and shows a loss
of separation."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from utm_predict import config
from utm_predict.daemon import Daemon
from utm_predict.predict.registry import load_predictor
from utm_predict.web import WebServer

ROOT = Path(__file__).resolve().parents[1]
ENCOUNTER = ROOT / "replay_logs" / "encounter_7days1_g24.tlog"
CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
NO_BROWSER = "Debian's chromium and chromium-driver are not installed (.ci/run installs them)"


def browser_test(test):
    """A test in a real browser: slow, and run only where chromium and its driver are installed."""
    return pytest.mark.slow(pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason=NO_BROWSER)(test))


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1400,900"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@browser_test
def test_the_page_shows_the_traffic_and_an_alert_and_keeps_updating(tmp_path, free_port) -> None:
    port = free_port(socket.SOCK_STREAM)
    alerts = tmp_path / "alerts.jsonl"
    replay = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "replay", str(ENCOUNTER), "--realtime", "--speed", "4",
         "--web-port", str(port), "--alerts", str(alerts)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    browser = None
    try:
        # Starting takes the model's loading; on a busy machine that can be long.
        _wait(lambda: _reachable(port) or replay.poll() is not None, 120, "the page to be served")
        assert replay.poll() is None, replay.communicate()[1]
        browser = _browser()
        browser.get(f"http://127.0.0.1:{port}/")
        rows = lambda: browser.execute_script(
            "return [...document.querySelectorAll('#aircraft-list tr')].map(r => r.dataset.id)")
        _wait(lambda: len(rows()) >= 2, 60, "two aircraft on the page")
        first_time = float(browser.execute_script("return document.getElementById('clock').dataset.time"))
        alert_pairs = _wait(lambda: browser.execute_script(
            "return [...document.querySelectorAll('#alerts li[data-pair]')].map(li => li.dataset.pair)"),
            60, "an alert on the page")
        later_time = float(browser.execute_script("return document.getElementById('clock').dataset.time"))
        assert later_time > first_time  # it keeps updating
        assert browser.execute_script("return document.getElementById('connection').textContent") == "live"
        browser.save_screenshot(str(tmp_path / "live_page.png"))
        # What the page shows is what the daemon wrote.
        raised = [json.loads(line) for line in alerts.read_text().splitlines() if '"raised"' in line]
        assert any(",".join(a["aircraft"]) in alert_pairs for a in raised)
        assert (tmp_path / "live_page.png").stat().st_size > 10_000
    finally:
        if browser is not None:
            browser.quit()
        replay.terminate()
        replay.communicate(timeout=30)


def _uav_stopping_short_of_a_hovering_one(path: Path, seconds: int = 80) -> Path:
    """sys2 hovers at 40 m; sys1 flies at it at 10 m/s and stops 30 m short, inside the UAS volume:
    a loss of separation from about 51 s on that lasts until the end."""
    from uas_scenes import Scene

    scene = Scene()
    for t in range(seconds):
        moving = -600.0 + 10.0 * t < -30.0
        scene.uav(1, t, [min(-600.0 + 10.0 * t, -30.0), 0.0, 40.0], [10.0 if moving else 0.0, 0.0, 0.0])
        scene.uav(2, t + 0.2, [0.0, 0.0, 40.0], [0.0, 0.0, 0.0])
    return scene.write(path)


@browser_test
def test_the_page_counts_the_time_to_loss_down_and_shows_a_loss_of_separation(tmp_path, free_port) -> None:
    port = free_port(socket.SOCK_STREAM)
    alerts = tmp_path / "alerts.jsonl"
    tlog = _uav_stopping_short_of_a_hovering_one(tmp_path / "stop_short.tlog")
    browser = _browser()  # first: on a busy machine it takes longer to start than the replay runs
    replay = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "replay", str(tlog), "--realtime", "--speed", "2",
         "--web-port", str(port), "--alerts", str(alerts), "--set", "predictor=cv"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _wait(lambda: _reachable(port) or replay.poll() is not None, 120, "the page to be served")
        assert replay.poll() is None, replay.communicate()[1]
        browser.get(f"http://127.0.0.1:{port}/")
        # (the page's clock, the pair's alert as shown, its classes), read at once.
        read = lambda: browser.execute_script(
            "const li = document.querySelector('#alerts li[data-pair=\"sys1,sys2\"]');"
            "return li && [Number(document.getElementById('clock').dataset.time), li.textContent, li.className];")
        shown = []
        _wait(lambda: (shown.append(read()) or shown[-1]) and "LOSS OF SEPARATION" in shown[-1][1], 90,
              "the loss of separation on the page")
        lost_at, _, classes = shown[-1]
        assert "loss" in classes.split()
    finally:
        browser.quit()
        replay.terminate()
        replay.communicate(timeout=30)
    events = [json.loads(line) for line in alerts.read_text().splitlines()]
    (loss,) = [e for e in events if e["event"] == "loss"]
    assert loss["time"] <= lost_at
    # Every count-down shown is the latest event's figure less the message time since it.
    counted = {}
    for clock, text, _ in (s for s in shown if s and "loss in" in s[1]):
        latest = [e for e in events if e["time"] <= clock][-1]
        assert f"loss in {round(max(0.0, latest['time_to_los_s'] - (clock - latest['time'])))} s" in text
        counted.setdefault(latest["time"], set()).add(clock)
    assert any(len(clocks) > 1 for clocks in counted.values()), "the page never counted down between events"


def _reachable(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1) as response:
            return response.status == 200 and b"utm_predict" in response.read()
    except OSError:
        return False


def test_a_client_that_does_not_read_is_dropped_and_the_daemon_goes_on(tmp_path) -> None:
    """Cycles keep coming while a page holds the stream open without reading it."""
    cfg = config.load(overrides=["predictor=cv"])
    daemon = Daemon(cfg, load_predictor("cv"), sinks=[])
    import threading

    server = WebServer(daemon, threading.Lock(), "127.0.0.1", 0)
    try:
        port = server.address[1]
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")  # and never reads
        _wait(lambda: server.view._clients, 5, "the stalled client to subscribe")
        from reports import T0, adsb
        from utm_predict import geo

        frame = geo.Site.from_reference(cfg.reference).local_frame()
        # 150 aircraft for 300 s: tens of MB of pictures, more than any socket buffer holds.
        for k in range(300):
            for n in range(150):
                daemon.handle(T0 + k + n / 1000, adsb(frame, 0xA00001 + n, 300.0 * (n % 15) + 10 * k,
                                                      400.0 * (n // 15), speed_ms=10.0))
        assert daemon.cycle_stats.count >= 299
        assert server.view.dropped_clients == 1 and not server.view._clients
        stalled.close()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
            assert b"utm_predict_cycles_total" in response.read()
    finally:
        server.close()


def test_plot_draws_an_encounter_at_its_first_alert(tmp_path, capsys) -> None:
    from utm_predict import cli

    out = tmp_path / "encounter.png"
    assert cli.main(["plot", str(ENCOUNTER), "--pair", "AC4208,A18148", "--out", str(out),
                     "--set", "predictor=cv"]) == 0
    line = capsys.readouterr().out
    assert "A18148–AC4208" in line and "(first alert)" in line and "alert events" in line
    assert out.stat().st_size > 20_000
    assert cli.main(["plot", str(ENCOUNTER), "--pair", "AC4208,ABCDEF", "--out", str(out)]) == 2
    assert "never tracked at the same time" in capsys.readouterr().err
