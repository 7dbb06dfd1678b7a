"""What a log lacks to be calibrated, when it is not unusable: exit 3, with what would do.

:class:`Insufficient` is the base the command line turns into exit 3 ("not calibrated"), as a
log without magnetometer or attitude is exit 2 ("unusable").

A compass that cannot be fitted from the motion a log has is named, with the motion missing.

Copters hovering, planes flying straight and short logs give the motion they give. When a fit
cannot even be made (too few samples, a yaw-free solve that does not converge), the answer is
not "unusable input" but "not enough motion" (exit 3): :class:`InsufficientMotion` names the
compass, the fit's own reason, what was seen (samples, time, headings, roll and pitch) and the
motion that would fix it, in the words of
:func:`companion.estimation.observability.observability`; where no motion is missing, the
compass to check.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from companion.estimation.fit import FitError
from companion.estimation.observability import _motion_words, heading_span_deg
from companion.sources import LogError

T = TypeVar("T")
Array = NDArray[np.float64]


class Insufficient(ValueError):
    """The log is usable but lacks what a calibration needs; the message says what would do."""


class NoPosition(Insufficient, LogError):
    """No GPS fix and no other position in the log, and none given."""

    def __init__(self) -> None:
        super().__init__("no position: the log has no GPS fix, home, EKF origin or steady "
                         "position estimate; give --position LAT,LON")


class NoDate(Insufficient, LogError):
    """No clock in the log (GPS time, SYSTEM_TIME), and no date given."""

    def __init__(self) -> None:
        super().__init__("no date: the log has no clock (GPS time, SYSTEM_TIME) for the field "
                         "model; give --date YYYY-MM-DD")


class InsufficientMotion(Insufficient, FitError):
    """Compass ``index`` could not be fitted from this motion; ``missing``: what would do."""

    def __init__(self, index: int, message: str, missing: tuple[str, ...]) -> None:
        super().__init__(message)
        self.index = index
        self.missing = missing


def describe(index: int, cause: str, t_s: Array, yaw_rad: Array, roll_rad: Array,
             pitch_rad: Array) -> InsufficientMotion:
    """The refusal of compass ``index`` whose fit failed with ``cause`` on these samples. Where
    the headings and tilts seen are what a calibration needs (no motion is missing), the
    motion is not blamed: the compass is to be checked (a real copter log: 359° of headings
    over 20 minutes, roll and pitch ±10°, its field's strength 140-580 mG)."""
    n = len(t_s)
    head = "not enough motion to calibrate"
    if n == 0:
        missing: tuple[str, ...] = ("needs magnetometer samples with attitude around them",)
        seen = "no aligned samples"
    else:
        span = heading_span_deg(yaw_rad) if np.all(np.isfinite(yaw_rad)) else 0.0
        rr = tuple(float(x) for x in np.degrees(np.percentile(roll_rad, [2, 98])))
        pr = tuple(float(x) for x in np.degrees(np.percentile(pitch_rad, [2, 98])))
        missing = _motion_words(span, rr, pr)  # type: ignore[arg-type]
        if not missing:
            head = "the fit failed on enough headings and tilts"
            missing = (COMPASS_SUSPECT, f"or collect for longer ({n} samples so far)")
        seen = (f"{n} samples over {float(np.ptp(t_s)):.0f} s, headings span {span:.0f}°, "
                f"roll {rr[0]:+.1f}..{rr[1]:+.1f}°, pitch {pr[0]:+.1f}..{pr[1]:+.1f}°")
    return InsufficientMotion(index, f"compass {index}: {head} ({cause}); seen: {seen}; "
                              f"{'; '.join(missing)}", missing)


# what a failed fit on enough motion points to: a field no fixed iron makes
COMPASS_SUSPECT = ("check the compass: such motion fits a compass with fixed iron, so its field "
                   "may not follow the vehicle as one does (interference from motors or "
                   "current, a faulty sensor, a wrong orientation)")


def fitting(index: int, samples: Callable[[], tuple[Array, Array, Array, Array]],
            fit: Callable[[], T]) -> T:
    """``fit()``, with a FitError turned into the :class:`InsufficientMotion` of compass
    ``index``; ``samples()``: (t_s, yaw, roll, pitch) of what it was fitted on."""
    try:
        return fit()
    except InsufficientMotion:
        raise
    except FitError as exc:
        raise describe(index, str(exc), *samples()) from exc
