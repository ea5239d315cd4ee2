"""The live page in a real browser: the daemon replays a recording with --web-port, headless Chromium
shows its aircraft and alerts, the page keeps updating, counts the time to loss down and shows a loss
of separation; it fits far traffic and zooms, shows the latest picture at once to a page opened while
the feed is paused, says "replay" or "live", and reconnects by itself after a refusal or a restart."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from utm_predict import config, geo
from utm_predict.daemon import Daemon
from utm_predict.predict.registry import load_predictor
from utm_predict.web import LiveView, WebServer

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
        assert browser.execute_script("return document.getElementById('connection').textContent") == "replay"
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
    view = LiveView(geo.Site.from_reference(cfg.reference), mode="live")
    daemon = Daemon(cfg, load_predictor("cv"), [view], listeners=[view.publish])
    server = WebServer(daemon.stats, threading.Lock(), "127.0.0.1", 0, view=view)
    try:
        port = server.address[1]
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")  # and never reads
        _wait(lambda: server.view._clients, 5, "the stalled client to subscribe")
        from reports import T0, adsb

        frame = geo.Site.from_reference(cfg.reference).local_frame()
        # 150 aircraft for 300 s: tens of MB of pictures, more than any socket buffer holds.
        for k in range(300):
            for n in range(150):
                daemon.handle(T0 + k + n / 1000, adsb(frame, 0xA00001 + n, 300.0 * (n % 15) + 10 * k,
                                                      400.0 * (n // 15), speed_ms=10.0))
        assert daemon.times.count >= 299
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


PAUSED_AT_S = 13.0  # the paused replay's last cycle, seconds after the scene's start
PAIR = ["rid:FLEET|7", "rid:SURVEY-2"]  # Remote ID ids are free text: one holds a "|"


def _far_traffic_then_a_long_pause(path: Path) -> Path:
    """Two Remote ID UAVs closing head-on 7 km east-north-east of the site (an alert from 1 s on) and a
    UAV hovering 4 km south-west, for 14 s; then nothing for an hour but one last heartbeat."""
    from uas_scenes import Scene

    scene = Scene()
    east, north = 6000.0, 4000.0
    for t in range(14):
        scene.remote_id(b"\x02\x00\x00\x00\x00\x01", PAIR[0].removeprefix("rid:"), t,
                        [east - 300.0 + 10.0 * t, north, 40.0], [10.0, 0.0, 0.0])
        scene.remote_id(b"\x02\x00\x00\x00\x00\x02", PAIR[1].removeprefix("rid:"), t + 0.3,
                        [east + 300.0 - 10.0 * (t + 0.3), north, 40.0], [-10.0, 0.0, 0.0])
        scene.uav(1, t + 0.5, [-3000.0, -2500.0, 40.0], [0.0, 0.0, 0.0])
    scene.uav(1, 3600.0, [-3000.0, -2500.0, 40.0], [0.0, 0.0, 0.0])
    return scene.write(path)


def _message_time(port: int) -> float:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        for line in response.read().decode().splitlines():
            if line.startswith("utm_predict_message_time_seconds "):
                return float(line.split()[1])
    raise AssertionError("no message time in /metrics")


@pytest.fixture(scope="module")
def paused_replay(tmp_path_factory, free_port):
    """The port of a `replay --realtime --web-port` whose feed has stopped after its last cycle."""
    from uas_scenes import T0

    tlog = _far_traffic_then_a_long_pause(tmp_path_factory.mktemp("paused") / "far_then_pause.tlog")
    port = free_port(socket.SOCK_STREAM)
    replay = subprocess.Popen(
        [sys.executable, "-m", "utm_predict.cli", "replay", str(tlog), "--realtime", "--speed", "2",
         "--web-port", str(port), "--alerts", os.devnull, "--set", "predictor=cv"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _wait(lambda: _reachable(port) or replay.poll() is not None, 120, "the page to be served")
        assert replay.poll() is None, replay.communicate()[1]
        _wait(lambda: _message_time(port) >= T0 + PAUSED_AT_S + 0.5, 60, "the feed to pause")
        yield port
    finally:
        replay.terminate()
        replay.communicate(timeout=30)


def _rows(browser) -> list[str]:
    return browser.execute_script("return [...document.querySelectorAll('#aircraft-list tr')].map(r => r.dataset.id)")


@browser_test
def test_a_page_opened_while_the_feed_is_paused_shows_the_latest_picture_and_says_replay(paused_replay) -> None:
    from uas_scenes import T0

    browser = _browser()
    try:
        browser.get(f"http://127.0.0.1:{paused_replay}/")
        # No cycle runs until the feed goes on, an hour later: what the page shows is the one kept.
        assert sorted(_wait(lambda: _rows(browser), 30, "the aircraft on the page")) == [*PAIR, "sys1"]
        assert float(browser.execute_script("return document.getElementById('clock').dataset.time")) == \
            T0 + PAUSED_AT_S
        assert browser.execute_script("return document.getElementById('connection').textContent") == "replay"
    finally:
        browser.quit()


def _view(browser) -> dict:
    return browser.execute_script("return window.utmView")


def _three_aircraft_drawn(browser, port: int) -> dict:
    """The page opened on the paused replay, once it has drawn its three aircraft: the view it drew."""
    browser.get(f"http://127.0.0.1:{port}/")
    return _wait(lambda: (v := _view(browser)) and len(v["aircraft"]) == 3 and v, 30, "three aircraft drawn")


def _inside(box_x: float, box_y: float, view: dict) -> bool:
    return 0 <= box_x <= view["width"] and 0 <= box_y <= view["height"]


@browser_test
def test_the_view_fits_traffic_kilometres_away_zooms_and_fits_again(paused_replay) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    browser = _browser()
    try:
        fitted = _three_aircraft_drawn(browser, paused_replay)
        assert fitted["auto"]
        for drawn in fitted["aircraft"]:  # 10 km apart east to west, all on the canvas with their labels
            assert _inside(drawn["x"], drawn["y"], fitted), drawn
            label = drawn["label"]
            assert label["x"] >= 0 and label["x"] + label["width"] <= fitted["width"], drawn
            assert 0 <= label["y"] <= fitted["height"], drawn
        assert fitted["ringStepM"] in (1000, 2000, 5000)
        # Each aircraft's dot where its position is at the view's scale, drawn relative to the others.
        by_id = {drawn["id"]: drawn for drawn in fitted["aircraft"]}
        across_m = (by_id[PAIR[0]]["x"] - by_id["sys1"]["x"]) * fitted["metresPerPixel"]
        assert 8500 < across_m < 9500

        browser.find_element(By.ID, "zoom-in").click()
        zoomed = _view(browser)
        assert not zoomed["auto"] and zoomed["metresPerPixel"] == pytest.approx(fitted["metresPerPixel"] / 1.5)
        canvas = browser.find_element(By.ID, "view")
        ActionChains(browser).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -200).perform()
        wheeled = _wait(lambda: (v := _view(browser))["metresPerPixel"] < zoomed["metresPerPixel"] and v, 5,
                        "the wheel to zoom in")
        assert wheeled["ringStepM"] <= zoomed["ringStepM"]
        for drawn in wheeled["aircraft"]:  # a label only beside a dot on the canvas, and inside it
            if drawn["label"] is not None:
                assert _inside(drawn["x"], drawn["y"], wheeled)
                assert drawn["label"]["x"] + drawn["label"]["width"] <= wheeled["width"]

        browser.find_element(By.ID, "fit").click()
        refitted = _view(browser)
        assert refitted["auto"] and refitted["metresPerPixel"] == pytest.approx(fitted["metresPerPixel"])
        assert refitted["centre"] == pytest.approx(fitted["centre"])
    finally:
        browser.quit()


@browser_test
def test_a_pair_whose_id_holds_a_bar_is_joined_and_both_drawn_in_alert(paused_replay) -> None:
    browser = _browser()
    try:
        drawn = _three_aircraft_drawn(browser, paused_replay)
        assert [line["aircraft"] for line in drawn["alertLines"]] == [PAIR]
        colours = {a["id"]: a["colour"] for a in drawn["aircraft"]}
        assert colours[PAIR[0]] == colours[PAIR[1]] == "#ff4d4d" != colours["sys1"]
        assert browser.execute_script(
            "return [...document.querySelectorAll('#alerts li[data-pair]')].length") == 1
    finally:
        browser.quit()


def _connection(browser) -> tuple[str, str]:
    return tuple(browser.execute_script(
        "const c = document.getElementById('connection'); return [c.textContent, c.className]"))


def _clock(browser) -> float | None:
    shown = browser.execute_script("return document.getElementById('clock').dataset.time")
    return None if shown is None else float(shown)


def _hold_an_event_stream(port: int) -> socket.socket:
    """A client of /events that the daemon serves (and keeps a slot for) until it is closed."""
    client = socket.create_connection(("127.0.0.1", port), timeout=10)
    client.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    assert client.recv(64).startswith(b"HTTP/1.0 200")
    return client


@browser_test
def test_the_page_retries_after_a_refusal_and_after_a_restart_and_says_live(free_port, live_daemon) -> None:
    from utm_predict.web import MAX_CLIENTS

    web_port = free_port(socket.SOCK_STREAM)
    args = ("--connect", f"udpin:127.0.0.1:{free_port()}", "--web-port", str(web_port), "--alerts", os.devnull,
            "--set", "predictor=cv")
    browser = _browser()
    daemon = live_daemon(*args)
    held = []
    try:
        _wait(lambda: _reachable(web_port), 60, "the page to be served")
        held = [_hold_an_event_stream(web_port) for _ in range(MAX_CLIENTS)]
        browser.get(f"http://127.0.0.1:{web_port}/")
        # Refused with 503, which a bare EventSource never retries: the page goes on trying, backing off.
        _wait(lambda: _connection(browser) == ("reconnecting in 4 s…", "down"), 30, "the third refusal")
        assert _clock(browser) is None
        held.pop().close()  # the daemon lets the slot go at its next write to it
        _wait(lambda: _connection(browser) == ("live", ""), 30, "the page to connect")
        before_restart = _wait(lambda: _clock(browser), 10, "a picture on the page")

        daemon.stop()
        _wait(lambda: _connection(browser)[1] == "down", 30, "the page to see the daemon go")
        live_daemon(*args)
        _wait(lambda: _connection(browser) == ("live", "") and _clock(browser) > before_restart, 60,
              "the page to reconnect to the restarted daemon")
    finally:
        for client in held:
            client.close()
        browser.quit()
