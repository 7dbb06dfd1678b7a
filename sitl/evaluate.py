"""Score a compass correction against the simulator's truth on independent headings and tilts.

The attitudes are drawn fresh (uniform heading, uniform roll/pitch within the limits), not taken
from the log the calibration was fitted on, so the score says how the compass will do at sea.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from companion import ardupilot, frames
from companion.model import PoissonModel

Array = NDArray[np.float64]


def truth_model(truth: Mapping[str, Any], index: int) -> tuple[PoissonModel, Array]:
    """(Poisson truth, mount rotation matrix) of compass ``index`` from a truth.json dict."""
    for c in truth["compasses"]:
        if int(c["index"]) == index:
            m = PoissonModel(np.array(c["soft_iron_F"], float), np.array(c["hard_iron_mG"], float))
            return m, ardupilot.rotation_matrix(int(c.get("mount_rotation", 0)), {})
    raise KeyError(f"truth has no compass {index}")


def local_field_ned_mG(truth: Mapping[str, Any]) -> Array:
    """The simulator's local field at the start position (WMM times the anomaly), NED mG."""
    ef = truth["earth_field"]
    ned = np.array([ef["north_nT"], ef["east_nT"], ef["down_nT"]], float) / 100.0
    an = truth.get("anomaly", {})
    h, z = np.hypot(ned[0], ned[1]), ned[2]
    decl = np.arctan2(ned[1], ned[0]) + np.radians(an.get("declination_deg", 0.0))
    incl = np.arctan2(z, h) + np.radians(an.get("inclination_deg", 0.0))
    total = np.hypot(h, z) * (1.0 + an.get("intensity_pct", 0.0) / 100.0)
    return total * np.array([np.cos(incl) * np.cos(decl), np.cos(incl) * np.sin(decl),
                             np.sin(incl)])


def heading_error_deg(read: Callable[[Array], Array], field_ned_mG: Array, *, n: int = 4000,
                      max_roll_deg: float = 10.0, max_pitch_deg: float = 5.0,
                      attitude_bias_deg: tuple[float, float] = (0.0, 0.0),
                      seed: int = 12345) -> Array:
    """Magnetic heading error (deg) of ``read`` (earth field in body (N,3) -> reading (N,3)).

    The heading is tilt-compensated with the vehicle's own roll and pitch, which carry the
    attitude reference's bias ``attitude_bias_deg`` (roll, pitch): a compass calibrated against
    that reference is right in the reference's frame, which is the frame the vehicle uses.
    """
    rng = np.random.default_rng(seed)
    psi = rng.uniform(0.0, 2 * np.pi, n)
    roll = np.radians(rng.uniform(-max_roll_deg, max_roll_deg, n))
    pitch = np.radians(rng.uniform(-max_pitch_deg, max_pitch_deg, n))
    b = frames.earth_to_body(field_ned_mG, roll, pitch, psi)
    roll_v, pitch_v = roll + np.radians(attitude_bias_deg[0]), pitch + np.radians(attitude_bias_deg[1])
    err = frames.heading(read(b), roll_v, pitch_v) - frames.heading(b, roll, pitch)
    return np.degrees(frames.wrap_pi(err))


def true_heading_error_deg(read: Callable[[Array], Array], truth: Mapping[str, Any],
                           declination_deg: float, **kw: Any) -> Array:
    """True heading error (deg) of ``read`` when its magnetic heading is turned true with
    ``declination_deg``: the magnetic error against the local field plus the declination's."""
    local = local_field_ned_mG(truth)
    decl_err = declination_deg - np.degrees(np.arctan2(local[1], local[0]))
    return heading_error_deg(read, local, **kw) + float(frames.wrap_180(decl_err))


def attitude_bias_deg(truth: Mapping[str, Any]) -> tuple[float, float]:
    err = truth.get("attitude_error", {})
    return float(err.get("roll_bias_deg", 0.0)), float(err.get("pitch_bias_deg", 0.0))


def vehicle_reader(truth: Mapping[str, Any], index: int, params: Mapping[str, float]
                   ) -> Callable[[Array], Array]:
    """What the vehicle publishes, with ``params`` in effect (after a reboot), for body fields."""
    model, mount = truth_model(truth, index)
    corr = ardupilot.CompassCorrection.from_params(index, params)
    return lambda b: corr.apply(model.distort(b) @ mount)  # sensor = mount^T raw (row form)


def rms(x: Array) -> float:
    return float(np.sqrt(np.mean(np.square(x))))
