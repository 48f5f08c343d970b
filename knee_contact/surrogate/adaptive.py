"""Adaptive design of experiments (``surrogate.design: adaptive``, ``surrogate6.design: adaptive``).

One loop for either DOF. The design is split into groups, each with its own design and fit:
the planar design has one (over (x_t, z_r), every condyle analysed at each point); the six-DOF
design one per condyle (over the condyle's inputs, adduction 0 in its designs). Each group starts from the same
Latin hypercube of ``initial_points``; then batches of ``batch_points`` are added where the
Kriging predictive variance (of log_f), weighted by the leave-one-out F_y error spread over the
neighbourhood, is largest. A group stops when its hold-out F_y error meets
``tolerance_fy_rel``, or when it has no batch in flight and the next would pass
``max_analyses`` (all groups together).

The variance depends on where the data are, not on their values (given the length scales), so
a batch can be chosen before the one in flight has returned: a group keeps up to ``in_flight``
batches on the workers (the planar ``adaptive.in_flight``, 2: the older is fitted while the
newer computes; six-DOF 1) and the groups take turns, so that one group's fit overlaps the
other's analyses. Points of a batch are chosen greedily, each a site before the next is picked,
which keeps them apart (the variance is zero at a site). The choice depends only on results,
never on timing, so a resumed build chooses the same batches and finds them in its journal.

What differs per DOF is one object, a :class:`JointSpace` or :class:`CondyleSpace` (the
inputs, the fields, the split into groups, the fit and the numerics of the choice):

- planar: every fit maximises the likelihood; the leave-one-out errors refit per left-out
  point and the greedy batch recomputes the full variance per pick (a few hundred sites);
- six-DOF: with ~10^3 sites that costs O(n^4), so the length scales are kept between full
  fits (``refit_growth``), the variance is computed once per batch and updated by rank one per
  pick (the posterior covariance with the picked candidate), and the leave-one-out residuals
  of all points come from one factorisation (Dubrule 1983: e_i = gamma_i / [C]_ii, C the data
  block of the inverse of the bordered Kriging matrix).

(The planar numerics are kept, not replaced by the six-DOF's: in floating point they choose
other points, and the planar models stay the same to the bit.)
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import linalg

from ..config import PLANAR_MIN_POINTS_ADAPTIVE, Config
from .design import by_region, design, planar_poses, region_centres, region_tasks
from .engine import Engine, Result, Task
from .fields import Kriging, SurrogateError, add_nugget, correlation, kriging_variance, monomials, single_threaded_blas
from .fit import HoldoutData, fit_condyle, fit_planar, rel_rms
from .law import PlanarLaw
from .model import D_REF, SurrogateContact
from .six import Condyle, condyle_inputs, condyle_stack


@dataclass
class GroupFit:
    """One group's fit to its design so far: the hold-out F_y relative RMS (``err``), the
    length scales of its log_f field, the DOF's fit (``fit``) and, once a batch has been
    chosen from it, the leave-one-out F_y error per fitted point (``loo``)."""

    err: float
    theta: np.ndarray
    fit: Any
    loo: np.ndarray | None = None


@dataclass
class AdaptiveRun:
    designs: dict[str, np.ndarray]  # per group: its points (planar (m, 2), six-DOF (m, 6)) in the order computed
    fits: dict[str, GroupFit]  # per group: the fit of all its points
    results: dict[tuple, Result]  # every design task's result, by key
    holdout_results: list[Result]
    curve: list[list[float]]  # [[analyses of all groups, max hold-out F_y rel RMS], ...]
    curves: dict[str, list[list[float]]]  # per group: [[its analyses, its hold-out error], ...]
    summary: dict[str, Any]
    fit_s: float  # fits and choices, in this process


# Floor of the leave-one-out weight, relative to its mean: keeps some exploration where the
# fields happen to be predicted well by the points there so far.
LOO_FLOOR = float(os.environ.get("KNEE_CONTACT_LOO_FLOOR", "0.1"))


def _joint_loo_fy_error(krig: dict, fits: list, law: PlanarLaw) -> np.ndarray:
    """Per fitted point: the relative RMS error of F_y at its own (fitted) analyses when the
    point is left out of the law's fields of F_y (what the hold-out measures, at the sites)."""
    names = law.fields[:-2]  # all but ratio and arm
    loo = {name: krig[name].leave_one_out() for name in names}
    out = np.empty(len(fits))
    for i, p in enumerate(fits):
        arr = p[6]
        own = law.point_values(p[3])
        vals = {name: np.full(len(arr), own[name] + loo[name][i]) for name in names}
        if law.name == "hertz":
            vals["y_max"] = np.maximum(vals["y_max"], arr[:, 1] + 1e-12)  # as before: a penetration >= 1e-12 m
        pred = law.forces(vals, arr[:, 1])
        out[i] = float(np.sqrt(np.mean((pred / arr[:, 3] - 1.0) ** 2)))
    return np.where(np.isfinite(out), out, np.nanmax(out))


def _loo_weight(model, r: np.ndarray, uc: np.ndarray) -> np.ndarray:
    """The sites' leave-one-out errors ``r`` spread over the candidates by the correlation
    kernel, over their mean (at least :data:`LOO_FLOOR`): large where a point left out was
    missed (here, at high flexion and posterior x_t, where contact changes arcs)."""
    k = correlation(uc, model.x, model.theta)
    smooth = (k @ r) / np.maximum(k.sum(axis=1), 1e-300)
    return np.maximum(smooth / max(float(np.mean(r)), 1e-300), LOO_FLOOR)


class JointSpace:
    """The planar adaptive design (section ``surrogate``): one group, one design over (x_t, z_r)
    that every condyle is analysed at (alone, as in the Latin hypercube), each condyle's five
    fields fitted by maximum likelihood at every batch; a batch goes where the worst condyle's
    weighted variance is largest."""

    dof = 3
    groups = ("joint",)
    refit_growth: float | None = None  # every fit maximises the likelihood
    criterion = "Kriging predictive variance x smoothed leave-one-out F_y error, the larger of the condyles'"

    def __init__(self, cfg: Config, holdout_tasks: list[Task]):
        self.cfg, self.settings = cfg, cfg.surrogate.adaptive
        self.section, self.seed = "surrogate", cfg.surrogate.seed
        self.loads = tuple(self.settings.loads_n or cfg.surrogate.loads_n)
        self.regions = list(cfg.contact.regions)
        self.analyses_per_point = len(self.loads) * len(self.regions)
        self.in_flight = self.settings.in_flight
        self.holdout_tasks = holdout_tasks

    def tasks(self, group: str, pts: np.ndarray) -> list[Task]:
        return region_tasks(planar_poses(pts), self.regions, self.loads)

    def holdout(self, res: list[Result]) -> HoldoutData:
        return HoldoutData.from_results(self.holdout_tasks, res, self.cfg.contact.edge_share)

    def fit(self, group: str, pts: np.ndarray, results: list[Result], holdout: HoldoutData,
            theta: np.ndarray | None = None) -> GroupFit:
        """The condyles' Kriging fields of these points and the joint's hold-out F_y rel RMS
        (``theta`` unused: every fit maximises the likelihood)."""
        try:
            pl = fit_planar(self.cfg, pts, by_region(self.tasks(group, pts), results, self.regions), ("kriging",),
                            min_points=PLANAR_MIN_POINTS_ADAPTIVE)
        except SurrogateError as e:
            raise SurrogateError(f"adaptive design: {e}") from None
        sur = SurrogateContact("kriging", pl.domain, pl.fams["kriging"], law=pl.law)
        b = sur.evaluate(holdout.x, holdout.y, holdout.z_r)
        return GroupFit(rel_rms(b.fy, holdout.fy), pl.fams["kriging"][self.regions[0]][pl.law.fields[0]].theta, pl)

    def choose(self, group: str, gf: GroupFit, sites: np.ndarray, cand: np.ndarray, count: int) -> np.ndarray:
        """``count`` candidates of largest predictive variance (at ``sites``: every point of the
        design, in flight too) weighted by the leave-one-out error (:func:`_loo_weight`), the
        larger of the condyles', chosen one at a time: each is a site before the next is picked.
        None whose nearest design point was dropped for edge contact for some condyle."""
        pl = gf.fit
        krig = pl.fams["kriging"]
        if gf.loo is None:
            with single_threaded_blas():
                gf.loo = [_joint_loo_fy_error(krig[nm], pl.points[nm].fits, pl.law) for nm in self.regions]
        uc = pl.domain.scale(cand[:, 0], cand[:, 1])
        us = pl.domain.scale(sites[:, 0], sites[:, 1])
        models = [krig[nm][pl.law.fields[0]] for nm in self.regions]  # log_f of the Hertz law
        weights = [_loo_weight(m, r, uc) for m, r in zip(models, gf.loo, strict=True)]
        taken = np.zeros(len(uc), bool)
        for nm in self.regions:
            taken |= pl.domain.edge[nm].dropped_near(uc)
        out = []
        for _ in range(count):
            var = np.max([kriging_variance(us, uc, m.theta, m.exps, m.options.nugget) * w
                          for m, w in zip(models, weights, strict=True)], axis=0)
            var[taken] = -1.0
            k = int(np.argmax(var))
            taken[k] = True
            out.append(cand[k])
            us = np.vstack([us, uc[k]])
        return np.array(out)

    def lhs_points(self, sizes: list[int]) -> list[int]:
        """Points per group of the plain Latin hypercubes :func:`compare_lhs` fits: one per size
        of the learning curve (analyses), of more than 15 points (what a fit needs)."""
        return [n // self.analyses_per_point for n in sizes if n // self.analyses_per_point > 15]

    def summary(self, run: dict[str, Any]) -> dict[str, Any]:
        return {"stopped_by": run["stopped"]["joint"], "batches": run["batches"]["joint"],
                "in_flight": self.in_flight, "discarded_analyses": run["discarded"]}


def _factor(model: Kriging) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky factor of the correlation matrix of a fitted model and its trend matrix F."""
    x = model.x
    r = add_nugget(correlation(x, x, model.theta), model.options.nugget)
    return linalg.cholesky(r, lower=True), monomials(x, model.exps)


def loo_residuals(models: list[Kriging]) -> list[np.ndarray]:
    """Leave-one-out residuals (prediction minus value, physical units) of models that share
    their sites and length scales, at those length scales, the trend re-estimated too."""
    c, f = _factor(models[0])
    ci = linalg.solve_triangular(c, np.eye(len(c)), lower=True)  # L^-1
    diag_rinv = np.sum(ci * ci, axis=0)
    rinv_f = ci.T @ (ci @ f)  # R^-1 F
    g = f.T @ rinv_f
    diag_c = diag_rinv - np.einsum("ij,ij->i", rinv_f @ np.linalg.inv(g), rinv_f)
    return [-m.std * m.gamma / diag_c for m in models]


def _condyle_loo_fy_error(fit: dict[str, Any], zc: float) -> np.ndarray:
    """Per fitted point: relative RMS of F_y at its own analyses when the point is left out of
    the log_f, n and y_max fields."""
    lo = loo_residuals(fit["models"][:3])
    vals = fit["values"]
    out = np.empty(len(fit["inputs"]))
    for i, (arr, q) in enumerate(zip(fit["fit_rows"], fit["fit_poses"], strict=True)):
        logf, n, ymax = vals["log_f"][i] + lo[0][i], vals["n"][i] + lo[1][i], vals["y_max"][i] + lo[2][i]
        d = np.maximum(ymax - (arr[:, 1] - zc * math.sin(q[4])), 1e-12)
        pred = np.exp(logf + n * np.log(d / D_REF))
        out[i] = float(np.sqrt(np.mean((pred / arr[:, 3] - 1.0) ** 2)))
    return np.where(np.isfinite(out), out, np.nanmax(out))


def choose_batch(model: Kriging, loo: np.ndarray, cand_u: np.ndarray, count: int, floor: float = 0.1) -> list[int]:
    """Indices of ``count`` candidates (scaled inputs (k, 4)) of largest universal-Kriging
    variance times the spread leave-one-out error, picked one at a time; after each pick the
    variances drop by the (simple-Kriging) posterior covariance with it, so a batch spreads."""
    c, f = _factor(model)
    x, th = model.x, model.theta
    r0 = correlation(cand_u, x, th)  # (k, m)
    rt = linalg.solve_triangular(c, r0.T, lower=True)  # (m, k)
    ft = linalg.solve_triangular(c, f, lower=True)
    _, g = linalg.qr(ft, mode="economic")
    u = ft.T @ rt - monomials(cand_u, model.exps).T
    v = linalg.solve_triangular(g, u, trans="T")
    var = np.maximum(1.0 + np.sum(v**2, axis=0) - np.sum(rt**2, axis=0), 0.0)
    smooth = (r0 @ loo) / np.maximum(r0.sum(axis=1), 1e-300)
    weight = np.maximum(smooth / max(float(np.mean(loo)), 1e-300), floor)
    picked: list[int] = []
    covs: list[tuple[np.ndarray, float]] = []  # posterior covariance with each pick, its variance then
    for _ in range(count):
        score = var * weight
        score[picked] = -1.0
        k = int(np.argmax(score))
        if var[k] <= 0:
            break
        ck = correlation(cand_u, cand_u[k:k + 1], th)[:, 0] - rt.T @ rt[:, k]
        for cj, vj in covs:
            ck = ck - cj * (cj[k] / vj)
        vk = max(float(var[k]), 1e-300)
        covs.append((ck, vk))
        picked.append(k)
        var = np.maximum(var - ck * ck / vk, 0.0)
    return picked


def _condyle_holdout(fit: dict[str, Any], htasks: list[Task], hres: list[Result], nm: str, edge_share: float) -> float:
    """The condyle's hold-out F_y rel RMS, over its analyses without edge contact."""

    idx = [i for i, t in enumerate(htasks) if t.region == nm and not hres[i].error
           and hres[i].rows[0][-1] <= edge_share]
    q = np.array([[htasks[i].x, hres[i].rows[0][1], htasks[i].z, htasks[i].z_r, htasks[i].adduction,
                   htasks[i].rotation] for i in idx])
    ref = np.array([hres[i].rows[0][3] for i in idx])
    st = condyle_stack([Condyle(fit["z_c"], tuple(fit["models"]), fit["centre"], fit["half"])], gradient=False)
    s, cy = condyle_inputs(q, fit["z_c"])
    val = st(s, gradient=False)[0][:, 0]
    d = val[:, 2] - cy
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        fy = np.where(d > 0, np.exp(val[:, 0] + val[:, 1] * np.log(np.maximum(d, 1e-300) / D_REF)), 0.0)
    return float(np.sqrt(np.mean((fy - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


class CondyleSpace:
    """The six-DOF adaptive design (section ``surrogate6``): a group per condyle, over the
    condyle's inputs, its eight fields sharing length scales; one batch in flight per condyle."""

    dof = 6
    in_flight = 1
    criterion = "Kriging variance of log_f x smoothed leave-one-out F_y error, per condyle"

    def __init__(self, cfg: Config, holdout_tasks: list[Task]):
        self.cfg, self.settings = cfg, cfg.surrogate6.adaptive
        self.section, self.seed = "surrogate6", cfg.surrogate6.seed
        self.loads = tuple(self.settings.loads_n)
        self.analyses_per_point = len(self.loads)  # per group: one condyle
        self.refit_growth: float | None = self.settings.refit_growth
        self.centres = region_centres(cfg)
        self.groups = tuple(self.centres)
        self.holdout_tasks = holdout_tasks

    def tasks(self, group: str, q: np.ndarray) -> list[Task]:
        return region_tasks(q, [group], self.loads)

    def holdout(self, res: list[Result]) -> list[Result]:
        return res

    def fit(self, group: str, q: np.ndarray, results: list[Result], holdout: list[Result],
            theta: np.ndarray | None = None) -> GroupFit:
        """The condyle's fields (length scales by maximum likelihood, or ``theta``) and its
        hold-out F_y rel RMS."""
        fit = fit_condyle(self.cfg, group, q, results, theta)
        err = _condyle_holdout(fit, self.holdout_tasks, holdout, group, self.cfg.contact.edge_share)
        return GroupFit(err, fit["models"][0].theta, fit)

    def choose(self, group: str, gf: GroupFit, sites: np.ndarray, cand: np.ndarray, count: int) -> np.ndarray:
        """:func:`choose_batch` over the candidates but those near a point dropped for edge
        contact (``sites`` unused: with one batch in flight they are the fitted points)."""
        fit, zc = gf.fit, self.centres[group]
        with single_threaded_blas():
            gf.loo = _condyle_loo_fy_error(fit, zc)
            cu = (condyle_inputs(cand, zc)[0] - fit["centre"]) / fit["half"]
            near = fit["edge"].dropped_near(cu)  # where a new point would be dropped for edge contact too
            if near.any():
                keep = np.flatnonzero(~near)
                pick = [int(keep[k]) for k in choose_batch(fit["models"][0], gf.loo, cu[keep], count)]
            else:
                pick = choose_batch(fit["models"][0], gf.loo, cu, count)
        return cand[pick]

    def lhs_points(self, sizes: list[int]) -> list[int]:
        """Points per condyle of the plain Latin hypercubes :func:`compare_lhs` fits: for four of
        the curve's sizes (about 1/4, 1/2, 3/4 and all of its analyses: each costs its own
        analyses, so not every size), those larger than the initial design."""
        if sizes:
            sizes = sorted({min(sizes, key=lambda v, f=f: abs(v - f * sizes[-1])) for f in (0.25, 0.5, 0.75, 1.0)})
        pts = [n // (len(self.loads) * len(self.groups)) for n in sizes]
        return [p for p in pts if p > self.settings.initial_points]

    def summary(self, run: dict[str, Any]) -> dict[str, Any]:
        return {"stopped_by": run["stopped"], "points": {g: len(q) for g, q in run["designs"].items()},
                "holdout_fy_rel_rms": run["errors"]}


def adaptive_space(cfg: Config, holdout_tasks: list[Task], dof: int) -> JointSpace | CondyleSpace:
    """The DOF's adaptive design space: the one place the DOF is chosen."""
    return CondyleSpace(cfg, holdout_tasks) if dof == 6 else JointSpace(cfg, holdout_tasks)


def run_adaptive(space: JointSpace | CondyleSpace, engine: Engine, *, log: Callable[[str], None]) -> AdaptiveRun:
    """The adaptive design of ``space`` (:func:`adaptive_space`), its hold-out computed alongside."""
    cfg, a = space.cfg, space.settings
    groups, loads = list(space.groups), space.loads
    per = space.analyses_per_point
    cand = design(cfg, a.candidates, space.seed, dof=space.dof, kind="halton")
    q0 = design(cfg, a.initial_points, space.seed, dof=space.dof)
    if a.initial_points * per * len(groups) > a.max_analyses:
        split = f" x {len(groups)} condyles" if len(groups) > 1 else ""
        raise SurrogateError(f"adaptive design: the initial {a.initial_points} points x {per} loads{split} exceed "
                             f"{space.section}.adaptive.max_analyses = {a.max_analyses}")
    got: dict[tuple, Result] = {}
    htasks = space.holdout_tasks
    engine.submit(htasks)  # computed alongside the initial design
    batches = {g: [q0] for g in groups}
    for g in groups:
        engine.submit(space.tasks(g, q0))
    submitted = a.initial_points * per * len(groups)
    engine.wait_for({t.key for t in htasks}, got)
    hres = [got[t.key] for t in htasks]
    holdout = space.holdout(hres)
    fitted = dict.fromkeys(groups, 0)  # batches of each group fitted so far
    fits: dict[str, GroupFit] = {}
    theta: dict[str, np.ndarray | None] = dict.fromkeys(groups)
    mle_at = dict.fromkeys(groups, 0)  # points at the last likelihood fit
    curves: dict[str, list[list[float]]] = {g: [] for g in groups}
    errors: dict[str, float] = {}
    stopped: dict[str, str] = {}
    curve: list[list[float]] = []
    fit_s = 0.0
    label = (lambda g: f"{g} ") if len(groups) > 1 else (lambda g: "")
    while len(stopped) < len(groups):
        for g in groups:
            if g in stopped:
                continue
            fitted[g] += 1
            q = np.vstack(batches[g][:fitted[g]])
            tasks = space.tasks(g, q)
            engine.wait_for({t.key for t in tasks}, got)
            t0 = time.perf_counter()
            refit = space.refit_growth is None or theta[g] is None or len(q) >= space.refit_growth * mle_at[g]
            gf = space.fit(g, q, [got[t.key] for t in tasks], holdout, None if refit else theta[g])
            if refit:
                theta[g], mle_at[g] = gf.theta, len(q)
            fits[g], errors[g] = gf, gf.err
            curves[g].append([len(q) * per, gf.err])
            fit_s += time.perf_counter() - t0
            kept = " (length scales refitted)" if refit and space.refit_growth is not None else ""
            log(f"adaptive: {label(g)}{len(q)} points ({len(q) * per} analyses), Kriging hold-out F_y "
                f"{gf.err * 100:.3f} %{kept}")
            if gf.err <= a.tolerance_fy_rel:
                stopped[g] = "tolerance"
                continue
            t0 = time.perf_counter()
            while len(batches[g]) - fitted[g] < space.in_flight and submitted + a.batch_points * per <= a.max_analyses:
                new = space.choose(g, gf, np.vstack(batches[g]), cand, a.batch_points)
                batches[g].append(new)
                engine.submit(space.tasks(g, new))
                submitted += len(new) * per
            fit_s += time.perf_counter() - t0
            if fitted[g] == len(batches[g]):
                stopped[g] = "budget"  # nothing in flight, and the next batch would pass the budget
        if len(errors) == len(groups):
            total = sum(sum(len(b) for b in batches[g][:fitted[g]]) for g in groups) * per
            if curve and curve[-1][0] == total:
                curve.pop()  # nothing new was fitted since: the newer errors replace the entry
            curve.append([total, max(errors.values())])
    designs = {g: np.vstack(batches[g][:fitted[g]]) for g in groups}
    # A group stopped by the budget whose last fit kept the length scales gets a likelihood fit.
    for g in groups:
        if stopped[g] == "budget" and mle_at[g] != len(designs[g]):
            tasks = space.tasks(g, designs[g])
            t0 = time.perf_counter()
            fits[g] = space.fit(g, designs[g], [got[t.key] for t in tasks], holdout)
            fit_s += time.perf_counter() - t0
            errors[g] = fits[g].err
            curves[g].append([len(designs[g]) * per, errors[g]])
    # The model is the fit that met the tolerance: a batch still in flight is cancelled, and
    # what of it had finished (journalled) is counted apart, not added -- adding points to a
    # Kriging fit can raise its error as well as lower it.
    for t, r in engine.results(block=False):
        got[t.key] = r
    engine.cancel()
    late = [t for g in groups for b in batches[g][fitted[g]:] for t in space.tasks(g, b)]
    discarded = sum(len(t.loads) for t in late if t.key in got and not got[t.key].resumed)
    run = {"stopped": stopped, "batches": {g: fitted[g] - 1 for g in groups}, "discarded": discarded,
           "designs": designs, "errors": errors}
    summary = {"initial_points": a.initial_points, "batch_points": a.batch_points, "loads_n": list(loads),
               "tolerance_fy_rel": a.tolerance_fy_rel, "max_analyses": a.max_analyses, "criterion": space.criterion,
               **space.summary(run)}
    return AdaptiveRun(designs, fits, got, hres, curve, curves, summary, fit_s)


def compare_lhs(space: JointSpace | CondyleSpace, engine: Engine, sizes: list[int], hres: list[Result],
                log: Callable[[str], None]) -> tuple[list[list[float]], int]:
    """Hold-out F_y error (the worse group's) of plain Latin hypercubes of the adaptive
    curve's sizes (``sizes``, analyses; which of them: the space's ``lhs_points``), and the
    analyses they computed."""
    cfg, groups, per = space.cfg, list(space.groups), space.analyses_per_point
    holdout = space.holdout(hres)
    designs = {p: design(cfg, p, space.seed, dof=space.dof) for p in space.lhs_points(sizes)}
    tasks = [t for q in designs.values() for g in groups for t in space.tasks(g, q)]
    res = dict(zip([t.key for t in tasks], engine.run(tasks), strict=True))
    out = []
    for p, q in designs.items():
        try:
            err = max(space.fit(g, q, [res[t.key] for t in space.tasks(g, q)], holdout).err for g in groups)
        except SurrogateError as e:
            log(f"plain LHS of {p * per * len(groups)} analyses: {e}")
            continue
        out.append([p * per * len(groups), err])
        log(f"plain LHS: {out[-1][0]} analyses, Kriging hold-out F_y {err * 100:.3f} %"
            f"{' (the worse condyle)' if len(groups) > 1 else ''}")
    spent = sum(len(t.loads) for t in tasks if not res[t.key].resumed)
    return out, spent


def write_learning_curve(out: Path, report: dict[str, Any], quantity: str = "Kriging hold-out F_y relative RMS",
                         ylabel: str = "hold-out F_y relative RMS (Kriging)") -> dict[str, str]:
    """learning_curve.json and learning_curve.png: hold-out F_y error against analyses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ad = report.get("learning_curve", [])
    lhs = report.get("learning_curve_lhs", [])
    data = {"quantity": quantity, "adaptive": ad, "lhs": lhs,
            "tolerance_fy_rel": report["adaptive"]["tolerance_fy_rel"],
            "max_analyses": report["adaptive"]["max_analyses"], "loads_per_point": report["loads_per_point"]}
    (out / "learning_curve.json").write_text(json.dumps(data, indent=2))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    if ad:
        ax.semilogy(*zip(*ad, strict=True), "o-", label="adaptive (Kriging variance x leave-one-out error)")
    if lhs:
        ax.semilogy(*zip(*lhs, strict=True), "s--", label="plain Latin hypercube")
    ax.axhline(data["tolerance_fy_rel"], color="grey", lw=0.8, ls=":", label="tolerance")
    ax.set_xlabel("static analyses")
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=120)
    plt.close(fig)
    return {"json": "learning_curve.json", "png": "learning_curve.png"}


__all__ = ["AdaptiveRun", "CondyleSpace", "GroupFit", "JointSpace", "adaptive_space", "choose_batch",
           "compare_lhs", "loo_residuals", "run_adaptive", "write_learning_curve"]
