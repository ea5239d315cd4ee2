"""YAML configuration → one frozen, validated settings schema.

The packaged `default.yaml` holds every key; a user file and `--set KEY=VALUE`
overrides are laid over it. Unknown keys and bad values raise `ConfigError`
naming the dotted key, which the CLI prints as one line and exits 2.

Each setting is declared once below, as a field of a pydantic model: its type,
its bounds and a one-line description. Pydantic because it checks types and
bounds from that one declaration, reports each failure with its location in
the input (the dotted key of the message), can write the schema out as JSON
Schema for editors and documentation, and is a widely used, maintained library.
"""

from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator,
                      model_validator)
from typing_extensions import Self

from utm_predict.keyfile import read_key
from utm_predict.predict.registry import daemon_names


class ConfigError(ValueError):
    """A bad configuration: the message names the key or the file."""


class _Rule(ValueError):
    """A rule between settings is broken; `key` is the setting it names (its location parts), within the
    model checking it."""

    def __init__(self, key: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.key = key


# Numbers as YAML writes them: an integer is a number, true is not, and nor is a quoted "3".
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Whole = Annotated[int, Field(strict=True)]
Flag = Annotated[bool, Field(strict=True)]
Text = Annotated[str, Field(strict=True, min_length=1)]
Port = Annotated[int, Field(strict=True, ge=1, le=65535)]

SOURCES = ("adsb", "own_uav", "remote_id")
Source = Literal[SOURCES]  # type: ignore[valid-type]
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
PredictorName = Literal[tuple(daemon_names())]  # type: ignore[valid-type]


def _aircraft_id(value: Any) -> Any:
    """ICAO addresses are written as 6 upper-case hex digits; YAML may read one as a number."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = str(value)
    if isinstance(value, str) and len(value) == 6 and all(c in "0123456789abcdefABCDEF" for c in value):
        return value.upper()
    return value


AircraftId = Annotated[Text, BeforeValidator(_aircraft_id)]


class Settings(BaseModel):
    """A frozen section of the configuration: keyword construction only, unknown keys refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    def replaced(self, **changes: Any) -> Self:
        """A copy with `changes`, validated again as a whole (`model_copy` would not check them)."""
        return type(self).model_validate({**self.model_dump(), **changes})


class Reference(Settings):
    lat: Number = Field(ge=-90.0, le=90.0, description="latitude of the runway threshold, degrees north")
    lon: Number = Field(ge=-180.0, le=180.0, description="longitude of the runway threshold, degrees east")
    elevation_m: Number = Field(ge=-500.0, le=9000.0, description="threshold elevation above mean sea level, m")
    runway_heading_deg: Number = Field(ge=0.0, le=360.0,
                                       description="true bearing of the runway from the threshold, degrees")
    geoid_height_m: Number = Field(ge=-120.0, le=100.0,
                                   description="height of mean sea level above the WGS84 ellipsoid here, m")
    area_radius_km: Number = Field(gt=0.0, le=2000.0,
                                   description="reports farther than this from the reference are rejected, km")


class Separation(Settings):
    horizontal_m: Number = Field(gt=0.0, description="horizontal distance under which separation is lost, m")
    vertical_m: Number = Field(gt=0.0, description="vertical distance under which separation is lost, m")


class AlertLevel(Settings):
    name: Text = Field(description="the level's name, as alerts report it")
    min_probability: Number = Field(gt=0.0, le=1.0,
                                    description="share of sample pairs losing separation in time that meets it")
    max_time_to_los_s: Number = Field(ge=0.0, description="losses of separation later than this never count, s")
    # A record of how the level was chosen; the daemon does not read it.
    false_alerts_per_h: Number | None = Field(
        default=None, ge=0.0, description="false alerts per hour of recording the offline choice kept within")


class Hysteresis(Settings):
    clear_probability_factor: Number = Field(
        ge=0.0, le=1.0, description="an alert clears below the first level's probability times this")
    clear_after_s: Number = Field(ge=0.0, description="seconds below it before an alert clears")
    raise_after_s: Number = Field(ge=0.0, description="seconds a pair meets the first level before it is raised")


class Ground(Settings):
    max_speed_ms: Number = Field(ge=0.0, description="manned traffic slower than this may be on the ground, m/s")
    max_height_m: Number = Field(description="manned traffic lower than this above the reference may be, m")
    rotorcraft_max_speed_ms: Number = Field(
        ge=0.0, description="rotorcraft and balloons must also be slower than this to be on the ground, m/s")


class Identity(Settings):
    same_aircraft: tuple[tuple[AircraftId, AircraftId], ...] = Field(
        description="explicit pairs [kept id, id folded into it] of one aircraft")
    auto_fuse: Flag = Field(description="fuse two tracks from different sources that stay together")
    fuse_horizontal_m: Number = Field(ge=0.0, description="horizontal distance within which tracks fuse, m")
    fuse_vertical_m: Number = Field(ge=0.0, description="vertical distance within which tracks fuse, m")
    fuse_speed_ms: Number = Field(ge=0.0, description="speed difference within which tracks fuse, m/s")
    fuse_after_s: Number = Field(ge=0.0, description="seconds together before two tracks fuse")
    default_accuracy_m: dict[Source, Annotated[Number, Field(gt=0.0)]] = Field(
        description="95 % horizontal error of a report that declares none, by source, m")

    @model_validator(mode="after")
    def _pairs_fold_once(self) -> Self:
        for i, (kept, folded) in enumerate(self.same_aircraft):
            if kept == folded:
                raise _Rule(("same_aircraft", i), f"must be two different aircraft ids, got [{kept}, {folded}]")
        folded = [b for _, b in self.same_aircraft]
        if len(set(folded)) != len(folded) or set(folded) & {a for a, _ in self.same_aircraft}:
            raise _Rule(("same_aircraft",), "must fold an id into one other id only, "
                                            "and a kept id cannot be folded")
        if set(self.default_accuracy_m) != set(SOURCES):
            raise _Rule(("default_accuracy_m",), f"must give metres for each of {', '.join(SOURCES)}, "
                                              f"got {', '.join(self.default_accuracy_m) or 'none'}")
        return self


class Tracking(Settings):
    drop_after_s: Number = Field(gt=0.0, description="seconds without a report after which a track is dropped")
    gate_speed_ms: Number = Field(gt=0.0, description="reports implying a faster move are rejected, m/s")
    max_report_age_s: Number = Field(ge=0.0, description="ADS-B reports heard longer ago are rejected as stale, s")
    min_height_m: Number = Field(le=0.0, description="reports lower than this above the reference are rejected, m")
    max_aircraft: Whole = Field(ge=2, description="aircraft tracked at once; new, unconfirmed or grounded "
                                                  "tracks give way beyond it")
    measurement_noise_horizontal_m: Number = Field(gt=0.0, description="Kalman horizontal measurement noise, "
                                                                       "1 sigma, m")
    measurement_noise_vertical_m: Number = Field(gt=0.0, description="Kalman vertical measurement noise, "
                                                                     "1 sigma, m")
    process_noise_horizontal_ms2: Number = Field(gt=0.0, description="Kalman horizontal process noise, "
                                                                     "1 sigma, m/s²")
    process_noise_vertical_ms2: Number = Field(gt=0.0, description="Kalman vertical process noise, 1 sigma, m/s²")

    @model_validator(mode="after")
    def _reports_younger_than_tracks(self) -> Self:
        if not self.max_report_age_s < self.drop_after_s:
            # A report older than a track may be silent would start a track only to drop it at once.
            raise _Rule(("max_report_age_s",), f"must be below 'tracking.drop_after_s' ({self.drop_after_s:g}), "
                                            f"got {self.max_report_age_s:g}")
        return self


class Wind(Settings):
    from_deg: Number = Field(ge=0.0, le=360.0, description="direction the fixed wind blows from, degrees true")
    speed_ms: Number = Field(ge=0.0, description="speed of the fixed wind, m/s")


class CollisionOutput(Settings):
    enabled: Flag = Field(description="also send alerts as MAVLink COLLISION messages")
    connect: Text | None = Field(description="connection string to send them on; null: the input link of run")


class Metrics(Settings):
    port: Port | None = Field(description="TCP port of the Prometheus metrics endpoint; null: none")
    bind: Text = Field(description="address the metrics endpoint listens on")


class RateCapsConfig(Settings):
    per_link_per_s: Number = Field(ge=1.0, description="messages a second one input link may bring")
    per_sender_per_s: Number = Field(ge=1.0, description="messages a second one MAVLink system id may bring")
    new_ids_per_sender_per_s: Number = Field(gt=0.0, description="aircraft ids a sender may introduce a second, "
                                                                 "after its burst")
    new_ids_burst: Number = Field(ge=1.0, description="aircraft ids a sender may introduce at once")


class Cluster(Settings):
    """Sharing one airspace between machines (`gateway`, `worker`, `alerts`); unused by `run`."""

    max_speed_ms: Number = Field(gt=0.0, description="fastest traffic expected, m/s: sets each cell's halo")
    resolution: Whole = Field(ge=0, le=15, description="H3 resolution of the airspace cells")
    lease_s: Number = Field(ge=1.0, description="a worker's cell lease lapses this long after its last renewal, s")
    rebuild_s: Number = Field(gt=0.0, description="input a worker replays to rebuild a cell's tracks it takes over, s")
    stream_age_s: Number = Field(gt=0.0, description="how long the input stream keeps a message, s")


class Web(Settings):
    port: Port | None = Field(description="TCP port of the live traffic page; null: none")
    bind: Text = Field(description="address the live page listens on")


class Link(Settings):
    """What one input link (by its connection string) may carry, and how it is signed."""

    sources: frozenset[Source] = Field(default=frozenset(SOURCES), min_length=1,
                                       description="the kinds of report the link may bring")
    signing_key: bytes | None = Field(default=None, repr=False,
                                      description="MAVLink 2 signing key file (the secret is read from it)")
    require_signed: Flag = Field(default=False, description="take only packets signed with the link's key")
    # signing.MAX_FUTURE_S
    max_future_s: Number = Field(default=60.0, ge=0.0,
                                 description="how far ahead of this clock a signed packet's timestamp may be, s")

    @field_validator("signing_key", mode="before")
    @classmethod
    def _read_key_file(cls, value: Any) -> Any:
        return read_key(value) if isinstance(value, str) else value

    @model_validator(mode="after")
    def _signed_needs_key(self) -> Self:
        if self.require_signed and self.signing_key is None:
            raise _Rule(("require_signed",), "needs signing_key on the same link")
        return self


class Prediction(Settings):
    repredict_every: Whole = Field(ge=1, le=4, description="cycles one learned prediction of an aircraft may "
                                                           "serve, shifted by the seconds elapsed, before it is "
                                                           "predicted afresh; 1: every aircraft every cycle")
    stray_sigmas: Number = Field(gt=0.0, description="an aircraft served a reused prediction is predicted afresh "
                                                     "when it is farther from its samples' mean than this many "
                                                     "Kalman measurement noise sigmas (tracking), horizontally or "
                                                     "vertically")
    threads: Whole = Field(ge=0, description="threads a learned model's prediction of one cycle is split across, "
                                             "each on its own aircraft; 0: every core the process may use")


class Config(Settings):
    reference: Reference = Field(description="the site: a runway threshold and its true heading")
    connect: tuple[Text, ...] = Field(min_length=1, description="MAVLink input: one connection string or a list")
    alerts: Text = Field(description='JSON-lines file the alerts are appended to, or "-" for stdout')
    predictor: PredictorName = Field(description="trajectory predictor")
    checkpoint: Text | None = Field(description="checkpoint file for gmr/gmrnet; null: the shipped model")
    samples: Whole = Field(ge=1, description="samples per aircraft drawn from a stochastic predictor")
    seed: Whole = Field(ge=0, description="seed of the predictor's sampling")
    cycle_s: Number = Field(gt=0.0, le=60.0, description="seconds of message time between prediction cycles")
    lookahead_s: Number = Field(gt=0.0, le=120.0, description="how far ahead conflicts are searched, s")
    separation: Separation = Field(description="loss of separation for every pair with a manned aircraft")
    separation_uas: Separation = Field(description="loss of separation when neither aircraft is manned")
    alert_levels: tuple[AlertLevel, ...] = Field(min_length=1, description="alert levels for pairs judged on "
                                                                          "separation, least severe first")
    alert_levels_uas: tuple[AlertLevel, ...] = Field(min_length=1, description="the same levels for pairs "
                                                                              "judged on separation_uas")
    hysteresis: Hysteresis = Field(description="when an alert is raised and cleared")
    ground: Ground = Field(description="who is on the ground")
    identity: Identity = Field(description="one aircraft heard on two sources")
    tracking: Tracking = Field(description="track keeping and the Kalman filter")
    wind: Wind = Field(description="fixed wind used when the link carries no WIND message")
    log_level: Literal[LOG_LEVELS] = Field(description="logging level")  # type: ignore[valid-type]
    collision_output: CollisionOutput = Field(description="alerts as MAVLink COLLISION messages")
    metrics: Metrics = Field(description="Prometheus text metrics over HTTP")
    web: Web = Field(description="the live traffic page")
    links: dict[Text, Link] = Field(description="by connection string: what a link may carry, how it is signed")
    rate_caps: RateCapsConfig = Field(description="messages a second a link and a sender may bring")
    prediction: Prediction = Field(description="reuse of an aircraft's last learned prediction between "
                                                "cycles, and the threads prediction runs on")
    cluster: Cluster = Field(description="more than one machine on NATS JetStream")

    @field_validator("connect", mode="before")
    @classmethod
    def _one_or_many(cls, value: Any) -> Any:
        return (value,) if isinstance(value, str) else value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_case(cls, value: Any) -> Any:
        return value.upper() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _one_set_of_levels(self) -> Self:
        names, names_uas = [lv.name for lv in self.alert_levels], [lv.name for lv in self.alert_levels_uas]
        if names_uas != names:
            # A level's index and name must mean the same for every pair (COLLISION threat levels, scoring).
            raise _Rule(("alert_levels_uas",), f"must name the same levels in the same order as 'alert_levels' "
                                            f"({', '.join(names)}), got {', '.join(names_uas)}")
        return self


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
            _merge(merged, user)
    for item in overrides:
        _set_dotted(merged, *parse_assignment(item))
    for key, value in (strings or {}).items():
        _set_dotted(merged, key, value)
    return from_mapping(merged)


def from_mapping(mapping: dict[str, Any]) -> Config:
    """The validated configuration of a whole mapping (every key given), or ConfigError."""
    try:
        return Config.model_validate(mapping)
    except ValidationError as exc:
        raise ConfigError(_first_error(exc)) from None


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


def _merge(base: dict, update: dict) -> None:
    """Lay `update` over `base` key by key; the schema refuses what does not belong."""
    for key, value in update.items():
        if isinstance(base.get(key), dict) and base[key] and isinstance(value, dict):
            _merge(base[key], value)
        else:  # a value, or a free-form mapping whose default is empty (e.g. `links`), replaced whole
            base[key] = copy.deepcopy(value)


def _set_dotted(base: dict, dotted: str, value: Any) -> None:
    *sections, leaf = dotted.split(".")
    node = base
    for depth, part in enumerate(sections):
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"config key {'.'.join(sections[:depth + 1])!r} has no keys: cannot set {dotted!r}")
    if isinstance(node.get(leaf), dict):
        raise ConfigError(f"config key {dotted!r} is a section; set one of its keys")
    node[leaf] = value


# Pydantic's bound errors, as the comparison they ask for.
_BOUNDS = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="), "less_than": ("lt", "<"),
           "less_than_equal": ("le", "<=")}


def _first_error(exc: ValidationError) -> str:
    """One line naming the dotted key of the first failure and what it must be."""
    error = exc.errors()[0]
    loc, kind, ctx = error["loc"], error["type"], error.get("ctx", {})
    rule = ctx.get("error")
    if isinstance(rule, _Rule):
        loc = (*loc, *rule.key)
    key = _dotted(loc)
    got = error.get("input")
    if kind == "extra_forbidden":
        return f"unknown config key {key!r}"
    if kind == "missing":
        return f"config key {key!r} is required"
    if kind in _BOUNDS:
        name, symbol = _BOUNDS[kind]
        return f"config key {key!r} must be {symbol} {ctx[name]:g}, got {got!r}"
    if kind == "value_error":
        text = str(rule)
        return f"config key {key!r} {text}" if text.startswith(("must ", "needs ")) else f"config key {key!r}: {text}"
    message = error["msg"]
    if message.startswith("Input should be "):
        return f"config key {key!r} must be {message.removeprefix('Input should be ')}, got {got!r}"
    return f"config key {key!r}: {message[:1].lower()}{message[1:]}, got {got!r}"


def _dotted(loc: tuple) -> str:
    """('links', 'udpin:host:1', 'sources', 0) → "links['udpin:host:1'].sources[0]"."""
    key = ""
    for part in loc:
        if part == "[key]":  # the failure is in a mapping's key, named by the part before
            continue
        if isinstance(part, int):
            key += f"[{part}]"
        elif part.isidentifier():
            key += f".{part}" if key else part
        else:
            key += f"[{part!r}]"
    return key
