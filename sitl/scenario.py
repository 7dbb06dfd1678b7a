"""Scenarios: one TOML file per simulated voyage, loaded into frozen dataclasses and validated.

A scenario states the truth the companion has to find: per compass the Poisson terms of the
vessel paper (1) ``raw = (I + F) @ B_body + M`` (F dimensionless 3×3, M in mG, body FRD), the
mounting, noise, spikes and lag of the sensor, the errors of the attitude reference, the sea
state and heading programme, the place and date (hence the WMM field) and the vehicle's initial
parameters. Every key is checked: an unknown key, a wrong type or a value out of range raises
:class:`ScenarioError` naming the file and the key.

Units are in the key names (``_deg``, ``_s``, ``_mG``, ``_hz``); angles are degrees in the file.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.ardupilot import ROTATIONS_DEG

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_START_UNIX_S = 1780272000.0  # 2026-06-01T00:00:00Z
YAW_SOURCES = ("true", "compass")
SEGMENT_KINDS = ("straight", "turn", "zigzag")
FIELD_MODELS = ("wmm", "wmmhr")


class ScenarioError(ValueError):
    """A scenario that cannot be used; ``str()`` is one line naming the file and the key."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source, self.key, self.problem = source, key, problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


def _range(lo: float | None = None, hi: float | None = None, *, gt: float | None = None,
           toml: str | None = None, shape: tuple[int, ...] | None = None,
           choices: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Field metadata the loader checks: bounds, TOML key, array shape, string choices."""
    return {k: v for k, v in (("min", lo), ("max", hi), ("gt", gt), ("toml", toml),
                              ("shape", shape), ("choices", choices)) if v is not None}


@dataclass(frozen=True)
class SegmentConfig:
    """One leg of the heading programme (the programme repeats when it runs out)."""

    kind: str = field(metadata=_range(choices=SEGMENT_KINDS))
    duration_s: float = field(metadata=_range(gt=0.0))
    rate_deg_s: float = 0.0  # turn: rate of turn, + = to starboard
    amplitude_deg: float = field(default=0.0, metadata=_range(0.0, 90.0))  # zigzag
    period_s: float = field(default=60.0, metadata=_range(gt=0.0))  # zigzag


@dataclass(frozen=True)
class ShipConfig:
    lat_deg: float = field(default=57.0, metadata=_range(-89.0, 89.0))
    lon_deg: float = field(default=19.0, metadata=_range(-180.0, 360.0))
    alt_m: float = 0.0
    speed_m_s: float = field(default=5.0, metadata=_range(0.0, 40.0))
    drift_deg: float = field(default=0.0, metadata=_range(-45.0, 45.0))  # course - heading
    heading_deg: float = 0.0  # initial true heading
    heel_deg_per_deg_s: float = field(default=0.0, metadata=_range(0.0, 20.0))  # outward heel
    programme: tuple[SegmentConfig, ...] = (SegmentConfig("straight", 600.0),)


@dataclass(frozen=True)
class SeaConfig:
    """Sea state: each angle is a sum of random-phase sinusoids around its period.

    An amplitude is that of the single sinusoid with the same RMS (the sum's RMS is
    amplitude/√2); components spread their periods evenly over ±period_spread; a slow
    modulation 1 + depth·sin(2π t / modulation_period_s) scales each angle.
    """

    roll_amplitude_deg: float = field(default=0.0, metadata=_range(0.0, 45.0))
    roll_period_s: float = field(default=10.0, metadata=_range(gt=0.0))
    pitch_amplitude_deg: float = field(default=0.0, metadata=_range(0.0, 30.0))
    pitch_period_s: float = field(default=6.0, metadata=_range(gt=0.0))
    yaw_amplitude_deg: float = field(default=0.0, metadata=_range(0.0, 30.0))
    yaw_period_s: float = field(default=12.0, metadata=_range(gt=0.0))
    components: int = field(default=4, metadata=_range(1, 64))
    period_spread: float = field(default=0.15, metadata=_range(0.0, 0.9))
    modulation_period_s: float = field(default=120.0, metadata=_range(gt=0.0))
    modulation_depth: float = field(default=0.3, metadata=_range(0.0, 0.9))


@dataclass(frozen=True)
class AttitudeErrorConfig:
    """Errors of the attitude reference (the autopilot's roll/pitch/yaw), degrees.

    As an EKF errs (:class:`sitl.sensors.ReferenceErrors`): a constant bias, a slow wander
    (first-order Gauss-Markov: σ² exp(−|Δt|/τ)), the vertical tilted by the accelerations the
    filter does not model (the waves' at the lever arm of the IMU above the roll centre, and a
    fraction of the centripetal one in a turn, both seen through the filter's own time constant
    ``correlation_time_s``) and white noise. The defaults are those of a real ArduPilot EKF3 in
    waves (ArduPilot SITL motorboat, ATTITUDE against SIMSTATE: roll mean 0.21° σ 0.15°, pitch
    mean 0.10° σ 0.26°, correlation time about 8.5 s); zero every field for a perfect reference.
    """

    roll_bias_deg: float = 0.2
    pitch_bias_deg: float = 0.1
    roll_wander_deg: float = field(default=0.14, metadata=_range(0.0))
    pitch_wander_deg: float = field(default=0.25, metadata=_range(0.0))
    correlation_time_s: float = field(default=8.5, metadata=_range(gt=0.0, hi=3600.0))
    wave_lever_m: float = field(default=0.5, metadata=_range(0.0, 50.0))
    turn_coupling: float = field(default=0.1, metadata=_range(0.0, 1.0))
    roll_noise_deg: float = field(default=0.02, metadata=_range(0.0))
    pitch_noise_deg: float = field(default=0.02, metadata=_range(0.0))
    yaw_noise_deg: float = field(default=0.05, metadata=_range(0.0))
    yaw_wander_deg: float = field(default=0.1, metadata=_range(0.0))  # of a trusted EKF yaw
    yaw_correlation_time_s: float = field(default=60.0, metadata=_range(gt=0.0, hi=36000.0))

    @classmethod
    def perfect(cls) -> "AttitudeErrorConfig":
        """A reference without any error (for tests of the mechanics, not of accuracy)."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls)
                      if not f.name.endswith("correlation_time_s")})


@dataclass(frozen=True)
class AnomalyConfig:
    """Local field = WMM rotated by these angles and scaled by (1 + intensity_pct/100)."""

    declination_deg: float = field(default=0.0, metadata=_range(-30.0, 30.0))
    inclination_deg: float = field(default=0.0, metadata=_range(-30.0, 30.0))
    intensity_pct: float = field(default=0.0, metadata=_range(-50.0, 50.0))


@dataclass(frozen=True)
class GpsConfig:
    rate_hz: float = field(default=5.0, metadata=_range(gt=0.0, hi=50.0))
    dual_antenna: bool = False  # GPS_RAW_INT.yaw carries the true heading
    yaw_noise_deg: float = field(default=0.2, metadata=_range(0.0))
    yaw_wander_deg: float = field(default=0.1, metadata=_range(0.0))  # slow: multipath, baseline
    yaw_correlation_time_s: float = field(default=60.0, metadata=_range(gt=0.0, hi=36000.0))
    satellites: int = field(default=14, metadata=_range(0, 60))


@dataclass(frozen=True)
class CompassConfig:
    """Poisson truth of one compass (vessel paper (1)) and its sensor errors."""

    soft_iron_F: tuple[tuple[float, ...], ...] = field(metadata=_range(shape=(3, 3)))
    hard_iron_mG: tuple[float, ...] = field(metadata=_range(shape=(3,)))
    mount_rotation: int = 0  # ArduPilot enum Rotation of the sensor in the body
    noise_mG: float = field(default=1.0, metadata=_range(0.0, 1000.0))
    spike_fraction: float = field(default=0.0, metadata=_range(0.0, 1.0))
    spike_amplitude_mG: float = field(default=300.0, metadata=_range(0.0, 30000.0))

    @property
    def F(self) -> np.ndarray:
        return np.array(self.soft_iron_F, dtype=float)

    @property
    def M_mG(self) -> np.ndarray:
        return np.array(self.hard_iron_mG, dtype=float)


@dataclass(frozen=True)
class FaultConfig:
    """Faults of the live link (:mod:`sitl.faults`); none by default. Not the vessel's clock:
    delays and disconnect times are wall-clock, counted from the server's start."""

    drop: float = field(default=0.0, metadata=_range(0.0, 1.0))  # probability a packet is lost
    duplicate: float = field(default=0.0, metadata=_range(0.0, 1.0))  # ... is sent twice
    reorder: float = field(default=0.0, metadata=_range(0.0, 1.0))  # ... is held back
    reorder_max: int = field(default=3, metadata=_range(1, 1000))  # by up to this many packets
    delay_ms: float = field(default=0.0, metadata=_range(0.0, 60000.0))  # fixed, every packet
    jitter_ms: float = field(default=0.0, metadata=_range(0.0, 60000.0))  # + uniform 0..jitter
    disconnect_every_s: float = field(default=0.0, metadata=_range(0.0))  # 0: never
    disconnect_for_s: float = field(default=1.0, metadata=_range(gt=0.0))
    disconnect_at_s: tuple[float, ...] = field(default=(), metadata=_range(0.0, shape=(-1,)))
    incoming: bool = False  # drop/duplicate/reorder/delay what the vehicle hears as well

    @property
    def active(self) -> bool:
        return any((self.drop, self.duplicate, self.reorder, self.delay_ms, self.jitter_ms,
                    self.disconnect_every_s, self.disconnect_at_s))


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    source: str = ""  # file it came from
    duration_s: float = field(default=600.0, metadata=_range(gt=0.0))  # suggested length
    rate_hz: float = field(default=20.0, metadata=_range(gt=0.0, hi=400.0))  # mag, ATTITUDE
    start_unix_s: float = field(default=DEFAULT_START_UNIX_S, metadata=_range(0.0))
    yaw_source: str = field(default="true", metadata=_range(choices=YAW_SOURCES))
    ekf_yaw_tau_s: float = field(default=4.0, metadata=_range(gt=0.0, hi=600.0))
    lag_s: float = field(default=0.0, metadata=_range(0.0, 5.0))  # mag sampled at t - lag
    field_model: str = field(default="wmm", metadata=_range(choices=FIELD_MODELS))
    reboot_s: float = field(default=2.0, metadata=_range(0.0, 60.0))  # silence on reboot
    ship: ShipConfig = ShipConfig()
    sea: SeaConfig = SeaConfig()
    attitude_error: AttitudeErrorConfig = AttitudeErrorConfig()
    anomaly: AnomalyConfig = AnomalyConfig()
    gps: GpsConfig = GpsConfig()
    compasses: tuple[CompassConfig, ...] = field(default=(), metadata=_range(toml="compass"))
    params: dict[str, float] = field(default_factory=dict)  # initial vehicle parameters
    faults: FaultConfig = FaultConfig()  # of the live link; the tlog writer ignores them


# --- loading ---------------------------------------------------------------------------------

def scenario_names() -> list[str]:
    """Names of the scenarios shipped in configs/."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def resolve(name_or_path: str | Path) -> Path:
    """configs/NAME.toml for a bare name, else the path itself."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or "/" in text or path.exists():
        return path
    return CONFIG_DIR / f"{text}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by name (configs/NAME.toml) or path."""
    path = resolve(name_or_path)
    source = str(path)
    if not path.is_file():
        known = ", ".join(scenario_names())
        raise ScenarioError(source, "", f"no such scenario file (shipped: {known})")
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "", f"cannot read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "", f"not valid TOML: {exc}") from exc
    table.setdefault("name", path.stem)
    if "source" in table:
        raise ScenarioError(source, "source", "unknown key")
    table["source"] = source
    return scenario_from_dict(table, source)


def scenario_from_dict(table: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Build and validate a scenario from a parsed TOML table."""
    scenario: Scenario = _build(Scenario, table, "", source)
    _check(scenario, source)
    return scenario


def faults_from_dict(table: Mapping[str, Any], source: str = "<dict>") -> FaultConfig:
    """Build and validate a ``[faults]`` table alone (the CLI's fault options)."""
    faults: FaultConfig = _build(FaultConfig, table, "faults.", source)
    _check_faults(faults, source)
    return faults


def _build(cls: Any, table: Any, where: str, source: str) -> Any:
    if not isinstance(table, Mapping):
        raise ScenarioError(source, where.rstrip(".") or "(top level)", "expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.metadata.get("toml", f.name): f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise ScenarioError(source, where + key, "unknown key")
    kwargs = {}
    for key, f in fields.items():
        if key in table:
            kwargs[f.name] = _convert(hints[f.name], table[key], where + key, source, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(source, where + key, "missing (required)")
    return cls(**kwargs)


def _number(value: Any, key: str, source: str, meta: Mapping[str, Any]) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(source, key, f"expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ScenarioError(source, key, f"must be finite, got {value!r}")
    if "min" in meta and x < meta["min"]:
        raise ScenarioError(source, key, f"must be >= {meta['min']}, got {value!r}")
    if "max" in meta and x > meta["max"]:
        raise ScenarioError(source, key, f"must be <= {meta['max']}, got {value!r}")
    if "gt" in meta and x <= meta["gt"]:
        raise ScenarioError(source, key, f"must be > {meta['gt']}, got {value!r}")
    return x


def _convert(tp: Any, value: Any, key: str, source: str, meta: Mapping[str, Any]) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(source, key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(source, key, f"expected an integer, got {value!r}")
        _number(value, key, source, meta)
        return value
    if tp is float:
        return _number(value, key, source, meta)
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(source, key, f"expected a string, got {value!r}")
        if "choices" in meta and value not in meta["choices"]:
            raise ScenarioError(source, key, f"must be one of {', '.join(meta['choices'])}, "
                                             f"got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key + ".", source)
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ScenarioError(source, key, "expected a table of NAME = number")
        return {str(k): _number(v, f"{key}.{k}", source, {}) for k, v in value.items()}
    if origin is tuple and dataclasses.is_dataclass(args[0]):
        if not isinstance(value, list):
            raise ScenarioError(source, key, "expected an array of tables ([[...]])")
        return tuple(_build(args[0], v, f"{key}[{i}].", source) for i, v in enumerate(value))
    if origin is tuple:  # numeric arrays with a fixed shape (-1: any length)
        shape = meta["shape"]
        arr = value
        try:
            a = np.array(arr, dtype=float) if _all_numbers(arr) else None
        except ValueError:
            a = None
        if a is None or a.ndim != len(shape) or not np.all(np.isfinite(a)) \
                or any(want not in (-1, got) for want, got in zip(shape, a.shape)):
            dims = "x".join("N" if s == -1 else str(s) for s in shape)
            what = "an array" if shape == (-1,) else f"a {dims} array"
            raise ScenarioError(source, key, f"expected {what} of numbers, got {value!r}")
        if meta.keys() & {"min", "max", "gt"}:
            for i, x in enumerate(a.flat):
                _number(float(x), f"{key}[{i}]", source, meta)
        if len(shape) == 1:
            return tuple(float(x) for x in a)
        return tuple(tuple(float(x) for x in row) for row in a)
    raise TypeError(f"scenario loader cannot convert {tp}")  # programming error


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check(s: Scenario, source: str) -> None:
    """Cross-field checks the per-key conversion cannot do."""
    from sitl.autopilot import PARAM_DEFS  # late: autopilot imports this module's types

    if not 1 <= len(s.compasses) <= 3:
        raise ScenarioError(source, "compass", f"need 1 to 3 [[compass]] tables, got "
                                               f"{len(s.compasses)}")
    for i, c in enumerate(s.compasses):
        key = f"compass[{i}]"
        if c.mount_rotation not in ROTATIONS_DEG:
            raise ScenarioError(source, f"{key}.mount_rotation",
                                f"{c.mount_rotation} is not a standard ArduPilot rotation (0..43)")
        if np.linalg.det(np.eye(3) + c.F) <= 0.1:
            raise ScenarioError(source, f"{key}.soft_iron_F", "I + F must be well invertible "
                                                              "with det > 0.1")
    if not s.ship.programme:
        raise ScenarioError(source, "ship.programme", "needs at least one segment")
    for i, seg in enumerate(s.ship.programme):
        key = f"ship.programme[{i}]"
        if seg.kind == "turn" and seg.rate_deg_s == 0.0:
            raise ScenarioError(source, f"{key}.rate_deg_s", "a turn needs a non-zero rate")
        if seg.kind == "zigzag" and seg.amplitude_deg == 0.0:
            raise ScenarioError(source, f"{key}.amplitude_deg", "a zigzag needs an amplitude")
    for name in s.params:
        if name not in PARAM_DEFS:
            raise ScenarioError(source, f"params.{name}", "unknown parameter")
    _check_faults(s.faults, source)
    if "EK3_SRC1_YAW" in s.params:
        want = 1 if s.yaw_source == "compass" else 2
        if int(s.params["EK3_SRC1_YAW"]) != want:
            raise ScenarioError(source, "params.EK3_SRC1_YAW",
                                f"must be {want} for yaw_source = {s.yaw_source!r}")


def _check_faults(f: FaultConfig, source: str) -> None:
    if 0 < f.disconnect_every_s <= f.disconnect_for_s:
        raise ScenarioError(source, "faults.disconnect_for_s",
                            f"must be shorter than disconnect_every_s ({f.disconnect_every_s:g})")
