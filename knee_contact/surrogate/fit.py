"""Fits: per design point the Hertz law, then each field over the pose.

Planar: per condyle and point (y_max, k, n) by nonlinear least squares (and from it, with
``surrogate.law: log_quadratic``, y_max and the approaches at the reference loads) and ratio (and arm) as
means of quotients over its loads without edge contact; then each field over (x_t, z_r) by
Kriging and poly-Fourier. Six DOF: the same per condyle, along the condyle's approach, its
fields over the condyle's inputs by Kriging (in the adaptive loop and at its end) and by
poly-Fourier (once, on the final design). The hold-out errors compare a fitted surrogate with the EF.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import PLANAR_MIN_POINTS, Config
from .design import design_box, region_centres
from .engine import Result, Task
from .fields import Kriging, PolyFourier, SurrogateError, monomial_exponents, single_threaded_blas
from .hertz import fit_hertz, fit_log_quadratic
from .law import HERTZ, PlanarLaw
from .model import D_REF, FAMILIES, MIN_FIT_LOADS, Domain, EdgeLimits, clean_rows
from .six import CONDYLE_FIELDS, CONDYLE_INPUTS, CONDYLE_STEP_AXES, Condyle, PoseBoxDomain, Surrogate6, condyle_inputs


def make_domain(cfg: Config, fy_max: dict[str, float]) -> Domain:
    """The planar design box of ``cfg`` with each region's heaviest F_y (N)."""
    s = cfg.surrogate
    return Domain(x=(s.x_range_mm[0] * 1e-3, s.x_range_mm[1] * 1e-3),
                  z_r=(math.radians(s.flexion_range_deg[0]), math.radians(s.flexion_range_deg[1])), fy_max=fy_max)


def planar_rows(res: Result) -> Result:
    """A region task's result (rows: load, y, fx, fy, fz, mx, my, mz, evaluations, edge share)
    in the planar rows' columns (load, y, fx, fy, mz, evaluations, edge share)."""
    return dataclasses.replace(res, rows=[(r[0], r[1], r[2], r[3], r[7], r[8], r[9]) for r in res.rows])


@dataclass
class PlanarFits:
    """The planar model's fits of one design: per region its :class:`PointFits` (``points``),
    field values and scaled sites ``u`` (m, 2) of its fitted points; the domain; the families'
    fields (family -> region -> field -> model); the fits' wall time (s)."""

    points: dict[str, PointFits]
    values: dict[str, dict[str, np.ndarray]]
    u: dict[str, np.ndarray]
    domain: Domain
    fams: dict[str, dict[str, dict[str, Any]]]
    fit_s: float
    law: PlanarLaw = HERTZ


def fit_planar(cfg: Config, pts: np.ndarray, results: dict[str, list[Result]], families: tuple[str, ...] = FAMILIES,
               min_points: int = PLANAR_MIN_POINTS) -> PlanarFits:
    """Per region (condyle) of ``cfg``, the Hertz law of each design point of ``pts`` (m, 2) from
    that region's results (region tasks, in the points' order), then its fields over (x_t, z_r)
    by each of ``families``. A region with fewer than ``min_points`` fitted points is refused."""
    pfs, values, us = {}, {}, {}
    law = PlanarLaw.from_config(cfg.surrogate)
    for nm, res in results.items():
        pf = point_fits(pts, [planar_rows(r) for r in res], cfg.contact.edge_share, law)
        if len(pf.fits) < min_points:
            dropped = sum(e["dropped"] for e in pf.edge)
            raise SurrogateError(f"condyle '{nm}': {len(pf.fits)} of {len(pts)} design points gave a fit of the "
                                 f"{law.name} law"
                                 f"{f' ({dropped} dropped for edge contact)' if dropped else ''}, fewer than the "
                                 f"{min_points} its fields need"
                                 f"{'; first failure: ' + pf.failed[0]['reason'] if pf.failed else ''}")
        pfs[nm] = pf
    domain = make_domain(cfg, {nm: float(np.array(pf.rows)[:, 5].max()) for nm, pf in pfs.items()})
    domain = dataclasses.replace(domain, edge={nm: edge_limits(domain, pf) for nm, pf in pfs.items()})
    t1 = time.perf_counter()
    fams: dict[str, dict[str, dict[str, Any]]] = {f: {} for f in families}
    for nm, pf in pfs.items():
        values[nm] = field_values(pf.fits, law)
        us[nm] = domain.scale(np.array([p[1] for p in pf.fits]), np.array([p[2] for p in pf.fits]))
        if families == FAMILIES:
            per = fit_fields(us[nm], values[nm], cfg)
        elif families == ("kriging",):
            per = {"kriging": fit_kriging(us[nm], values[nm], cfg)}
        else:
            raise SurrogateError(f"planar families {families}: expected {FAMILIES} or ('kriging',)")
        for f in families:
            fams[f][nm] = per[f]
    return PlanarFits(pfs, values, us, domain, fams, time.perf_counter() - t1, law)


@dataclass
class PointFits:
    """Per design point of the planar design: ``fits`` (index, x_t, z_r, Hertz fit, ratio, arm,
    the rows fitted), ``failed`` (analyses or fits that failed), ``rows`` (every analysis:
    x_t, z_r, then the engine's row), ``edge`` (the points with edge contact at some load) and
    ``sites`` (index, x_t, z_r, largest F_y without edge contact or inf) of every analysed point."""

    fits: list
    failed: list
    rows: list
    edge: list
    sites: list


def point_fits(pts: np.ndarray, results: list[Result], edge_share: float, law: PlanarLaw = HERTZ) -> PointFits:
    """Per design point: the fit of ``law`` (Hertz: y_max, k, n; log-quadratic: from the Hertz
    fit, y_max and the approaches at its reference loads), ratio and arm over its analyses without
    edge contact (a region's share of force on its boundary ring above ``edge_share``); a point
    with fewer than :data:`MIN_FIT_LOADS` of them is dropped, and reported in ``edge``."""
    rows, failed, fits, edge, sites = [], [], [], [], []
    for i, (res, (x, z)) in enumerate(zip(results, pts, strict=True)):
        x, z = float(x), float(z)
        if res.error:
            failed.append({"point": i, "x_t": x, "z_r": z, "reason": f"static analysis: {res.error}"})
            continue
        all_rows = np.array(res.rows)
        rows += [(x, z, *r) for r in res.rows]
        arr, fy_clean = clean_rows(all_rows, edge_share, 3)
        sites.append((i, x, z, fy_clean))
        if len(arr) < len(all_rows):
            cut = all_rows[all_rows[:, -1] > edge_share]
            edge.append({"point": i, "x_t": x, "z_r": z, "loads_n": sorted(cut[:, 0].tolist()),
                         "edge_share_max": float(cut[:, -1].max()),
                         "fy_clean": fy_clean if len(arr) >= MIN_FIT_LOADS else None,
                         "fitted_loads": len(arr), "dropped": len(arr) < MIN_FIT_LOADS})
            if len(arr) < MIN_FIT_LOADS:
                continue
        fit = fit_hertz(arr[:, 1], arr[:, 3])
        ratio = float(np.mean(arr[:, 2] / arr[:, 3]))
        arm = float(np.mean(arr[:, 4] / arr[:, 3]))
        if law.name == "log_quadratic":  # from the Hertz fit, which may miss a curved law's pairs
            fit = fit_log_quadratic(arr[:, 1], arr[:, 3], law.loads_n, fit)  # type: ignore[assignment]
        if not fit.ok:
            failed.append({"point": i, "x_t": x, "z_r": z, "reason": f"{law.name} fit: {fit.message}"})
            continue
        fits.append((i, x, z, fit, ratio, arm, arr))
    return PointFits(fits, failed, rows, edge, sites)


def edge_limits(domain: Domain, pf: PointFits) -> EdgeLimits:
    """The design's :class:`~knee_contact.surrogate.model.EdgeLimits` over the domain's scaled
    inputs, from every analysed point (none without edge contact)."""
    if not pf.edge:
        return EdgeLimits.none(2)
    sites = np.array([[p[1], p[2]] for p in pf.sites])
    return EdgeLimits(domain.scale(sites[:, 0], sites[:, 1]), np.array([p[3] for p in pf.sites]))


def edge_summary(edge: list, analyses: int, edge_share: float, ring_cells: int, limited_sites: int) -> dict[str, Any]:
    """The build's record of edge contact (report and model.json): counts and the points."""
    cut = sum(len(e["loads_n"]) for e in edge)
    unfitted = cut + sum(e["fitted_loads"] for e in edge if e["dropped"])  # a dropped point's other loads too
    return {"edge_share": edge_share, "ring_cells": ring_cells, "analyses": cut, "of_analyses": analyses,
            "points": len(edge), "dropped_points": sum(e["dropped"] for e in edge),
            "unfitted_analyses": unfitted, "limited_sites": limited_sites, "where": edge}


def field_values(fits: list, law: PlanarLaw = HERTZ) -> dict[str, np.ndarray]:
    """The fields (the law's order) at the fitted points ``fits`` (:class:`PointFits`' entries)."""
    per = [law.point_values(p[3]) for p in fits]
    out = {name: np.array([v[name] for v in per]) for name in law.fields[:-2]}
    return {**out, "ratio": np.array([p[4] for p in fits]), "arm": np.array([p[5] for p in fits])}


def fit_kriging(u: np.ndarray, values: dict[str, np.ndarray], cfg: Config) -> dict[str, Kriging]:
    """The Kriging family alone (what the adaptive design needs between batches), of the fields
    ``values`` (the law's order)."""
    kopt = cfg.surrogate.kriging
    names = tuple(values)
    out: dict[str, Kriging] = {}
    with single_threaded_blas():
        for group in kopt.shared_length_scales:
            shared = Kriging.fit_shared(u, [values[g] for g in group], kopt, first_own_start=True)
            for name, model in zip(group, shared, strict=True):
                out[name] = model
        for name in names:
            if name not in out:
                out[name] = Kriging(kopt).fit(u, values[name])
    return {name: out[name] for name in names}


def fit_fields(u: np.ndarray, values: dict[str, np.ndarray], cfg: Config) -> dict[str, dict[str, Any]]:
    """Fit every field with both families at scaled inputs u (m, 2)."""
    fams: dict[str, dict[str, Any]] = {f: {} for f in FAMILIES}
    names = tuple(values)
    fams["kriging"] = fit_kriging(u, values, cfg)
    pf = PolyFourier.fit_many(u, [values[name] for name in names], cfg.surrogate.polyfourier)
    fams["polyfourier"] = dict(zip(names, pf, strict=True))
    return {fam: {name: fams[fam][name] for name in names} for fam in FAMILIES}


def polyfourier_form(model: PolyFourier, domain: Domain) -> dict[str, Any]:
    """Which form a planar poly-Fourier field took, its transition line in pose units if blended
    (flexion at the domain's middle x_t, slope d flexion / d x_t, width of the step)."""
    centre = (0.5 * (domain.x[0] + domain.x[1]), 0.5 * (domain.z_r[0] + domain.z_r[1]))
    half = (0.5 * (domain.x[1] - domain.x[0]), 0.5 * (domain.z_r[1] - domain.z_r[0]))
    return condyle_polyfourier_form(model, centre, half, "at_x_mm")


def condyle_polyfourier_form(model: PolyFourier, centre, half, at: str = "at_c_x_mm") -> dict[str, Any]:
    """Which form a poly-Fourier field over scaled inputs (s - centre) / half took, and if blended
    its transition in physical units: the flexion at the step's middle AP input (``at``, mm), the
    slope d flexion / d AP input and the width (a six-DOF condyle's C_x, the plane's x_t)."""
    d = model.describe()
    out: dict[str, Any] = {"form": d["form"], "loo_rms": d["loo_rms"]}
    if d["form"] == "blended":
        c, s0, delta, d1, d2 = (float(v) for v in model.blend)
        iu, iv = model.step_axes
        hx, hz, cx, cz = float(half[iu]), float(half[iv]), float(centre[iu]), float(centre[iv])
        out["transition"] = {at: cx * 1e3, "flexion_deg": math.degrees(cz + hz * s0),
                             "slope_deg_per_mm": math.degrees(c * hz / hx) * 1e-3,
                             "width_deg": math.degrees(delta * hz), "piece_degrees": [int(d1), int(d2)],
                             "scaled": [c, s0, delta]}
    return out


@dataclass
class HoldoutData:
    """EF at the hold-out poses: where (x, z_r), the y_t found, and the forces. Poses whose
    analysis failed (``failed``) or had edge contact (``edge_contact``: the EF's patch is cut,
    and the surrogate flags such answers out of its domain) are left out."""

    x: np.ndarray
    z_r: np.ndarray
    y: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    mz: np.ndarray
    failed: int
    edge_contact: int = 0

    @classmethod
    def from_results(cls, tasks: list[Task], res: list[Result], edge_share: float) -> HoldoutData:
        ok = [i for i, r in enumerate(res) if not r.error]
        cut = {i for i in ok if res[i].rows[0][-1] > edge_share}
        ok = [i for i in ok if i not in cut]
        col = lambda j: np.array([res[i].rows[0][j] for i in ok], dtype=float)  # noqa: E731
        return cls(np.array([tasks[i].x for i in ok]), np.array([tasks[i].z_r for i in ok]), col(1), col(2), col(3),
                   col(4), len(res) - len(ok) - len(cut), len(cut))


def rel_rms(pred: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - ref) ** 2)) / max(np.sqrt(np.mean(ref**2)), 1e-300))


def _condyle_values(q: np.ndarray, results: list[Result], zc: float,
                    edge_share: float) -> tuple[np.ndarray, dict, list, int, dict[str, Any]]:
    """Per design point of one condyle: inputs s (k, 5), field values, failures, EF rows, and
    the design's edge contact: ``points`` (those with edge contact at some load; their other
    loads are fitted, or the point dropped below 3), ``analyses`` with it, ``fit_rows`` and
    ``fit_poses`` (the rows fitted and the pose, per fitted point), ``sites`` (inputs of every
    analysed point) and their ``fy_clean`` (:func:`~knee_contact.surrogate.model.clean_rows`)."""
    s_list, vals, failed, rows = [], {f: [] for f in CONDYLE_FIELDS}, [], 0
    edge: dict[str, Any] = {"points": [], "analyses": 0, "unfitted_analyses": 0, "fit_rows": [], "fit_poses": [],
                            "sites": [], "fy_clean": []}
    for i, (p, res) in enumerate(zip(q, results, strict=True)):
        if res.error:
            failed.append({"point": i, "reason": f"static analysis: {res.error}"})
            continue
        every = np.array(res.rows)  # load, y, fx, fy, fz, mx, my, mz, evaluations, edge share
        rows += len(every)
        arr, fy_clean = clean_rows(every, edge_share, 3)
        edge["sites"].append(condyle_inputs(p, zc)[0][0])
        edge["fy_clean"].append(fy_clean)
        if len(arr) < len(every):
            cut = every[every[:, -1] > edge_share]
            dropped = len(arr) < MIN_FIT_LOADS
            edge["points"].append({"point": i, "pose": [float(v) for v in p], "loads_n": sorted(cut[:, 0].tolist()),
                                   "edge_share_max": float(cut[:, -1].max()),
                                   "fy_clean": None if dropped else fy_clean, "fitted_loads": len(arr),
                                   "dropped": dropped})
            edge["analyses"] += len(cut)
            edge["unfitted_analyses"] += len(every) if dropped else len(cut)
            if dropped:
                continue
        fit = fit_hertz(arr[:, 1] - zc * math.sin(p[4]), arr[:, 3])
        if not fit.ok:
            failed.append({"point": i, "reason": f"hertz fit: {fit.message}"})
            continue
        fy = arr[:, 3]
        vals["log_f"].append(math.log(fit.k) + fit.n * math.log(D_REF))
        vals["n"].append(fit.n)
        vals["y_max"].append(fit.y_max)
        for name, col in (("ratio_x", 2), ("ratio_z", 4), ("arm_x", 5), ("arm_y", 6), ("arm_z", 7)):
            vals[name].append(float(np.mean(arr[:, col] / fy)))
        s_list.append(condyle_inputs(p, zc)[0][0])
        edge["fit_rows"].append(arr)
        edge["fit_poses"].append(p)
    return np.array(s_list), {k: np.array(v) for k, v in vals.items()}, failed, rows, edge


def _input_box(cfg: Config, zc: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-width (5,) of a condyle's inputs over the pose box (corners and a grid
    of adduction and rotation, as C_x and C_z are not monotonic in them)."""
    lo, hi = design_box(cfg, 6)
    g = np.linspace(0.0, 1.0, 21)
    aa, rr = np.meshgrid(lo[3] + g * (hi[3] - lo[3]), lo[4] + g * (hi[4] - lo[4]))
    corners = []
    for x in (lo[0], hi[0]):
        for z in (lo[1], hi[1]):
            q = np.zeros((aa.size, 6))
            q[:, 0], q[:, 2], q[:, 4], q[:, 5] = x, z, aa.ravel(), rr.ravel()
            corners.append(condyle_inputs(q, zc)[0])
    s = np.vstack(corners)
    smin, smax = s.min(axis=0), s.max(axis=0)
    smin[2], smax[2] = lo[2], hi[2]
    return 0.5 * (smin + smax), 0.5 * (smax - smin)


def fit_condyle(cfg: Config, nm: str, q: np.ndarray, results: list[Result],
                theta: np.ndarray | None = None) -> dict[str, Any]:
    """One condyle's Kriging fields from its design poses q (k, 6) and their results: length
    scales by maximum likelihood, or ``theta`` as given (the adaptive design between refits)."""
    opts = cfg.surrogate6.kriging.options()
    zc = region_centres(cfg)[nm]
    s, vals, failed, rows, edge = _condyle_values(q, results, zc, cfg.contact.edge_share)
    terms = len(monomial_exponents(opts.trend_degree, len(CONDYLE_INPUTS)))
    if len(s) <= terms:
        dropped = sum(e["dropped"] for e in edge["points"])
        raise SurrogateError(f"condyle '{nm}': {len(s)} of {len(q)} design points gave a Hertz fit"
                             f"{f' ({dropped} dropped for edge contact)' if dropped else ''}, "
                             f"the Kriging trend needs more than {terms}"
                             f"{'; first failure: ' + failed[0]['reason'] if failed else ''}")
    centre, half = _input_box(cfg, zc)
    limits = (EdgeLimits((np.array(edge["sites"]) - centre) / half, np.array(edge["fy_clean"]))
              if edge["points"] else EdgeLimits.none(len(CONDYLE_INPUTS)))
    u = (s - centre) / half
    with single_threaded_blas():
        models = Kriging.fit_shared(u, [vals[f] for f in CONDYLE_FIELDS], opts, theta=theta)
    fy_max = max(float(np.max(np.array(r.rows)[:, 3])) for r in results if not r.error)
    return {"z_c": zc, "models": models, "centre": centre, "half": half, "values": vals, "inputs": s,
            "failed": failed, "rows": rows, "fy_max": fy_max, "design": q,
            "fit_rows": edge["fit_rows"], "fit_poses": np.array(edge["fit_poses"]),
            "edge": limits, "edge_points": edge["points"], "edge_analyses": edge["analyses"],
            "edge_unfitted": edge["unfitted_analyses"]}


def fit_condyles(cfg: Config, q: np.ndarray, results: dict[str, list[Result]]) -> dict[str, Any]:
    """Kriging fields per condyle from one design's results."""
    return {nm: fit_condyle(cfg, nm, q, results[nm]) for nm in region_centres(cfg)}


def fit_condyles_polyfourier(cfg: Config, fits: dict[str, Any]) -> float:
    """Each condyle's poly-Fourier fields over its fitted points (``surrogate6.polyfourier``, the
    step across (C_x, flexion)), kept in its fit as ``fits[nm]["polyfourier"]``; returns the wall
    time (s). The condyles are fitted on threads (the fits are BLAS solves, which release the GIL,
    each on one BLAS thread)."""
    opts = cfg.surrogate6.polyfourier

    def one(f: dict[str, Any]) -> list[PolyFourier]:
        u = (f["inputs"] - f["centre"]) / f["half"]
        return PolyFourier.fit_many(u, [f["values"][n] for n in CONDYLE_FIELDS], opts, step_axes=CONDYLE_STEP_AXES)

    t0 = time.perf_counter()
    # BLAS held to one thread for the whole pool, here: the limit is the process's, and a thread
    # leaving its own limit would restore BLAS's threads under the other (other sums, other bits).
    with single_threaded_blas(), ThreadPoolExecutor(max_workers=max(1, min(len(fits), os.cpu_count() or 1))) as pool:
        for f, models in zip(fits.values(), pool.map(one, fits.values()), strict=True):
            f["polyfourier"] = models
    return time.perf_counter() - t0


def surrogate_from_fits(cfg: Config, fits: dict[str, Any], family: str = "kriging") -> Surrogate6:
    """The six-DOF surrogate of one family from the condyles' fits (poly-Fourier: after
    :func:`fit_condyles_polyfourier`)."""
    lo, hi = design_box(cfg, 6)
    dom = PoseBoxDomain(tuple(lo.tolist()), tuple(hi.tolist()), {nm: f["fy_max"] for nm, f in fits.items()},
                  {nm: f["edge"] for nm, f in fits.items()})
    key = "models" if family == "kriging" else "polyfourier"
    return Surrogate6(dom, {nm: Condyle(f["z_c"], tuple(f[key]), f["centre"], f["half"])
                            for nm, f in fits.items()})


def holdout_errors(tasks: list[Task], res: list[Result], surrogates: dict[str, Any],
                   edge_share: float) -> dict[str, Any]:
    """The EF at the hold-out analyses (``tasks``, :func:`~knee_contact.surrogate.design.holdout_design`)
    against each surrogate family (name -> planar SurrogateContact or six-DOF Surrogate6),
    the analyses that failed or had edge contact (whose EF patch is cut; the surrogate flags
    them) left out. Planar: F_y, F_x and M_z per family; six-DOF: per family the wrench per
    condyle, and the worse condyle's F_y error; the Kriging family's at the top (as models
    built before the six-DOF poly-Fourier have it), every family's under its name."""
    cut = sum(1 for r in res if not r.error and r.rows[0][-1] > edge_share)
    head: dict[str, Any] = {"failed": sum(1 for r in res if r.error), "edge_contact": cut}
    if all(getattr(sur, "dof", 3) == 3 for sur in surrogates.values()):
        h = HoldoutData.from_results(tasks, res, edge_share)
        out: dict[str, Any] = {"poses": len(h.x), **head, "ef_fy_rms": float(np.sqrt(np.mean(h.fy**2))),
                               "ef_fx_rms": float(np.sqrt(np.mean(h.fx**2)))}
        for fam, sur in surrogates.items():
            b = sur.evaluate(h.x, h.y, h.z_r)
            out[fam] = {
                "fy_rel_rms": rel_rms(b.fy, h.fy), "fx_rel_rms": rel_rms(b.fx, h.fx),
                "mz_rel_rms": rel_rms(b.mz, h.mz),
                "fy_rms_n": float(np.sqrt(np.mean((b.fy - h.fy) ** 2))),
                "fx_rms_n": float(np.sqrt(np.mean((b.fx - h.fx) ** 2))),
                "fy_max_abs_n": float(np.max(np.abs(b.fy - h.fy))),
            }
        return out
    names = list(next(iter(surrogates.values())).names)
    out = {"poses": len(tasks) // max(len(names), 1), **head}
    for fam, sur in surrogates.items():
        part: dict[str, Any] = {}
        for nm in names:
            idx = [i for i, t in enumerate(tasks) if t.region == nm and not res[i].error
                   and res[i].rows[0][-1] <= edge_share]
            qq = np.array([[tasks[i].x, res[i].rows[0][1], tasks[i].z, tasks[i].z_r, tasks[i].adduction,
                            tasks[i].rotation] for i in idx])
            ref = np.array([res[i].rows[0][2:8] for i in idx])  # fx, fy, fz, mx, my, mz
            pred = sur.evaluate(qq).regions[nm]
            e = pred - ref
            rel = float(np.sqrt(np.mean(e[:, 1] ** 2)) / np.sqrt(np.mean(ref[:, 1] ** 2)))
            part[nm] = {"fy_rel_rms": rel, "fy_rms_n": float(np.sqrt(np.mean(e[:, 1] ** 2))),
                        "fy_max_abs_n": float(np.max(np.abs(e[:, 1]))),
                        "fx_rms_n": float(np.sqrt(np.mean(e[:, 0] ** 2))),
                        "fz_rms_n": float(np.sqrt(np.mean(e[:, 2] ** 2))),
                        "moment_rms_nm": [float(v) for v in np.sqrt(np.mean(e[:, 3:] ** 2, axis=0))],
                        "poses": len(idx)}
        part["fy_rel_rms_max"] = max(part[nm]["fy_rel_rms"] for nm in names)
        out[fam] = part
        if fam == "kriging":
            out.update(part)
    return out
