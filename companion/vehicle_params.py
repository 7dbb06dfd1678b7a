"""The parameters each compass gets on the vehicle, chosen by the heading ArduPilot will show.

Per compass two candidates (:mod:`companion.estimation.vehicle`):

- *custom rotation*: the polar split ``(I+F)⁻¹ = S R`` with R written as COMPASS_ORIENTn =
  101/102 (CUST_ROTk_*, a reboot); exact up to int16. An internal compass can take it only made
  external (COMPASS_EXTERNn = 2, ``Settings.force_external``), since ArduPilot gives an internal
  compass AHRS_ORIENTATION and never COMPASS_ORIENTn (AP_Compass_Backend::rotate_field);
- *symmetric fit*: OFS and SCALE·DIA/ODI fitted directly to the heading the vehicle will show
  at the orientation it has now (no reboot).

ArduPilot has two custom rotations: they go to the compasses where the rotation lowers most the
heading error the vehicle is predicted to show, (V3) with the fit's own σ (and by more than
``max_dropped_rotation_deg``: a reboot is not asked for what the fit's noise hides). Then the
do-no-harm rule: the current calibration is judged on the same fit, and a compass whose new set
is not better beyond the fit's uncertainty keeps its calibration (no parameter of it is
proposed).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from companion import ardupilot, frames
from companion.estimation import vehicle
from companion.estimation.fit import OBSERVED_RATIO
from companion.estimation.localfield import vehicle_model
from companion.model import PoissonModel

if TYPE_CHECKING:
    from companion.pipeline import CompassFit, CompassResult, Settings


@dataclass(frozen=True)
class VehicleOutcome:
    """What compass ``index`` gets on the vehicle, and the heading error it will show there."""

    method: str  # "custom rotation", "custom rotation, forced external", "symmetric fit"
    decision: str  # "change" or "keep" (the current calibration)
    reason: str
    new: vehicle.VehicleError  # of the proposed parameters
    current: vehicle.VehicleError  # of the vehicle's parameters now, on the same fit
    proposed: dict[str, float] = field(default_factory=dict)  # even when kept (for the record)
    rotation_gain_deg: float = 0.0  # (V3) a custom rotation gains over the symmetric fit

    @property
    def predicted_heading_error_deg(self) -> float:
        """(V3) of what the vehicle will have: the new set if changed, else the current one."""
        return (self.new if self.decision == "change" else self.current).predicted_deg


@dataclass(frozen=True, eq=False)
class _Candidates:
    cf: "CompassFit"
    grid: vehicle.Grid
    written: PoissonModel  # the model written (_written_model)
    symmetric: ardupilot.ParamSolution
    exact_gain_deg: float  # (V3) gained over symmetric; nan when no exact candidate is possible
    offer: str | None = None  # what --force-external would give an internal compass
    offset_deg: float = 0.0  # the declination anomaly ArduPilot does not know (chart_offset_deg)


def chart_offset_deg(cf: "CompassFit", settings: "Settings") -> float:
    """The local declination's anomaly the vehicle does not know: ArduPilot turns the compass
    true with its chart's declination, unless the local one is written (--write-declination)."""
    if settings.write_declination and "declination" in cf.anomaly.estimated:
        return 0.0
    return cf.anomaly.declination_deg


def _written_model(cf: "CompassFit", current: dict[str, float], measured: bool,
                   settings: "Settings") -> PoissonModel:
    """The model to realise: the fit's, referred to the declination ArduPilot will use, with
    what the data barely see held as the vehicle has it: the terms the fit kept (already at the
    current calibration), and without a heading reference the rotation about the vertical when
    the fit does not fix it OBSERVED_RATIO times better than the prior does."""
    m, prior = cf.fit.model, cf.fit.prior
    if not measured and prior is not None:
        sigma = vehicle.vertical_rotation_sigma_rad(cf.fit.covariance)
        prior_sigma = vehicle.vertical_rotation_sigma_rad(np.diag(prior.sigma ** 2))
        if not sigma < OBSERVED_RATIO * prior_sigma:
            held = ardupilot.CompassCorrection.from_params(cf.samples.index, current)
            m = vehicle.without_vertical_rotation(m, held.implied_model())
    return vehicle_model(m, chart_offset_deg(cf, settings))


def _error(cf: "CompassFit", grid: vehicle.Grid, params: dict[str, float],
           now: ardupilot.CompassCorrection, offset_deg: float) -> vehicle.VehicleError:
    corr = ardupilot.CompassCorrection.from_params(cf.samples.index, params)
    return vehicle.predict(corr, cf.fit.model, now.orientation, cf.field_ned_mG, grid,
                           cf.observability.predicted_heading_error_deg, offset_deg)


def _symmetric(cf: "CompassFit", grid: vehicle.Grid, written: PoissonModel,
               current: dict[str, float]) -> ardupilot.ParamSolution:
    """OFS and SCALE·DIA/ODI fitted to the vehicle's heading, the orientation left as it is."""
    index = cf.samples.index
    sym = vehicle.fit_symmetric(written, cf.field_ned_mG, grid)  # written: chart-referred
    params = ardupilot.correction_params(index, sym.matrix, sym.offsets_mG)
    _, r = ardupilot.polar_split(written)
    warn = ardupilot.offsets_warning(index, sym.offsets_mG, current)
    return ardupilot.ParamSolution(index, params, float(np.degrees(
        frames.rotation_angle(r))), False, 0.0, False, (warn,) if warn else ())


def _exact(cf: "CompassFit", written: PoissonModel, planned: dict[str, float], settings: "Settings"
           ) -> ardupilot.ParamSolution | None:
    sol = ardupilot.split_params(written, cf.samples.index, planned, cf.field_ned_mG,
                                 write_rotation=True, force_external=settings.force_external)
    return sol if sol.rotation_kept else None


def _external_offer(cf: "CompassFit", grid: vehicle.Grid, written: PoissonModel, current: dict[str, float],
                    settings: "Settings", sym: vehicle.VehicleError,
                    now: ardupilot.CompassCorrection, offset_deg: float) -> str | None:
    """For an internal compass left to the symmetric fit: what forcing it external would give
    (with the custom rotations as they are now)."""
    index = cf.samples.index
    if settings.force_external or ardupilot.orientation_param(index, current)[0] != \
            "AHRS_ORIENTATION":
        return None
    sol = ardupilot.split_params(written, index, current, cf.field_ned_mG, write_rotation=True,
                                 force_external=True)
    if not sol.rotation_kept:
        return None
    forced = _error(cf, grid, {**current, **sol.params}, now, offset_deg)
    if sym.predicted_deg - forced.predicted_deg <= settings.max_dropped_rotation_deg:
        return None
    ext = ardupilot.names(index)["external"]
    return (f"compass {index} is internal (AHRS_ORIENTATION): its soft-iron rotation cannot be "
            f"written; the best offsets and symmetric matrix leave {sym.predicted_deg:.2f}° on "
            f"the vehicle; --force-external ({ext} = 2, a custom orientation, a reboot; a later "
            f"AHRS_ORIENTATION change would no longer turn it) would give "
            f"{forced.predicted_deg:.2f}°")


def choose(fits: list["CompassFit"], current: dict[str, float], settings: "Settings",
           measured: bool = True
           ) -> dict[int, tuple[dict[str, float], ardupilot.ParamSolution, VehicleOutcome]]:
    """Per compass index: (the parameters the others' plan leaves, the solution to write — no
    parameters when the current calibration is kept —, its vehicle outcome)."""
    cands = []
    for cf in fits:
        grid = vehicle.Grid.of(cf.samples.roll_rad, cf.samples.pitch_rad)
        written = _written_model(cf, current, measured, settings)
        off = chart_offset_deg(cf, settings)
        now = ardupilot.CompassCorrection.from_params(cf.samples.index, current)
        sym = _symmetric(cf, grid, written, current)
        exact = _exact(cf, written, current, settings)
        sym_error = _error(cf, grid, {**current, **sym.params}, now, off)
        gain = float("nan") if exact is None else (
            sym_error.predicted_deg
            - _error(cf, grid, {**current, **exact.params}, now, off).predicted_deg)
        offer = _external_offer(cf, grid, written, current, settings, sym_error, now, off)
        cands.append(_Candidates(cf, grid, written, sym, gain, offer, off))
    planned = dict(current)
    out = {}
    for c in sorted(cands, key=lambda c: -np.nan_to_num(c.exact_gain_deg, nan=-np.inf)):
        index = c.cf.samples.index
        now = ardupilot.CompassCorrection.from_params(index, current)  # the model's frame
        solution, method = c.symmetric, "symmetric fit"
        if c.exact_gain_deg > settings.max_dropped_rotation_deg:
            exact = _exact(c.cf, c.written, planned, settings)
            if exact is not None:
                solution = exact
                method = "custom rotation" + (", forced external" if any(
                    k.startswith("COMPASS_EXTERN") for k in exact.params) else "")
        new = _error(c.cf, c.grid, {**planned, **solution.params}, now, c.offset_deg)
        cur = _error(c.cf, c.grid, planned, now, c.offset_deg)
        decision, reason = vehicle.decide(cur, new, vehicle.bias_heading_sigma_deg(
            settings.vertical_bias_deg, c.cf.field_ned_mG))
        outcome = VehicleOutcome(method, decision, reason, new, cur, dict(solution.params),
                                 float(np.nan_to_num(c.exact_gain_deg)))
        if method == "symmetric fit" and np.isfinite(c.exact_gain_deg) \
                and c.exact_gain_deg > settings.max_dropped_rotation_deg:
            solution = replace(solution, warnings=(*solution.warnings, (
                f"compass {index}: both custom rotations went to compasses that gain more: "
                f"its rotation would have gained {c.exact_gain_deg:.2f}° on the vehicle")))
        if c.offer and decision == "change":
            solution = replace(solution, warnings=(*solution.warnings, c.offer))
        if decision == "keep":
            solution = replace(solution, params={}, rotation_kept=False, needs_reboot=False,
                               warnings=())
        out[index] = (dict(planned), solution, outcome)
        planned.update(solution.params)
    return out


def push_selection(compasses: Iterable["CompassResult"], limit_deg: float
                   ) -> tuple[dict[str, float], list[str]]:
    """What a live push writes, compass by compass by the vehicle's own figure: the parameters
    of each compass that is ok, changes, and is predicted within ``limit_deg`` on the vehicle;
    and one line per compass left alone, saying why."""
    wanted: dict[str, float] = {}
    left = []
    for r in compasses:
        v = r.vehicle
        figure = v.predicted_heading_error_deg if v is not None \
            else r.observability.predicted_heading_error_deg
        if v is not None and v.decision == "keep":
            left.append(f"compass {r.index}: keeps its current calibration ({v.reason})")
        elif r.status != "ok":
            left.append(f"compass {r.index}: {r.status_reason or r.status}")
        elif figure > limit_deg:
            left.append(f"compass {r.index}: {figure:.3f}° predicted on the vehicle, above the "
                        f"push limit {limit_deg:g}°")
        else:
            wanted.update(r.solution.params)
    return wanted, left


CLEARLY_BETTER = 2.0  # the best compass's vehicle figure at most half the next one's


@dataclass(frozen=True)
class VehicleWide:
    """What concerns the vehicle as a whole: which compass to trust, and the declination."""

    best_index: int | None  # the compass clearly best on the vehicle (None: none is)
    trust: str  # in words: which compass to trust and why (or why none stands out)
    proposed: dict[str, float]  # COMPASS_PRIMARY / COMPASS_USEn / COMPASS_DEC / AUTODEC
    written: dict[str, float]  # the part asked for (--set-primary, --write-declination)
    declination: str = ""  # what writing COMPASS_DEC means, when offered


def vehicle_wide(results: list["CompassResult"], current: dict[str, float],
                 settings: "Settings", chart_declination_deg: float) -> VehicleWide:
    """Which compass to trust on the vehicle (COMPASS_PRIMARY where the firmware has it, else
    the COMPASS_PRIO1_ID to give it; COMPASS_USEn = 0 for a compass not ok on the vehicle), and
    the local declination as COMPASS_DEC with COMPASS_AUTODEC = 0 where it was estimated."""
    ranked = sorted(results, key=lambda r: r.vehicle_error_deg)
    best, proposed, words = None, {}, []
    if len(ranked) >= 2 and ranked[0].status == "ok":
        if ranked[1].vehicle_error_deg >= CLEARLY_BETTER * ranked[0].vehicle_error_deg:
            best = ranked[0].index
            words.append(f"compass {best} is clearly best on the vehicle "
                         f"({ranked[0].vehicle_error_deg:.3f}° predicted, next compass "
                         f"{ranked[1].index} {ranked[1].vehicle_error_deg:.3f}°)")
            if "COMPASS_PRIMARY" in current:  # before ArduPilot 4.0
                proposed["COMPASS_PRIMARY"] = float(best - 1)
            elif (dev := current.get(ardupilot.names(best)["dev_id"])) is not None:
                words.append(f"make it the first priority, COMPASS_PRIO1_ID = {dev:.0f} (its "
                             "COMPASS_DEV_ID; not written: it renumbers the compasses)")
        else:
            words.append("no compass is clearly better than the others on the vehicle")
        for r in ranked[1:]:
            if r.status != "ok":
                use = "COMPASS_USE" + ("" if r.index == 1 else str(r.index))
                proposed[use] = 0.0
                words.append(f"compass {r.index} is not ok on the vehicle ({r.status_reason}): "
                             f"{use} = 0 keeps it out of the heading")
    trust = "; ".join(words)
    decl_note = ""
    if any("declination" in r.anomaly.estimated for r in results):
        local = [r.anomaly.declination_deg for r in results if "declination" in r.anomaly.estimated]
        decl = chart_declination_deg + float(np.mean(local))
        proposed["COMPASS_DEC"] = float(np.radians(decl))
        proposed["COMPASS_AUTODEC"] = 0.0
        decl_note = (f"local declination {decl:+.2f}° (chart {chart_declination_deg:+.2f}°)"
                     + (" written" if settings.write_declination else
                        " offered (--write-declination)")
                     + " as COMPASS_DEC with COMPASS_AUTODEC = 0: ArduPilot then keeps it fixed "
                     "for the whole voyage instead of following its chart as the ship moves; "
                     "write it again in other waters, or set COMPASS_AUTODEC = 1")
    written = {k: v for k, v in proposed.items()
               if (settings.set_primary and k.startswith(("COMPASS_PRIMARY", "COMPASS_USE")))
               or (settings.write_declination and k in ("COMPASS_DEC", "COMPASS_AUTODEC"))}
    return VehicleWide(best, trust, proposed, written, decl_note)
