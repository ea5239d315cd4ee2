"""A bad config gets one line naming the key or the path and exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from utm_predict import config


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "utm_predict.cli", *args], capture_output=True, text=True, timeout=60)


def test_defaults_load_and_are_the_documented_ones() -> None:
    cfg = config.load()
    assert cfg.separation.horizontal_m == pytest.approx(609.6)
    assert cfg.separation.vertical_m == pytest.approx(76.2)
    assert cfg.lookahead_s == 120
    assert cfg.connect == ("udpin:127.0.0.1:14550",)


def test_file_and_set_overrides_layer_in_order(tmp_path: Path) -> None:
    user = tmp_path / "site.yaml"
    user.write_text("separation:\n  horizontal_m: 300\nlookahead_s: 60\n")
    cfg = config.load(user, ["lookahead_s=90", "reference.lat=51.5"])
    assert cfg.separation.horizontal_m == 300
    assert cfg.separation.vertical_m == pytest.approx(76.2)
    assert cfg.lookahead_s == 90
    assert cfg.reference.lat == 51.5


@pytest.mark.parametrize("override, named", [
    ("separation.horizontl_m=300", "separation.horizontl_m"),
    ("separation.horizontal_m=-5", "separation.horizontal_m"),
    ("separation.vertical_m=abc", "separation.vertical_m"),
    ("reference.lat=95", "reference.lat"),
    ("lookahead_s=600", "lookahead_s"),
    ("predictor=magic", "predictor"),
    ("samples=0", "samples"),
    ("separation=3", "separation"),
])
def test_bad_set_exits_2_with_one_line_naming_the_key(tmp_path: Path, override: str, named: str) -> None:
    result = _run("replay", str(tmp_path / "none.tlog"), "--set", override)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert named in lines[0]


def test_bad_config_file_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("separation: [1, 2\n")
    result = _run("replay", str(tmp_path / "none.tlog"), "--config", str(bad))
    assert result.returncode == 2
    assert str(bad) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    result = _run("replay", str(tmp_path / "none.tlog"), "--config", str(tmp_path / "missing.yaml"))
    assert result.returncode == 2 and "missing.yaml" in result.stderr


def test_missing_tlog_exits_2_naming_the_path(tmp_path: Path) -> None:
    result = _run("replay", str(tmp_path / "none.tlog"), "--alerts", str(tmp_path / "a.jsonl"))
    assert result.returncode == 2
    assert "none.tlog" in result.stderr and len(result.stderr.strip().splitlines()) == 1
