"""What ArduPilot Rover (a boat, FRAME_CLASS 2) does on its MAVLink link, on a simulated clock.

:class:`Simulator` is the whole vehicle: it owns the ship (:mod:`sitl.ship`), the compasses
(:mod:`sitl.sensors`) and the autopilot state (parameters, message intervals, armed state, boot
clock, EKF yaw), takes decoded MAVLink messages in :meth:`Simulator.receive` and returns the
packets it sends, time-stamped, from :meth:`Simulator.advance`. No sockets and no wall clock:
the live server and the tlog writer (:mod:`sitl.server`) are two drivers of this one code path.

Behaviour copied from ArduPilot (GCS_Common, GCS_Param, GCS_MAVLink_Parameters, AP_Compass):

- streams: Rover's default of 1 Hz per stream (SRx_* defaults); REQUEST_DATA_STREAM sets all
  messages of a stream, MAV_CMD_SET_MESSAGE_INTERVAL one message (0 = default, -1 = off);
  intervals are whole milliseconds; everything returns to the defaults on reboot;
- parameters: PARAM_VALUE carries the float of the value with its AP type; integers are set as
  ``int(value ± 0.01)`` saturated to the type; unknown names are ignored without an answer;
  COMPASS_DEV_ID* are read-only (the old value is echoed with a STATUSTEXT); the CUST_ROT1/2_*
  group is hidden while CUST_ROT_ENABLE is 0; replies to PARAM_SET and to a by-name read carry
  param_index 65535 (-1);
- compass: the published field is ``CompassCorrection.apply(r_s)`` with the current offsets,
  DIA/ODI and SCALE but with the orientation-related parameters (COMPASS_ORIENTn,
  AHRS_ORIENTATION, CUST_ROT*) as they were at boot (an external compass takes COMPASS_ORIENTn
  alone, an internal one AHRS_ORIENTATION alone: AP_Compass_Backend::rotate_field); at boot
  the drivers set COMPASS_EXTERNn to what they detect unless it is 2 (forced); all-zero
  COMPASS_DIAn_* read back as 1 after boot; COMPASS_AUTODEC sets COMPASS_DEC at boot;
- EKF yaw: with ``yaw_source = "compass"`` (EK3_SRC1_YAW 1) the yaw is pulled towards the
  tilt-compensated heading of the primary compass plus COMPASS_DEC by a first-order filter
  (``ekf_yaw_tau_s``), so it carries the compass deviation; with ``"true"`` (EK3_SRC1_YAW 2)
  it is the true heading plus noise;
- signing (GCS_Signing.cpp), with ``signing_key``: every packet sent is signed (link id 0); a
  frame received unsigned, wrongly signed or replayed is ignored, except RADIO_STATUS and RADIO
  (``accept_unsigned_callback``: a SiK radio cannot sign); counted in ``signing_rejected``.
  ArduPilot also accepts anything on channel 0 (USB; SERIAL0 = tcp:5760 in its SITL): not
  copied, every client here must sign. The timestamp starts at the simulated clock; the driver
  raises it to its clock (:meth:`Simulator.update_signing_timestamp`, ArduPilot's at GPS lock).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from operator import itemgetter
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion import frames, geomag
from companion.ardupilot import CompassCorrection, ParamError
from companion.ardupilot import names as compass_param_names
from companion.link.signing import SigningParser, new_signing, raise_timestamp
from sitl import sensors
from sitl.scenario import Scenario
from sitl.ship import ShipAttitude, ShipModel, body_rates, integrate_track

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
MAV = mavlink2

# what ArduPilot accepts unsigned once signing is set up (GCS_Signing.cpp accept_list)
ACCEPT_UNSIGNED = frozenset({MAV.MAVLINK_MSG_ID_RADIO_STATUS, MAV.MAVLINK_MSG_ID_RADIO})


def accept_unsigned(mav: Any, msg_id: int) -> bool:
    """ArduPilot's ``accept_unsigned_callback`` (minus its channel-0 exemption)."""
    return msg_id in ACCEPT_UNSIGNED


# --- parameters ------------------------------------------------------------------------------

INT8, INT16, INT32, REAL32 = (MAV.MAV_PARAM_TYPE_INT8, MAV.MAV_PARAM_TYPE_INT16,
                              MAV.MAV_PARAM_TYPE_INT32, MAV.MAV_PARAM_TYPE_REAL32)
_INT_LIMITS = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-2**31, 2**31 - 1)}
SITL_DEV_IDS = (97539, 131874, 263178)  # what ArduPilot SITL reports for its three compasses
PARAM_INDEX_NONE = 65535  # -1 as the uint16 param_index


@dataclass(frozen=True)
class ParamDef:
    name: str
    type: int  # MAV_PARAM_TYPE
    default: float
    read_only: bool = False
    boot: bool = False  # read at boot only (orientation); see Simulator docstring
    enabled_by: str | None = None  # hidden while this parameter is 0


def _param_defs() -> dict[str, ParamDef]:
    defs: list[ParamDef] = []

    def add(name: str, type_: int, default: float, **kw: Any) -> None:
        defs.append(ParamDef(name, type_, float(default), **kw))

    for i, dev_id in zip((1, 2, 3), SITL_DEV_IDS):
        n, k = compass_param_names(i), "" if i == 1 else str(i)
        for axis in "XYZ":
            add(n["ofs"] + axis, REAL32, 0.0)
            add(n["dia"] + axis, REAL32, 0.0)
            add(n["odi"] + axis, REAL32, 0.0)
            add(f"COMPASS_MOT{k}_{axis}", REAL32, 0.0)
        add(n["scale"], REAL32, 0.0)
        add(n["orient"], INT8, 0)  # AP_Compass reads it every sample
        add(n["external"], INT8, 1)
        add(n["dev_id"], INT32, dev_id, read_only=True)
        add(f"COMPASS_USE{k}", INT8, 1)
        add(f"COMPASS_PRIO{i}_ID", INT32, dev_id)
    for name, type_, default in (
            ("COMPASS_ENABLE", INT8, 1), ("COMPASS_DEC", REAL32, 0.0),
            ("COMPASS_AUTODEC", INT8, 1), ("COMPASS_LEARN", INT8, 0),
            ("COMPASS_MOTCT", INT8, 0), ("COMPASS_OFFS_MAX", INT16, 1800),
            ("COMPASS_CAL_FIT", REAL32, 16.0), ("COMPASS_AUTO_ROT", INT8, 2),
            ("COMPASS_DISBLMSK", INT32, 0), ("COMPASS_FLTR_RNG", INT8, 0),
            ("COMPASS_OPTIONS", INT16, 0),
            ("AHRS_EKF_TYPE", INT8, 3), ("AHRS_GPS_USE", INT8, 1), ("AHRS_RP_P", REAL32, 0.2),
            ("AHRS_YAW_P", REAL32, 0.2), ("AHRS_TRIM_X", REAL32, 0.0),
            ("AHRS_TRIM_Y", REAL32, 0.0), ("AHRS_TRIM_Z", REAL32, 0.0),
            ("AHRS_WIND_MAX", INT8, 0),
            ("EK3_ENABLE", INT8, 1), ("EK3_SRC1_YAW", INT8, 2), ("EK3_SRC1_POSXY", INT8, 3),
            ("EK3_SRC1_VELXY", INT8, 3), ("EK3_SRC1_POSZ", INT8, 1), ("EK3_SRC1_VELZ", INT8, 3),
            ("EK3_MAG_CAL", INT8, 2), ("EK3_MAG_M_NSE", REAL32, 0.05),
            ("EK3_YAW_M_NSE", REAL32, 0.5),
            ("ARMING_CHECK", INT32, 1), ("ARMING_REQUIRE", INT8, 1),
            ("FRAME_CLASS", INT8, 2), ("FRAME_TYPE", INT8, 0), ("INITIAL_MODE", INT8, 0),
            ("GPS_TYPE", INT8, 1), ("GPS_TYPE2", INT8, 0), ("GPS_AUTO_SWITCH", INT8, 1),
            ("SYSID_THISMAV", INT16, 1), ("SYSID_MYGCS", INT16, 255),
            ("STAT_BOOTCNT", INT16, 1)):
        add(name, type_, default)
    add("AHRS_ORIENTATION", INT8, 0)
    add("CUST_ROT_ENABLE", INT8, 0, boot=True)
    for slot in (1, 2):
        for axis in ("ROLL", "PITCH", "YAW"):
            add(f"CUST_ROT{slot}_{axis}", REAL32, 0.0, boot=True, enabled_by="CUST_ROT_ENABLE")
    return {d.name: d for d in sorted(defs, key=lambda d: d.name)}


PARAM_DEFS: dict[str, ParamDef] = _param_defs()


def coerce_param(definition: ParamDef, value: float) -> float:
    """The value ArduPilot stores for ``value`` (AP_Param::set_float), as a float."""
    if definition.type == REAL32:
        return float(np.float32(value))
    lo, hi = _INT_LIMITS[definition.type]
    v = min(max(value + (0.01 if value >= 0 else -0.01), lo), hi)
    return float(int(v))


class ParamStore:
    """The vehicle's parameter values (kept across simulated reboots)."""

    def __init__(self, values: Mapping[str, float] | None = None) -> None:
        self._values = {n: coerce_param(d, d.default) for n, d in PARAM_DEFS.items()}
        for name, value in (values or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def visible(self, name: str) -> bool:
        d = PARAM_DEFS.get(name)
        return d is not None and (d.enabled_by is None or self._values[d.enabled_by] != 0)

    def names(self) -> list[str]:
        """Visible parameters in PARAM_REQUEST_LIST order."""
        return [n for n in self._values if self.visible(n)]

    def set(self, name: str, value: float) -> float:
        """Store ``value`` as ArduPilot would and return what is stored (no access checks)."""
        self._values[name] = coerce_param(PARAM_DEFS[name], float(value))
        return self._values[name]

    def snapshot(self) -> dict[str, float]:
        return dict(self._values)


# --- messages and streams --------------------------------------------------------------------

DEFAULT_STREAM_HZ = 1.0  # AP_MAV_DEFAULT_STREAM_RATE_* for Rover
STREAMS: dict[int, tuple[str, ...]] = {  # GCS_MAVLink_Parameters.cpp, the messages we have
    MAV.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"),
    MAV.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    MAV.MAV_DATA_STREAM_RC_CHANNELS: (),
    MAV.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    MAV.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    MAV.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    MAV.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    MAV.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME",),
}
TELEMETRY: dict[str, int] = {name: getattr(MAV, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "RAW_IMU", "SCALED_IMU2",
    "SCALED_IMU3", "ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD")}
TELEMETRY_BY_ID = {v: k for k, v in TELEMETRY.items()}
ROVER_MODES = {0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW",
               7: "SIMPLE", 8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL",
               15: "GUIDED"}
_MANUAL_INPUT_MODES = {0, 1, 3, 7}
_AUTOPILOT_MODES = {5, 6, 8, 9, 10, 11, 12, 15}
CAPABILITIES = (MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_FTP
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
                | MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
FIRMWARE = (4, 6, 2)  # reported as ArduRover V4.6.2
ARMING_CHECK_ALL, ARMING_CHECK_COMPASS = 1, 4
FORCE_ARM_MAGIC = 21196


def interval_ms_for_request(interval_us: float) -> int:
    """ArduPilot's GCS_MAVLINK::set_message_interval for a positive interval, in ms."""
    if interval_us < 1000:
        return 1
    return int(min(interval_us, 60e6) // 1000)


def interval_ms_for_rate(rate_hz: float) -> int:
    """Message interval of a stream rate (initialise_message_intervals_for_stream); 0 = off."""
    return 0 if rate_hz <= 0 else max(1, int(1000 // rate_hz))


@dataclass
class _Schedule:
    interval_us: int  # 0 = not sent
    next_us: int


@dataclass(frozen=True)
class TruthSample:
    """The simulated world at one instant (noise-free), for tests and reports."""

    unix_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # true heading, wrapped to [-π, π)
    lat_deg: float
    lon_deg: float
    field_ned_mG: Array  # (3,) local field
    field_body_mG: Array  # (3,) B_body
    sensor_mG: Array  # (k, 3) noise-free r_s of each compass (B_body at t - lag)
    published_mG: Array  # (k, 3) correction.apply(sensor_mG) with the current correction


Outgoing = tuple[int, bytes]  # (unix time µs, MAVLink 2 packet)


class Simulator:
    """The boat and its autopilot stepping on a simulated clock (µs since the UNIX epoch)."""

    EKF_STEP_US = 100_000
    EKF_GATE_RAD = math.radians(45.0)
    PARAM_SPACING_US = 2_000  # parameter download pace
    REBOOT_DELAY_US = 100_000  # from the COMMAND_ACK to the reset
    TRACK_HISTORY_S = 120.0

    def __init__(self, scenario: Scenario, seed: int = 0,
                 stream_rates_hz: Mapping[int, float] | None = None,
                 signing_key: bytes | None = None) -> None:
        self.scenario = scenario
        self.seed = seed
        ship_rng, self._mag_rng, self._att_rng, self._ekf_rng, self._gps_rng, ref_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6))
        self.ship = ShipModel.from_config(scenario.ship, scenario.sea, ship_rng)
        self.reference_errors = sensors.ReferenceErrors.from_config(scenario.attitude_error,
                                                                    ref_rng)
        self._gps_yaw_wander = sensors.GaussMarkov.random(
            scenario.gps.yaw_wander_deg, scenario.gps.yaw_correlation_time_s, ref_rng)
        self.compasses = tuple(sensors.CompassTruth.from_config(i + 1, c)
                               for i, c in enumerate(scenario.compasses))
        self._stream_defaults_hz = {s: DEFAULT_STREAM_HZ for s in STREAMS}
        self._stream_defaults_hz.update(stream_rates_hz or {})
        self.params = ParamStore(self._initial_params())
        self._start_us = round(scenario.start_unix_s * 1e6)
        self._t_us = self._start_us
        self._mav = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
        self._signing = None if signing_key is None else new_signing(
            signing_key, allow_unsigned=accept_unsigned, unix_s=self._t_us / 1e6)
        if self._signing is not None:
            self._mav.signing = self._signing
        self.signing_rejected = 0  # frames ignored for a missing or wrong signature
        self._track_t = np.array([0.0])
        self._track_lat = np.array([scenario.ship.lat_deg])
        self._track_lon = np.array([scenario.ship.lon_deg])
        self._replies: list[tuple[int, Any]] = []
        self._param_queue: deque[tuple[int, str, int, int]] = deque()
        self._reboot_at_us: int | None = None
        self._down_until_us: int | None = None
        self._boot_us = self._t_us
        self._last_good: dict[int, CompassCorrection] = {}
        self._builders: dict[str, Callable[[NDArray[np.int64]], list[tuple[int, Any]]]] = {
            "HEARTBEAT": self._heartbeat, "SYS_STATUS": self._sys_status,
            "SYSTEM_TIME": self._system_time, "GPS_RAW_INT": self._gps_raw_int,
            "RAW_IMU": lambda t: self._imu(1, t), "SCALED_IMU2": lambda t: self._imu(2, t),
            "SCALED_IMU3": lambda t: self._imu(3, t), "ATTITUDE": self._attitude,
            "GLOBAL_POSITION_INT": self._global_position_int, "VFR_HUD": self._vfr_hud}
        self._boot(self._t_us, first=True)
        self.initial_params = self.params.snapshot()

    # --- clock and state ----------------------------------------------------------------------

    @property
    def unix_us(self) -> int:
        return self._t_us

    @property
    def elapsed_s(self) -> float:
        """Simulated seconds since the scenario started."""
        return (self._t_us - self._start_us) / 1e6

    @property
    def boot_unix_us(self) -> int:
        """UNIX time (µs) at which the current boot clock read zero."""
        return self._boot_us

    def boot_to_unix_us(self, boot_us: float) -> int:
        return self._boot_us + round(boot_us)

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def rebooting(self) -> bool:
        return self._reboot_at_us is not None or self._down_until_us is not None

    @property
    def sysid(self) -> int:
        return self._mav.srcSystem

    @property
    def signing(self) -> bool:
        """Signing is set up: what is sent is signed, unsigned commands are ignored."""
        return self._signing is not None

    def new_parser(self) -> Any:
        """A parser for one ground station's bytes (``robust_parsing``), checking signatures
        against the vehicle's key: what it rejects comes out as BAD_DATA, which
        :meth:`receive` counts and ignores."""
        return SigningParser(self._signing)

    def update_signing_timestamp(self, unix_s: float) -> None:
        """Raise the signing timestamp to this UNIX time (GCS_MAVLINK::update_signing_timestamp);
        nothing without signing."""
        if self._signing is not None:
            raise_timestamp(self._signing, unix_s)

    def message_interval_us(self, name: str) -> int:
        """Current interval of a telemetry message, 0 when it is not sent."""
        return self._schedule[name].interval_us

    def _sim_s(self, unix_us: Any) -> Array:
        return (np.asarray(unix_us, dtype=np.int64) - self._start_us) / 1e6

    def _initial_params(self) -> dict[str, float]:
        values: dict[str, float] = {}
        for i in range(len(self.compasses) + 1, 4):  # compasses the vehicle did not detect
            values[compass_param_names(i)["dev_id"]] = 0.0
            values[f"COMPASS_PRIO{i}_ID"] = 0.0
        values["EK3_SRC1_YAW"] = 1.0 if self.scenario.yaw_source == "compass" else 2.0
        if self.scenario.gps.dual_antenna:
            values["GPS_TYPE"], values["GPS_TYPE2"] = 17.0, 18.0  # moving-baseline pair
        values.update(self.scenario.params)
        return values

    def _boot(self, origin_us: int, first: bool = False) -> None:
        """Everything ArduPilot does from reset to running (the boot clock starts at origin)."""
        self._boot_us = origin_us
        if not first:
            self.params.set("STAT_BOOTCNT", self.params["STAT_BOOTCNT"] + 1)
        else:  # what the drivers detect: internal (0) or external (1)
            self._detected_external = {c.index: self.params[compass_param_names(c.index)[
                "external"]] != 0 for c in self.compasses}
        for index, external in self._detected_external.items():
            name = compass_param_names(index)["external"]
            if self.params[name] != 2:  # AP_Compass_Backend::set_external: 2 is the user's
                self.params.set(name, float(external))
        sysid = int(self.params["SYSID_THISMAV"])
        self._mav.srcSystem = sysid if 1 <= sysid <= 255 else 1
        self._boot_params = {n: self.params[n] for n, d in PARAM_DEFS.items() if d.boot}
        for c in self.compasses:
            dia = [compass_param_names(c.index)["dia"] + a for a in "XYZ"]
            if all(self.params[n] == 0.0 for n in dia):
                for n in dia:
                    self.params.set(n, 1.0)  # AP_Compass_Backend::correct_field
        if self.params["COMPASS_AUTODEC"] != 0:
            here = geomag.earth_field(self._track_lat[-1], self._track_lon[-1],
                                      self.scenario.ship.alt_m,
                                      geomag.decimal_year(self._t_us / 1e6))
            self.params.set("COMPASS_DEC", math.radians(here.declination_deg))
        self._corrections: dict[int, CompassCorrection] = {}
        self._armed = False
        mode = int(self.params["INITIAL_MODE"])
        self._mode = mode if mode in ROVER_MODES else 0
        self._schedule = self._default_schedule()
        self._param_queue.clear()
        self._ekf_reset()
        major, minor, patch = FIRMWARE
        self._text(MAV.MAV_SEVERITY_INFO, f"ArduRover V{major}.{minor}.{patch} (companion sitl)")
        self._text(MAV.MAV_SEVERITY_INFO, "Frame: BOAT")

    def _default_schedule(self) -> dict[str, _Schedule]:
        schedule = {name: _Schedule(0, self._t_us) for name in TELEMETRY}
        schedule["HEARTBEAT"].interval_us = 1_000_000
        for stream, names in STREAMS.items():
            for name in names:
                ms = interval_ms_for_rate(self._stream_defaults_hz[stream])
                schedule[name].interval_us = ms * 1000
        return schedule

    def _default_interval_us(self, name: str) -> int:
        if name == "HEARTBEAT":
            return 1_000_000
        for stream, names in STREAMS.items():
            if name in names:
                return interval_ms_for_rate(self._stream_defaults_hz[stream]) * 1000
        return 0

    # --- the world ----------------------------------------------------------------------------

    def _extend_track(self, t1_s: float) -> None:
        t0_s = float(self._track_t[-1])
        if t1_s <= t0_s:
            return
        t, lat, lon = integrate_track(self.ship, t0_s, t1_s, float(self._track_lat[-1]),
                                      float(self._track_lon[-1]))
        keep = self._track_t >= t1_s - self.TRACK_HISTORY_S
        keep[-1] = False  # the new grid starts with the last point
        self._track_t = np.concatenate([self._track_t[keep], t])
        self._track_lat = np.concatenate([self._track_lat[keep], lat])
        self._track_lon = np.concatenate([self._track_lon[keep], lon])

    def _position(self, t_s: Array) -> tuple[Array, Array]:
        return (np.interp(t_s, self._track_t, self._track_lat),
                np.interp(t_s, self._track_t, self._track_lon))

    def _field_body_mG(self, t_s: Array) -> Array:
        """B_body (N, 3) mG at sim times (N,) s: local field rotated by the true attitude."""
        att = self.ship.attitude(t_s)
        lat, lon = self._position(t_s)
        year = geomag.decimal_year(self.scenario.start_unix_s + float(t_s[0]))
        b_ned = sensors.local_field_ned_mG(lat, lon, self.scenario.ship.alt_m, year,
                                           self.scenario.anomaly, self.scenario.field_model)
        return frames.earth_to_body(b_ned, att.roll_rad, att.pitch_rad, att.yaw_rad)

    def correction(self, index: int) -> CompassCorrection:
        """COMPASS_* correction in effect for compass ``index`` (boot-time orientation)."""
        corr = self._corrections.get(index)
        if corr is None:
            merged = {**self.params.snapshot(), **self._boot_params}
            try:
                corr = CompassCorrection.from_params(index, merged)
                self._last_good[index] = corr
            except ParamError as exc:  # ArduPilot keeps running: keep the last usable one
                log.warning("compass %d: %s; keeping the previous correction", index, exc)
                corr = self._last_good.get(index, CompassCorrection.identity(index))
            self._corrections[index] = corr
        return corr

    def _mag_float_mG(self, c: sensors.CompassTruth, t_s: Array, rng: np.random.Generator
                      ) -> Array:
        """Published field of compass ``c`` (N, 3) mG before int16 rounding (lag applied)."""
        b_body = self._field_body_mG(t_s - self.scenario.lag_s)
        return self.correction(c.index).apply(c.sample_mG(b_body, rng))

    def truth_at(self, unix_us: float) -> TruthSample:
        """Noise-free state of the world at a recent instant (within TRACK_HISTORY_S)."""
        t = self._sim_s([round(unix_us)])
        att = self.ship.attitude(t)
        lat, lon = self._position(t)
        year = geomag.decimal_year(unix_us / 1e6)
        b_ned = sensors.local_field_ned_mG(lat, lon, self.scenario.ship.alt_m, year,
                                           self.scenario.anomaly, self.scenario.field_model)
        b_body = frames.earth_to_body(b_ned, att.roll_rad, att.pitch_rad, att.yaw_rad)
        b_lag = self._field_body_mG(t - self.scenario.lag_s)
        sensor = np.vstack([c.sensor_field_mG(b_lag) for c in self.compasses])
        published = np.vstack([self.correction(c.index).apply(s[None, :])
                               for c, s in zip(self.compasses, sensor)])
        return TruthSample(unix_us / 1e6, float(att.roll_rad[0]), float(att.pitch_rad[0]),
                           float(frames.wrap_pi(att.yaw_rad[0])), float(lat[0]), float(lon[0]),
                           b_ned[0], b_body[0], sensor, published)

    # --- EKF yaw ------------------------------------------------------------------------------

    def _primary_compass(self) -> sensors.CompassTruth | None:
        for c in self.compasses:
            if self.params["COMPASS_USE" + ("" if c.index == 1 else str(c.index))] != 0:
                return c
        return None

    def _compass_yaw_error(self, t_us: NDArray[np.int64]) -> Array | None:
        """Tilt-compensated compass heading + COMPASS_DEC − true heading (N,) rad."""
        c = self._primary_compass()
        if c is None:
            return None
        t_s = self._sim_s(t_us)
        mag = self._mag_float_mG(c, t_s, self._ekf_rng)
        att = self.ship.attitude(t_s)
        roll, pitch = self._reference_tilt(t_s, att)
        heading = frames.heading(mag, roll, pitch) + self.params["COMPASS_DEC"]
        return frames.wrap_pi(heading - att.yaw_rad)

    def _ekf_reset(self) -> None:
        self._ekf_t_us = self._t_us
        self._ekf_e = 0.0
        if self.scenario.yaw_source == "compass":
            d = self._compass_yaw_error(np.array([self._t_us]))
            self._ekf_e = float(d[0]) if d is not None else 0.0  # aligns yaw to the compass
        self._ekf_hist_t = np.array([self._t_us], dtype=np.int64)
        self._ekf_hist_e = np.array([self._ekf_e])

    def _ekf_advance(self, t1_us: int) -> None:
        if self.scenario.yaw_source != "compass":
            return
        times = np.arange(self._ekf_t_us + self.EKF_STEP_US, t1_us + 1, self.EKF_STEP_US,
                          dtype=np.int64)
        if len(times) == 0:
            return
        d = self._compass_yaw_error(times)
        e = self._ekf_e
        out = np.full(len(times), e)
        if d is not None:
            alpha = 1.0 - math.exp(-self.EKF_STEP_US / 1e6 / self.scenario.ekf_yaw_tau_s)
            for k, dk in enumerate(d.tolist()):
                innovation = (dk - e + math.pi) % (2.0 * math.pi) - math.pi
                if abs(innovation) < self.EKF_GATE_RAD:
                    e += alpha * innovation
                out[k] = e
        self._ekf_e, self._ekf_t_us = e, int(times[-1])
        keep = self._ekf_hist_t >= t1_us - int(self.TRACK_HISTORY_S * 1e6)
        self._ekf_hist_t = np.concatenate([self._ekf_hist_t[keep], times])
        self._ekf_hist_e = np.concatenate([self._ekf_hist_e[keep], out])

    def ekf_yaw_error_rad(self, t_us: Any) -> Array:
        """EKF yaw − true yaw (N,) rad at recent times (0 with the true yaw source)."""
        t = np.atleast_1d(np.asarray(t_us, dtype=np.int64))
        if self.scenario.yaw_source != "compass":
            return np.zeros(len(t))
        return np.interp(t, self._ekf_hist_t, np.unwrap(self._ekf_hist_e))

    # --- stepping -----------------------------------------------------------------------------

    def advance(self, dt_s: float) -> list[Outgoing]:
        """Run the world ``dt_s`` simulated seconds; the packets sent meanwhile, in time order.

        ``advance(0)`` flushes the replies to messages received since the last call.
        """
        end = self._t_us + max(0, round(dt_s * 1e6))
        items: list[tuple[int, Any]] = []
        while True:
            self._events()
            items.extend(self._take_replies())
            if self._t_us >= end:
                break
            stop = min([end] + [x for x in (self._reboot_at_us, self._down_until_us)
                                if x is not None and x > self._t_us])
            items.extend(self._run(self._t_us, stop))
            self._t_us = stop
        return self._pack(items)

    def _events(self) -> None:
        if self._reboot_at_us is not None and self._reboot_at_us <= self._t_us:
            log.info("reboot")
            self._reboot_at_us = None
            self._down_until_us = self._t_us + round(self.scenario.reboot_s * 1e6)
            self._reboot_origin_us = self._t_us
            self._replies.clear()
            self._param_queue.clear()
        if self._down_until_us is not None and self._down_until_us <= self._t_us:
            self._down_until_us = None
            self._boot(self._reboot_origin_us)

    def _take_replies(self) -> list[tuple[int, Any]]:
        out, self._replies = self._replies, []
        return out

    def _run(self, t0_us: int, t1_us: int) -> list[tuple[int, Any]]:
        self._extend_track(float(self._sim_s(t1_us)))
        if self._down_until_us is not None:
            return []
        self._ekf_advance(t1_us)
        items: list[tuple[int, Any]] = []
        while self._param_queue and self._param_queue[0][0] < t1_us:
            t, name, index, count = self._param_queue.popleft()
            items.append((max(t, t0_us), self._param_value(name, index, count)))
        for name, s in self._schedule.items():
            if s.interval_us <= 0:
                continue
            s.next_us = max(s.next_us, t0_us)
            if s.next_us >= t1_us:
                continue
            times = np.arange(s.next_us, t1_us, s.interval_us, dtype=np.int64)
            s.next_us = int(times[-1]) + s.interval_us
            items.extend(self._builders[name](times))
        return items

    def _pack(self, items: list[tuple[int, Any]]) -> list[Outgoing]:
        items.sort(key=itemgetter(0))
        out = []
        mav = self._mav
        for t, msg in items:
            out.append((t, msg.pack(mav)))
            mav.seq = (mav.seq + 1) % 256
        return out

    # --- telemetry builders: times (N,) unix µs -> [(time, message)] ---------------------------

    def _boot_ms(self, t_us: NDArray[np.int64]) -> list[int]:
        return ((t_us - self._boot_us) // 1000).tolist()

    def _heartbeat(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._mode in _MANUAL_INPUT_MODES:
            base |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self._mode in _AUTOPILOT_MODES:
            base |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        if self._armed:
            base |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        status = MAV.MAV_STATE_STANDBY if self._mode == 4 else MAV.MAV_STATE_ACTIVE
        msg = MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_SURFACE_BOAT,
                                            MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self._mode,
                                            status, 3)
        return [(t, msg) for t in t_us.tolist()]

    def _system_time(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        return [(t, MAV.MAVLink_system_time_message(t, b))
                for t, b in zip(t_us.tolist(), self._boot_ms(t_us))]

    def _sys_status(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        sensors_bits = (MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                        | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG | MAV.MAV_SYS_STATUS_SENSOR_GPS
                        | MAV.MAV_SYS_STATUS_AHRS | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        msg = MAV.MAVLink_sys_status_message(sensors_bits, sensors_bits, sensors_bits, 150,
                                             12600, -1, -1, 0, 0, 0, 0, 0, 0)
        return [(t, msg) for t in t_us.tolist()]

    def _imu(self, index: int, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        if index > len(self.compasses):
            return []
        t_s = self._sim_s(t_us)
        att = self.ship.attitude(t_s)
        acc = np.round(sensors.specific_force_mG(att.roll_rad, att.pitch_rad)).astype(int)
        gyro = np.round(1000.0 * body_rates(att)).astype(int)
        mag_f = self._mag_float_mG(self.compasses[index - 1], t_s, self._mag_rng)
        mag = sensors.quantise_int16(mag_f).tolist()
        rows = zip(t_us.tolist(), acc.tolist(), gyro.tolist(), mag)
        if index == 1:
            return [(t, MAV.MAVLink_raw_imu_message(t - self._boot_us, *a, *g, *m, 0, 4500))
                    for t, a, g, m in rows]
        cls = MAV.MAVLink_scaled_imu2_message if index == 2 else MAV.MAVLink_scaled_imu3_message
        return [(t, cls((t - self._boot_us) // 1000, *a, *g, *m, 4500)) for t, a, g, m in rows]

    def _reported_attitude(self, t_us: NDArray[np.int64]) -> tuple[Array, Array, Array, Array]:
        """Roll, pitch, yaw (N,) rad as the AHRS reports them, and body rates (N, 3)."""
        t_s = self._sim_s(t_us)
        att = self.ship.attitude(t_s)
        roll, pitch = self._reference_tilt(t_s, att)
        noise = sensors.attitude_noise_rad(len(t_us), self.scenario.attitude_error,
                                           self._att_rng)
        yaw = att.yaw_rad + self.ekf_yaw_error_rad(t_us) + noise[:, 2]
        if self.scenario.yaw_source != "compass":  # a trusted EKF yaw wanders slowly
            yaw = yaw + self.reference_errors.yaw_error_rad(t_s)
        return roll + noise[:, 0], pitch + noise[:, 1], frames.wrap_pi(yaw), body_rates(att)

    def _reference_tilt(self, t_s: Array, att: ShipAttitude) -> tuple[Array, Array]:
        """Roll and pitch (N,) rad as the EKF holds them, white noise apart."""
        d_roll, d_pitch = self.reference_errors.tilt_error_rad(t_s, self.ship)
        return att.roll_rad + d_roll, att.pitch_rad + d_pitch

    def _attitude(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        roll, pitch, yaw, rates = self._reported_attitude(t_us)
        return [(t, MAV.MAVLink_attitude_message(b, r, p, y, *w)) for t, b, r, p, y, w in zip(
            t_us.tolist(), self._boot_ms(t_us), roll.tolist(), pitch.tolist(), yaw.tolist(),
            rates.tolist())]

    def _gps_raw_int(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        t_s = self._sim_s(t_us)
        lat, lon = self._position(t_s)
        course_cd = np.round(self.ship.course_deg(t_s) * 100).astype(int) % 36000
        speed_cm = round(self.scenario.ship.speed_m_s * 100)
        alt_mm = round(self.scenario.ship.alt_m * 1000)
        gps = self.scenario.gps
        yaw_cd = np.zeros(len(t_us), dtype=int)
        hdg_acc = 0
        if gps.dual_antenna:
            yaw = np.degrees(self.ship.attitude(t_s).yaw_rad + self._gps_yaw_wander.at(t_s)) + \
                self._gps_rng.normal(0.0, gps.yaw_noise_deg, len(t_us))
            yaw_cd = np.round(np.mod(yaw, 360.0) * 100).astype(int) % 36000
            yaw_cd[yaw_cd == 0] = 36000  # 0 means "no yaw"
            hdg_acc = round(gps.yaw_noise_deg * 1e5)
        return [(t, MAV.MAVLink_gps_raw_int_message(
            t - self._boot_us, MAV.GPS_FIX_TYPE_3D_FIX, round(la * 1e7), round(lo * 1e7),
            alt_mm, 121, 200, speed_cm, c, gps.satellites, alt_mm, 300, 500, 100, hdg_acc, y))
            for t, la, lo, c, y in zip(t_us.tolist(), lat.tolist(), lon.tolist(),
                                       course_cd.tolist(), yaw_cd.tolist())]

    def _ekf_heading_cd(self, t_us: NDArray[np.int64]) -> list[int]:
        yaw = self.ship.attitude(self._sim_s(t_us)).yaw_rad + self.ekf_yaw_error_rad(t_us)
        return (np.round(np.mod(np.degrees(yaw), 360.0) * 100).astype(int) % 36000).tolist()

    def _global_position_int(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        t_s = self._sim_s(t_us)
        lat, lon = self._position(t_s)
        vel = np.round(self.ship.velocity_ned_m_s(t_s) * 100).astype(int).tolist()
        alt_mm = round(self.scenario.ship.alt_m * 1000)
        return [(t, MAV.MAVLink_global_position_int_message(
            b, round(la * 1e7), round(lo * 1e7), alt_mm, 0, *v, h))
            for t, b, la, lo, v, h in zip(t_us.tolist(), self._boot_ms(t_us), lat.tolist(),
                                          lon.tolist(), vel, self._ekf_heading_cd(t_us))]

    def _vfr_hud(self, t_us: NDArray[np.int64]) -> list[tuple[int, Any]]:
        speed = self.scenario.ship.speed_m_s
        return [(t, MAV.MAVLink_vfr_hud_message(speed, speed, h // 100, 0,
                                                self.scenario.ship.alt_m, 0.0))
                for t, h in zip(t_us.tolist(), self._ekf_heading_cd(t_us))]

    # --- what the GCS asks for ----------------------------------------------------------------

    def _queue(self, msg: Any) -> None:
        self._replies.append((self._t_us, msg))

    def _text(self, severity: int, text: str) -> None:
        self._queue(MAV.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _param_value(self, name: str, index: int, count: int | None = None) -> Any:
        return MAV.MAVLink_param_value_message(
            name.encode(), self.params[name], PARAM_DEFS[name].type,
            len(self.params.names()) if count is None else count, index)

    def receive(self, msg: Any) -> None:
        """Handle one decoded MAVLink message from a ground station."""
        if msg.get_type() == "BAD_DATA":
            if getattr(msg, "reason", "") == "Invalid signature":
                self.signing_rejected += 1
            return
        if self._down_until_us is not None:
            return  # a rebooting vehicle hears nothing
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            self.request_param_list()
        elif kind == "PARAM_REQUEST_READ":
            self.request_param_read(msg.param_id, msg.param_index)
        elif kind == "PARAM_SET":
            self.set_param(msg.param_id, msg.param_value)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            p = (msg.param1, msg.param2, msg.param3, msg.param4)
            result, after = self._command(msg.command, p)
            self._queue(MAV.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                        msg.get_srcSystem(),
                                                        msg.get_srcComponent()))
            if after is not None:
                after()
        elif kind == "REQUEST_DATA_STREAM":
            self.request_data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
        elif kind == "SET_MODE" and msg.custom_mode in ROVER_MODES:
            self._mode = int(msg.custom_mode)

    def request_param_list(self) -> None:
        """PARAM_REQUEST_LIST: queue every visible parameter (and send the banner)."""
        major, minor, patch = FIRMWARE
        self._text(MAV.MAV_SEVERITY_INFO, f"ArduRover V{major}.{minor}.{patch} (companion sitl)")
        names = self.params.names()
        self._param_queue.clear()
        for i, name in enumerate(names):
            self._param_queue.append((self._t_us + i * self.PARAM_SPACING_US, name, i,
                                      len(names)))

    def request_param_read(self, name: str, index: int) -> None:
        names = self.params.names()
        if index >= 0:
            if index < len(names):
                self._queue(self._param_value(names[index], index, len(names)))
        elif self.params.visible(name):
            self._queue(self._param_value(name, PARAM_INDEX_NONE, len(names)))

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET: store and echo, echo the old value of a read-only one, ignore unknown."""
        if not self.params.visible(name) or not math.isfinite(value):
            return
        if PARAM_DEFS[name].read_only:
            self._text(MAV.MAV_SEVERITY_WARNING, f"Param write denied ({name})")
        else:
            self.params.set(name, value)
            if name.startswith("COMPASS_"):
                self._corrections = {}
        self._queue(self._param_value(name, PARAM_INDEX_NONE))

    def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL; returns the MAV_RESULT."""
        name = TELEMETRY_BY_ID.get(int(msg_id))
        if name is None:
            self._text(MAV.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({int(msg_id)})")
            return MAV.MAV_RESULT_DENIED
        if interval_us == 0:
            us = self._default_interval_us(name)
        elif interval_us < 0:
            us = 0
        else:
            us = interval_ms_for_request(interval_us) * 1000
        self._schedule[name] = _Schedule(us, self._t_us)
        return MAV.MAV_RESULT_ACCEPTED

    def request_data_stream(self, stream_id: int, rate_hz: int, start_stop: int) -> None:
        """REQUEST_DATA_STREAM: set the interval of every message of a stream (0: all)."""
        if start_stop not in (0, 1):
            return
        ms = interval_ms_for_rate(rate_hz if start_stop == 1 else 0)
        if stream_id == MAV.MAV_DATA_STREAM_ALL:
            names = [n for msgs in STREAMS.values() for n in msgs]
        else:
            names = list(STREAMS.get(stream_id, ()))
        for name in names:
            self._schedule[name] = _Schedule(ms * 1000, self._t_us)

    def _command(self, command: int, p: tuple[float, ...]
                 ) -> tuple[int, Callable[[], None] | None]:
        if command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self.set_message_interval(int(p[0]), p[1]), None
        if command == MAV.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = TELEMETRY_BY_ID.get(int(p[0]))
            if name is None:
                return MAV.MAV_RESULT_DENIED, None
            us = self._schedule[name].interval_us or -1
            return MAV.MAV_RESULT_ACCEPTED, lambda: self._queue(
                MAV.MAVLink_message_interval_message(int(p[0]), us))
        if command == MAV.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(p[0]))
        if command == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if int(p[0]) != 1:
                return MAV.MAV_RESULT_ACCEPTED, None
            return self._request_message(MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p[0] == 1, int(p[1]) == FORCE_ARM_MAGIC), None
        if command == MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 0:
                return MAV.MAV_RESULT_ACCEPTED, None
            if int(p[0]) != 1:
                return MAV.MAV_RESULT_UNSUPPORTED, None
            if self._armed:
                return MAV.MAV_RESULT_FAILED, None
            self._reboot_at_us = self._t_us + self.REBOOT_DELAY_US
            return MAV.MAV_RESULT_ACCEPTED, None
        if command == MAV.MAV_CMD_DO_SET_MODE:
            if int(p[1]) not in ROVER_MODES:
                return MAV.MAV_RESULT_DENIED, None
            self._mode = int(p[1])
            return MAV.MAV_RESULT_ACCEPTED, None
        return MAV.MAV_RESULT_UNSUPPORTED, None

    def _request_message(self, msg_id: int) -> tuple[int, Callable[[], None] | None]:
        if msg_id == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return MAV.MAV_RESULT_ACCEPTED, lambda: self._queue(self._autopilot_version())
        name = TELEMETRY_BY_ID.get(msg_id)
        if name is None:
            return MAV.MAV_RESULT_FAILED, None

        def send_once() -> None:
            self._replies.extend(self._builders[name](np.array([self._t_us], dtype=np.int64)))
        return MAV.MAV_RESULT_ACCEPTED, send_once

    def _autopilot_version(self) -> Any:
        major, minor, patch = FIRMWARE
        version = (major << 24) | (minor << 16) | (patch << 8) | MAV.FIRMWARE_VERSION_TYPE_OFFICIAL
        return MAV.MAVLink_autopilot_version_message(
            CAPABILITIES, version, 0, 0, 0, list(b"c0mpan10"), [0] * 8, [0] * 8, 0, 0, 0,
            [0] * 18)

    def _arm_disarm(self, arm: bool, force: bool) -> int:
        if not arm:
            self._armed = False
            return MAV.MAV_RESULT_ACCEPTED
        if self._armed:
            return MAV.MAV_RESULT_ACCEPTED
        checks = int(self.params["ARMING_CHECK"])
        if not force and checks & (ARMING_CHECK_ALL | ARMING_CHECK_COMPASS):
            limit = self.params["COMPASS_OFFS_MAX"]
            for c in self.compasses:
                ofs = [self.params[compass_param_names(c.index)["ofs"] + a] for a in "XYZ"]
                if math.hypot(*ofs) > limit:
                    self._text(MAV.MAV_SEVERITY_CRITICAL, "PreArm: Compass offsets too high")
                    return MAV.MAV_RESULT_FAILED
        self._armed = True
        return MAV.MAV_RESULT_ACCEPTED

    # --- truth --------------------------------------------------------------------------------

    def truth(self) -> dict[str, Any]:
        """What the scenario hides from the companion (JSON-ready)."""
        s = self.scenario
        here = geomag.earth_field(s.ship.lat_deg, s.ship.lon_deg, s.ship.alt_m,
                                  geomag.decimal_year(s.start_unix_s), s.field_model)
        return {
            "scenario": s.name, "description": s.description, "seed": self.seed,
            "start_unix_s": s.start_unix_s, "rate_hz": s.rate_hz,
            "compasses": [{
                "index": c.index, "message": c.message,
                "soft_iron_F": c.model.soft_iron_F.tolist(),
                "hard_iron_mG": c.model.hard_iron_mG.tolist(),
                "mount_rotation": c.mount_rotation, "noise_mG": c.noise_mG,
                "spike_fraction": c.spike_fraction, "spike_amplitude_mG": c.spike_amplitude_mG,
                "dev_id": int(self.initial_params[compass_param_names(c.index)["dev_id"]]),
            } for c in self.compasses],
            "earth_field": {
                "model": s.field_model, "north_nT": here.north_nT, "east_nT": here.east_nT,
                "down_nT": here.down_nT, "declination_deg": here.declination_deg,
                "inclination_deg": here.inclination_deg, "lat_deg": s.ship.lat_deg,
                "lon_deg": s.ship.lon_deg, "alt_m": s.ship.alt_m,
                "decimal_year": here.decimal_year},
            "anomaly": dataclasses.asdict(s.anomaly),
            "yaw_source": s.yaw_source, "ekf_yaw_tau_s": s.ekf_yaw_tau_s,
            "params": {n: v for n, v in self.initial_params.items()
                       if n.startswith(("COMPASS_", "AHRS_", "CUST_ROT")) or n == "EK3_SRC1_YAW"},
            "motion": {"ship": dataclasses.asdict(s.ship), "sea": dataclasses.asdict(s.sea)},
            "attitude_error": dataclasses.asdict(s.attitude_error),
            "gps": dataclasses.asdict(s.gps),
            "lag_s": s.lag_s,
        }
