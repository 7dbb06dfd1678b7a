"""Command line: arguments -> one frozen config -> run. Only this module prints errors and sets
up logging; only ``main`` returns exit codes (0 ok, 2 unusable input, 3 insufficient motion)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

from companion import __version__
from companion.ardupilot import ParamError
from companion.estimation.fit import FitError
from companion.estimation.uncertainty import (HEADING_LAG_SIGMA_S, REFERENCE_CORRELATION_S,
                                              VERTICAL_BIAS_DEG, VERTICAL_DRIFT_DEG,
                                              VERTICAL_ERROR_DEG)
from companion.geomag import GeomagError
from companion.insufficient import Insufficient
from companion.pipeline import Settings
from companion.sources import LogError

EXIT_OK, EXIT_USAGE, EXIT_INPUT, EXIT_INSUFFICIENT = 0, 2, 2, 3
log = logging.getLogger(__name__)


class UsageError(ValueError):
    """A command-line value that cannot be used."""


@dataclass(frozen=True)
class ReplayConfig:
    log_path: Path
    out_dir: Path
    settings: Settings
    quiet: bool = False
    gyrocompass: Path | None = None


def _position(text: str) -> tuple[float, float]:
    try:
        lat, lon = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 360):
        raise argparse.ArgumentTypeError(f"position {text!r} is off the globe")
    return lat, lon


def _date(text: str) -> float:
    import datetime as dt

    from companion.geomag import decimal_year

    try:
        d = dt.datetime.strptime(text, "%Y-%m-%d").replace(tzinfo=dt.timezone.utc)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from None
    return decimal_year(d.timestamp())


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number ≥ 0, got {text!r}")
    return v


def add_settings_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("calibration")
    g.add_argument("--compass", type=int, choices=(1, 2, 3), help="calibrate only this compass")
    g.add_argument("--max-predicted-error-deg", type=_positive, default=1.0,
                   help="refuse (exit 3) above this predicted heading error (default 1)")
    g.add_argument("--vertical-error-deg", type=_positive, default=VERTICAL_ERROR_DEG,
                   help="roll/pitch error σB of the attitude reference, its random part "
                        f"(default {VERTICAL_ERROR_DEG}: a real EKF in waves)")
    g.add_argument("--reference-correlation-s", type=_non_negative,
                   default=REFERENCE_CORRELATION_S,
                   help="correlation time of that error, 0 for white "
                        f"(default {REFERENCE_CORRELATION_S})")
    g.add_argument("--vertical-bias-deg", type=_non_negative, default=VERTICAL_BIAS_DEG,
                   help="σ of the reference's constant roll/pitch bias: harmless to the "
                        "compass, but one heading cannot tell it from an inclination anomaly "
                        f"(default {VERTICAL_BIAS_DEG})")
    g.add_argument("--vertical-drift-deg", type=_non_negative, default=VERTICAL_DRIFT_DEG,
                   help="σ of how much that bias moves between legs and turns "
                        f"(default {VERTICAL_DRIFT_DEG})")
    g.add_argument("--max-dropped-rotation-deg", type=_positive, default=0.05,
                   help="drop the soft-iron rotation when it lowers the vehicle's predicted "
                        "heading error less than this, else write a custom orientation "
                        "(default 0.05)")
    g.add_argument("--force-external", action="store_true",
                   help="an internal compass whose soft-iron rotation matters is made external "
                        "(COMPASS_EXTERNn = 2) so that a custom COMPASS_ORIENTn holds it exactly "
                        "(a reboot; a later AHRS_ORIENTATION change no longer turns it)")
    g.add_argument("--set-primary", action="store_true",
                   help="when one compass is clearly best on the vehicle, write COMPASS_PRIMARY "
                        "(before ArduPilot 4.0) and COMPASS_USEn = 0 for a compass not ok")
    g.add_argument("--write-declination", action="store_true",
                   help="where the local declination is estimated, write it as COMPASS_DEC with "
                        "COMPASS_AUTODEC = 0 (then fixed for the whole voyage)")
    g.add_argument("--reference", choices=("auto", "attitude", "gps-yaw", "gyrocompass", "none"),
                   default="auto",
                   help="heading reference: auto picks a trusted EKF yaw, else dual-antenna GPS "
                        "yaw, else a gyrocompass, else the yaw-free solve (default auto)")
    g.add_argument("--lag-s", type=float, metavar="S",
                   help="magnetometer lag behind the attitude (default: estimated)")
    g.add_argument("--field-model", choices=("wmm", "wmmhr"), default="wmm",
                   help="chart of the Earth field: WMM2025, or its high-resolution WMMHR2025 "
                        "(slower per call, cached per position cell) (default wmm)")
    g.add_argument("--local-field", choices=("auto", "chart"), default="auto",
                   help="auto: estimate the local field's declination and inclination against "
                        "the chart with a trusted true-heading reference; chart: trust the chart "
                        "(default auto)")
    g.add_argument("--known-scale", action="store_true",
                   help="the magnetometer's overall gain with the ship's iron is as the current "
                        "calibration says: lets the field's intensity anomaly be estimated too")
    g.add_argument("--reference-error-deg", type=_positive, default=0.1,
                   help="σ of the true-heading reference per sample (white; its slow wander "
                        "is the reference kind's), for the fit's and the measured declination's "
                        "error (default 0.1)")
    g.add_argument("--reference-lag-s", type=_non_negative,
                   default=HEADING_LAG_SIGMA_S,
                   help="σ of the heading reference's timing error (its latency is assumed, not "
                        "measured: ArduPilot dates a GPS yaw by the driver's stated lag); on a "
                        "turn the heading is off by the rate of turn times it "
                        "(default %(default)s)")
    g.add_argument("--reference-wander-deg", type=_non_negative,
                   help="σ of the heading reference's slow wander (default: by its kind, a "
                        "fraction of --reference-error-deg)")
    g.add_argument("--reference-wander-s", type=_non_negative,
                   help="its correlation time (default: by the reference's kind)")
    g.add_argument("--position", type=_position, metavar="LAT,LON",
                   help="position for the field model, instead of the log's GPS (needed when "
                        "the log has no GPS fix, home or EKF origin)")
    g.add_argument("--date", type=_date, metavar="YYYY-MM-DD",
                   help="date for the field model, instead of the log's clock (needed when the "
                        "log has none, or it is wrong)")


def settings_from(args: argparse.Namespace) -> Settings:
    return Settings(compass=args.compass, max_predicted_error_deg=args.max_predicted_error_deg,
                    vertical_error_deg=args.vertical_error_deg,
                    reference_correlation_s=args.reference_correlation_s,
                    vertical_bias_deg=args.vertical_bias_deg,
                    vertical_drift_deg=args.vertical_drift_deg,
                    max_dropped_rotation_deg=args.max_dropped_rotation_deg,
                    field_model=args.field_model, position=args.position,
                    decimal_year=args.date, reference=args.reference, lag_s=args.lag_s,
                    local_field=args.local_field, known_scale=args.known_scale,
                    reference_heading_error_deg=args.reference_error_deg,
                    reference_heading_lag_s=args.reference_lag_s,
                    reference_wander_deg=args.reference_wander_deg,
                    reference_wander_s=args.reference_wander_s,
                    force_external=args.force_external, set_primary=args.set_primary,
                    write_declination=args.write_declination)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__.split("\n")[0])
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("replay", help="calibrate from a recorded log (.tlog or DataFlash .bin)")
    r.add_argument("log", type=Path, help="the log file")
    r.add_argument("--out", type=Path, help="output folder (default ./calibration-<log name>/)")
    r.add_argument("-q", "--quiet", action="store_true", help="no summary on stdout")
    r.add_argument("--gyrocompass", type=Path, metavar="NMEA_FILE",
                   help="true heading (HDT/THS) recorded beside the log, as a reference")
    add_settings_arguments(r)
    run = sub.add_parser("run", help="live beside an autopilot: collect, solve, publish, push")
    run.add_argument("--connect", required=True, metavar="URL",
                     help="tcp:HOST:PORT, udpin:0.0.0.0:14550, udpout:HOST:PORT, /dev/ttyUSB0,57600")
    run.add_argument("--source-system", type=int, default=1)
    run.add_argument("--source-component", type=int, default=191)
    from companion.link.signing import add_signing_argument

    add_signing_argument(run)
    run.add_argument("--rate-hz", type=_positive, default=20.0,
                     help="magnetometer and attitude stream rate to request (default 20)")
    run.add_argument("--solve-period-s", type=_positive, default=5.0)
    run.add_argument("--push", action="store_true",
                     help="push the parameters once READY and below --push-limit-deg")
    run.add_argument("--push-limit-deg", type=_positive, default=0.5,
                     help="push only below this predicted heading error on the vehicle "
                          "(default 0.5)")
    run.add_argument("--push-min-span-deg", type=_positive, default=270.0,
                     help="and only once the headings seen span this much (default 270)")
    run.add_argument("--reboot", action="store_true",
                     help="reboot the vehicle after a push that writes a custom orientation")
    run.add_argument("--nmea", metavar="udp:HOST:PORT", help="send HDG/HDM/HDT/THS there")
    run.add_argument("--nmea-rate-hz", type=_positive, default=10.0)
    run.add_argument("--gyrocompass", metavar="udp:HOST:PORT|/dev/ttyX,BAUD",
                     help="a gyrocompass's HDT/THS as the heading reference")
    run.add_argument("--mqtt", metavar="mqtt://HOST:PORT/PREFIX")
    run.add_argument("--mqtt-username")
    run.add_argument("--mqtt-password", help="or set COMPANION_MQTT_PASSWORD")
    run.add_argument("--state-dir", type=Path, help="keep samples and calibration here")
    run.add_argument("--backup-dir", type=Path,
                     help="push backups and reports (default: STATE_DIR/backups, else ./backups)")
    run.add_argument("--duration", type=_positive, help="stop after this many seconds")
    run.add_argument("--http", metavar="[HOST:]PORT",
                     help="serve the live page there (just a port: on 127.0.0.1 only)")
    run.add_argument("--http-token", help="token for a push from the page (or set "
                     "COMPANION_HTTP_TOKEN; default: a new one, printed on start)")
    run.add_argument("--config", type=Path, metavar="companion.toml",
                     help="options from a TOML file; the command line overrides them")
    add_settings_arguments(run)
    p.run_parser = run  # type: ignore[attr-defined] - for --config (companion.config)
    rp = sub.add_parser("report", help="one self-contained HTML page of a replay's folder")
    rp.add_argument("dir", type=Path, help="the folder companion replay wrote")
    from companion.push import add_armed_modes_argument, add_push_parser

    add_armed_modes_argument(run, "--push-armed-modes")
    add_push_parser(sub)
    d = sub.add_parser("demo", help="the built-in simulator end to end (the README's main job)")
    d.add_argument("--scenario", default="moderate_turn")
    d.add_argument("--speedup", type=_positive, default=25.0)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--timeout", type=_positive, default=90.0, help="wall seconds at most")
    d.add_argument("--out", type=Path, default=Path("demo-output"))
    sub.add_parser("sitl", help="the built-in ship simulator (companion sitl --help)",
                   add_help=False)
    return p


@contextlib.contextmanager
def _progress(show: bool):
    """A spinner with the current step on a terminal; nothing otherwise."""
    if not (show and sys.stdout.isatty()):
        yield lambda text: None
        return
    from rich.console import Console

    with Console().status("starting") as status:
        yield lambda text: status.update(text)


def gyro_track_on_boot_clock(track, data):
    """A gyrocompass track (UNIX time) on a log's boot clock, through the log's UNIX offset."""
    import math

    import numpy as np

    from companion.samples import YawTrack

    if not math.isfinite(data.unix_offset_s):
        raise LogError(f"{data.path}: no clock in the log to place the gyrocompass headings on")
    ok = track.valid
    t = track.unix_s[ok] - data.unix_offset_s
    boot = np.full(len(t), int(data.attitude.boot.max()) if len(data.attitude.boot) else 0)
    return YawTrack(t, boot.astype(np.int64), np.radians(track.heading_true_deg[ok]),
                    "gyrocompass")


def run_replay(cfg: ReplayConfig) -> int:
    from companion.outputs import report
    from companion.outputs.views import series_of
    from companion.outputs.web import write_report_page
    from companion.pipeline import calibrate
    from companion.sources.read import read_log

    # the plot's child first: it imports matplotlib while this reads, before the spinner's thread
    with report.PlotChild() as plot, _progress(not cfg.quiet) as step:
        step(f"reading {cfg.log_path}")
        data = read_log(cfg.log_path)
        gyro = None
        if cfg.gyrocompass is not None:
            from companion.sources.gyrocompass import read_nmea_file

            gyro = gyro_track_on_boot_clock(read_nmea_file(cfg.gyrocompass), data)
        step(f"calibrating {sum(len(m.t_s) for m in data.mags)} magnetometer samples")
        cal = calibrate(data, cfg.settings, gyrocompass=gyro)
        step("writing reports")
        paths = report.write_reports(cal, cfg.out_dir, str(cfg.log_path), plot=plot)
        paths["html"] = write_report_page(cfg.out_dir, series_of(cal))
    if not cfg.quiet:
        print(report.summary(cal, paths))
    return EXIT_OK if cal.status == "ok" else EXIT_INSUFFICIENT


def run_config_from(args: argparse.Namespace):
    import os

    from companion.link.endpoint import parse_endpoint
    from companion.link.signing import signing_key_from
    from companion.service import RunConfig

    parse_endpoint(args.connect)  # a bad URL is a usage error now, not a retry loop later
    if args.http:
        from companion.outputs.web import parse_bind

        parse_bind(args.http)
    signing_key = signing_key_from(args.signing_key)  # --signing-key or COMPANION_SIGNING_KEY
    return RunConfig(
        endpoint=args.connect, settings=settings_from(args), source_system=args.source_system,
        source_component=args.source_component, rate_hz=args.rate_hz,
        solve_period_s=args.solve_period_s, push=args.push, push_limit_deg=args.push_limit_deg,
        push_min_span_deg=args.push_min_span_deg,
        reboot=args.reboot, nmea=args.nmea, nmea_rate_hz=args.nmea_rate_hz,
        gyrocompass=args.gyrocompass, mqtt=args.mqtt,
        mqtt_username=args.mqtt_username,
        mqtt_password=args.mqtt_password or os.environ.get("COMPANION_MQTT_PASSWORD"),
        state_dir=args.state_dir, backup_dir=args.backup_dir, max_run_s=args.duration,
        push_armed_modes=args.push_armed_modes,
        panel=sys.stdout.isatty(), signing_key=signing_key, http=args.http,
        http_token=args.http_token or os.environ.get("COMPANION_HTTP_TOKEN"))


def run_live(cfg) -> int:
    """Run the live service; SIGINT/SIGTERM stop it gracefully, a second one forces exit."""
    import asyncio
    import os
    import signal

    from companion import service

    async def main_task() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        def on_signal() -> None:
            if stop.is_set():
                os._exit(130)
            print("companion: stopping (again to force)", file=sys.stderr)
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        result = await service.run(cfg, stop)
        print(f"companion: stopped in state {result.state.value}")
        return EXIT_OK

    return asyncio.run(main_task())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "sitl":
        from sitl.cli import main as sitl_main

        return sitl_main(argv[1:])
    parser = build_parser()
    if argv and argv[0] == "run":
        from companion.config import ConfigError, expand

        try:
            argv = ["run", *expand(argv[1:], parser.run_parser)]  # type: ignore[attr-defined]
        except ConfigError as exc:
            print(f"companion: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "replay":
            out = args.out or Path(f"calibration-{args.log.stem}")
            return run_replay(ReplayConfig(args.log, out, settings_from(args), args.quiet,
                                           args.gyrocompass))
        if args.command == "run":
            return run_live(run_config_from(args))
        if args.command == "report":
            from companion.outputs.web import write_report_page

            print(f"Wrote {write_report_page(args.dir)}")
            return EXIT_OK
        if args.command == "push":
            from companion.push import run_push

            return run_push(args)
        if args.command == "demo":
            from companion.demo import DemoConfig, run_demo

            return run_demo(DemoConfig(args.scenario, args.speedup, args.seed, args.timeout,
                                       args.out))
    except Insufficient as exc:  # a usable log that lacks motion or a position: exit 3
        print(f"companion: not calibrated: {exc}", file=sys.stderr)
        return EXIT_INSUFFICIENT
    except (LogError, ParamError, FitError, GeomagError, UsageError, ValueError) as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except (TimeoutError, ConnectionError) as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:
        print(f"companion: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "),
              file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        return 130
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
