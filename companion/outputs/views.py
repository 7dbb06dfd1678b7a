"""What the web page shows of a calibration, as plain JSON-able values and inline SVG. Pure.

One builder for both faces of the page: the live one (``companion run --http``, fed the
:class:`~companion.pipeline.Calibration` in memory) and the report of a replay
(``companion report DIR``, fed ``calibration.json`` and ``heading.csv``). Every figure shown is
read from the calibration.json document itself (:func:`calibration_view`), so the page and the
file cannot disagree; only the plots over time and the coverage need the samples
(:class:`Series`).

Coverage: a heading × roll × pitch grid of ``HEADING_SECTOR_DEG`` sectors and three tilt bands
each (to port / level / to starboard beyond ``ROLL_LEVEL_DEG``; bow down / level / bow up
beyond ``PITCH_LEVEL_DEG``), with what is still missing in words. The fit's own verdict on the
motion (``observability.missing_motion``) is shown beside it, unchanged.

Plots are drawn here as SVG text (no matplotlib: a live page redraws them every solve).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import frames

HEADING_SECTOR_DEG = 30.0
ROLL_LEVEL_DEG = 2.0  # |roll| below this is "level" in the coverage grid
PITCH_LEVEL_DEG = 1.0
MAX_PLOT_POINTS = 400  # residuals over time are thinned to at most this many points
MAX_SERIES_ROWS = 20_000  # samples kept for coverage (evenly thinned)
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")


@dataclass(frozen=True)
class Series:
    """Samples of one compass over time, for coverage and residual plots (N,), degrees.

    ``before_deg`` / ``after_deg``: deviation magnetic − compass heading with the vehicle's
    current correction and with this calibration (the pipeline's ``dev_before``/``dev_after``).
    """

    t_s: np.ndarray
    heading_deg: np.ndarray  # the reference's true heading
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    before_deg: np.ndarray
    after_deg: np.ndarray


def deviation_deg(reference_deg: Any, declination_deg: Any, compass_deg: Any) -> np.ndarray:
    """δ = magnetic heading of the reference − compass heading, wrapped to ±180°."""
    return frames.wrap_180(np.asarray(reference_deg) - np.asarray(declination_deg)
                           - np.asarray(compass_deg))


def _thin(n: int, most: int) -> np.ndarray:
    return np.arange(0, n, max(1, math.ceil(n / most))) if n else np.arange(0)


def series_of(cal: Any) -> dict[int, Series]:
    """Per compass of a :class:`~companion.pipeline.Calibration`, thinned."""
    out = {}
    for r in cal.compasses:
        s = r.samples
        k = _thin(len(s.t_s), MAX_SERIES_ROWS)
        ref, decl = r.reference_heading_deg[k], r.declination_deg[k]
        out[r.index] = Series(
            s.t_s[k] + 0.0, ref, np.degrees(s.roll_rad[k]), np.degrees(s.pitch_rad[k]),
            deviation_deg(ref, decl, r.heading_vehicle_deg[k]),
            deviation_deg(ref, decl, r.heading_compensated_deg[k]))
    return out


def series_from_csv(path: Path) -> dict[int, Series]:
    """Per compass, from a heading.csv written by :func:`companion.outputs.report.heading_csv`
    (rows evenly thinned while reading: a one-hour log has 72 000)."""
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
        lines = fh.readlines()
    rows = [lines[i] for i in _thin(len(lines), MAX_SERIES_ROWS)]
    table = np.array([[float(v) if v else math.nan for v in line.rstrip("\n").split(",")]
                      for line in rows], dtype=float).reshape(len(rows), len(header))
    col = {name: table[:, i] for i, name in enumerate(header)}
    out = {}
    for name in header:
        if name.endswith("_heading_compensated_deg"):
            n = int(name[1:name.index("_")])
            ref, decl = col["reference_heading_deg"], col["declination_deg"]
            ok = np.isfinite(col[name])
            out[n] = Series(col["time_s"][ok], ref[ok], col["roll_deg"][ok],
                            col["pitch_deg"][ok],
                            deviation_deg(ref, decl, col[f"c{n}_heading_vehicle_deg"])[ok],
                            deviation_deg(ref, decl, col[name])[ok])
    return out


# --- coverage --------------------------------------------------------------------------------

ROLL_BANDS = ("to port", "level", "to starboard")  # FRD: roll < 0 lowers the port side
PITCH_BANDS = ("bow down", "level", "bow up")


def _band(x_deg: np.ndarray, level_deg: float) -> np.ndarray:
    return np.where(x_deg < -level_deg, 0, np.where(x_deg > level_deg, 2, 1))


def coverage(heading_deg: np.ndarray, roll_deg: np.ndarray,
             pitch_deg: np.ndarray) -> dict[str, Any]:
    """Samples per heading sector × roll band × pitch band, and what is missing in words."""
    sectors = int(round(360.0 / HEADING_SECTOR_DEG))
    ok = np.isfinite(heading_deg) & np.isfinite(roll_deg) & np.isfinite(pitch_deg)
    h = (frames.wrap_360(heading_deg[ok]) // HEADING_SECTOR_DEG).astype(int) % sectors
    r, p = _band(roll_deg[ok], ROLL_LEVEL_DEG), _band(pitch_deg[ok], PITCH_LEVEL_DEG)
    counts = np.bincount((r * 3 + p) * sectors + h, minlength=9 * sectors).reshape(3, 3, sectors)
    missing = []
    empty = np.flatnonzero(counts.sum(axis=(0, 1)) == 0)
    if len(empty) == sectors:
        missing.append("no samples yet")
    elif len(empty):
        missing.append("headings not yet sailed: " + ", ".join(
            _sectors_text(a, b) for a, b in _runs(empty, sectors)))
    if len(empty) < sectors:
        for bands, axis, level, what in ((ROLL_BANDS, (1, 2), ROLL_LEVEL_DEG, "heel"),
                                         (PITCH_BANDS, (0, 2), PITCH_LEVEL_DEG, "pitch")):
            seen = counts.sum(axis=axis)
            for i in (0, 2):
                if seen[i] == 0:
                    missing.append(f"no {what} {bands[i]} beyond {level:g}°")
        tilted = counts.copy()
        tilted[1, 1] = 0
        level_only = [s for s in range(sectors) if counts[:, :, s].sum() and not
                      tilted[:, :, s].sum()]
        if level_only and len(level_only) < sectors - len(empty):
            missing.append("headings seen only level: " + ", ".join(
                _sectors_text(a, b) for a, b in _runs(np.array(level_only), sectors)))
    return {"counts": counts.tolist(), "cells": int(counts.size),
            "cells_with_samples": int(np.count_nonzero(counts)), "samples": int(ok.sum()),
            "missing": missing, "svg": coverage_svg(counts)}


def _sectors_text(a: int, b: int) -> str:
    """Sectors a..b (b < a: through north) as '090–150°'."""
    lo, hi = a * HEADING_SECTOR_DEG, (b + 1) * HEADING_SECTOR_DEG % 360.0
    return f"{lo:03.0f}–{hi:03.0f}°" + (" (through 000)" if b < a and hi > 0 else "")


def _runs(indices: np.ndarray, n: int) -> list[tuple[int, int]]:
    """Consecutive runs of sorted sector indices, joined across 360°."""
    runs: list[list[int]] = []
    for i in indices.tolist():
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    if len(runs) > 1 and runs[0][0] == 0 and runs[-1][1] == n - 1:
        runs[0][0] = runs.pop()[0] - n
    return [(a % n if a < 0 else a, b) for a, b in runs]


def coverage_svg(counts: np.ndarray) -> str:
    counts = np.asarray(counts)
    sectors = counts.shape[2]
    cell_w, cell_h, left, top = 30, 16, 150, 18
    w, h = left + sectors * cell_w + 10, top + 9 * cell_h + 22
    peak = max(1, int(counts.max()))
    out = [_svg_open(w, h, "coverage: heading × roll × pitch")]
    for s in range(sectors):
        out.append(f'<text x="{left + s * cell_w + cell_w / 2:.0f}" y="{top - 5}" '
                   f'text-anchor="middle" font-size="10">{s * HEADING_SECTOR_DEG:03.0f}</text>')
    for r in range(3):
        for p in range(3):
            y = top + (r * 3 + p) * cell_h
            out.append(f'<text x="{left - 4}" y="{y + cell_h - 4}" text-anchor="end" '
                       f'font-size="10">roll {ROLL_BANDS[r]}, {PITCH_BANDS[p]}</text>')
            for s in range(sectors):
                n = int(counts[r, p, s])
                a = 0.0 if n == 0 else 0.25 + 0.75 * math.log1p(n) / math.log1p(peak)
                fill = f'fill="#1f77b4" fill-opacity="{a:.2f}"' if n else 'fill="#f3f3f3"'
                out.append(f'<rect x="{left + s * cell_w}" y="{y}" width="{cell_w - 1}" '
                           f'height="{cell_h - 1}" {fill}><title>{n} samples</title></rect>')
    out.append(f'<text x="{left}" y="{h - 6}" font-size="10">heading sector (deg), '
               f'shade: samples (log)</text></svg>')
    return "".join(out)


# --- plots -----------------------------------------------------------------------------------

def _svg_open(w: int, h: int, label: str) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
            f'viewBox="0 0 {w} {h}" role="img" aria-label="{html.escape(label)}" '
            f'font-family="sans-serif">')


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else [0.0]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [k * step for k in range(math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9) + 1)]


def line_plot_svg(series: list[tuple[str, np.ndarray, np.ndarray, str, int]], *, x_label: str,
                  y_label: str, title: str, x_ticks: list[float] | None = None,
                  x_range: tuple[float, float] | None = None, width: int = 600,
                  height: int = 254) -> str:
    """Series of (label, x, y, style, colour number) with style "line" or "points"; the legend
    in a row between the title and the plot (never over the data)."""
    left, right, top, bottom = 52, 12, 38, 36
    xs = [np.asarray(x, float) for _, x, _, _, _ in series]
    ys = [np.asarray(y, float) for _, _, y, _, _ in series]
    finite_x = np.concatenate([x[np.isfinite(x)] for x in xs] or [np.zeros(0)])
    finite_y = np.concatenate([y[np.isfinite(y)] for y in ys] or [np.zeros(0)])
    x0, x1 = x_range or ((float(finite_x.min()), float(finite_x.max())) if finite_x.size
                         else (0.0, 1.0))
    if x1 <= x0:
        x1 = x0 + 1.0
    span = float(np.max(np.abs(finite_y))) if finite_y.size else 1.0
    span = max(span * 1.1, 0.05)
    y0, y1 = -span, span
    pw, ph = width - left - right, height - top - bottom

    def px(x: np.ndarray) -> np.ndarray:
        return left + (x - x0) / (x1 - x0) * pw

    def py(y: np.ndarray) -> np.ndarray:
        return top + (y1 - y) / (y1 - y0) * ph

    out = [_svg_open(width, height, title),
           f'<text x="{left}" y="15" font-size="12" font-weight="bold">{html.escape(title)}</text>',
           f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>']
    for t in x_ticks or nice_ticks(x0, x1, 6):
        if x0 <= t <= x1:
            x = float(px(np.array(t)))
            out.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + ph}" '
                       f'stroke="#eee"/><text x="{x:.1f}" y="{top + ph + 13}" font-size="10" '
                       f'text-anchor="middle">{t:g}</text>')
    for t in nice_ticks(y0, y1, 4):
        y = float(py(np.array(t)))
        out.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + pw}" y2="{y:.1f}" '
                   f'stroke="{"#999" if t == 0 else "#eee"}"/><text x="{left - 4}" '
                   f'y="{y + 3:.1f}" font-size="10" text-anchor="end">{t:g}</text>')
    out.append(f'<text x="{left + pw / 2:.0f}" y="{height - 6}" font-size="11" '
               f'text-anchor="middle">{html.escape(x_label)}</text>'
               f'<text x="12" y="{top + ph / 2:.0f}" font-size="11" text-anchor="middle" '
               f'transform="rotate(-90 12 {top + ph / 2:.0f})">{html.escape(y_label)}</text>')
    lx, ly = left, top - 6  # the legend's row
    for (label, _, _, style, c), x, y in zip(series, xs, ys):
        colour = COLOURS[c % len(COLOURS)]
        ok = (np.isfinite(x) & np.isfinite(y)).tolist()
        sx, sy = px(x).round(1).tolist(), py(np.clip(y, y0, y1)).round(1).tolist()
        if style == "line":
            d, pen = [], "M"
            for good, a, b in zip(ok, sx, sy):
                if good:
                    d.append(f"{pen}{a} {b}")
                pen = "L" if good else "M"
            out.append(f'<path d="{" ".join(d)}" fill="none" stroke="{colour}" '
                       f'stroke-width="1.3"/>')
        else:
            out.extend(f'<circle cx="{a}" cy="{b}" r="2.2" fill="{colour}"/>'
                       for good, a, b in zip(ok, sx, sy) if good)
        mark = (f'<circle cx="{lx + 6}" cy="{ly - 4}" r="2.5" fill="{colour}"/>'
                if style == "points" else f'<line x1="{lx}" y1="{ly - 4}" x2="{lx + 12}" '
                f'y2="{ly - 4}" stroke="{colour}" stroke-width="2"/>')
        out.append(f'{mark}<text x="{lx + 16}" y="{ly}" font-size="10">'
                   f'{html.escape(label)}</text>')
        lx += 16 + 6 * len(label) + 14  # about 6 px a character at 10 px
    out.append("</svg>")
    return "".join(out)


def card_svg(card: list[dict[str, Any]], index: int, message: str) -> str:
    """The deviation card of calibration.json: before and after, model and measured."""
    h = np.array([c["heading_deg"] for c in card], float)

    def col(k: str) -> np.ndarray:
        return np.array([math.nan if c[k] is None else c[k] for c in card], float)

    return line_plot_svg([("before (model)", h, col("before_deg"), "line", 0),
                          ("after (model)", h, col("after_deg"), "line", 1),
                          ("before (measured)", h, col("measured_before_deg"), "points", 0),
                          ("after (measured)", h, col("measured_after_deg"), "points", 1)],
                         x_label="magnetic heading (deg)", y_label="deviation (deg)",
                         title=f"Deviation card, compass {index} ({message})",
                         x_ticks=[float(t) for t in range(0, 361, 45)], x_range=(0.0, 360.0))


def residual_svg(s: Series, index: int) -> str:
    k = _thin(len(s.t_s), MAX_PLOT_POINTS)
    t = s.t_s[k] - (s.t_s[0] if len(s.t_s) else 0.0)
    return line_plot_svg([("before (vehicle now)", t, s.before_deg[k], "line", 0),
                          ("after (this calibration)", t, s.after_deg[k], "line", 1)],
                         x_label="time (s)", y_label="heading residual (deg)",
                         title=f"Residual against the reference over time, compass {index}")


# --- the view --------------------------------------------------------------------------------

def _find(doc: dict[str, Any], key: str) -> Any:
    """``key`` in ``doc`` or in one of its dict values (where a newer schema may put it)."""
    if key in doc:
        return doc[key]
    return next((v[key] for v in doc.values() if isinstance(v, dict) and key in v), None)


def params_rows(wanted: dict[str, float], current: dict[str, float]) -> list[dict[str, Any]]:
    rows = []
    for name, value in sorted(wanted.items()):
        now = current.get(name)
        rows.append({"name": name, "current": now, "wanted": value,
                     "changes": now is None or not math.isclose(float(now), float(value),
                                                                rel_tol=1e-6, abs_tol=1e-6)})
    return rows


def calibration_view(doc: dict[str, Any], series: dict[int, Series],
                     current_params: dict[str, float] | None) -> dict[str, Any]:
    """The page's calibration part: figures straight from the calibration.json ``doc``, plots
    and coverage from ``series``; ``current_params`` are the vehicle's values now."""
    current = dict(current_params or {})
    compasses = []
    for c in doc["compasses"]:
        o, f = c["observability"], c["fit"]
        s = series.get(c["index"])
        cov = coverage(s.heading_deg, s.roll_deg, s.pitch_deg) if s is not None else None
        compasses.append({
            "index": c["index"], "message": c["message"], "status": c["status"],
            "predicted_heading_error_deg": o["predicted_heading_error_deg"],
            "predicted_heading_error_max_deg": o["predicted_heading_error_max_deg"],
            "vehicle_predicted_heading_error_deg": _find(c,
                                                         "vehicle_predicted_heading_error_deg"),
            "true_heading_error_deg": c.get("true_heading_error_deg"),
            "heading_rms_before_deg": f["heading_rms_before_deg"],
            "heading_rms_after_deg": f["heading_rms_after_deg"],
            "residual_rms_mG": f["residual_rms_mG"], "samples_used": f["samples_used"],
            "heading_span_deg": o["heading_span_deg"], "roll_range_deg": o["roll_range_deg"],
            "pitch_range_deg": o["pitch_range_deg"], "missing_motion": o["missing_motion"],
            "kept_terms": o["kept_terms"],
            "coefficients_deg": c["deviation_coefficients_deg"],
            "needs_reboot": c["ardupilot_split"]["needs_reboot"],
            "card_svg": card_svg(c["deviation_card"], c["index"], c["message"]),
            "residual_svg": residual_svg(s, c["index"]) if s is not None and len(s.t_s) else "",
            "coverage": cov,
            "params": params_rows(c["ardupilot_params"], current),
        })
    return {"source": doc["source"], "status": doc["status"], "generator": doc["generator"],
            "reference": doc["reference"], "earth_field": doc["earth_field"],
            "local_field": {k: doc["local_field"][k] for k in
                            ("declination_deg", "inclination_deg", "intensity_nT", "estimated")},
            "warnings": doc["warnings"], "compasses": compasses}


def coverage_view(series: dict[int, Series]) -> dict[int, dict[str, Any]]:
    """Coverage per compass before there is a calibration (samples only)."""
    return {i: coverage(s.heading_deg, s.roll_deg, s.pitch_deg) for i, s in series.items()}
