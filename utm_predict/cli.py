"""Command line: argument parsing only; the work is done by the modules it calls."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import textwrap
from collections.abc import Callable

from utm_predict import config as config_module
from utm_predict.predict import registry

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """An argument parser whose epilog may be written only when its help is shown (`epilog_from`):
    help that needs a learnt model's modules (and torch) costs nothing to the other commands."""

    def __init__(self, *args, epilog_from: Callable[[], str] | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._epilog_from = epilog_from

    def format_help(self) -> str:
        if self._epilog_from is not None:
            self.epilog = self._epilog_from()
        return super().format_help()


def _fit_options() -> str:
    """Each trainable predictor's --option keys and defaults, read from its fit settings dataclass."""
    lines = ["--option KEY=VALUE keys, with their defaults:"]
    for name in registry.trainable_names():
        defaults = registry.settings_of(name)()
        keys = ", ".join(f"{f.name}={getattr(defaults, f.name)}" for f in dataclasses.fields(defaults))
        lines.append(textwrap.fill(f"{name}: {keys}", width=78, initial_indent="  ", subsequent_indent="    "))
    return "\n".join(lines)


def _init_from(value: str) -> str:
    """--init-from: a checkpoint path, or the predictor name gmrnet for the shipped GMR-net model."""
    return str(registry.shipped_checkpoint(registry.NETWORK_FILE)) if value == "gmrnet" else value


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML file laid over the packaged defaults")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one dotted config key, e.g. --set separation.horizontal_m=300 (repeatable)")
    p.add_argument("--alerts", metavar="PATH", help="alerts JSON-lines file, or - for stdout (config: alerts)")


def _cluster_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--nats", metavar="URL", help="NATS server (default nats://127.0.0.1:4222)")
    p.add_argument("--config", metavar="FILE", help="YAML file laid over the packaged defaults: the same for the "
                                                    "gateways, workers and alert consumer of one cluster")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one dotted config key (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="utm-predict", description=
                                     "Predict aircraft trajectories from MAVLink and alert before loss of separation.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="monitor a live MAVLink link")
    p.add_argument("--connect", action="append", metavar="URL",
                   help="pymavlink connection string; repeat it to read several links at once (config: connect)")
    _config_args(p)
    p.add_argument("--metrics-port", type=int, metavar="PORT",
                   help="serve Prometheus metrics at http://127.0.0.1:PORT/metrics "
                        "(config: metrics.port, metrics.bind)")
    p.add_argument("--web-port", type=int, metavar="PORT",
                   help="serve the live traffic page at http://127.0.0.1:PORT/ (config: web.port, web.bind)")
    p.add_argument("--record", metavar="DIR",
                   help="also write every message received to hourly .tlog files in DIR (for replay and train --tlogs)")

    p = sub.add_parser("replay", help="run the daemon over a recorded .tlog on its message time")
    p.add_argument("tlog", metavar="FILE.tlog")
    _config_args(p)
    p.add_argument("--realtime", action="store_true", help="pace the replay at the recorded rate")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: pace multiplier (default 1)")
    p.add_argument("--web-port", type=int, metavar="PORT",
                   help="serve the live traffic page at http://127.0.0.1:PORT/ (config: web.port, web.bind)")

    p = sub.add_parser("gateway", help="publish MAVLink links (or a .tlog) to NATS JetStream by airspace cell, "
                                       "for workers on other machines")
    links = p.add_mutually_exclusive_group()
    links.add_argument("--connect", action="append", metavar="URL",
                       help="pymavlink connection string, as for run; repeat it for several links (config: connect)")
    links.add_argument("--tlog", metavar="FILE", help="publish this recording on its message times instead, then "
                                                      "an end marker to every cell it reached")
    p.add_argument("--speed", type=float, metavar="X",
                   help="with --tlog: X times the recorded pace (default: as fast as the server takes it)")
    _cluster_args(p)

    p = sub.add_parser("alerts", help="write the cluster's alert events from NATS JetStream to one JSON-lines file")
    p.add_argument("--out", required=True, metavar="FILE.jsonl", help="appended to; a restart goes on where it stopped")
    p.add_argument("--durable", default="alerts-file", metavar="NAME",
                   help="the consumer's durable name: one per file (default alerts-file)")
    p.add_argument("--until-ended", action="store_true",
                   help="exit once every cell has sent its end-of-recording marker (after gateway --tlog)")
    _cluster_args(p)

    p = sub.add_parser("worker", help="take airspace cells by lease on NATS JetStream and alert for them "
                                      "(more than one machine)")
    _cluster_args(p)
    p.add_argument("--name", metavar="NAME", help="this worker's name in its leases (default: host-pid)")

    p = sub.add_parser("score-alerts", help="detection rate, lead time and false alerts of an alerts file "
                                            "against the positions recorded in a .tlog")
    p.add_argument("--alerts", required=True, metavar="FILE", help="alerts JSON-lines file written by run or replay")
    p.add_argument("--truth", required=True, metavar="TLOG", help="the recording the alerts were made from")
    p.add_argument("--config", metavar="FILE", help="YAML file laid over the packaged defaults (separation, ground, "
                                                    "lookahead, reference)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one dotted config key (repeatable)")
    p.add_argument("--json", metavar="FILE", help="write every figure as JSON")
    p.add_argument("--level", metavar="NAME", help="score the alerts at this alert level or a more severe one "
                                                   "(default: whole alerts, raised to cleared)")

    p = sub.add_parser("feed", help="stream a .tlog to a MAVLink link at its recorded pace")
    p.add_argument("tlog", metavar="FILE.tlog")
    p.add_argument("--to", required=True, metavar="URL", help="e.g. udpout:127.0.0.1:14550")
    p.add_argument("--speed", type=float, default=1.0, help="pace multiplier (default 1: as recorded)")

    p = sub.add_parser("convert-trajair", help="turn TrajAir scenes into an ADSB_VEHICLE .tlog")
    p.add_argument("--data", required=True, metavar="DIR", help="TrajAir folder with 7days1 … 7days4")
    p.add_argument("--subset", required=True)
    p.add_argument("--split", default="test", choices=("train", "test", "fit", "validation"),
                   help="test, train, or a part of train: fit or validation (default test)")
    p.add_argument("--groups", metavar="S,S,…", help="file groups (leading integer of the file names) to take; default all")
    p.add_argument("--frames", metavar="FIRST:LAST", help="frame range to take (inclusive)")
    p.add_argument("--start-time", type=float, default=1767225600.0,
                   help="Unix time of frame 0 of the first day (default 2026-01-01T00:00Z)")
    p.add_argument("--out", required=True, metavar="FILE.tlog")

    p = sub.add_parser("evaluate", help="ADE/FDE of predictors on TrajAir windows: best of N per window "
                                        "(1 Hz and 10 s grids) and per scene (TrajAirNet's protocol, 10 s grid)")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--subset", required=True)
    p.add_argument("--split", default="test", choices=("train", "test", "fit", "validation"),
                   help="test, train, or a part of train: fit or validation (default test)")
    p.add_argument("--predictor", action="append", required=True, choices=registry.names(),
                   help="predictor name (repeatable)")
    p.add_argument("--checkpoint", action="append", default=[],
                   help="checkpoint per --predictor, in order (default: the shipped one)")
    p.add_argument("--samples", type=int, default=5, help="best of N samples, or of N draws per scene (default 5)")
    p.add_argument("--stride", type=int, default=10, help="window stride in frames (default 10, the benchmark)")
    p.add_argument("--json", metavar="FILE", help="write every figure as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="plot error against prediction horizon")
    p.add_argument("--reliability-plot", metavar="FILE.png",
                   help="plot predicted against observed probability of losing separation")
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("train", help="fit a predictor on TrajAir train splits or on recorded traffic",
                       epilog_from=_fit_options, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictor", required=True, choices=registry.trainable_names())
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", metavar="DIR", help="TrajAir folder with 7days1 … 7days4 (KBTP)")
    source.add_argument("--tlogs", nargs="+", metavar="FILE_OR_DIR",
                        help="recorded traffic (run --record, or any tlog) at the site of --config's reference")
    p.add_argument("--config", metavar="FILE", help="with --tlogs: the site's config (reference, tracking, wind)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="with --tlogs: override one dotted config key (repeatable)")
    p.add_argument("--init-from", metavar="CHECKPOINT", type=_init_from,
                   help="gmrnet: start the networks from another GMR-net model (fine-tuning on little traffic); "
                        "gmrnet names the shipped one, from any folder (a file of that name: ./gmrnet)")
    p.add_argument("--subsets", default="7days1,7days2,7days3,7days4")
    p.add_argument("--split", default="train", choices=("train", "fit"),
                   help="train (all of it) or fit (train less its validation part, to choose settings on)")
    p.add_argument("--out", required=True, metavar="PATH")
    p.add_argument("--stride", type=int, default=None, help="training window stride (default: the predictor's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--option", dest="options", action="append", default=[], metavar="KEY=VALUE",
                   help="a fit setting of --predictor, e.g. --option components=30 (repeatable; "
                        "the keys are listed below, and an unknown one is refused before any data is read)")

    p = sub.add_parser("plot", help="draw one encounter of a recording: tracks, predicted samples, separation")
    p.add_argument("tlog", metavar="FILE.tlog")
    p.add_argument("--pair", required=True, metavar="A,B", help="the two aircraft ids, e.g. A18148,AC4208")
    p.add_argument("--at", type=float, metavar="TIME",
                   help="draw the samples predicted at this message time (default: the pair's first alert)")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument("--config", metavar="FILE", help="YAML file laid over the packaged defaults")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one dotted config key (repeatable)")

    p = sub.add_parser("model-info", help="where a model was trained, where it may be trusted, and on what")
    p.add_argument("--checkpoint", metavar="PATH", help="a checkpoint file (default: the shipped models)")
    return parser


def _configure(args: argparse.Namespace) -> config_module.Config:
    strings = {key: getattr(args, key) for key in ("alerts", "connect") if getattr(args, key, None)}
    for option, key in (("metrics_port", "metrics.port"), ("web_port", "web.port")):
        if getattr(args, option, None) is not None:
            strings[key] = getattr(args, option)
    cfg = config_module.load(args.config, args.overrides, strings)
    logging.getLogger().setLevel(cfg.log_level)
    return cfg


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    args = build_parser().parse_args(argv)
    try:
        return _dispatch(args)
    except config_module.ConfigError as exc:
        print(f"utm-predict: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (FileNotFoundError, ValueError) as exc:  # CheckpointError is a ValueError
        print(f"utm-predict: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _dispatch(args: argparse.Namespace) -> int:
    if args.command in ("run", "replay"):
        cfg = _configure(args)
        from utm_predict import daemon

        if args.command == "run":
            return daemon.run_live(cfg, record=args.record)
        return daemon.run_replay(cfg, args.tlog, realtime=args.realtime, speed=args.speed)
    if args.command == "gateway":
        if args.speed is not None and args.tlog is None:
            raise ValueError("--speed goes with --tlog")
        cfg = _configure(args)
        from utm_predict.cluster import gateway, wire

        return gateway.run(cfg, args.nats or wire.DEFAULT_URL, tlog=args.tlog, speed=args.speed)
    if args.command == "alerts":
        cfg = _configure(args)
        from utm_predict.cluster import alerts_out, wire

        return alerts_out.run(cfg.cluster, args.nats or wire.DEFAULT_URL, args.out, durable=args.durable,
                              until_ended=args.until_ended)
    if args.command == "worker":
        cfg = _configure(args)
        from utm_predict.cluster import wire, worker

        return worker.run(cfg, args.nats or wire.DEFAULT_URL, args.name)
    if args.command == "score-alerts":
        from utm_predict.offline import alert_quality

        result = alert_quality.score(config_module.load(args.config, args.overrides), args.alerts, args.truth,
                                     level=args.level)
        print(result.table())
        if args.json:
            alert_quality.write_json(result, args.json)
        return 0
    if args.command == "feed":
        from utm_predict.mavlink import source

        sent = source.feed(args.tlog, args.to, speed=args.speed)
        print(f"sent {sent} messages to {args.to}")
        return 0
    if args.command == "convert-trajair":
        from utm_predict.offline import trajair_tlog

        groups = [int(g) for g in args.groups.split(",")] if args.groups else None
        frames = tuple(int(f) for f in args.frames.split(":")) if args.frames else None
        summary = trajair_tlog.convert(args.data, args.subset, args.split, args.out, groups=groups,
                                       frames=frames, start_time=args.start_time)
        print(summary)
        return 0
    if args.command == "evaluate":
        from utm_predict.offline import evaluation

        evaluation.run(args.data, args.subset, args.split, args.predictor, args.checkpoint,
                       samples=args.samples, stride=args.stride, json_path=args.json,
                       plot_path=args.plot, seed=args.seed, reliability_path=args.reliability_plot)
        return 0
    if args.command == "train":
        from utm_predict.offline import training

        options = dict(config_module.parse_assignment(o) for o in args.options)
        if args.tlogs:
            cfg = config_module.load(args.config, args.overrides)
            training.train_on_tlogs(args.predictor, args.tlogs, cfg, args.out, stride=args.stride, seed=args.seed,
                                    options=options, init_from=args.init_from)
        else:
            if args.config or args.overrides:
                raise ValueError("--config and --set go with --tlogs: TrajAir's site is KBTP")
            training.train(args.predictor, args.data, args.subsets.split(","), args.out, split=args.split,
                           stride=args.stride, seed=args.seed, options=options, init_from=args.init_from)
        return 0
    if args.command == "plot":
        from utm_predict.offline import encounter_plot

        from utm_predict.core import AircraftId

        names = [a.strip() for a in args.pair.split(",")]
        if len(names) != 2 or not all(names):
            raise ValueError(f"--pair takes two aircraft ids, e.g. A18148,AC4208; got {args.pair!r}")
        pair = (AircraftId.from_text(names[0]), AircraftId.from_text(names[1]))
        cfg = config_module.load(args.config, args.overrides)
        print(encounter_plot.plot(cfg, args.tlog, pair, args.out, at=args.at))
        return 0
    if args.command == "model-info":
        from utm_predict.predict import checkpoint

        paths = [args.checkpoint] if args.checkpoint else [registry.shipped_checkpoint(f) for f in registry.SHIPPED]
        for i, path in enumerate(paths):
            print(("\n" if i else "") + f"{path}\n{checkpoint.load(path).describe()}")
        return 0
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
