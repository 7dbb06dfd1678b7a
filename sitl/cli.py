"""``companion sitl``: arguments -> one frozen config -> run the simulator.

    companion sitl --scenario NAME|FILE [--listen tcp:127.0.0.1:5760 | --connect udpout:H:P]
                   [--speedup N] [--seed S] [--tlog out.tlog --duration S] [--rate-hz HZ]
                   [--signing-key PASSPHRASE]   (or COMPANION_SIGNING_KEY)
                   [--drop P] [--duplicate P] [--reorder P [--reorder-max N]]
                   [--delay-ms MS] [--jitter-ms MS] [--faults-incoming]
                   [--disconnect-every-s S | --disconnect-at-s S,S,...] [--disconnect-for-s S]

With ``--tlog`` and no endpoint the tlog is generated offline as fast as possible; otherwise the
simulator is served live (``--listen tcp:127.0.0.1:5760`` by default) and ``--tlog`` records
what it sends. ``--signing-key`` (live only) makes the vehicle sign what it sends and ignore
what is not signed with that key, as ArduPilot does once signing is set up. The link-fault
options (live only, :mod:`sitl.faults`) override the scenario's ``[faults]`` table. Errors
become one line on stderr: exit 2 for bad input, 1 for a failed run.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.signing import add_signing_argument, signing_key_from
from sitl.autopilot import Simulator
from sitl.scenario import (
    FaultConfig,
    Scenario,
    ScenarioError,
    faults_from_dict,
    load_scenario,
    scenario_names,
)
from sitl.server import (
    Endpoint,
    EndpointError,
    SimServer,
    generate_tlog,
    parse_endpoint,
    truth_path,
)

log = logging.getLogger(__name__)
PROG = "companion sitl"
DEFAULT_LISTEN = "tcp:127.0.0.1:5760"
FAULT_KEYS = frozenset(f.name for f in dataclasses.fields(FaultConfig))


@dataclass(frozen=True)
class SitlConfig:
    scenario: Scenario
    endpoint: Endpoint | None  # None: offline tlog generation
    speedup: float
    seed: int
    tlog: Path | None
    duration_s: float | None
    rate_hz: float | None
    signing_key: bytes | None = field(default=None, repr=False)  # SHA-256 of the passphrase


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Built-in ArduPilot-boat simulator.")
    p.add_argument("--scenario", required=True,
                   help=f"name in configs/ ({', '.join(scenario_names())}) or a TOML file")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--listen", help=f"serve on TCP (default {DEFAULT_LISTEN})")
    where.add_argument("--connect", help="send to a UDP address, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated s per wall s (live)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tlog", type=Path, help="write a tlog (offline unless an endpoint is given)")
    p.add_argument("--duration", type=float, help="simulated seconds (tlog default: scenario's)")
    p.add_argument("--rate-hz", type=float,
                   help="mag and ATTITUDE rate (tlog; live: initial RAW_SENSORS/EXTRA1 rate)")
    add_signing_argument(p, "sign what the vehicle sends and ignore unsigned commands (live)")
    f = p.add_argument_group("link faults (live; override the scenario's [faults])")
    f.add_argument("--drop", type=float, metavar="P", help="probability a packet is lost")
    f.add_argument("--duplicate", type=float, metavar="P", help="... is delivered twice")
    f.add_argument("--reorder", type=float, metavar="P", help="... is held back")
    f.add_argument("--reorder-max", type=int, metavar="N", help="held back by up to N packets")
    f.add_argument("--delay-ms", type=float, metavar="MS", help="fixed delay of every packet")
    f.add_argument("--jitter-ms", type=float, metavar="MS", help="plus uniform 0..MS")
    f.add_argument("--faults-incoming", dest="incoming", action="store_const", const=True,
                   help="the same faults on what the vehicle hears")
    f.add_argument("--disconnect-every-s", type=float, metavar="S",
                   help="the link goes down every S wall seconds")
    f.add_argument("--disconnect-at-s", type=_seconds_list, metavar="S,S,...",
                   help="... at these wall seconds after the start")
    f.add_argument("--disconnect-for-s", type=float, metavar="S", help="... for S (default 1)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _seconds_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds separated by commas, got {text!r}") \
            from None


def parse_config(argv: list[str]) -> SitlConfig:
    args = build_parser().parse_args(argv)
    for name, value in (("--speedup", args.speedup), ("--duration", args.duration),
                        ("--rate-hz", args.rate_hz)):
        if value is not None and not value > 0:
            raise EndpointError(f"{name} must be positive, got {value}")
    scenario = load_scenario(args.scenario)
    if args.tlog is not None and args.listen is None and args.connect is None:
        endpoint = None
    else:
        endpoint = parse_endpoint(args.connect, ("udpout",)) if args.connect else \
            parse_endpoint(args.listen or DEFAULT_LISTEN, ("tcp",))
    if endpoint is None and args.signing_key is not None:
        raise EndpointError("--signing-key needs a live endpoint (--listen or --connect)")
    key = signing_key_from(args.signing_key) if endpoint is not None else None
    faults = {k: v for k, v in vars(args).items() if k in FAULT_KEYS and v is not None}
    if faults:
        if endpoint is None:
            raise EndpointError("link faults need a live endpoint (--listen or --connect)")
        table = {k: list(v) if isinstance(v, tuple) else v
                 for k, v in dataclasses.asdict(scenario.faults).items()}
        try:
            scenario = dataclasses.replace(
                scenario, faults=faults_from_dict({**table, **faults}, "command line"))
        except ScenarioError as exc:  # name the option, not the table key
            key = exc.key.removeprefix("faults.").split("[")[0]
            flag = "--faults-incoming" if key == "incoming" else "--" + key.replace("_", "-")
            raise EndpointError(f"{flag}: {exc.problem}") from None
    return SitlConfig(scenario, endpoint, args.speedup, args.seed, args.tlog, args.duration,
                      args.rate_hz, key)


def run(config: SitlConfig) -> int:
    if config.endpoint is None:
        assert config.tlog is not None
        duration = config.duration_s or config.scenario.duration_s
        wall0 = time.perf_counter()
        truth = generate_tlog(config.scenario, config.tlog, duration, config.seed,
                              config.rate_hz)
        wall = time.perf_counter() - wall0
        print(f"wrote {config.tlog} ({truth['packets']} packets, {duration:.0f} s of "
              f"{config.scenario.name} in {wall:.1f} s) and {truth_path(config.tlog)}")
        return 0
    return asyncio.run(_serve(config))


async def _serve(config: SitlConfig) -> int:
    rates = None
    if config.rate_hz is not None:
        rates = {mavlink2.MAV_DATA_STREAM_RAW_SENSORS: config.rate_hz,
                 mavlink2.MAV_DATA_STREAM_EXTRA1: config.rate_hz}
    sim = Simulator(config.scenario, seed=config.seed, stream_rates_hz=rates,
                    signing_key=config.signing_key)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    signals = 0

    def on_signal() -> None:  # first: graceful stop; second: force
        nonlocal signals
        signals += 1
        if signals == 1:
            log.info("stopping (again to force)")
            stop.set()
        elif task is not None:
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal)
    assert config.endpoint is not None
    async with SimServer(sim, endpoint=config.endpoint, speedup=config.speedup,
                         tlog=config.tlog) as server:
        log.info("scenario %s, speedup %g, port %d%s", config.scenario.name, config.speedup,
                 server.port, ", signing" if sim.signing else "")
        await server.run(duration_s=config.duration_s, stop=stop)
    return 0


def main(argv: list[str]) -> int:
    """Entry point of ``companion sitl``; returns the exit code."""
    try:
        config = parse_config(argv)
    except SystemExit as exc:  # argparse has printed its message
        return int(exc.code or 0)
    except (ScenarioError, EndpointError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.DEBUG if "-v" in argv or "--verbose" in argv
                        else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        return run(config)
    except asyncio.CancelledError:
        return 130
    except OSError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
