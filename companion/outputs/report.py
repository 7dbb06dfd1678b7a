"""Calibration reports: calibration.json, calibration.param, deviation.txt/.png, heading.csv,
and the short summary printed on stdout. Files are written atomically."""

from __future__ import annotations

import io
import json
import math
import os
import pickle
import signal
from pathlib import Path
from typing import Any

import numpy as np

from companion import __version__, ardupilot
from companion.pipeline import Calibration, CompassResult

SCHEMA = "companion.calibration/1"


def _num(x: float, digits: int = 6) -> float | None:
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def _compass_json(r: CompassResult) -> dict[str, Any]:
    f, o, b = r.fit, r.observability, r.budget
    return {
        "index": r.index,
        "message": r.samples.message,
        "status": r.status,
        "soft_iron_F": [[_num(v, 7) for v in row] for row in r.fit.model.soft_iron_F],
        "hard_iron_mG": [_num(v, 3) for v in r.fit.model.hard_iron_mG],
        "ardupilot_params": {k: float(ardupilot.format_param_value(v))
                             for k, v in sorted(r.solution.params.items())},
        "status_reason": r.status_reason or None,
        "vehicle_predicted_heading_error_deg": _num(r.vehicle_error_deg, 4),
        "vehicle": _vehicle_json(r),
        "ardupilot_split": {
            "rotation_deg": _num(r.solution.rotation_deg, 4),
            "rotation_kept": r.solution.rotation_kept,
            "dropped_rotation_heading_deg": _num(r.solution.dropped_rotation_heading_deg, 4),
            "needs_reboot": r.solution.needs_reboot,
        },
        "deviation_coefficients_deg": {k: _num(v, 4) for k, v in r.coefficients.as_dict().items()},
        "deviation_card": [
            {"heading_deg": _num(h, 1), "before_deg": _num(b, 3), "after_deg": _num(a, 3),
             "measured_before_deg": _num(mb, 3), "measured_after_deg": _num(ma, 3)}
            for h, b, a, mb, ma in zip(r.card.heading_deg, r.card.before_deg, r.card.after_deg,
                                       r.card.measured_before_deg, r.card.measured_after_deg)],
        "fit": {
            "samples_used": f.samples_used,
            "samples_rejected": {"outliers": f.outliers, **r.samples.rejected},
            "input_quality": r.samples.quality.as_dict(),  # what companion.quality found
            "residual_rms_mG": _num(f.residual_rms_mG, 3),
            "residual_sigma_mG": [_num(v, 3) for v in f.sigma_mG],
            "predicted_heading_error_deg": _num(o.predicted_heading_error_deg, 4),
            "heading_rms_before_deg": _num(r.heading_rms_before_deg, 4),
            "heading_rms_after_deg": _num(r.heading_rms_after_deg, 4),
            "lag_s": _num(r.samples.lag.lag_s, 4) if r.samples.lag else 0.0,
            "lag_sigma_s": _num(r.samples.lag.sigma_s, 4) if r.samples.lag else None,
            # the honest covariance (estimation/uncertainty.py): the residuals' correlation
            # time, how much its variances exceed white independent samples' (on average),
            # and how much larger the reference's slow errors look than stated (U8)
            "residual_correlation_s": _num(f.honest.residual_correlation_s, 2)
            if f.honest else None,
            "variance_inflation": _num(f.honest.inflation, 1) if f.honest else None,
            "reference_error_scale": _num(f.honest.reference_scale, 2) if f.honest else None,
        },
        "observability": {
            "predicted_heading_error_deg": _num(o.predicted_heading_error_deg, 4),
            "predicted_heading_error_max_deg": _num(o.predicted_heading_error_max_deg, 4),
            "heading_span_deg": _num(o.heading_span_deg, 1),
            "roll_range_deg": [_num(v, 2) for v in o.roll_range_deg],
            "pitch_range_deg": [_num(v, 2) for v in o.pitch_range_deg],
            "condition_number": _num(o.condition_number, 1),
            "term_sigma": {k: _num(v, 6) for k, v in o.term_sigma.items()},
            "missing_motion": list(o.missing_motion),
            "estimated_terms": [t for t, e in f.estimated().items() if e],
            "kept_terms": list(f.kept),
        },
        "error_budget": {
            "sigma_k_mG": _num(b.sigma_k_mG, 3), "horizontal_mG": _num(b.horizontal_mG, 2),
            "sigma_B_deg": _num(b.sigma_B_deg, 3), "inclination_deg": _num(b.inclination_deg, 3),
            "component_term_deg": _num(b.component_term_deg, 4),
            "vertical_term_deg": _num(b.vertical_term_deg, 4),
            "per_sample_heading_noise_deg": _num(b.total_deg, 4),
        },
        "local_field_anomaly": {
            "declination_deg": _num(r.anomaly.declination_deg, 4),
            "inclination_deg": _num(r.anomaly.inclination_deg, 4),
            "intensity_pct": _num(r.anomaly.intensity_pct, 4),
            "declination_sigma_deg": _num(r.anomaly.declination_sigma_deg, 4),
            "inclination_sigma_deg": _num(r.anomaly.inclination_sigma_deg, 4),
            "intensity_sigma_pct": _num(r.anomaly.intensity_sigma_pct, 4),
            "estimated": list(r.anomaly.estimated),
        },
        "measured_field": _measured_json(r),
        "true_heading_error_deg": _num(r.true_heading_error_deg, 4),
        "declination_sigma_deg": _num(r.declination_sigma_deg, 4),
    }


def _vehicle_json(r: CompassResult) -> dict[str, Any] | None:
    v = r.vehicle
    if v is None:
        return None

    def err(e: Any) -> dict[str, Any]:
        return {"predicted_heading_error_deg": _num(e.predicted_deg, 4),
                "published_heading_error_deg": _num(e.published_deg, 4),
                "unheld_heading_rms_deg": _num(e.written_deg, 4),
                "unheld_heading_max_deg": _num(e.max_deg, 4)}

    return {"decision": v.decision, "reason": v.reason, "method": v.method,
            "predicted_heading_error_deg": _num(v.predicted_heading_error_deg, 4),
            "fit_heading_sigma_deg": _num(v.new.fit_sigma_deg, 4),
            "new": err(v.new), "current": err(v.current),
            "rotation_gain_deg": _num(v.rotation_gain_deg, 4),
            "proposed_params": {k: float(ardupilot.format_param_value(x))
                                for k, x in sorted(v.proposed.items())}}


def vehicle_line(r: CompassResult) -> str:
    """One summary line: what the vehicle gets and the heading error it will show."""
    v = r.vehicle
    if v is None:
        return ""
    if v.decision == "keep":
        return (f"  on the vehicle: KEEP the current calibration ({v.reason}); "
                f"{v.predicted_heading_error_deg:.3f}° predicted")
    return (f"  on the vehicle: {v.method}, {v.predicted_heading_error_deg:.3f}° predicted "
            f"(now {v.current.predicted_deg:.3f}°; from the int16 messages "
            f"{v.new.published_deg:.3f}°)")


def _measured_json(r: CompassResult) -> dict[str, Any]:
    """Heading-errors paper (1)-(3) over the samples used: mean, predicted 1σ per sample (the
    median of (6), (13), (17)) and the scatter seen, fields in nT."""
    m, used = r.measured, r.fit.weights > 0
    out: dict[str, Any] = {}
    for name, value, sigma, scale, unit in (
            ("total", m.total_mG, m.total_sigma_mG, 100.0, "nT"),
            ("horizontal", m.horizontal_mG, m.horizontal_sigma_mG, 100.0, "nT"),
            ("vertical", m.vertical_mG, m.vertical_sigma_mG, 100.0, "nT"),
            ("inclination", m.inclination_deg, m.inclination_sigma_deg, 1.0, "deg"),
            ("declination", m.declination_deg, m.declination_sigma_deg, 1.0, "deg")):
        v, sd = value[used], sigma[used]
        ok = np.isfinite(v)
        out[f"{name}_{unit}"] = _num(scale * np.mean(v[ok]), 3) if ok.any() else None
        out[f"{name}_sigma_{unit}"] = _num(scale * np.median(sd[ok]), 3) if ok.any() else None
        out[f"{name}_scatter_{unit}"] = _num(scale * np.std(v[ok]), 3) if ok.any() else None
    return out


def local_field_json(cal: Calibration) -> dict[str, Any]:
    """The local field: the chart's plus what the joint fit estimated (with its σ), else the
    chart's value with the field model's own uncertainty (WMM error model)."""
    ef, a = cal.earth_field, cal.anomaly
    est = set(a.estimated)

    def sig(name: str, anomaly_sigma: float, chart_sigma: float) -> float | None:
        return _num(anomaly_sigma if name in est else chart_sigma, 4)

    intensity = ef.total_nT * (1.0 + a.intensity_pct / 100.0)
    return {
        "declination_deg": _num(ef.declination_deg + a.declination_deg, 4),
        "inclination_deg": _num(ef.inclination_deg + a.inclination_deg, 4),
        "intensity_nT": _num(intensity, 1),
        "declination_sigma_deg": sig("declination", a.declination_sigma_deg,
                                     ef.declination_sigma_deg),
        "inclination_sigma_deg": sig("inclination", a.inclination_sigma_deg,
                                     ef.inclination_sigma_deg),
        "intensity_sigma_nT": _num(ef.total_nT * a.intensity_sigma_pct / 100.0
                                   if "intensity" in est else ef.intensity_sigma_nT, 1),
        "declination_anomaly_deg": _num(a.declination_deg, 4),
        "inclination_anomaly_deg": _num(a.inclination_deg, 4),
        "intensity_anomaly_pct": _num(a.intensity_pct, 4),
        "declination_anomaly_sigma_deg": _num(a.declination_sigma_deg, 4),
        "inclination_anomaly_sigma_deg": _num(a.inclination_sigma_deg, 4),
        "intensity_anomaly_sigma_pct": _num(a.intensity_sigma_pct, 4),
        "estimated": list(a.estimated),
        "not_estimated": dict(a.not_estimated),
        "chart": {"model": ef.chart,
                  "declination_deg": _num(ef.declination_deg, 4),
                  "inclination_deg": _num(ef.inclination_deg, 4),
                  "intensity_nT": _num(ef.total_nT, 1),
                  "declination_sigma_deg": _num(ef.declination_sigma_deg, 4),
                  "inclination_sigma_deg": _num(ef.inclination_sigma_deg, 4),
                  "intensity_sigma_nT": _num(ef.intensity_sigma_nT, 1)},
    }


def calibration_json(cal: Calibration, source: str) -> dict[str, Any]:
    ef = cal.earth_field
    return {
        "schema": SCHEMA,
        "generator": f"companion {__version__}",
        "source": source,
        "status": cal.status,
        "earth_field": {
            "model": ef.chart,
            # estimated from the samples: north and east unknown (no declination)
            "north_nT": None if ef.estimated else _num(ef.north_nT, 1),
            "east_nT": None if ef.estimated else _num(ef.east_nT, 1),
            "horizontal_nT": _num(ef.horizontal_nT, 1),
            "down_nT": _num(ef.down_nT, 1), "declination_deg": _num(ef.declination_deg, 3),
            "inclination_deg": _num(ef.inclination_deg, 3), "lat_deg": _num(ef.lat_deg, 5),
            "lon_deg": _num(ef.lon_deg, 5), "decimal_year": _num(ef.decimal_year, 4),
            "estimated": ef.estimated,  # from the samples: no position or date for a chart
        },
        "reference": {"yaw_source": cal.reference.yaw_source, "circular": cal.reference.circular,
                      "ek3_src1_yaw": cal.reference.ek3_src1_yaw, "reason": cal.reference.reason},
        "local_field": local_field_json(cal),
        "params_source": cal.params_source,
        # the vehicle's values of what ardupilot_params would write (None: it had none)
        "current_params": {k: cal.current_params.get(k) for k in sorted(all_params(cal))},
        "warnings": list(cal.warnings),
        "compasses": [_compass_json(r) for r in cal.compasses],
        "vehicle": _vehicle_wide_json(cal),
    }


def _vehicle_wide_json(cal: Calibration) -> dict[str, Any] | None:
    w = cal.vehicle
    if w is None:
        return None
    return {"best_compass": w.best_index, "trust": w.trust or None,
            "declination": w.declination or None,
            "proposed_params": {k: float(ardupilot.format_param_value(v))
                                for k, v in sorted(w.proposed.items())},
            "written_params": {k: float(ardupilot.format_param_value(v))
                               for k, v in sorted(w.written.items())}}


def all_params(cal: Calibration) -> dict[str, float]:
    out: dict[str, float] = {}
    for r in cal.compasses:
        out.update(r.solution.params)
    if out and cal.vehicle is not None:
        out.update(cal.vehicle.written)
    return out


def deviation_text(cal: Calibration) -> str:
    buf = io.StringIO()
    ef = cal.earth_field
    buf.write(f"Deviation card (δ = magnetic − compass heading, degrees, level ship)\n"
              f"Earth field {ef.chart}: H {ef.horizontal_nT:.0f} nT, Z {ef.down_nT:.0f} nT,"
              + (" declination unknown (magnetic heading only)" if ef.estimated else
                 f" declination {ef.declination_deg:+.2f}°")
              + f", inclination {ef.inclination_deg:.2f}°\n")
    if cal.reference.circular:
        buf.write("WARNING: circular reference (" + cal.reference.reason + ")\n")
    for r in cal.compasses:
        c = r.coefficients
        buf.write(f"\nCompass {r.index} ({r.samples.message})\n"
                  f"Coefficients (vessel paper (3)): A {c.A:+.2f}  B {c.B:+.2f}  C {c.C:+.2f}  "
                  f"D {c.D:+.2f}  E {c.E:+.2f}\n")
        if r.vehicle is not None:
            buf.write(vehicle_line(r).strip() + "\n")
        buf.write("  heading | before  | after   | measured before | measured after\n")
        card = r.card
        for i, h in enumerate(card.heading_deg):
            mb, ma = card.measured_before_deg[i], card.measured_after_deg[i]
            buf.write(f"   {h:5.0f}  | {card.before_deg[i]:+6.2f}  | {card.after_deg[i]:+6.2f}  |"
                      f" {_fmt(mb):>15} | {_fmt(ma):>14}\n")
    return buf.getvalue()


def _fmt(x: float) -> str:
    return f"{x:+6.2f}" if math.isfinite(x) else "—"


CSV_MAX_RATE_HZ = 20.0  # heading.csv keeps at most this many rows a second


def heading_csv(cal: Calibration) -> str:
    """One row per sample of the first compass (thinned to CSV_MAX_RATE_HZ), the others'
    headings at the nearest sample."""
    first = cal.compasses[0]
    t_s = first.samples.t_s
    rate = len(t_s) / max(float(np.ptp(t_s)), 1e-9) if len(t_s) > 1 else 1.0
    rows = np.arange(0, len(t_s), max(1, int(np.ceil(rate / CSV_MAX_RATE_HZ - 1e-9))))
    cols = ["time_s", "roll_deg", "pitch_deg", "reference_heading_deg", "declination_deg"]
    data = [t_s[rows], np.degrees(first.samples.roll_rad[rows]),
            np.degrees(first.samples.pitch_rad[rows]), first.reference_heading_deg[rows],
            first.declination_deg[rows]]
    for r in cal.compasses:
        m = r.measured
        field_cols = {"total_mG": m.total_mG, "horizontal_mG": m.horizontal_mG,
                      "vertical_mG": m.vertical_mG, "inclination_deg": m.inclination_deg,
                      "declination_measured_deg": m.declination_deg,
                      "total_sigma_mG": m.total_sigma_mG,
                      "horizontal_sigma_mG": m.horizontal_sigma_mG,
                      "vertical_sigma_mG": m.vertical_sigma_mG,
                      "inclination_sigma_deg": m.inclination_sigma_deg,
                      "declination_measured_sigma_deg": m.declination_sigma_deg}
        cols += [f"c{r.index}_heading_raw_deg", f"c{r.index}_heading_vehicle_deg",
                 f"c{r.index}_heading_compensated_deg"] + [f"c{r.index}_{k}" for k in field_cols]
        grid = t_s[rows] + first.samples.boot[rows] * 1e9
        own = r.samples.t_s + r.samples.boot * 1e9
        idx = np.clip(np.searchsorted(own, grid), 0, len(own) - 1)
        near = np.abs(own[idx] - grid) < 0.05
        for h in (r.heading_raw_deg, r.heading_vehicle_deg, r.heading_compensated_deg,
                  *field_cols.values()):
            data.append(np.where(near, h[idx], np.nan))
    return ",".join(cols) + "\n" + fixed4_rows(np.column_stack(data))


_DIGITS = np.array([np.arange(10_000) // p % 10 + ord("0") for p in (1000, 100, 10, 1)],
                   np.uint8)  # _DIGITS[:, n]: the four digits of n < 10⁴ in ASCII, leading zeros


def fixed4_rows(table: np.ndarray) -> str:
    """The rows of ``table`` (n×m) exactly as ``np.savetxt(fmt="%.4f", delimiter=",")`` writes
    them, NaN cells left empty, about five times faster: each |x|·10⁴ is rounded to an integer
    (half to even, as '%.4f' rounds an exact half) and spelt four digits at a time, one row of
    ``chars`` per character place of a cell. A cell this cannot spell exactly, being not finite,
    beyond 2⁵², or within an ulp of a half (where the product's own rounding might decide), is
    written by '%.4f' itself."""
    x = table.ravel()
    with np.errstate(over="ignore"):
        y = np.abs(x) * 1e4
    by_hand = ~(y < 2.0**52) | (np.abs(np.modf(y)[0] - 0.5) <= np.spacing(y))
    k = np.rint(np.where(by_hand, 0.0, y)).astype(np.int64)
    spelt = {i: ("%.4f" % x[i]).encode() for i in np.flatnonzero(by_hand & ~np.isnan(x))}
    whole = k // 10_000
    n_int = len(str(whole.max(initial=0)))  # integer digits of the widest cell
    groups = -(-n_int // 4) + 1
    digits = np.empty((4 * groups, x.size), np.uint8)  # k's, most significant first
    for g in range(groups):
        group = k // 10 ** (4 * (groups - 1 - g)) % 10_000
        for d in range(4):
            digits[4 * g + d] = _DIGITS[d].take(group)
    int_digits = digits[-4 - n_int:-4]
    for i in range(n_int - 1):  # no leading zeros
        int_digits[i] *= whole >= 10 ** (n_int - 1 - i)
    width = max([n_int + 6] + [len(s) for s in spelt.values()])  # of the widest cell
    chars = np.zeros((width + 1, x.size), np.uint8)  # NUL: no character there
    chars[0] = np.signbit(x) * ord("-")
    chars[width - 5 - n_int:width - 5] = int_digits
    chars[width - 5] = ord(".")
    chars[width - 4:width] = digits[-4:]
    chars[width] = ord(",")
    chars[width, table.shape[1] - 1::table.shape[1]] = ord("\n")
    chars[:width, by_hand] = 0  # NaN stays empty
    for i, text in spelt.items():
        chars[:len(text), i] = np.frombuffer(text, np.uint8)
    cells = chars.T
    return cells[cells != 0].tobytes().decode("ascii")


Card = tuple[int, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def deviation_cards(cal: Calibration) -> list[Card]:
    """What deviation.png shows, in plain values that pickle small: per compass its index, its
    message and the card's heading, before, after, measured before and measured after (deg)."""
    return [(r.index, r.samples.message, r.card.heading_deg, r.card.before_deg, r.card.after_deg,
             r.card.measured_before_deg, r.card.measured_after_deg) for r in cal.compasses]


def deviation_png(cal: Calibration, path: Path) -> None:
    draw_deviation_png(deviation_cards(cal), path)


def draw_deviation_png(cards: list[Card], path: Path) -> None:
    """One panel per compass, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, height_in = len(cards), 3.2 * len(cards)
    fig, axes = plt.subplots(n, 1, figsize=(8, height_in), squeeze=False)
    # fixed margins, in inches where tight_layout puts them, for a fifth less drawing
    top_in, bottom_in, gap_in = 0.4, 0.6, 0.8
    panel_in = (height_in - top_in - bottom_in - (n - 1) * gap_in) / n
    fig.subplots_adjust(left=0.85 / 8, right=1 - 0.25 / 8, top=1 - top_in / height_in,
                        bottom=bottom_in / height_in, hspace=gap_in / panel_in)
    for ax, (index, message, heading, before, after, measured_before, measured_after) in zip(
            axes[:, 0], cards):
        ax.plot(heading, before, "o-", label="before (model)")
        ax.plot(heading, after, "s-", label="after (model)")
        ax.plot(heading, measured_before, "x", label="before (measured)")
        ax.plot(heading, measured_after, "+", label="after (measured)")
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_title(f"Compass {index} ({message})")
        ax.set_xlabel("magnetic heading (deg)")
        ax.set_ylabel("deviation (deg)")
        ax.set_xticks(np.arange(0, 361, 45))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    tmp = path.with_name("." + path.name + ".tmp.png")
    try:
        fig.savefig(tmp, dpi=100)
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)


class ReportError(OSError):
    """A report could not be written."""


class PlotChild:
    """deviation.png from a child forked at the start of a command-line run: it imports
    matplotlib (half a second) while the parent reads and calibrates, then draws the cards it is
    sent (see write_reports). Leaving the block without ``draw`` ends the child at once, with no
    file written. Enter it before any thread starts; without os.fork the plot is drawn here, in
    ``wait``."""

    def __init__(self) -> None:
        self._pid, self._job_fd, self._why_fd = 0, -1, -1  # no child, no pipes
        self._job: tuple[list[Card], Path] | None = None

    def __enter__(self) -> PlotChild:
        if not hasattr(os, "fork"):
            return self
        job_r, job_w = os.pipe()
        why_r, why_w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: draw what it is sent, say why not if so, leave without clean-up
            os.close(job_w)
            os.close(why_r)
            code = 0
            try:
                _plot_when_sent(job_r)
            except BaseException as exc:  # noqa: BLE001 - the parent turns this into one line
                os.write(why_w, str(exc).encode()[:4000])
                code = 1
            finally:
                os._exit(code)
        os.close(job_r)
        os.close(why_w)
        self._pid, self._job_fd, self._why_fd = pid, job_w, why_r
        return self

    def draw(self, cards: list[Card], path: Path) -> None:
        """Have the cards drawn into ``path``; ``wait`` for it."""
        self._job = (cards, path)
        if self._pid:
            self._send(self._job)

    def wait(self) -> None:
        """Wait for the plot; raise ReportError if it could not be written."""
        assert self._job is not None, "draw first"
        if not self._pid:
            draw_deviation_png(*self._job)
            return
        with os.fdopen(self._why_fd, "rb") as pipe:
            why = pipe.read().decode(errors="replace")
        self._why_fd = -1
        _, status = os.waitpid(self._pid, 0)
        self._pid = 0
        if os.waitstatus_to_exitcode(status) != 0:
            raise ReportError(f"could not write {self._job[1]}: {why or 'the plotter died'}")

    def __exit__(self, *exc_info: object) -> None:
        if self._job_fd >= 0:
            self._send(None)  # nothing to draw: the child leaves
            if self._pid:  # at once, not after its matplotlib import (seconds on a busy CPU)
                os.kill(self._pid, signal.SIGKILL)
        if self._why_fd >= 0:
            os.close(self._why_fd)
        if self._pid:
            os.waitpid(self._pid, 0)

    def _send(self, job: tuple[list[Card], Path] | None) -> None:
        try:
            with os.fdopen(self._job_fd, "wb") as pipe:
                pickle.dump(job, pipe)
        except BrokenPipeError:  # the child is gone already; wait says why
            pass
        self._job_fd = -1


def _plot_when_sent(job_fd: int) -> None:
    """In the child: import matplotlib, then draw the one job the parent sends (None: none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401 - the slow import, done while the parent works

    with os.fdopen(job_fd, "rb") as pipe:
        try:
            job = pickle.load(pipe)
        except EOFError:  # the parent died
            return
    if job is not None:
        draw_deviation_png(*job)


def write_reports(cal: Calibration, out_dir: Path, source: str, *,
                  plot: PlotChild | None = None) -> dict[str, Path]:
    """Write every report into ``out_dir``; returns their paths by kind. ``plot``: the child
    that draws deviation.png meanwhile (a command-line run), else it is drawn here, last."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {k: out_dir / n for k, n in (("json", "calibration.json"), ("param", "calibration.param"),
                                         ("card", "deviation.txt"), ("png", "deviation.png"),
                                         ("csv", "heading.csv"))}
    if plot is not None:
        plot.draw(deviation_cards(cal), paths["png"])
    ardupilot.atomic_write_text(paths["csv"], heading_csv(cal))
    ardupilot.atomic_write_text(paths["json"], json.dumps(calibration_json(cal, source), indent=2,
                                                          ensure_ascii=False) + "\n")
    header = [f"companion {__version__} calibration of {source}", f"status: {cal.status}"]
    header += [f"needs a reboot: compass {r.index} custom orientation" for r in cal.compasses
               if r.solution.needs_reboot]
    ardupilot.write_param_file(paths["param"], all_params(cal), header)
    ardupilot.atomic_write_text(paths["card"], deviation_text(cal))
    if plot is None:
        deviation_png(cal, paths["png"])
    else:
        plot.wait()
    return paths


def local_field_line(cal: Calibration) -> str:
    """One line: what was estimated of the local field, and what was not and why."""
    a, parts = cal.anomaly, []
    for name, unit, fmt in (("declination", "deg", "{:+.3f}°"), ("inclination", "deg", "{:+.3f}°"),
                            ("intensity", "pct", "{:+.2f} %")):
        if name in a.estimated:
            parts.append(f"{name} {fmt.format(getattr(a, f'{name}_{unit}'))} ± "
                         f"{fmt.format(getattr(a, f'{name}_sigma_{unit}')).lstrip('+')}")
    line = ("Field vs the samples' own (no chart): " if cal.earth_field.estimated else
            "Local field vs chart: ") + (", ".join(parts) if parts else "chart kept")
    why: dict[str, list[str]] = {}
    for name, reason in a.not_estimated:
        why.setdefault(reason, []).append(name)
    for reason, names in why.items():
        line += f"; {', '.join(names)} not estimated: {reason}"
    return line


def summary(cal: Calibration, paths: dict[str, Path] | None = None) -> str:
    lines = []
    ef = cal.earth_field
    lines.append(f"Earth field (field: {ef.chart}): H {ef.horizontal_nT:.0f} nT, Z "
                 f"{ef.down_nT:.0f} nT, declination unknown (magnetic heading only)"
                 if ef.estimated else
                 f"Earth field ({ef.chart}, {ef.lat_deg:.3f}, {ef.lon_deg:.3f}, "
                 f"{ef.decimal_year:.2f}): H {ef.horizontal_nT:.0f} nT, Z {ef.down_nT:.0f} nT, "
                 f"declination {ef.declination_deg:+.2f}°")
    lines.append(f"Reference yaw: {cal.reference.yaw_source} ({cal.reference.reason})")
    lines.append(local_field_line(cal))
    for w in cal.warnings:
        lines.append("WARNING: " + w)
    for r in cal.compasses:
        o = r.observability
        versus = (f"vs reference: before {r.heading_rms_before_deg:.2f}°, after "
                  f"{r.heading_rms_after_deg:.2f}° RMS" if cal.reference.measured
                  else "no reference heading to compare with (yaw-free)")
        lines.append(
            f"Compass {r.index} ({r.samples.message}): {r.status.upper()}  "
            f"{r.fit.samples_used} samples, residual {r.fit.residual_rms_mG:.2f} mG, "
            f"predicted heading error {o.predicted_heading_error_deg:.3f}° (max "
            f"{o.predicted_heading_error_max_deg:.3f}°), {versus}")
        lines.append(f"  motion: headings span {o.heading_span_deg:.0f}°, roll "
                     f"{o.roll_range_deg[0]:+.1f}..{o.roll_range_deg[1]:+.1f}°, pitch "
                     f"{o.pitch_range_deg[0]:+.1f}..{o.pitch_range_deg[1]:+.1f}°")
        excluded = {k: n for k, n in r.samples.rejected.items() if n}
        if excluded or r.fit.outliers:
            lines.append("  excluded: " + ", ".join(
                [f"{n} {k.replace('_', ' ')}" for k, n in excluded.items()]
                + [f"{r.fit.outliers} outliers"] * bool(r.fit.outliers)))
        for m in o.missing_motion:
            lines.append(f"  needed: {m}")
        if r.fit.kept:
            lines.append(f"  not seen in this motion, kept at the current calibration: "
                         f"{', '.join(r.fit.kept)}")
        mf = _measured_json(r)
        lines.append(f"  measured field: T {mf['total_nT']:.0f} nT, H {mf['horizontal_nT']:.0f}"
                     f" nT, Z {mf['vertical_nT']:.0f} nT, inclination "
                     f"{mf['inclination_deg']:.2f}°" + (
                         f", declination {mf['declination_deg']:+.2f}°"
                         if mf["declination_deg"] is not None else "")
                     + (f"; true heading error {r.true_heading_error_deg:.3f}° predicted"
                        if math.isfinite(r.true_heading_error_deg) else
                        "; true heading unknown (no declination)"))
        if r.vehicle is not None:
            lines.append(vehicle_line(r))
        if r.status_reason:
            lines.append(f"  not ok: {r.status_reason}")
    if cal.vehicle is not None:
        w = cal.vehicle
        if w.trust:
            lines.append("Which compass: " + w.trust + (
                "" if not any(k.startswith(("COMPASS_PRIMARY", "COMPASS_USE")) for k in w.proposed)
                else "; proposed " + ", ".join(
                    f"{k} = {v:g}" for k, v in sorted(w.proposed.items())
                    if k.startswith(("COMPASS_PRIMARY", "COMPASS_USE")))
                + (" (written)" if any(k.startswith(("COMPASS_PRIMARY", "COMPASS_USE"))
                                       for k in w.written) else " (--set-primary writes it)")))
        if w.declination:
            lines.append("Declination: " + w.declination)
    if paths:
        lines.append("Wrote " + ", ".join(str(p) for p in paths.values()))
    return "\n".join(lines)
