"""Real ArduPilot SITL (ArduRover, motorboat) for tests and benchmarks, from ../shared/ardupilot-sitl.

::

    with ArduPilotSitl.start(tmp_path, speedup=10) as sitl:     # skips the test where absent
        async with Gcs(sitl) as gcs:                            # a ground station on SERIAL1
            await gcs.set_params({"SIM_MAG1_OFS_X": 60.0})
            await gcs.arm(); gcs.drive(steer=1620, throttle=1545)
            truth = await gcs.record(span_s=60.0)               # SIMSTATE beside the compasses

- Each simulator takes its own ``SITL_INSTANCE`` (ports 5760 + 10·N, ...), held by a lock file
  so that several test sessions on one machine never share ports; it runs in its own process
  group, killed at the end (SITL also exits when its parent dies).
- Waits are for events (a port that listens, a heartbeat, a parameter echo) with generous limits:
  the machine may be loaded.
- ``--serial0 tcp:0`` starts the simulation without waiting for a client on SERIAL0 (the flag
  survives a reboot), so the ground station on SERIAL1 can set it up before the companion comes.
- The truth for a compass's heading: SITL's own DataFlash log (``logs/*.BIN``, written while
  armed): SIM (the simulator's attitude, SIMSTATE's, 50 Hz, stamped) and MAG (each compass's
  published field, int16 mG, with ``S``, the moment it was read). The field read at ``S`` is
  the mean of the 100 Hz samples since the read before (AP_Compass_SITL::_timer,
  AP_Compass_Backend::accumulate_sample/drain_accumulated_samples), 50 ms before ``S``
  (``MAG_LAG_S``). Over MAVLink the moment is not known: the message repeating a value is sent
  0–100 ms after the read, a phase that differs from run to run and across a reboot, and
  SIMSTATE has no stamp of its own; at the 21°/s of the circles that made 0.1–1.8° of
  heading "error" of an exact compass (benchmarks/sitl_truth.py). :meth:`Gcs.record` stays
  for what needs no such timing (the EKF's yaw against SIMSTATE).
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion import ardupilot, frames
from companion.link.mavlink import MavlinkLink, mavlink
from companion.link.params import ParamClient

ROOT = Path(__file__).resolve().parents[2]
SITL_DIR = Path(os.environ.get("ARDUPILOT_SITL_DIR", ROOT.parent / "shared" / "ardupilot-sitl"))
START_SCRIPT = SITL_DIR / "start-motorboat"
START_TIMEOUT_S = 60.0  # for the ports to listen (a loaded machine: generous)
GCS_SYSTEM = 255  # SYSID_MYGCS: ArduPilot takes RC overrides only from its ground station
FORCE_ARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm/disarm whatever the checks say
MAG_LAG_S = 0.05  # the field read at MAG.S is the mean of the 10 ms samples of the 100 ms before

# A moderate sea (about ±8° pitch heading into it: README there) and circles (RC override)
WAVES = {"SIM_WAVE_ENABLE": 1.0, "SIM_WAVE_AMP": 2.0, "SIM_WAVE_LENGTH": 40.0,
         "SIM_WAVE_SPEED": 1.5, "SIM_WAVE_DIR": 45.0}
CIRCLE = {"steer": 1620, "throttle": 1545}


def unavailable() -> str | None:
    """Why real SITL cannot run here (the reason to skip with), or None."""
    if not START_SCRIPT.exists():
        return f"real ArduPilot SITL not found at {SITL_DIR} (see the common brief)"
    if not os.access(START_SCRIPT, os.X_OK) or not os.access(SITL_DIR / "ardurover", os.X_OK):
        return f"{SITL_DIR}/start-motorboat or ardurover is not executable"
    return None


def _free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass
class ArduPilotSitl:
    """One running simulator; ``port`` is SERIAL0 (the companion's), ``gcs_port`` SERIAL1."""

    workdir: Path
    speedup: float
    instance: int
    extra: tuple[str, ...] = ()
    proc: subprocess.Popen[bytes] | None = None
    _lock: Any = field(default=None, repr=False)
    restarts: int = 0

    @property
    def port(self) -> int:
        return 5760 + 10 * self.instance

    @property
    def gcs_port(self) -> int:
        return 5762 + 10 * self.instance

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    @property
    def gcs_url(self) -> str:
        return f"tcp:127.0.0.1:{self.gcs_port}"

    @property
    def log_path(self) -> Path:
        return self.workdir / "sitl.out"

    def dataflash_logs(self) -> list[Path]:
        """SITL's DataFlash logs so far, oldest first (a new one at every boot)."""
        return sorted((self.workdir / "logs").glob("*.BIN"))

    @classmethod
    @contextlib.contextmanager
    def start(cls, workdir: Path, *, speedup: float = 10.0,
              extra: tuple[str, ...] = ()) -> Iterator[ArduPilotSitl]:
        """Start SITL in ``workdir`` on a free instance; stop it (its process group) at the
        end. Skips the calling test with the reason when SITL is absent."""
        import pytest

        why = unavailable()
        if why is not None:
            pytest.skip(why)
        sitl = cls(workdir, speedup, -1, extra)
        sitl._take_instance()
        try:
            sitl.launch()
            yield sitl
        finally:
            sitl.stop()
            sitl._release_instance()

    def _take_instance(self) -> None:
        for n in range(20, 90):
            lock = open(f"/tmp/companion-ardupilot-sitl-{n}.lock", "w")  # noqa: SIM115
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                lock.close()
                continue
            if all(_free(5760 + 10 * n + k) for k in (0, 2, 3)):
                self.instance, self._lock = n, lock
                return
            lock.close()
        raise RuntimeError("no free SITL instance (ports 5960..6653)")

    def _release_instance(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def launch(self) -> None:
        """Start the simulator and wait until SERIAL0 and SERIAL1 listen."""
        assert self.proc is None or self.proc.poll() is not None
        self.workdir.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "SITL_INSTANCE": str(self.instance)}
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(
                [str(START_SCRIPT), str(self.workdir), f"{self.speedup:g}", "--serial0", "tcp:0",
                 *self.extra], env=env, stdout=out, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"SITL exited ({self.proc.returncode}): "
                                   f"{self.log_path.read_text(errors='replace')[-2000:]}")
            if not _free(self.port) and not _free(self.gcs_port):
                return
            time.sleep(0.05)
        raise RuntimeError(f"SITL did not listen on {self.port}/{self.gcs_port} within "
                           f"{START_TIMEOUT_S:g} s: {self.log_path.read_text()[-2000:]}")

    def kill(self) -> None:
        """Kill the simulator's process group at once (a crash, not a shutdown)."""
        self._signal_group(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(30.0)

    def restart(self) -> None:
        """A fresh simulator on the same ports (``-w``: from the defaults again)."""
        self.kill()
        self.restarts += 1
        self.launch()

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self._signal_group(signal.SIGTERM)
        try:
            self.proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._signal_group(signal.SIGKILL)
            self.proc.wait(10.0)

    def _signal_group(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)  # the group we started (start_new_session)


@dataclass
class Truth:
    """SIMSTATE (the simulator's attitude) and per compass the published field (body FRD, mG)
    with the moment it was read: from SITL's DataFlash log (:meth:`from_dataflash`, exact), or
    as the ground station saw them (:meth:`Gcs.record`: SIMSTATE on the ATTITUDE clock, the
    field stamped by the message that changed it, a phase off by up to 100 ms)."""

    t_s: np.ndarray  # (N,) boot s of each SIMSTATE
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    ekf_yaw_rad: np.ndarray  # ATTITUDE.yaw beside it
    mags: dict[int, tuple[np.ndarray, np.ndarray]]  # index -> (t_s (M,), field_mG (M, 3))

    @classmethod
    def from_dataflash(cls, path: Path, t0_s: float = -math.inf, t1_s: float = math.inf
                       ) -> Truth:
        """SIM, ATT and MAG of SITL's DataFlash log ``path`` between boot times ``t0_s`` and
        ``t1_s`` (a compass's moment: MAG.S, when it was read; ATT: the EKF, beside SIM)."""
        from pymavlink import DFReader

        log = DFReader.DFReader_binary(str(path), zero_time_base=True)
        sim: list[tuple[float, float, float, float]] = []
        att: list[tuple[float, float]] = []
        mags: dict[int, dict[float, tuple[float, float, float]]] = {1: {}, 2: {}, 3: {}}
        while (m := log.recv_match(type=["SIM", "ATT", "MAG"])) is not None:
            kind = m.get_type()
            if kind == "SIM":
                sim.append((m.TimeUS * 1e-6, m.Roll, m.Pitch, m.Yaw))
            elif kind == "ATT":
                att.append((m.TimeUS * 1e-6, m.Yaw))
            elif m.I < 3:
                mags[m.I + 1][m.S * 1e-6] = (float(m.MagX), float(m.MagY), float(m.MagZ))
        s, a = np.array(sim), np.array(att)
        s = s[(s[:, 0] >= t0_s) & (s[:, 0] <= t1_s)]
        rad = np.radians(s[:, 1:])
        ekf = np.interp(s[:, 0], a[:, 0], np.unwrap(np.radians(a[:, 1])))
        out = {}
        for i, v in mags.items():
            t = np.array(sorted(v))
            t = t[(t >= t0_s) & (t <= t1_s)]
            if len(t) > 10:
                out[i] = (t, np.array([v[k] for k in t]))
        return cls(s[:, 0], rad[:, 0], rad[:, 1], rad[:, 2], ekf, out)

    def heading_error_deg(self, index: int, declination_deg: float) -> np.ndarray:
        """Compass ``index``'s tilt-compensated heading plus the declination, minus SIMSTATE's
        yaw, at each reading of its field (degrees, wrapped to ±180); the int16 field taken at
        the middle of its interval (truncated toward zero)."""
        t, b = self.mags[index]
        t, b = t - MAG_LAG_S, ardupilot.dequantise(b)
        ok = (t > self.t_s[0]) & (t < self.t_s[-1])
        t, b = t[ok], b[ok]
        yaw = np.unwrap(self.yaw_rad)
        truth = np.interp(t, self.t_s, yaw)
        roll = np.interp(t, self.t_s, self.roll_rad)
        pitch = np.interp(t, self.t_s, self.pitch_rad)
        mag = frames.heading(b, roll, pitch)
        return frames.wrap_180(np.degrees(mag - truth) + declination_deg)

    def heading_rms_deg(self, index: int, declination_deg: float) -> float:
        e = self.heading_error_deg(index, declination_deg)
        return float(np.sqrt(np.mean(e ** 2)))

    def ekf_yaw_error_deg(self) -> np.ndarray:
        return frames.wrap_180(np.degrees(self.ekf_yaw_rad - self.yaw_rad))

    def heading_span_deg(self) -> float:
        """How much of the circle SIMSTATE's yaw covered (0..360)."""
        bins = np.unique(np.floor(np.degrees(np.mod(self.yaw_rad, 2 * math.pi)) / 10.0))
        return float(len(bins) * 10.0)


MAG_MESSAGES = {"RAW_IMU": 1, "SCALED_IMU2": 2, "SCALED_IMU3": 3}


class Gcs:
    """A ground station (system 255) on the simulator's SERIAL1: parameters, arming, driving
    by RC override, and the truth."""

    def __init__(self, sitl: ArduPilotSitl, *, rate_hz: float = 10.0) -> None:
        self.sitl = sitl
        self.rate_hz = rate_hz
        self.link = MavlinkLink(sitl.gcs_url, source_system=GCS_SYSTEM, source_component=190,
                                connect_timeout_s=10.0)
        self.params = ParamClient(self.link)
        self._drive: asyncio.Task[None] | None = None
        self._rc: tuple[int, int] | None = None

    async def __aenter__(self) -> Gcs:
        await self.link.__aenter__()
        await self.link.wait_vehicle(START_TIMEOUT_S)
        await self.streams()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.stop_driving()
        await self.link.__aexit__(None, None, None)

    async def streams(self) -> None:
        """The truth and the compasses on this channel, and nothing else: SITL's default
        streams at 10x would cost this process (the companion's too) parsing time and the
        simulator's link its room (asked again after a restart by the link itself)."""
        sysid, compid = self.link.vehicle or (1, 1)
        for _ in range(3):
            self.link.send_nowait(self.link.mav.request_data_stream_encode(
                sysid, compid, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
        await self.link.request_streams({"SIMSTATE": self.rate_hz, "ATTITUDE": self.rate_hz,
                                         "RAW_IMU": self.rate_hz, "SCALED_IMU2": self.rate_hz,
                                         "SCALED_IMU3": self.rate_hz, "GPS_RAW_INT": 2.0},
                                        timeout_s=2.0, retries=5)

    async def set_params(self, values: dict[str, float]) -> None:
        for name, value in values.items():
            result = await self.params.set(name, value, retries=10, timeout_s=2.0)
            assert result.ok, (name, value, result)

    async def read(self, names: list[str]) -> dict[str, float]:
        return await self.params.read(names, timeout_s=20.0)

    async def arm(self, arm: bool = True) -> None:
        result = await self.link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                              1.0 if arm else 0.0, FORCE_ARM, timeout_s=2.0,
                                              retries=10)
        assert result == mavlink.MAV_RESULT_ACCEPTED, result
        loop = asyncio.get_running_loop()
        deadline = loop.time() + START_TIMEOUT_S
        while self.link.armed is not arm:
            assert loop.time() < deadline, f"still {'dis' if arm else ''}armed"
            await self.link.wait_heartbeat(START_TIMEOUT_S)

    async def set_mode(self, mode: int) -> None:
        await self.link.send(self.link.mav.set_mode_encode(
            1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode))

    async def wait_gps(self, timeout_s: float = 120.0) -> None:
        """Until a 3D fix, and ArduPilot has its declination from it."""
        with self.link.subscribe("GPS_RAW_INT") as fixes:
            async with asyncio.timeout(timeout_s):
                while (await fixes.get()).fix_type < 3:
                    pass

    def drive(self, steer: int = CIRCLE["steer"], throttle: int = CIRCLE["throttle"]) -> None:
        """RC override of steering (ch 1) and throttle (ch 3), re-sent 10 times a wall second
        (RC_OVERRIDE_TIME is 3 s of the simulator's clock, 0.3 s at 10x)."""
        self._rc = (steer, throttle)
        if self._drive is None or self._drive.done():
            self._drive = asyncio.create_task(self._drive_loop())

    def stop_driving(self) -> None:
        self._rc = None
        if self._drive is not None:
            self._drive.cancel()
            self._drive = None

    async def _drive_loop(self) -> None:
        while self._rc is not None:
            steer, throttle = self._rc
            with contextlib.suppress(Exception):  # the link may be down for a moment
                self.link.send_nowait(self.link.mav.rc_channels_override_encode(
                    1, 1, steer, 0, throttle, 0, 0, 0, 0, 0))
            await asyncio.sleep(0.1)

    async def record(self, span_s: float, timeout_s: float = 300.0) -> Truth:
        """SIMSTATE, ATTITUDE and the compasses over ``span_s`` of the simulator's clock.

        SIMSTATE has no stamp: each takes that of the ATTITUDE sent beside it — the one just
        before it in the stream, or the one just after: whichever order gives the nearer roll
        and pitch over the whole recording (100 ms of waves move them by about a degree)."""
        atts: list[tuple[float, float, float, float]] = []  # t, roll, pitch, yaw
        sims: list[tuple[int, float, float, float]] = []  # index of the next ATTITUDE, r, p, y
        mags: dict[int, list[tuple[float, float, float, float]]] = {1: [], 2: [], 3: []}
        last: dict[int, tuple[int, int, int]] = {}
        start: float | None = None
        with self.link.subscribe("SIMSTATE", "ATTITUDE", *MAG_MESSAGES, maxsize=100000) as box:
            async with asyncio.timeout(timeout_s):
                while True:
                    m = await box.get()
                    kind = m.get_type()
                    if kind == "ATTITUDE":
                        t = m.time_boot_ms * 1e-3
                        start = t if start is None else start
                        if t - start >= span_s:
                            break
                        atts.append((t, m.roll, m.pitch, m.yaw))
                    elif kind == "SIMSTATE":
                        sims.append((len(atts), m.roll, m.pitch, m.yaw))
                    elif kind in MAG_MESSAGES:
                        index = MAG_MESSAGES[kind]
                        v = (m.xmag, m.ymag, m.zmag)
                        if last.get(index) != v:  # a new value of the compass
                            last[index] = v
                            t = (m.time_usec * 1e-6 if kind == "RAW_IMU"
                                 else m.time_boot_ms * 1e-3)
                            mags[index].append((t, *map(float, v)))
        def pairs(offset: int) -> list[tuple[float, float, float, float, float]]:
            return [(atts[k][0], r, p, y, atts[k][3]) for nxt, r, p, y in sims
                    if 0 <= (k := nxt + offset) < len(atts)]

        def misfit(rows: list[tuple[float, float, float, float, float]]) -> float:
            by_t = {a[0]: a for a in atts}
            return float(np.median([abs(by_t[t][1] - r) + abs(by_t[t][2] - p)
                                    for t, r, p, _, _ in rows]))

        # one order for the whole recording (per SIMSTATE the EKF's own error would decide)
        rows = min((pairs(-1), pairs(0)), key=misfit)
        rows.sort()
        arr = np.array(rows)
        _, first = np.unique(arr[:, 0], return_index=True)  # one SIMSTATE per stamp
        arr = arr[first]
        return Truth(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4],
                     {i: (np.array([r[0] for r in v]), np.array([r[1:] for r in v]))
                      for i, v in mags.items() if len(v) > 10})


def injected_errors() -> dict[str, float]:
    """A disturbed compass 1 (hard and soft iron, symmetric: a SIM_MAG matrix is) — all three
    DIA set, else SITL ignores the matrix — and compasses 2 and 3 left exact."""
    return {"SIM_MAG1_OFS_X": 60.0, "SIM_MAG1_OFS_Y": -45.0, "SIM_MAG1_OFS_Z": 30.0,
            "SIM_MAG1_DIA_X": 1.06, "SIM_MAG1_DIA_Y": 0.95, "SIM_MAG1_DIA_Z": 1.02,
            "SIM_MAG1_ODI_X": 0.03, "SIM_MAG1_ODI_Y": -0.02, "SIM_MAG1_ODI_Z": 0.01}


class CompanionProcess:
    """``companion run ARGS`` in its own process (its own share of the CPU, as beside a real
    vehicle); its output lines collected as they come."""

    def __init__(self, *args: str, cwd: Path = ROOT) -> None:
        import sys
        import threading

        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "companion", "run", *args], cwd=cwd,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     stdin=subprocess.DEVNULL)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def said(self, text: str) -> list[str]:
        return [line for line in list(self.lines) if text in line]

    async def wait_for(self, *texts: str, timeout_s: float) -> str:
        """The first output line holding one of ``texts``; AssertionError after ``timeout_s``
        or when the process ends first."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            for line in list(self.lines):
                if any(t in line for t in texts):
                    return line
            if self.proc.poll() is not None and not self._reader.is_alive():
                raise AssertionError(f"companion exited ({self.proc.returncode}) before "
                                     f"{texts}: " + "\n".join(self.lines[-20:]))
            assert loop.time() < deadline, f"no {texts} within {timeout_s:g} s: " + \
                "\n".join(self.lines[-20:])
            await asyncio.sleep(0.2)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(60.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(10.0)
        self._reader.join(10.0)
        return code
