"""YAML configuration → frozen, validated dataclasses.

The packaged `default.yaml` holds every key; a user file and `--set KEY=VALUE`
overrides are laid over it. Unknown keys and bad values raise `ConfigError`
naming the dotted key, which the CLI prints as one line and exits 2.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A bad configuration: the message names the key or the file."""


@dataclass(frozen=True)
class Reference:
    lat: float
    lon: float
    elevation_m: float


@dataclass(frozen=True)
class Separation:
    horizontal_m: float
    vertical_m: float


@dataclass(frozen=True)
class AlertLevel:
    name: str
    min_probability: float
    max_time_to_los_s: float


@dataclass(frozen=True)
class Hysteresis:
    clear_probability_factor: float
    clear_after_s: float
    raise_after_s: float


@dataclass(frozen=True)
class Ground:
    max_speed_ms: float
    max_height_m: float


@dataclass(frozen=True)
class Tracking:
    drop_after_s: float
    gate_speed_ms: float
    measurement_noise_horizontal_m: float
    measurement_noise_vertical_m: float
    process_noise_horizontal_ms2: float
    process_noise_vertical_ms2: float


@dataclass(frozen=True)
class Wind:
    from_deg: float
    speed_ms: float


@dataclass(frozen=True)
class CollisionOutput:
    enabled: bool
    connect: str | None  # None: the input link of `run`


@dataclass(frozen=True)
class Metrics:
    port: int | None  # None: no metrics endpoint
    bind: str


@dataclass(frozen=True)
class Config:
    reference: Reference
    connect: str
    alerts: str
    predictor: str
    checkpoint: str | None
    samples: int
    seed: int
    cycle_s: float
    lookahead_s: float
    separation: Separation
    alert_levels: tuple[AlertLevel, ...]
    hysteresis: Hysteresis
    ground: Ground
    tracking: Tracking
    wind: Wind
    log_level: str
    collision_output: CollisionOutput
    metrics: Metrics


PREDICTORS = ("cv", "gmr", "gmrnet")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def default_mapping() -> dict[str, Any]:
    text = resources.files("utm_predict").joinpath("default.yaml").read_text()
    return yaml.safe_load(text)


def load(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
         strings: dict[str, str] | None = None) -> Config:
    """Defaults, then the file at `path`, then `KEY=VALUE` overrides, then `strings`.

    `strings` sets (dotted) keys to values taken literally (a path, a
    connection string or a port from a dedicated option, where "-" must stay "-").
    """
    merged = default_mapping()
    if path is not None:
        try:
            user = yaml.safe_load(Path(path).read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
        if user is not None:
            if not isinstance(user, dict):
                raise ConfigError(f"config file {path} must hold a mapping of keys")
            _merge(merged, user, "")
    for item in overrides:
        _set_dotted(merged, *parse_assignment(item))
    for key, value in (strings or {}).items():
        _set_dotted(merged, key, value)
    return from_mapping(merged)


def parse_assignment(item: str) -> tuple[str, Any]:
    """'KEY=VALUE' → (key, value parsed as YAML, so numbers and null come out typed)."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"{item!r}: expected KEY=VALUE")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def _merge(base: dict, update: dict, prefix: str) -> None:
    for key, value in update.items():
        dotted = f"{prefix}{key}"
        if key not in base:
            raise ConfigError(f"unknown config key {dotted!r}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {dotted!r} must be a mapping")
            _merge(base[key], value, dotted + ".")
        else:
            base[key] = copy.deepcopy(value)


def _set_dotted(base: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = base
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"unknown config key {dotted!r}")
        if i == len(parts) - 1:
            if isinstance(node[part], dict):
                raise ConfigError(f"config key {dotted!r} is a section; set one of its keys")
            node[part] = value
        else:
            node = node[part]


def _number(value: Any, key: str, low: float | None = None, high: float | None = None,
            low_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"config key {key!r} must be a finite number, got {value!r}")
    value = float(value)
    if low is not None and (value <= low if low_open else value < low):
        raise ConfigError(f"config key {key!r} must be {'>' if low_open else '>='} {low:g}, got {value:g}")
    if high is not None and value > high:
        raise ConfigError(f"config key {key!r} must be <= {high:g}, got {value:g}")
    return value


def _integer(value: Any, key: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"config key {key!r} must be an integer >= {low}, got {value!r}")
    return value


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"config key {key!r} must be true or false, got {value!r}")
    return value


def _string(value: Any, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"config key {key!r} must be a non-empty string, got {value!r}")
    return value


def from_mapping(m: dict[str, Any]) -> Config:
    ref = m["reference"]
    predictor = _string(m["predictor"], "predictor")
    if predictor not in PREDICTORS:
        raise ConfigError(f"config key 'predictor' must be one of {', '.join(PREDICTORS)}, got {predictor!r}")
    checkpoint = m["checkpoint"]
    if checkpoint is not None:
        checkpoint = _string(checkpoint, "checkpoint")
    log_level = _string(m["log_level"], "log_level").upper()
    if log_level not in LOG_LEVELS:
        raise ConfigError(f"config key 'log_level' must be one of {', '.join(LOG_LEVELS)}, got {m['log_level']!r}")
    levels_raw = m["alert_levels"]
    if not isinstance(levels_raw, list) or not levels_raw:
        raise ConfigError("config key 'alert_levels' must be a non-empty list")
    levels = []
    for i, lv in enumerate(levels_raw):
        key = f"alert_levels[{i}]"
        if not isinstance(lv, dict) or set(lv) != {"name", "min_probability", "max_time_to_los_s"}:
            raise ConfigError(f"config key {key!r} must have exactly name, min_probability, max_time_to_los_s")
        levels.append(AlertLevel(
            _string(lv["name"], f"{key}.name"),
            _number(lv["min_probability"], f"{key}.min_probability", 0.0, 1.0, low_open=True),
            _number(lv["max_time_to_los_s"], f"{key}.max_time_to_los_s", 0.0),
        ))
    lookahead = _number(m["lookahead_s"], "lookahead_s", 0.0, 120.0, low_open=True)
    s, h, g, t, w = m["separation"], m["hysteresis"], m["ground"], m["tracking"], m["wind"]
    c, mx = m["collision_output"], m["metrics"]
    if mx["port"] is not None and (isinstance(mx["port"], bool) or not isinstance(mx["port"], int)
                                   or not 1 <= mx["port"] <= 65535):
        raise ConfigError(f"config key 'metrics.port' must be null or a TCP port 1-65535, got {mx['port']!r}")
    return Config(
        reference=Reference(
            _number(ref["lat"], "reference.lat", -90.0, 90.0),
            _number(ref["lon"], "reference.lon", -180.0, 180.0),
            _number(ref["elevation_m"], "reference.elevation_m", -500.0, 9000.0),
        ),
        connect=_string(m["connect"], "connect"),
        alerts=_string(m["alerts"], "alerts"),
        predictor=predictor,
        checkpoint=checkpoint,
        samples=_integer(m["samples"], "samples", 1),
        seed=_integer(m["seed"], "seed", 0),
        cycle_s=_number(m["cycle_s"], "cycle_s", 0.0, 60.0, low_open=True),
        lookahead_s=lookahead,
        separation=Separation(
            _number(s["horizontal_m"], "separation.horizontal_m", 0.0, low_open=True),
            _number(s["vertical_m"], "separation.vertical_m", 0.0, low_open=True),
        ),
        alert_levels=tuple(levels),
        hysteresis=Hysteresis(
            _number(h["clear_probability_factor"], "hysteresis.clear_probability_factor", 0.0, 1.0),
            _number(h["clear_after_s"], "hysteresis.clear_after_s", 0.0),
            _number(h["raise_after_s"], "hysteresis.raise_after_s", 0.0),
        ),
        ground=Ground(
            _number(g["max_speed_ms"], "ground.max_speed_ms", 0.0),
            _number(g["max_height_m"], "ground.max_height_m"),
        ),
        tracking=Tracking(
            _number(t["drop_after_s"], "tracking.drop_after_s", 0.0, low_open=True),
            _number(t["gate_speed_ms"], "tracking.gate_speed_ms", 0.0, low_open=True),
            _number(t["measurement_noise_horizontal_m"], "tracking.measurement_noise_horizontal_m", 0.0, low_open=True),
            _number(t["measurement_noise_vertical_m"], "tracking.measurement_noise_vertical_m", 0.0, low_open=True),
            _number(t["process_noise_horizontal_ms2"], "tracking.process_noise_horizontal_ms2", 0.0, low_open=True),
            _number(t["process_noise_vertical_ms2"], "tracking.process_noise_vertical_ms2", 0.0, low_open=True),
        ),
        wind=Wind(_number(w["from_deg"], "wind.from_deg", 0.0, 360.0), _number(w["speed_ms"], "wind.speed_ms", 0.0)),
        log_level=log_level,
        collision_output=CollisionOutput(
            _boolean(c["enabled"], "collision_output.enabled"),
            None if c["connect"] is None else _string(c["connect"], "collision_output.connect"),
        ),
        metrics=Metrics(mx["port"], _string(mx["bind"], "metrics.bind")),
    )
