"""``companion push``: write a calibration's COMPASS_* parameters to the vehicle, verified, with a
backup and a rollback.

The rules, in the order they apply:

1. refuse while the vehicle is armed (its HEARTBEAT is checked before and between writes; armed
   in the middle stops the push and rolls back) — "refused" with ``refused_because = "armed"``,
   which the live service keeps as a pending push until the vehicle disarms. With
   ``armed_modes`` (Rover mode numbers, e.g. MANUAL and HOLD) an armed vehicle in one of them is
   pushed to, the safe way (:meth:`_Push.write_all_armed`): compass by compass, each out of use
   (``COMPASS_USEn = 0``) while its parameters change, so that no half-written correction is
   ever fused, then the EKF's yaw reset; never a custom orientation (it needs a reboot, which
   ArduPilot refuses while armed);
2. never write COMPASS_DEV_ID* (dropped with a warning: they identify the sensors);
3. read the current value of every parameter to be written and save them to a new file
   ``backup-<UTC>-<sysid>.param`` (never over an existing one);
4. PARAM_SET each changed parameter with retries and an echo check (parameters already at the
   wanted value are left alone); ``*_ENABLE`` parameters go first since they reveal the groups
   behind them (CUST_ROT_ENABLE -> CUST_ROT1_*), names the vehicle did not report go last;
5. any failure (rejected, silent, link lost, armed, Ctrl-C) rolls every parameter already
   written back to its backup value and verifies that the same way: "rolled_back", or "failed"
   naming the parameters in doubt when the rollback cannot be verified;
6. re-read everything and compare at float32: "verified";
7. custom orientations (COMPASS_ORIENTn = 101/102, CUST_ROT*) take effect at boot: with
   ``reboot`` send MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1), wait for the vehicle to come
   back (STAT_BOOTCNT counts up) and check the values again; otherwise the report says so.

A dry run reads the current values and reports the differences; it writes nothing, not even a
file, and so is allowed while armed. Otherwise ``push-<UTC>.json`` (the :class:`PushReport`) is
written beside the backup.

The EKF's yaw reset: EKF3 resets its yaw and magnetic field states from the compass whenever
its yaw source changes back to the compass (``NavEKF3_core::SelectMagFusion``: a new
``EK3_SRC1_YAW`` sets ``yaw_source_reset``, which sets ``magYawResetRequest``), so after an armed
push with ``EK3_SRC1_YAW`` 1 (compass) or 3 (GPS, compass fallback) it is set to 0 and back;
otherwise the EKF would take the corrected field for a magnetic anomaly and drift to it slowly.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as dt
import json
import logging
import math
import os
import re
import signal
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion import __version__, ardupilot
from companion.link.endpoint import Endpoint, EndpointError, parse_endpoint
from companion.link.errors import LinkError, LinkTimeout
from companion.link.mavlink import MavlinkLink, mavlink
from companion.link.params import ParamClient, SetResult, normalise_names, same_f32
from companion.link.signing import add_signing_argument, signing_key_from

log = logging.getLogger(__name__)

PushStatus = Literal["verified", "rolled_back", "refused", "dry_run", "failed"]
EXIT_OK, EXIT_FAILED, EXIT_INPUT = 0, 1, 2
_DEV_ID = re.compile(r"^COMPASS_DEV_ID\d?$")
_CUSTOM_ORIENT = re.compile(r"^COMPASS_ORIENT\d?$")
BOOT_COUNT = "STAT_BOOTCNT"


class PushInputError(ValueError):
    """A calibration or parameter file that cannot be pushed."""


@dataclass(frozen=True)
class PushTimeouts:
    """How long each step may take (seconds) and how often a PARAM_SET is repeated."""

    heartbeat_s: float = 10.0  # first vehicle HEARTBEAT (``--timeout``); also a fresh one
    read_s: float = 5.0  # one read of all the parameters (backup, read-back)
    read_retry_s: float = 0.3  # ask again for the values still missing this often
    set_s: float = 1.0  # wait for the echo of one PARAM_SET
    set_retries: int = 5
    reconnect_s: float = 15.0  # link lost mid-push: wait this long for it before rolling back
    reboot_s: float = 60.0  # for the vehicle to come back after MAV_CMD_PREFLIGHT_REBOOT


@dataclass(frozen=True)
class PushConfig:
    calibration_path: Path
    endpoint: Endpoint
    dry_run: bool = False
    reboot: bool = False
    backup_dir: Path = Path(".")
    source_system: int = 1
    source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    timeouts: PushTimeouts = PushTimeouts()
    force: bool = False
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing (secret)
    armed_modes: frozenset[int] = frozenset()  # Rover modes a push may happen in while armed


@dataclass(frozen=True)
class ParamChange:
    """One parameter of a push (or of its rollback: ``new`` is then the backup value).

    status: "ok" (echo equals ``new``), "rejected", "silent" (see :class:`SetResult`),
    "unchanged" (already at ``new``: not written), "not_written" (the push stopped before it),
    "differs" / "same" / "unknown" / "hidden" (dry run: would change / would not / the vehicle
    has no such parameter / it appears once its group's ``*_ENABLE`` is written).
    """

    name: str
    old: float | None
    new: float
    status: str
    echoed: float | None = None
    readback: float | None = None
    attempts: int = 0
    detail: str = ""


@dataclass(frozen=True)
class PushReport:
    """What a push did; :meth:`to_json` is what ``push-<UTC>.json`` holds."""

    status: PushStatus
    endpoint: str
    vehicle: tuple[int, int] | None
    started_utc: str
    finished_utc: str
    params: tuple[ParamChange, ...]
    backup_path: str | None = None
    report_path: str | None = None
    rollback: tuple[ParamChange, ...] = ()
    in_doubt: tuple[str, ...] = ()
    dropped: tuple[str, ...] = ()
    needs_reboot: bool = False
    rebooted: bool = False
    messages: tuple[str, ...] = ()
    refused_because: str = ""  # "armed" (worth trying again when disarmed), "nothing", ...
    armed: bool = False  # written while armed (armed_modes), compass by compass
    yaw_reset: bool = False  # the EKF was told to take its yaw from the compass again

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["generator"] = f"companion {__version__}"
        out["vehicle"] = list(self.vehicle) if self.vehicle else None
        return out


# --- the push itself ---------------------------------------------------------------------------

def _utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _stamp(t: dt.datetime) -> str:
    return t.strftime("%Y%m%dT%H%M%SZ")


def _exclusive_path(directory: Path, stem: str, suffix: str) -> Path:
    """A new file ``stem<suffix>`` (or ``stem_2<suffix>``, ...) created empty, so that no other
    writer can take the name; the caller then replaces it atomically with the content."""
    directory.mkdir(parents=True, exist_ok=True)
    for n in range(1, 10000):
        path = directory / (f"{stem}{suffix}" if n == 1 else f"{stem}_{n}{suffix}")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        os.close(fd)
        return path
    raise OSError(f"no free file name for {stem}{suffix} in {directory}")


def needs_reboot(name: str, value: float) -> bool:
    """Parameters ArduPilot reads at boot only: custom orientations and their angles."""
    if name.startswith("CUST_ROT"):
        return True
    return bool(_CUSTOM_ORIENT.match(name)) and round(value) in ardupilot.CUSTOM_ROTATIONS


ROVER_MODES: dict[str, int] = {"MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5,
                               "FOLLOW": 6, "SIMPLE": 7, "DOCK": 8, "CIRCLE": 9, "AUTO": 10,
                               "RTL": 11, "SMART_RTL": 12, "GUIDED": 15}
COMPASS_YAW_SOURCES = (1, 3)  # EK3_SRC1_YAW: compass; GPS with compass fallback
YAW_SOURCE = "EK3_SRC1_YAW"


def parse_modes(text: str) -> frozenset[int]:
    """``"MANUAL,HOLD"`` -> Rover mode numbers; raises ValueError naming the unknown ones."""
    names = [n.strip().upper() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in ROVER_MODES]
    if bad:
        raise ValueError(f"unknown Rover mode {', '.join(bad)} (choose from "
                         f"{', '.join(ROVER_MODES)})")
    return frozenset(ROVER_MODES[n] for n in names)


def mode_names(modes: frozenset[int]) -> str:
    return ",".join(n for n, m in ROVER_MODES.items() if m in modes)


def armed_refusal(link: MavlinkLink, armed_modes: frozenset[int] = frozenset()) -> str | None:
    """Why the vehicle's arming forbids a push now (its last HEARTBEAT), or None: disarmed, or
    armed in one of ``armed_modes``."""
    if not link.armed:
        return None
    hb = link.heartbeat
    if hb is not None and int(hb.custom_mode) in armed_modes:
        return None
    also = f" or put it in {mode_names(armed_modes)}" if armed_modes else ""
    return f"the vehicle is armed: disarm it{also} before pushing parameters"


def compass_of(name: str) -> int | None:
    """Which compass (1..3) a COMPASS_* correction parameter belongs to."""
    for index in (1, 2, 3):
        for key, prefix in ardupilot.names(index).items():
            if key != "dev_id" and (name == prefix or (prefix.endswith("_")
                                                       and name[:-1] == prefix)):
                return index
    return None


def use_param(index: int) -> str:
    """COMPASS_USE, COMPASS_USE2, COMPASS_USE3: is the compass fused."""
    return "COMPASS_USE" if index == 1 else f"COMPASS_USE{index}"


def _write_order(names: Sequence[str], current: Mapping[str, float]) -> list[str]:
    """``*_ENABLE`` first (they reveal their groups), then in the given order, unknown last."""
    enables = [n for n in names if n.endswith("_ENABLE")]
    known = [n for n in names if n not in enables and n in current]
    unknown = [n for n in names if n not in enables and n not in current]
    return enables + known + unknown


class _Push:
    """The state of one push; :func:`push` is its only user."""

    def __init__(self, link: MavlinkLink, client: ParamClient, wanted: dict[str, float],
                 backup_dir: Path, timeouts: PushTimeouts, stop: asyncio.Event | None,
                 armed_modes: frozenset[int] = frozenset()) -> None:
        self.link, self.client, self.wanted = link, client, wanted
        self.armed_modes = armed_modes
        self.armed_push = False
        self.yaw_reset = False
        self.backup_dir, self.t, self.stop = backup_dir, timeouts, stop
        self.started = _utc_now()
        self.messages: list[str] = []
        self.dropped: tuple[str, ...] = ()
        self.current: dict[str, float] = {}
        self.hidden: dict[str, str] = {}  # name -> the *_ENABLE (at 0) that hides it
        self.backup: dict[str, float] = {}
        self.backup_path: Path | None = None
        self.results: dict[str, SetResult] = {}
        self.written: list[str] = []  # PARAM_SET sent, in order (whatever came back)
        self.readback: dict[str, float] = {}
        self.needs_reboot = False
        self.rebooted = False

    def say(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "%s", text)
        self.messages.append(text)

    def report(self, status: PushStatus, *, rollback: tuple[ParamChange, ...] = (),
               in_doubt: tuple[str, ...] = (), dry_run: bool = False,
               refused_because: str = "") -> PushReport:
        changes = []
        for name, new in self.wanted.items():
            old = self.current.get(name, self.backup.get(name))
            res = self.results.get(name)
            if dry_run:
                status_p = ("hidden" if name in self.hidden else "unknown") if old is None \
                    else "same" if same_f32(old, new) else "differs"
                changes.append(ParamChange(name, old, new, status_p))
            elif res is not None:
                changes.append(ParamChange(name, old, res.wanted, res.status, res.echoed,
                                           self.readback.get(name), res.attempts, res.detail))
            elif old is not None and same_f32(old, new):
                changes.append(ParamChange(name, old, new, "unchanged",
                                           readback=self.readback.get(name)))
            else:
                changes.append(ParamChange(name, old, new, "not_written"))
        return PushReport(status, str(self.link.endpoint), self.link.vehicle,
                          self.started.isoformat(timespec="seconds"),
                          _utc_now().isoformat(timespec="seconds"), tuple(changes),
                          str(self.backup_path) if self.backup_path else None, None, rollback,
                          in_doubt, self.dropped, self.needs_reboot, self.rebooted,
                          tuple(self.messages), refused_because, self.armed_push,
                          self.yaw_reset)

    # --- steps -------------------------------------------------------------------------------

    async def fresh_heartbeat(self, *, max_age_s: float | None = 2.0) -> None:
        """Make :attr:`MavlinkLink.armed` current: wait for the next HEARTBEAT unless the last
        one is younger than ``max_age_s`` (None: always wait; ArduPilot sends them at 1 Hz)."""
        if max_age_s is None or self.link.heartbeat_age_s > max_age_s:
            await self.link.wait_heartbeat(self.t.heartbeat_s)

    async def write_backup(self) -> None:
        """(Re)write the backup file, off the event loop (fsync may take a while on SD cards)."""
        vehicle = self.link.vehicle
        sysid = vehicle[0] if vehicle else 0
        if self.backup_path is None:
            self.backup_path = await asyncio.to_thread(
                _exclusive_path, self.backup_dir, f"backup-{_stamp(self.started)}-{sysid}",
                ".param")
        header = [(f"companion {__version__} push backup: vehicle {sysid} on "
                   f"{self.link.endpoint}, {self.started.isoformat(timespec='seconds')}"),
                  ("the values before the push; restore with: companion push THIS_FILE "
                   "--connect URL")]
        await asyncio.to_thread(ardupilot.write_param_file, self.backup_path, dict(self.backup),
                                header)

    def armed_refusal(self) -> str | None:
        return armed_refusal(self.link, self.armed_modes)

    def interrupted(self) -> str | None:
        if self.stop is not None and self.stop.is_set():
            return "interrupted"
        if self.armed_refusal() is not None:
            return "the vehicle was armed during the push"
        return None

    async def link_back(self) -> bool:
        """Wait (reconnect_s) for the link and a vehicle heartbeat when it is down."""
        if self.link.connected and self.link.heartbeat_age_s < self.link.vehicle_timeout_s:
            return True
        self.say(f"link to {self.link.endpoint} down; waiting up to {self.t.reconnect_s:g} s",
                 logging.WARNING)
        try:
            await self.link.wait_connected(self.t.reconnect_s)
            await self.link.wait_heartbeat(self.t.reconnect_s)
        except LinkTimeout:
            return False
        return True

    async def set(self, name: str, value: float) -> SetResult:
        return await self.client.set(name, value, retries=self.t.set_retries,
                                     timeout_s=self.t.set_s)

    async def read(self, names: Sequence[str]) -> dict[str, float]:
        return await self.client.read(names, self.t.read_s, retry_s=self.t.read_retry_s)

    async def write_all(self) -> str | None:
        """PARAM_SET every changed parameter; the reason it stopped, or None."""
        for name in _write_order(list(self.wanted), self.current):
            new = self.wanted[name]
            old = self.backup.get(name)
            if old is not None and same_f32(old, new):
                continue  # already so: nothing to write, nothing to undo
            if (why := self.interrupted()) is not None:
                return why
            if not await self.link_back():
                return f"link to {self.link.endpoint} lost"
            if old is None and self.hidden.get(name) in self.written:
                # revealed by the _ENABLE just written: back it up before writing it
                found = await self.read([name])
                if name in found:
                    self.backup[name] = found[name]
                    await self.write_backup()
                    if same_f32(found[name], new):
                        continue
            result = await self.set(name, new)
            self.written.append(name)
            self.results[name] = result
            if result.status != "ok":
                return f"{name}: {result.status} ({result.detail})"
        return None

    async def write_one(self, name: str, value: float) -> str | None:
        """PARAM_SET one parameter (recorded for the rollback); the reason it failed, or None."""
        if (why := self.interrupted()) is not None:
            return why
        if not await self.link_back():
            return f"link to {self.link.endpoint} lost"
        result = await self.set(name, value)
        if name not in self.written:
            self.written.append(name)
        self.results[name] = result
        if result.status != "ok":
            return f"{name}: {result.status} ({result.detail})"
        return None

    async def write_all_armed(self) -> str | None:
        """Armed, in an allowed mode: each compass's changed parameters written as one set
        while the compass is out of use (COMPASS_USEn = 0: the EKF does not fuse it), its use
        then given back; at the end the EKF's yaw reset (module doc). The reason it stopped, or
        None. Everything written, the use flags and the yaw source included, is in the backup
        and rolled back on failure."""
        groups: dict[int | None, list[str]] = {}
        for name in _write_order(list(self.wanted), self.current):
            old = self.backup.get(name)
            if old is None or not same_f32(old, self.wanted[name]):
                groups.setdefault(compass_of(name), []).append(name)
        for index, names in groups.items():
            use = use_param(index) if index is not None else None
            use_was = self.backup.get(use) if use is not None else None
            if use is not None and use_was:
                if (why := await self.write_one(use, 0.0)) is not None:
                    return why
            for name in names:
                if (why := await self.write_one(name, self.wanted[name])) is not None:
                    return why
            if use is not None and use_was:
                if (why := await self.write_one(use, use_was)) is not None:
                    return why
            self.say(f"compass {index}: {len(names)} parameters written while out of use"
                     if index is not None else f"{', '.join(names)} written")
        source = self.backup.get(YAW_SOURCE)
        if groups and source is not None and round(source) in COMPASS_YAW_SOURCES:
            for value in (0.0, source):  # back to the compass: EKF3 resets yaw and field
                if (why := await self.write_one(YAW_SOURCE, value)) is not None:
                    return why
            self.yaw_reset = True
            self.say(f"EKF yaw reset ({YAW_SOURCE} {source:g} -> 0 -> {source:g})")
        return None

    async def verify(self, names: Sequence[str], expected: Mapping[str, float]) -> list[str]:
        """Re-read ``names`` and return those that differ from ``expected`` (or did not come)."""
        got = await self.read(names)
        self.readback.update(got)
        return [n for n in names if n not in got or not same_f32(got[n], expected[n])]

    async def rollback(self) -> tuple[tuple[ParamChange, ...], tuple[str, ...]]:
        """Put every written parameter back to its backup value, last written first (so a
        ``*_ENABLE`` goes back after the group it reveals). Returns (what was done, the
        parameters in doubt)."""
        if not self.written:
            return (), ()
        if not await self.link_back():
            self.say("the link did not come back: nothing could be rolled back", logging.ERROR)
            return (), tuple(self.written)
        doubt: list[str] = []
        no_backup = [n for n in self.written if n not in self.backup]
        if no_backup:  # silent and never reported is an unknown name: nothing was changed
            exists = await self.read(no_backup)
            for name in no_backup:
                if name in exists or self.results[name].status != "silent":
                    doubt.append(name)
                    self.say(f"{name}: written, but its old value is unknown", logging.ERROR)
        changes: list[ParamChange] = []
        for name in reversed(self.written):
            if name not in self.backup:
                continue
            r = await self.set(name, self.backup[name])
            changes.append(ParamChange(name, self.results[name].echoed, self.backup[name],
                                       r.status, r.echoed, None, r.attempts, r.detail))
        if changes:
            restored = [c.name for c in changes]
            doubt.extend(await self.verify(restored, self.backup))
            changes = [dataclasses.replace(c, readback=self.readback.get(c.name))
                       for c in changes]
        return tuple(changes), tuple(doubt)

    async def reboot_and_wait(self) -> list[str]:
        """Reboot, wait for the vehicle to come back, re-read what was written; returns the
        parameters whose values differ after the boot."""
        boots = (await self.read([BOOT_COUNT])).get(BOOT_COUNT)
        if self.link.armed:
            self.say("not rebooting: the vehicle is armed", logging.WARNING)
            return []
        try:
            result = await self.link.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1,
                                                  timeout_s=self.t.set_s,
                                                  retries=self.t.set_retries)
        except LinkError as exc:
            self.say(f"reboot: {exc}", logging.WARNING)
            return []
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.say(f"reboot refused by the vehicle ({_result_name(result)})", logging.WARNING)
            return []
        self.say("rebooting the vehicle")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.t.reboot_s
        gone = False
        while loop.time() < deadline:
            try:
                await self.link.wait_heartbeat(min(2.0, max(0.1, deadline - loop.time())))
            except LinkTimeout:
                gone = True
                continue
            if boots is not None:
                now = (await self.client.read([BOOT_COUNT], 1.0,
                                              retry_s=self.t.read_retry_s)).get(BOOT_COUNT)
                back = now is not None and now > boots
            else:
                back = gone
            if back:
                self.rebooted = True
                break
            await asyncio.sleep(0.2)
        if not self.rebooted:
            self.say(f"the vehicle did not come back within {self.t.reboot_s:g} s of the "
                     "reboot", logging.WARNING)
            return []
        self.say("the vehicle is back after the reboot")
        bad = await self.verify(self.written, {n: self.results[n].wanted for n in self.written})
        if bad:
            self.say("after the reboot these differ: " + ", ".join(bad), logging.ERROR)
        return bad


async def push(link: MavlinkLink, params: Mapping[str, float], *, backup_dir: str | Path,
               dry_run: bool = False, reboot: bool = False,
               timeouts: PushTimeouts = PushTimeouts(), stop: asyncio.Event | None = None,
               client: ParamClient | None = None,
               armed_modes: frozenset[int] = frozenset()) -> PushReport:
    """Push ``params`` to the vehicle on ``link`` (see the module doc for the rules).

    ``stop`` (set by a first Ctrl-C) stops between two writes and rolls back. The report file is
    written unless ``dry_run``; raises :class:`LinkError` only when no vehicle is heard at all.
    """
    names = normalise_names(params)
    values = {n.strip().upper(): float(v) for n, v in params.items()}
    bad = [n for n in names if not math.isfinite(values[n])]
    if bad:
        raise PushInputError(f"not finite: {', '.join(bad)}")
    dropped = tuple(n for n in names if _DEV_ID.match(n))
    wanted = {n: values[n] for n in names if n not in dropped}
    job = _Push(link, client or ParamClient(link), wanted, Path(backup_dir), timeouts, stop,
                armed_modes)
    job.dropped = dropped
    for n in dropped:
        job.say(f"{n} is never written (it identifies the sensor): dropped", logging.WARNING)
    if link.vehicle is None:
        await link.wait_vehicle(timeouts.heartbeat_s)
    report = await _run(job, dry_run, reboot)
    if dry_run:
        return report
    path = await asyncio.to_thread(_exclusive_path, job.backup_dir,
                                   f"push-{_stamp(job.started)}", ".json")
    report = dataclasses.replace(report, report_path=str(path))
    await asyncio.to_thread(ardupilot.atomic_write_text, path,
                            json.dumps(report.to_json(), indent=2) + "\n")
    return report


async def _run(job: _Push, dry_run: bool, reboot: bool) -> PushReport:
    if not job.wanted:
        job.say("nothing to write")
        return job.report("refused", refused_because="nothing to write")
    await job.fresh_heartbeat()
    if not dry_run and (why := job.armed_refusal()) is not None:  # a dry run writes nothing
        job.say(why, logging.ERROR)
        return job.report("refused", refused_because="armed")
    # *_ENABLE first: while one is 0 the parameters of its group are hidden (AP_PARAM_FLAG_ENABLE)
    # and would only be waited for in vain; they are read once the _ENABLE has been written
    enables = [n for n in job.wanted if n.endswith("_ENABLE")]
    job.current = await job.read(enables) if enables else {}
    job.hidden = {n: e for n in job.wanted for e in enables
                  if n != e and n.startswith(e[:-len("_ENABLE")]) and job.current.get(e) == 0}
    job.current.update(await job.read([n for n in job.wanted
                                       if n not in enables and n not in job.hidden]))
    for enable in sorted(set(job.hidden.values())):
        group = [n for n, e in job.hidden.items() if e == enable]
        job.say(f"{', '.join(group)}: hidden while {enable} is 0; read after writing it")
    missing = [n for n in job.wanted if n not in job.current and n not in job.hidden]
    if missing:
        job.say("the vehicle did not report " + ", ".join(missing)
                + " (not a parameter of this firmware?)", logging.WARNING)
    job.needs_reboot = any(needs_reboot(n, v) for n, v in job.wanted.items()
                           if n not in job.current or not same_f32(job.current[n], v))
    if dry_run:
        if job.link.armed:
            job.say("the vehicle is armed (a dry run writes nothing)")
        return job.report("dry_run", dry_run=True)
    if job.link.armed and job.needs_reboot:
        job.say("the vehicle is armed and the custom orientation needs a reboot: disarm it "
                "before pushing", logging.ERROR)
        return job.report("refused", refused_because="armed")
    job.backup = dict(job.current)
    if job.link.armed:  # what write_all_armed touches beside the calibration, backed up too
        extra = [use_param(i) for i in sorted({compass_of(n) for n in job.wanted} - {None})
                 if i is not None] + [YAW_SOURCE]
        job.backup.update(await job.read([n for n in extra if n not in job.backup]))
    await job.write_backup()
    await job.fresh_heartbeat(max_age_s=None)  # armed meanwhile? a heartbeat right before
    if (armed_why := job.armed_refusal()) is not None:
        job.say(armed_why, logging.ERROR)
        return job.report("refused", refused_because="armed")
    job.armed_push = bool(job.link.armed)
    if job.armed_push:
        job.say(f"armed in an allowed mode ({mode_names(job.armed_modes)}): writing compass by "
                "compass")
    why = await (job.write_all_armed() if job.armed_push else job.write_all())
    if why is not None and not job.written:
        job.say(f"push stopped before any write: {why}", logging.ERROR)
        return job.report("refused", refused_because="armed" if "armed" in why else why)
    if why is None:
        changed = list(job.wanted)
        bad = await job.verify(changed, {n: job.results[n].wanted if n in job.results
                                         else job.wanted[n] for n in changed})
        if bad:
            why = "read-back differs for " + ", ".join(bad)
    if why is not None:
        job.say(f"push stopped: {why}; rolling back", logging.ERROR)
        rollback, doubt = await job.rollback()
        if doubt:
            job.say("could not verify the rollback of " + ", ".join(doubt), logging.ERROR)
            return job.report("failed", rollback=rollback, in_doubt=doubt)
        if rollback:
            job.say("rolled back and verified: the vehicle has its old values")
        return job.report("rolled_back", rollback=rollback)
    if not job.written:
        job.say("the vehicle already has these values")
    if job.needs_reboot:
        if reboot and job.written:
            changed_at_boot = await job.reboot_and_wait()
            if changed_at_boot:
                return job.report("failed", in_doubt=tuple(changed_at_boot))
        elif job.written:
            job.say("the custom orientation takes effect after a reboot of the vehicle "
                    "(--reboot does it)")
    return job.report("verified")


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


# --- inputs ------------------------------------------------------------------------------------

def load_push_params(path: Path, *, force: bool = False) -> dict[str, float]:
    """Parameters of a calibration.json (the ``ardupilot_params`` of each compass to change) or
    a .param file. Compass by compass: one that keeps its current calibration (``vehicle``
    ``decision`` "keep") or whose own ``status`` is not "ok" is left alone (said in the log);
    :class:`PushRefused` when none is left, unless ``force`` (which pushes the not-ok ones)."""
    if path.suffix.lower() != ".json":
        return ardupilot.read_param_file(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise PushInputError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}"
                             ) from exc
    except json.JSONDecodeError as exc:
        raise PushInputError(f"{path}: not JSON: {exc}") from exc
    compasses = data.get("compasses") if isinstance(data, dict) else None
    if not isinstance(compasses, list) or not compasses:
        raise PushInputError(f"{path}: no \"compasses\" list: not a calibration.json")
    status = data.get("status")
    out: dict[str, float] = {}
    left: list[str] = []
    for k, compass in enumerate(compasses):
        params = compass.get("ardupilot_params") if isinstance(compass, dict) else None
        if not isinstance(params, dict):
            raise PushInputError(f"{path}: compasses[{k}] has no \"ardupilot_params\"")
        which = f"compass {compass.get('index', k + 1)}"
        vehicle = compass.get("vehicle") if isinstance(compass.get("vehicle"), dict) else {}
        if vehicle.get("decision") == "keep":
            left.append(f"{which}: keeps its current calibration")
            continue
        own = compass.get("status", status)
        if own != "ok" and not force:
            why = compass.get("status_reason")
            left.append(f"{which}: status {own!r}" + (f" ({why})" if why else ""))
            continue
        for name, value in params.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) \
                    or not math.isfinite(value):
                raise PushInputError(f"{path}: {name} = {value!r} is not a finite number")
            out[str(name).upper()] = float(value)
    wide = data.get("vehicle") if isinstance(data.get("vehicle"), dict) else {}
    if out and isinstance(wide.get("written_params"), dict):  # --set-primary, --write-declination
        out.update({str(k).upper(): float(v) for k, v in wide["written_params"].items()
                    if isinstance(v, (int, float)) and math.isfinite(v)})
    for why in left:
        log.warning("left alone: %s", why)
    if not out and left:
        raise PushRefused(f"{path}: nothing to push: " + "; ".join(left) + (
            "" if status == "ok" else " (--force pushes a compass that is not ok)"))
    if not out:
        raise PushInputError(f"{path}: no parameters to push")
    return out


class PushRefused(ValueError):
    """The input is readable but must not be pushed (calibration status not ok)."""


# --- command line ------------------------------------------------------------------------------

def _byte(low: int) -> Any:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not low <= v <= 255:
            raise argparse.ArgumentTypeError(f"expected {low}..255, got {v}")
        return v
    return parse


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def add_push_parser(subparsers: Any) -> argparse.ArgumentParser:
    """``companion push CALIBRATION --connect URL [...]`` on a ``add_subparsers()`` object."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "push", help="write a calibration's COMPASS_* parameters to the vehicle (verified, "
                     "with backup and rollback)",
        description="Write a calibration's parameters to an ArduPilot vehicle: refuses while "
                    "armed, backs the old values up, checks every echo, rolls back on failure.")
    p.add_argument("calibration", type=Path,
                   help="calibration.json (status must be ok) or a .param file")
    p.add_argument("--connect", required=True, metavar="URL",
                   help="tcp:HOST:PORT, udpin:ADDR:PORT, udpout:HOST:PORT or /dev/ttyX[,BAUD]")
    p.add_argument("--dry-run", action="store_true",
                   help="show what would change; write nothing (no files either)")
    p.add_argument("--reboot", action="store_true",
                   help="reboot the vehicle after a verified push that needs it "
                        "(custom orientation)")
    p.add_argument("--backup-dir", type=Path, metavar="DIR",
                   help="where backup-*.param and push-*.json go (default: beside the input)")
    p.add_argument("--source-system", type=_byte(1), default=1, metavar="N",
                   help="our MAVLink system id (default 1)")
    p.add_argument("--source-component", type=_byte(0), default=191, metavar="N",
                   help="our MAVLink component id (default 191, onboard computer)")
    p.add_argument("--timeout", type=_seconds, default=10.0, metavar="S",
                   help="seconds to wait for the vehicle's heartbeat (default 10)")
    p.add_argument("--force", action="store_true",
                   help="push a calibration whose status is not ok")
    add_armed_modes_argument(p)
    add_signing_argument(p)
    return p


def _modes(text: str) -> frozenset[int]:
    try:
        return parse_modes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_armed_modes_argument(p: argparse.ArgumentParser, flag: str = "--armed-modes") -> None:
    p.add_argument(flag, type=_modes, default=frozenset(), metavar="MODE,MODE",
                   help="push while armed when the vehicle is in one of these Rover modes "
                        "(e.g. MANUAL,HOLD): compass by compass, each out of use while written, "
                        "then an EKF yaw reset; never a custom orientation (default: disarmed "
                        "only)")


def config_from_args(args: argparse.Namespace) -> PushConfig:
    path = Path(args.calibration)
    return PushConfig(
        calibration_path=path, endpoint=parse_endpoint(args.connect),
        dry_run=bool(args.dry_run), reboot=bool(args.reboot),
        backup_dir=Path(args.backup_dir) if args.backup_dir else path.parent,
        source_system=args.source_system, source_component=args.source_component,
        timeouts=PushTimeouts(heartbeat_s=args.timeout), force=bool(getattr(args, "force", False)),
        signing_key=signing_key_from(getattr(args, "signing_key", None)),
        armed_modes=getattr(args, "armed_modes", frozenset()))


async def run(config: PushConfig, params: Mapping[str, float]) -> PushReport:
    """Connect, wait for the vehicle, push. The first SIGINT/SIGTERM stops the push between two
    writes (and rolls back); a second one abandons it."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    task = asyncio.current_task()

    def on_signal() -> None:
        if stop.is_set() and task is not None:
            task.cancel()
            return
        log.warning("stopping after the current write and rolling back (again to abandon)")
        stop.set()

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass
    try:
        async with MavlinkLink(config.endpoint, source_system=config.source_system,
                               source_component=config.source_component,
                               signing_key=config.signing_key) as link:
            await link.wait_vehicle(config.timeouts.heartbeat_s)
            return await push(link, params, backup_dir=config.backup_dir,
                              dry_run=config.dry_run, reboot=config.reboot,
                              timeouts=config.timeouts, stop=stop,
                              armed_modes=config.armed_modes)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def _fmt(value: float | None) -> str:
    return "-" if value is None else ardupilot.format_param_value(value)


def format_report(report: PushReport) -> str:
    """The table (name, old, new, status) and what happened, for stdout."""
    rows = [("NAME", "OLD", "NEW", "STATUS")]
    rows += [(c.name, _fmt(c.old), _fmt(c.new), c.status) for c in report.params]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    if report.rollback:
        lines += ["", "rollback:"]
        lines += [f"  {c.name} -> {_fmt(c.new)}: {c.status}" for c in report.rollback]
    lines.append("")
    vehicle = f"vehicle {report.vehicle[0]}/{report.vehicle[1]}" if report.vehicle else "vehicle"
    why = f": {report.refused_because}" if report.refused_because else ""
    lines.append(f"push {report.status.upper().replace('_', ' ')}{why} ({vehicle} on "
                 f"{report.endpoint})")
    if report.in_doubt:
        lines.append("IN DOUBT (check these on the vehicle): " + ", ".join(report.in_doubt))
    lines += [f"  {m}" for m in report.messages]
    if report.backup_path:
        lines.append(f"backup: {report.backup_path}")
    if report.report_path:
        lines.append(f"report: {report.report_path}")
    return "\n".join(lines)


def run_push(args: argparse.Namespace) -> int:
    """``companion push``: 0 verified / dry run; 1 rolled back, refused or failed; 2 bad input
    or no vehicle. Errors are one line on stderr."""
    def error(text: str, code: int = EXIT_INPUT) -> int:
        print(f"companion: error: {text}", file=sys.stderr)
        return code

    try:
        config = config_from_args(args)
        params = load_push_params(config.calibration_path, force=config.force)
    except PushRefused as exc:
        print(f"companion: refused: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except (EndpointError, ardupilot.ParamError, PushInputError) as exc:
        return error(str(exc))
    try:
        report = asyncio.run(run(config, params))
    except LinkTimeout as exc:
        return error(str(exc))
    except (LinkError, PushInputError, ValueError) as exc:
        return error(str(exc))
    except OSError as exc:
        return error(f"{exc.strerror or exc}: {exc.filename or ''}".rstrip(": "))
    except (KeyboardInterrupt, asyncio.CancelledError):
        print("companion: push abandoned: check the vehicle's parameters", file=sys.stderr)
        return 130
    print(format_report(report))
    return EXIT_OK if report.status in ("verified", "dry_run") else EXIT_FAILED
