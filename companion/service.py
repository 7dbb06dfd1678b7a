"""``companion run``: the live companion beside an autopilot (asyncio I/O around live.Collector).

link (MAVLink) -> Collector (align, reservoir, solve: the replay pipeline) -> outputs
(NAMED_VALUE_FLOAT and STATUSTEXT on the link, NMEA 0183, MQTT, reports in --state-dir), and
optionally a verified parameter push with rollback (companion.push).

NAMED_VALUE_FLOAT names (≤ 10 characters), per compass N (1..3), degrees, sent at ``nvf_hz``:
``HDG_MAGn`` compensated magnetic heading, ``HDG_TRUEn`` true heading (+ declination),
``HDG_ERRn`` predicted heading error (1σ; NaN until calibrated), ``HDG_TERRn`` that of the true
heading (with the declination's: the estimated local one, else the field model's own).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion import ardupilot, quality
from companion.ardupilot import ParamError
from companion.estimation.fit import FitError
from companion.link.framing import RowBlock
from companion.link.mavlink import MavlinkLink
from companion.link.params import ParamClient
from companion.link.statustext import send_statustext
from companion.live import WANTED, Collector, Heading, Progress, State
from companion.pipeline import Calibration, CompassResult, Settings
from companion.samples import CompassSamples, SampleReservoir
from companion.vehicle_params import push_selection
from companion.schedule import SolveSchedule

log = logging.getLogger(__name__)

NEEDED_PARAMS = (
    [f"{p}{s}" for n in (1, 2, 3) for k, p in ardupilot.names(n).items() if k in ("ofs", "dia", "odi")
     for s in "XYZ"]
    + [ardupilot.names(n)[k] for n in (1, 2, 3) for k in ("scale", "orient", "external", "dev_id")]
    + ["CUST_ROT_ENABLE", "COMPASS_OFFS_MAX", "COMPASS_MOTCT", "COMPASS_DEC", "EK3_SRC1_YAW", "AHRS_ORIENTATION",
       "AHRS_EKF_TYPE"])
# ArduPilot hides these while CUST_ROT_ENABLE is 0: asked for only when it is not (else the
# read would wait its whole timeout for names that do not answer)
CUSTOM_ROTATION_PARAMS = [f"CUST_ROT{k}_{a}" for k in (1, 2) for a in ("ROLL", "PITCH", "YAW")]
STREAMS = ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE")
MAV_SEVERITY_NOTICE, MAV_SEVERITY_WARNING = 5, 4
MQTT_PERIOD_S = 0.2  # the heading topic's period
# an output is due at 90 % of its period since the last: the link is read once a period
# (consume), and two reads are a period apart give or take the event loop's jitter
ON_TIME = 0.9


@dataclass(frozen=True)
class RunConfig:
    endpoint: str
    settings: Settings = Settings()
    source_system: int = 1
    source_component: int = 191
    rate_hz: float = 20.0  # magnetometer and attitude streams requested
    solve_period_s: float = 5.0  # at most one solve this often, and only on new information
    push: bool = False
    # push only when the predicted error on the vehicle is below this: a figure the honest
    # prediction reaches at sea (it counts the reference's errors: it levels off near
    # 0.16-0.2° in the built-in moderate sea; real SITL pushed at 0.28-0.46°), and do no harm
    # guards the rest
    push_limit_deg: float = 0.5
    push_min_span_deg: float = 270.0  # ... and the headings seen span this much (a swing)
    reboot: bool = False
    nmea: str | None = None
    nmea_rate_hz: float = 10.0
    gyrocompass: str | None = None  # udp:HOST:PORT or /dev/ttyX,BAUD of HDT/THS
    mqtt: str | None = None
    mqtt_username: str | None = None
    mqtt_password: str | None = field(default=None, repr=False)  # a secret: never printed
    state_dir: Path | None = None
    backup_dir: Path | None = None  # push backups and reports: default state_dir/backups
    push_armed_modes: frozenset[int] = frozenset()  # Rover modes a push may go in while armed
    nvf_hz: float = 5.0
    heartbeat_timeout_s: float = 30.0
    stop_after: tuple[State, ...] = ()  # stop once one of these states is reached (demo, tests)
    max_run_s: float | None = None
    panel: bool = False
    # MAVLink 2 signing key (SHA-256 of the passphrase): never shown, logged or written
    signing_key: bytes | None = field(default=None, repr=False)
    http: str | None = None  # HOST:PORT of the live page (companion.outputs.web)
    http_token: str | None = field(default=None, repr=False)  # for a push from the page


@dataclass
class RunResult:
    state: State
    calibration: Calibration | None
    push_status: str | None = None
    pushed_params: dict[str, float] = field(default_factory=dict)
    progress: Progress | None = None
    collector: Collector | None = None


# --- persistence -----------------------------------------------------------------------------

_ARRAYS = ("t_s", "boot", "published_mG", "raw_mG", "roll_rad", "pitch_rad", "yaw_rad",
           "lat_deg", "lon_deg", "field_ned_mG")


def save_state(state_dir: Path, collector: Collector) -> None:
    """Collected samples (sensor frame) and the last calibration, written atomically (one
    writer at a time: the flushes and the reports both save, from worker threads)."""
    with _SAVE_LOCK:
        _save_state(state_dir, collector)


_SAVE_LOCK = threading.Lock()


def _save_state(state_dir: Path, collector: Collector) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {}
    for index, res in list(collector.reservoirs.items()):  # (a flush may add one meanwhile)
        s = res.samples(np.eye(3))  # raw kept in the sensor frame
        if s is None:
            continue
        for name in _ARRAYS:
            arrays[f"c{index}_{name}"] = getattr(s, name)
        arrays[f"c{index}_message"] = np.array(s.message)
    arrays["lag_s"] = np.array(collector.lag_s)  # the lag they were aligned with
    tmp = state_dir / ".samples.tmp.npz"
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        import os

        os.fsync(fh.fileno())
    tmp.replace(state_dir / "samples.npz")
    dir_fd = os.open(state_dir, os.O_RDONLY)  # and the rename itself, against a power cut
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_state(state_dir: Path, collector: Collector) -> int:
    """Samples saved by :func:`save_state`; a corrupt file is set aside, never used."""
    path = state_dir / "samples.npz"
    if not path.exists():
        return 0
    try:
        with np.load(path) as z:
            n = 0
            for index in (1, 2, 3):
                if f"c{index}_t_s" not in z:
                    continue
                arrays = {name: z[f"c{index}_{name}"] for name in _ARRAYS}
                if len({len(a) for a in arrays.values()}) != 1 or not all(
                        np.all(np.isfinite(a)) for a in arrays.values()):
                    raise ValueError(f"compass {index}: arrays of unequal length or not finite")
                s = CompassSamples(index, str(z[f"c{index}_message"]), **arrays)
                res = SampleReservoir(collector.reservoirs.get(index, SampleReservoir()).capacity)
                res.add(s, np.eye(3))
                collector.reservoirs[index] = res
                collector.messages[index] = s.message
                n += len(s)
            if "lag_s" in z and np.isfinite(z["lag_s"]):  # the lag those samples were aligned
                collector.lag_s = float(z["lag_s"])  # with, not measured afresh for the next
                collector.lag_known = True
        return n
    except Exception as exc:  # noqa: BLE001 - any damage: set aside, say so, start afresh
        aside = path.with_name(f"samples.corrupt-{int(time.time())}.npz")
        path.replace(aside)
        log.warning("state file %s is damaged (%s): set aside as %s", path, exc, aside.name)
        collector.reservoirs.clear()
        return 0


# --- the service -----------------------------------------------------------------------------

class Service:
    def __init__(self, cfg: RunConfig, link: MavlinkLink) -> None:
        self.cfg = cfg
        self.link = link
        self.params = ParamClient(link)
        self.collector: Collector | None = None
        self.nmea: Any = None
        self.mqtt: Any = None
        self.web: Any = None
        self.push_status: str | None = None
        self.pushed: dict[str, float] = {}
        self.pushed_compasses: set[int] = set()
        self._last_nvf: dict[int, float] = {}
        self._last_mqtt = 0.0
        self._headings: dict[int, Heading] = {}
        self._last_heading: dict[int, float] = {}  # compass -> when its heading was last made
        self.schedule = SolveSchedule(min_period_s=cfg.solve_period_s)
        self._persist_task: asyncio.Task[None] | None = None
        self._persist_cal: Calibration | None = None
        self._done = asyncio.Event()
        self._reference_said = False
        self._pending: Calibration | None = None  # refused because armed: goes at disarm
        self._pending_event = asyncio.Event()

    def say(self, text: str, severity: int = MAV_SEVERITY_NOTICE) -> None:
        log.info("%s", text)
        if not self.cfg.panel:
            print(f"companion: {text}", flush=True)
        with contextlib.suppress(Exception):  # ASCII, 50 characters a piece, words whole
            send_statustext(self.link, severity, f"companion: {text}")

    def set_state(self, state: State, why: str = "") -> None:
        c = self.collector
        assert c is not None
        if c.state != state:
            c.set_state(state)
            self.say(f"{state.value}" + (f": {why}" if why else ""))
            if self.mqtt is not None:
                self.mqtt.status({"state": state.value, "why": why, "time": time.time()})
            if self.web is not None:
                self.web.status(state.value, why)
        if state in self.cfg.stop_after:
            self._done.set()

    async def start(self) -> None:
        vehicle = await self.link.wait_vehicle(self.cfg.heartbeat_timeout_s)
        self.collector = Collector(self.cfg.settings, source=vehicle)
        self.collector.auto_flush = False  # solve_loop flushes, in a worker thread
        self.schedule.min_samples = self.collector.min_samples
        if self.cfg.state_dir is not None:
            n = load_state(self.cfg.state_dir, self.collector)
            if n:
                self.say(f"resumed with {n} samples from {self.cfg.state_dir}")
        rates = await self.link.negotiate_streams({**{m: self.cfg.rate_hz for m in STREAMS},
                                                   "GPS_RAW_INT": 5.0, "SYSTEM_TIME": 1.0})
        self.say(f"streams: {rates.summary()}")
        await self.refresh_params()
        self.say(f"collecting from system {vehicle[0]} on {self.cfg.endpoint}")

    async def watch_link(self) -> None:
        """Say every reconnect and vehicle reboot with what the link asked for again (it does
        so itself); after a reboot not of our making, read the parameters again."""
        async for event in self.link.events:
            self.say(event.text, MAV_SEVERITY_WARNING)
            c = self.collector
            if c is not None and c.state != State.PUSHING:
                with contextlib.suppress(Exception):
                    await self.refresh_params()

    def announce_reference(self) -> None:
        """Say once which heading reference the run uses, and why."""
        c = self.collector
        if c is not None and c.reference is not None and not self._reference_said:
            self._reference_said = True
            self.say(f"heading reference: {c.reference.reason}")

    async def refresh_params(self) -> None:
        assert self.collector is not None
        got = await self.params.read(NEEDED_PARAMS, timeout_s=5.0)
        if got.get("CUST_ROT_ENABLE", 0.0) > 0:
            got.update(await self.params.read(CUSTOM_ROTATION_PARAMS, timeout_s=5.0))
        lost = [n for i in (1, 2, 3) for n in quality.missing_compass_params(i, got)]
        if lost:  # one more try for what a lossy link swallowed
            got.update(await self.params.read(lost, timeout_s=5.0))
        self.collector.set_params(got)
        self.schedule.invalidate()  # solve again under the parameters now
        for index, names in self.collector.unusable.items():
            self.say(f"compass {index} left out: {', '.join(names)} not read from the vehicle, "
                     "so its correction cannot be undone", MAV_SEVERITY_WARNING)

    def heading_period_s(self) -> float:
        """How often a compass's heading is made: as often as the fastest output wants it."""
        rates = [self.cfg.nvf_hz, self.cfg.nmea_rate_hz if self.nmea is not None else 0.0,
                 1.0 / MQTT_PERIOD_S if self.mqtt is not None else 0.0]
        return 1.0 / max(rates)

    async def consume(self) -> None:
        """Per message only what must be: the collector takes it; per chunk the link read, a
        heading is made (and published) from each compass's latest sample when an output is
        due one. Nothing slow runs here (see solve_loop). A sample that waited longer than an
        output period since it arrived (the backlog of the start, while the parameters were
        read) is collected but makes no heading: a stale heading is worse than none.
        The link is read once an output period (:meth:`MavlinkLink.pace`): the process is
        woken for the outputs, not for every chunk the vehicle sends; a read's magnetometer and
        attitude rows come as blocks the collector takes at once (:meth:`Collector.take_block`)."""
        c = self.collector
        assert c is not None
        period_s, last = self.heading_period_s(), self._last_heading
        take, messages = c.take, self.link.messages
        latest: dict[int, float] = {}  # compass -> arrival of its latest sample in the batch
        due_s = ON_TIME * period_s
        self.link.pace(period_s)
        self.link.decode_only(WANTED)  # (the link decodes what it reads itself, and replies)
        self.link.deliver_blocks(True)  # the mag and attitude rows of a read at once
        take_block = c.take_block
        try:
            while True:
                for msg in await messages.batch():
                    if type(msg) is RowBlock:
                        for index in take_block(msg):
                            latest[index] = msg.arrival_s
                        continue
                    if not hasattr(msg, "_timestamp"):
                        msg._timestamp = time.time()  # arrival time, as a tlog records it
                    index = take(msg)
                    if index:
                        latest[index] = msg._timestamp
                if not latest:
                    continue
                now, fresh = time.monotonic(), time.time() - period_s
                for index, arrival in latest.items():
                    if arrival >= fresh and now - last.get(index, -math.inf) >= due_s:
                        h = c.heading(index)
                        if h is not None:
                            last[index] = now
                            self.publish(h, now)
                latest.clear()
        finally:
            self.link.pace(0.0)
            self.link.decode_only(None)
            self.link.deliver_blocks(False)

    def publish(self, h: Heading, now: float | None = None) -> None:
        self._headings[h.index] = h
        now = time.monotonic() if now is None else now
        if now - self._last_nvf.get(h.index, 0.0) >= ON_TIME / self.cfg.nvf_hz:
            self._last_nvf[h.index] = now
            i = h.index
            with contextlib.suppress(Exception):  # one write for them all
                self.link.send_named_floats(int(h.boot_time_s * 1000) & 0xFFFFFFFF, (
                    (f"HDG_MAG{i}", h.heading_mag_deg), (f"HDG_TRUE{i}", h.heading_true_deg),
                    (f"HDG_ERR{i}", h.predicted_error_deg), (f"HDG_TERR{i}", h.true_error_deg),
                    (f"HDG_VERR{i}", h.vehicle_error_deg)))
        first = min(self._headings)
        if self.nmea is not None and h.index == first:
            self.nmea.update(heading_mag_deg=h.heading_mag_deg,
                             heading_true_deg=h.heading_true_deg if math.isfinite(
                                 h.heading_true_deg) else None,
                             variation_deg=h.declination_deg if math.isfinite(
                                 h.declination_deg) else None, valid=True)
        if self.mqtt is not None and now - self._last_mqtt >= ON_TIME * MQTT_PERIOD_S:
            self._last_mqtt = now
            self.mqtt.heading({"time": time.time(), "boot_time_s": h.boot_time_s, "compasses": [
                {"index": x.index, "heading_mag_deg": x.heading_mag_deg,
                 "heading_true_deg": x.heading_true_deg,
                 "predicted_error_deg": x.predicted_error_deg,
                 "true_error_deg": x.true_error_deg, "declination_deg": x.declination_deg,
                 "vehicle_error_deg": x.vehicle_error_deg,
                 "field_total_mG": x.total_mG, "field_horizontal_mG": x.horizontal_mG,
                 "field_vertical_mG": x.vertical_mG, "inclination_deg": x.inclination_deg,
                 "calibrated": x.calibrated}
                for x in self._headings.values()]})

    async def solve_loop(self) -> None:
        """Flushes and solves, each in a worker thread (numpy releases the GIL; what Python is
        left yields every switch interval), so the heading output never waits for them; a
        solve when the schedule says the samples carry new information."""
        c = self.collector
        assert c is not None
        while True:
            await self.link.sleep(min(1.0, 0.5 * self.cfg.solve_period_s))
            if c.state == State.PUSHING:  # a push from the page: the vehicle's parameters are
                continue  # changing under what is buffered (set_params drops it afterwards)
            if c.flush_due(self.cfg.solve_period_s):
                job = c.flush_job()
                added = c.finish_flush(await asyncio.to_thread(job))
                if added and self.cfg.state_dir is not None:  # kept at every flush, not solve
                    await asyncio.to_thread(save_state, self.cfg.state_dir, c)
            why = self.schedule.due(time.monotonic(), c.boot_time_s, c.reservoirs)
            if why is None:
                continue
            job = c.solve_job()
            if job is None:  # nothing to solve yet: no date before the first flush (taken for
                continue  # a solve, a restart on samples kept sat in COLLECTING for minutes)
            log.debug("solving: %s", why)
            self.schedule.started(time.monotonic(), c.boot_time_s, c.reservoirs, why)
            before = c.state
            if before in (State.COLLECTING, State.READY):
                self.set_state(State.SOLVING)
            try:
                cal = await asyncio.to_thread(_cpu_timed, job, self.schedule)
            except (FitError, ParamError, np.linalg.LinAlgError) as exc:
                log.info("solve failed, collecting on: %s", exc)  # too little data yet
                cal = None
            if cal is not None:
                c.accept(cal)
                self.persist_soon(cal)
                self.after_solve(cal, before)
            elif before in (State.COLLECTING, State.READY):
                self.set_state(before)
            self.show(c.progress())
            if cal is not None and c.state in (State.READY, State.VERIFIED) and self.cfg.push \
                    and self.push_status in (None, "verified") and self.pushable(cal):
                await self.do_push(cal)  # after a verified push: a compass come within the limit

    def persist_soon(self, cal: Calibration) -> None:
        """:meth:`persist` in the background, the latest calibration only (one at a time)."""
        self._persist_cal = cal
        if self._persist_task is None or self._persist_task.done():
            self._persist_task = asyncio.create_task(self._persist_latest())

    async def _persist_latest(self) -> None:
        while self._persist_cal is not None:
            cal, self._persist_cal = self._persist_cal, None
            try:
                await self.persist(cal)
            except Exception as exc:  # noqa: BLE001 - a full disk must not stop the heading
                self.say(f"could not write the reports: {exc}", MAV_SEVERITY_WARNING)

    async def finish_persisting(self, timeout_s: float = 60.0) -> None:
        if self._persist_task is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._persist_task), timeout_s)

    async def persist(self, cal: Calibration) -> None:
        """The samples and reports to --state-dir and the calibration to MQTT, made in a worker
        thread and the plot in a process of its own (matplotlib holds the GIL for tenths of a
        second), published from here."""
        from companion.outputs import report

        c = self.collector
        assert c is not None

        def write() -> dict[str, Any] | None:
            if self.cfg.state_dir is not None:
                save_state(self.cfg.state_dir, c)
                report.write_reports(cal, self.cfg.state_dir / "calibration", "live",
                                     plot=_ProcessPlot())
            if self.mqtt is None:
                return None
            return report.calibration_json(cal, f"live {self.cfg.endpoint}")

        if self.cfg.state_dir is None and self.mqtt is None:
            return
        doc = await asyncio.to_thread(write)
        if doc is not None and self.mqtt is not None:
            self.mqtt.calibration(doc)

    def after_solve(self, cal: Calibration, before: State) -> None:
        c = self.collector
        assert c is not None
        self.announce_reference()
        if self.web is not None:
            self.web.calibration(cal)
        if before in (State.COLLECTING, State.READY, State.SOLVING):
            worst = max(r.observability.predicted_heading_error_deg for r in cal.compasses)
            if cal.status == "ok":
                self.set_state(State.READY, f"predicted heading error {worst:.2f}°")
            else:  # the motion still missing, else why the fit is not good enough yet
                self.set_state(State.COLLECTING, "; ".join(dict.fromkeys(
                    [m for r in cal.compasses for m in r.observability.missing_motion]
                    or [f"compass {r.index}: {r.status_reason}" for r in cal.compasses
                        if r.status != "ok"])))

    def pushable(self, cal: Calibration) -> bool:
        if cal.reference.circular:
            return False  # never push a fit learnt from the compass's own heading
        if not all(r.observability.heading_span_deg >= self.cfg.push_min_span_deg
                   for r in cal.compasses):
            return False  # the swing first; then compass by compass by the vehicle's figure
        return bool(push_selection(self.unpushed(cal), self.cfg.push_limit_deg)[0])

    def unpushed(self, cal: Calibration) -> list[CompassResult]:
        """The compasses this run has not written yet: one left above the push limit is pushed
        when it comes within it, one written is not written again."""
        return [r for r in cal.compasses if r.index not in self.pushed_compasses]

    def push_dir(self) -> Path:
        """Where push backups and reports go: --backup-dir, else the state directory."""
        if self.cfg.backup_dir is not None:
            return self.cfg.backup_dir
        return self.cfg.state_dir / "backups" if self.cfg.state_dir is not None \
            else Path("backups")

    def push_set(self, cal: Calibration) -> tuple[dict[str, float], list[str]]:
        """What a push of ``cal`` writes (compass by compass by the vehicle's figure, and the
        vehicle-wide part asked for) and why each compass left is left."""
        wanted, left = push_selection(self.unpushed(cal), self.cfg.push_limit_deg)
        if cal.vehicle is not None:
            wanted.update(cal.vehicle.written)  # --set-primary, --write-declination
        return wanted, left

    async def do_push(self, cal: Calibration) -> None:
        from companion.push import push

        self.set_state(State.PUSHING)
        wanted, left = self.push_set(cal)
        for why in left:
            self.say(f"push leaves {why}")
        for r in cal.compasses:  # and what each compass written is predicted to show
            if r.solution.params and r.solution.params.keys() <= wanted.keys():
                self.say(f"push writes compass {r.index}: {r.vehicle_error_deg:.3f}° predicted "
                         "on the vehicle")
        result = await push(self.link, wanted, backup_dir=self.push_dir(),
                            reboot=self.cfg.reboot, client=self.params,
                            armed_modes=self.cfg.push_armed_modes)
        self.push_status = str(result.status)
        await self.after_push(result, wanted, cal)

    async def after_push(self, result: Any, wanted: dict[str, float], cal: Calibration) -> None:
        """The state that says what the push did; a push refused because the vehicle is armed
        is kept pending (:meth:`push_when_disarmed`), not counted as a rollback."""
        last = "; ".join(result.messages[-2:])
        if result.status == "refused" and result.refused_because == "armed":
            self._pending = cal
            self.push_status = "pending"
            self._pending_event.set()
            self.set_state(State.PENDING, "waiting to push: disarm")
            return
        if result.status == "refused":
            self.set_state(State.REFUSED, f"push refused: {result.refused_because or last}")
            return
        await self.refresh_params()  # keep undoing the *current* correction
        if result.status == "verified":
            self.pushed.update(wanted)
            self.pushed_compasses.update(r.index for r in cal.compasses if r.solution.params
                                         and r.solution.params.keys() <= wanted.keys())
            self.set_state(State.VERIFIED, "parameters written and read back"
                           + (" (armed: compass by compass, EKF yaw reset)" if result.armed
                              else ""))
        elif result.status == "rolled_back":
            self.set_state(State.ROLLED_BACK, f"push rolled back: {last}")
        else:
            self.set_state(State.FAILED, f"push {result.status}: {last}")

    async def push_when_disarmed(self) -> None:
        """A pending push goes as soon as the vehicle's HEARTBEAT says it may (disarmed, or
        armed in one of --push-armed-modes), with the newest calibration that may be pushed."""
        from companion.link.errors import LinkTimeout
        from companion.push import armed_refusal

        while True:
            await self._pending_event.wait()
            with contextlib.suppress(LinkTimeout):
                await self.link.wait_heartbeat(self.cfg.heartbeat_timeout_s)
            c = self.collector
            if self._pending is None or c is None or c.state != State.PENDING \
                    or armed_refusal(self.link, self.cfg.push_armed_modes) is not None:
                continue
            newest = c.calibration
            cal = newest if newest is not None and newest.status == "ok" \
                and self.pushable(newest) else self._pending
            self._pending = None
            self._pending_event.clear()
            self.say("the vehicle may be pushed to now: pushing")
            await self.do_push(cal)

    def show(self, p: Progress) -> None:
        if self.cfg.panel:
            self._panel_update(p)
            return
        for cp in p.compasses:
            print(f"companion: [{p.state.value}] compass {cp.index}: {cp.samples} samples, "
                  f"headings {cp.heading_span_deg:.0f}°, roll {cp.roll_range_deg[0]:+.1f}.."
                  f"{cp.roll_range_deg[1]:+.1f}°, pitch {cp.pitch_range_deg[0]:+.1f}.."
                  f"{cp.pitch_range_deg[1]:+.1f}°, predicted {cp.predicted_error_deg:.3f}°",
                  flush=True)

    _live: Any = None

    def _panel_update(self, p: Progress) -> None:
        from rich.table import Table

        t = Table(title=f"companion — {p.state.value} — {self.cfg.endpoint}")
        for col in ("compass", "samples", "headings", "roll", "pitch", "predicted", "status"):
            t.add_column(col)
        for cp in p.compasses:
            t.add_row(str(cp.index), str(cp.samples), f"{cp.heading_span_deg:.0f}°",
                      f"{cp.roll_range_deg[0]:+.1f}..{cp.roll_range_deg[1]:+.1f}°",
                      f"{cp.pitch_range_deg[0]:+.1f}..{cp.pitch_range_deg[1]:+.1f}°",
                      f"{cp.predicted_error_deg:.3f}°", cp.status)
        if self._live is not None:
            self._live.update(t)


async def run(cfg: RunConfig, stop: asyncio.Event | None = None) -> RunResult:
    """Run until ``stop`` is set, ``cfg.stop_after`` is reached or ``cfg.max_run_s`` passes."""
    stop = stop or asyncio.Event()
    async with contextlib.AsyncExitStack() as stack:
        link = await stack.enter_async_context(MavlinkLink(
            cfg.endpoint, source_system=cfg.source_system, source_component=cfg.source_component,
            signing_key=cfg.signing_key))
        svc = Service(cfg, link)
        if cfg.nmea:
            from companion.outputs.nmea import NmeaOutput

            svc.nmea = await stack.enter_async_context(NmeaOutput(cfg.nmea,
                                                                  rate_hz=cfg.nmea_rate_hz))
        gyro = None
        if cfg.gyrocompass:
            from companion.sources.gyrocompass import GyrocompassInput

            gyro = await stack.enter_async_context(GyrocompassInput(cfg.gyrocompass))
        await svc.start()
        assert svc.collector is not None
        if gyro is not None:
            svc.collector.gyrocompass = gyro.track
        if cfg.mqtt:
            from companion.outputs.mqtt import MqttPublisher

            svc.mqtt = await stack.enter_async_context(MqttPublisher(
                cfg.mqtt, sysid=svc.collector.source[0], username=cfg.mqtt_username,
                password=cfg.mqtt_password))
            svc.mqtt.status({"state": svc.collector.state.value, "time": time.time()})
        if cfg.http:
            from companion.outputs.web import WebOutput, new_token

            token = cfg.http_token or new_token()
            svc.web = await stack.enter_async_context(WebOutput(
                cfg.http, token=token, endpoint=cfg.endpoint, collector=svc.collector,
                link=link, push=svc.do_push, selection=svc.push_set))
            print(f"companion: web page on {svc.web.url}" + (
                "" if cfg.http_token else f" (push token {token})"), flush=True)
        if cfg.panel and sys.stdout.isatty():
            from rich.live import Live

            svc._live = stack.enter_context(Live(refresh_per_second=2))
        tasks = [asyncio.create_task(svc.consume()), asyncio.create_task(svc.solve_loop()),
                 asyncio.create_task(svc.watch_link()),
                 asyncio.create_task(svc.push_when_disarmed())]
        waits = [asyncio.create_task(stop.wait()), asyncio.create_task(svc._done.wait())]
        try:
            await asyncio.wait([*waits, *tasks], timeout=cfg.max_run_s,
                               return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:  # a task that ended by itself failed: say why, do not hide it
                if t.done() and not t.cancelled() and t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
        finally:
            # a push in progress finishes (or rolls back) inside solve_loop: give it time
            if svc.collector.state == State.PUSHING:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(_until_not_pushing(svc), 60.0)
            for t in tasks + waits:
                t.cancel()
            await asyncio.gather(*tasks, *waits, return_exceptions=True)
            await svc.finish_persisting()
            if cfg.state_dir is not None:
                svc.collector.flush()  # what is still buffered is kept too
                if svc.collector.reservoirs:
                    save_state(cfg.state_dir, svc.collector)
        return RunResult(svc.collector.state, svc.collector.calibration, svc.push_status,
                         svc.pushed, svc.collector.progress(), svc.collector)


class _ProcessPlot:
    """report.write_reports's plotter (PlotChild's shape) drawing deviation.png in a process of
    its own, started per plot: matplotlib would hold this process's GIL for tenths of a second
    (the heading output stalled), and a fork beside running threads is not safe."""

    _CODE = ("import pickle, sys; from companion.outputs.report import draw_deviation_png; "
             "draw_deviation_png(*pickle.load(sys.stdin.buffer))")

    def __init__(self) -> None:
        self._proc: Any = None
        self._job: bytes = b""

    def draw(self, cards: Any, path: Path) -> None:
        import pickle
        import subprocess

        self._job = pickle.dumps((cards, path))
        self._proc = subprocess.Popen([sys.executable, "-c", self._CODE], stdin=subprocess.PIPE,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def wait(self) -> None:
        from companion.outputs.report import ReportError

        _, err = self._proc.communicate(self._job, timeout=120.0)
        if self._proc.returncode != 0:
            last = (err.decode(errors="replace").strip().splitlines() or ["the plotter died"])[-1]
            raise ReportError(f"could not draw deviation.png: {last}")


def _cpu_timed(job: Any, schedule: SolveSchedule) -> Any:
    """Run a solve job and tell the schedule its CPU time: the process's meanwhile (the solve
    fits its compasses in threads of its own, which this thread's time would miss; the live
    loop's share counts too, an upper bound)."""
    t0 = time.process_time()
    try:
        return job()
    finally:
        schedule.cost(time.process_time() - t0)


async def _until_not_pushing(svc: Service) -> None:
    while svc.collector is not None and svc.collector.state == State.PUSHING:
        await asyncio.sleep(0.1)

