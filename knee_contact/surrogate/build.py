"""Building a surrogate from the EF model (docs/design.md, section 5).

1. Design of experiments: a seeded Latin hypercube (scipy.stats.qmc) over (x_t, z_r).
   Or an adaptive design (surrogate.design: adaptive, surrogate/adaptive.py): a small
   hypercube, then batches where the Kriging predictive variance is largest.
2. Computational experiments: static EF analyses at each design point for every
   applied load, as Dask tasks (surrogate/engine.py), journalled in the model directory.
3. Fits: per point, (y_max, k, n) by nonlinear least squares and ratio (and arm) as
   means of quotients, over its loads without edge contact (a patch cut by a region's
   boundary); then each field over the pose by Kriging and by poly-Fourier. Where the design
   saw edge contact is kept (:class:`~knee_contact.surrogate.model.EdgeLimits`): an answer
   beyond it is out of the domain.

A hold-out set of random poses (random load, y_t from the EF static analysis) then
compares EF and each family at the same poses.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

from ..config import Config
from ..fsutil import ensure_writable_dir
from .engine import Engine, Journal, Result, Task, progress_bar
from .fields import Kriging, PolyFourier, SurrogateError, single_threaded_blas
from .hertz import fit_hertz
from .model import (
    D_REF,
    FAMILIES,
    FIELDS,
    MIN_FIT_LOADS,
    Domain,
    EdgeLimits,
    SurrogateContact,
    clean_rows,
    read_metadata,
    save_model,
)

CONFIG_SECTIONS = ("geometry", "contact", "surrogate")


def model_config_hash(cfg: Config) -> str:
    """Hash of what determines a surrogate: geometry (mesh files by their bytes), contact and
    the surrogate's design and fits (:meth:`Config.model_hash`)."""
    return cfg.model_hash(CONFIG_SECTIONS)


def _validation(cfg: Config) -> dict[str, int]:
    """The hold-out settings: not part of the model, but of the report a reuse returns."""
    return {"holdout_poses": cfg.surrogate.holdout_poses, "holdout_seed": cfg.surrogate.holdout_seed}


def design_bounds(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the design domain: x_t (m), z_r (rad)."""
    s = cfg.surrogate
    lo = np.array([s.x_range_mm[0] * 1e-3, math.radians(s.flexion_range_deg[0])])
    hi = np.array([s.x_range_mm[1] * 1e-3, math.radians(s.flexion_range_deg[1])])
    return lo, hi


def design(cfg: Config, points: int | None = None, seed: int | None = None) -> np.ndarray:
    """Latin hypercube design (points, 2): columns x_t (m), z_r (rad)."""
    s = cfg.surrogate
    lhs = qmc.LatinHypercube(d=2, rng=np.random.default_rng(s.seed if seed is None else seed),
                             optimization="random-cd")
    unit = lhs.random(s.points if points is None else points)
    lo, hi = design_bounds(cfg)
    return qmc.scale(unit, lo, hi)


def point_tasks(pts: np.ndarray, loads: tuple[float, ...]) -> list[Task]:
    """One task per design point: the static analyses at all its loads."""
    return [Task(float(x), float(z), tuple(float(v) for v in loads)) for x, z in pts]


def make_domain(cfg: Config, fy_max: float) -> Domain:
    s = cfg.surrogate
    return Domain(x=(s.x_range_mm[0] * 1e-3, s.x_range_mm[1] * 1e-3),
                  z_r=(math.radians(s.flexion_range_deg[0]), math.radians(s.flexion_range_deg[1])), fy_max=fy_max)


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


def point_fits(pts: np.ndarray, results: list[Result], edge_share: float) -> PointFits:
    """Per design point: the Hertz fit (y_max, k, n), ratio and arm over its analyses without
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
        if not fit.ok:
            failed.append({"point": i, "x_t": x, "z_r": z, "reason": f"hertz fit: {fit.message}"})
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


def field_values(fits: list) -> dict[str, np.ndarray]:
    return {"log_f": np.array([math.log(p[3].k) + p[3].n * math.log(D_REF) for p in fits]),
            "n": np.array([p[3].n for p in fits]),
            "y_max": np.array([p[3].y_max for p in fits]),
            "ratio": np.array([p[4] for p in fits]), "arm": np.array([p[5] for p in fits])}


def fit_kriging(u: np.ndarray, values: dict[str, np.ndarray], cfg: Config) -> dict[str, Kriging]:
    """The Kriging family alone (what the adaptive design needs between batches)."""
    kopt = cfg.surrogate.kriging
    out: dict[str, Kriging] = {}
    with single_threaded_blas():
        for group in kopt.shared_length_scales:
            for name, model in zip(group, Kriging.fit_shared(u, [values[g] for g in group], kopt), strict=True):
                out[name] = model
        for name in FIELDS:
            if name not in out:
                out[name] = Kriging(kopt).fit(u, values[name])
    return {name: out[name] for name in FIELDS}


def fit_fields(u: np.ndarray, values: dict[str, np.ndarray], cfg: Config) -> dict[str, dict[str, Any]]:
    """Fit every field with both families at scaled inputs u (m, 2)."""
    fams: dict[str, dict[str, Any]] = {f: {} for f in FAMILIES}
    fams["kriging"] = fit_kriging(u, values, cfg)
    pf = PolyFourier.fit_many(u, [values[name] for name in FIELDS], cfg.surrogate.polyfourier)
    fams["polyfourier"] = dict(zip(FIELDS, pf, strict=True))
    return {fam: {name: fams[fam][name] for name in FIELDS} for fam in FAMILIES}


def build_surrogate(cfg: Config, out: Path, *, rebuild: bool = False, progress: bool = True,
                    log: Callable[[str], None] = lambda s: None, in_process: bool | None = None) -> dict[str, Any]:
    """Build (or reuse) the surrogate model directory ``out``; returns the report.

    The static analyses run on :class:`~knee_contact.surrogate.engine.Engine` (Dask, or this
    process for one worker; ``in_process`` forces either) and are journalled in ``out``: a
    killed build, rerun, takes what was done from there.
    """
    out = Path(out)
    binding = cfg.model_binding(CONFIG_SECTIONS)
    reused, completed_hash = reuse_or_rebuild(out, binding, _validation(cfg), rebuild, log)
    if reused is not None:
        return reused
    s = cfg.surrogate
    journal = Journal.open(out, binding["hash"], fresh=rebuild, completed_hash=completed_hash)
    engine = Engine(cfg, binding["hash"], journal, workers=s.workers, scheduler=s.scheduler, in_process=in_process,
                    log=log)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    extra: dict[str, Any] = {}
    with engine:
        if journal.records:
            log(f"resuming: {len(journal.records)} analyses recorded in {journal.path}")
        holdout_tasks = holdout_design(cfg)
        if s.design == "lhs":
            pts = design(cfg)
            loads = s.loads_n
            tasks = point_tasks(pts, loads)
            log(f"design: {len(pts)} points x {len(loads)} loads = {len(pts) * len(loads)} static analyses "
                f"on {engine.workers} {'processes' if not engine.in_process else 'process (in this one)'}")
            with progress_bar(len(tasks), "static analyses", progress) as bar:
                results = engine.run(tasks, bar)
            t_doe = time.perf_counter() - t0
        else:
            from .adaptive import run_adaptive

            ad = run_adaptive(cfg, engine, holdout_tasks, progress=progress, log=log)
            pts, loads, results = ad.points, ad.loads, ad.results
            tasks = point_tasks(pts, loads)
            t_doe = time.perf_counter() - t0
            extra["learning_curve"] = ad.curve
            extra["adaptive"] = ad.summary
            extra["discarded_analyses"] = ad.summary["discarded_analyses"]
        built = _fit_all(cfg, pts, results)
        holdout_data = None
        if s.holdout_poses > 0:
            log(f"hold-out: {s.holdout_poses} random poses")
            with progress_bar(len(holdout_tasks), "hold-out", progress) as bar:
                holdout_data = HoldoutData.from_results(holdout_tasks, engine.run(holdout_tasks, bar),
                                                        cfg.contact.edge_share)
        if s.design == "adaptive" and s.adaptive.compare_lhs:
            from .adaptive import compare_lhs

            extra["learning_curve_lhs"], extra["comparison_analyses"] = compare_lhs(
                cfg, engine, [n for n, _ in extra["learning_curve"]], len(loads), holdout_data, progress, log)
        engine_report = engine.describe()
    fams, domain, values, pf, samples, t_fit = built
    fits, failed = pf.fits, pf.failed
    build_wall = time.perf_counter() - t0
    computed = sum(len(t.loads) for t, r in zip(tasks, results, strict=True) if not r.resumed)
    resumed = sum(len(t.loads) for t, r in zip(tasks, results, strict=True) if r.resumed)

    # Leave-one-out errors of every field, per family.
    loo = {fam: {} for fam in FAMILIES}
    for fam in FAMILIES:
        for name in FIELDS:
            with single_threaded_blas():  # thousands of small solves: threads only contend
                r = fams[fam][name].leave_one_out()
            spread = float(np.std(values[name])) or 1.0
            loo[fam][name] = {"rms": float(np.sqrt(np.nanmean(r**2))), "max": float(np.nanmax(np.abs(r))),
                              "rms_over_std": float(np.sqrt(np.nanmean(r**2)) / spread)}
    surrogates = {fam: SurrogateContact(fam, domain, fams[fam]) for fam in FAMILIES}
    holdout = holdout_errors(holdout_data, surrogates) if holdout_data is not None else {}
    curve = extra.get("learning_curve")
    if curve is not None and holdout and curve[-1][0] != computed + resumed:
        curve.append([computed + resumed, holdout["kriging"]["fy_rel_rms"]])  # with the batch still in flight

    residuals = np.array([p[3].rel_rms_residual for p in fits])
    fy_s = samples[:, 5]
    edge = edge_summary(pf.edge, len(samples), cfg.contact.edge_share, cfg.contact.edge_ring_cells,
                        domain.edge.limited)
    if pf.edge:
        log(f"edge contact: {edge['analyses']} of {edge['of_analyses']} analyses at {edge['points']} design points "
            f"(a patch cut by a region's boundary): not fitted, {edge['dropped_points']} points dropped")
    report: dict[str, Any] = {
        "design": s.design,
        "static_analyses": computed,
        "resumed_analyses": resumed,
        "design_analyses": computed + resumed,
        "holdout_analyses": len(holdout_tasks) if holdout_data is not None else 0,
        "design_points": len(pts),
        "loads_per_point": len(loads),
        "fitted_points": len(fits),
        "failed_fits": failed,
        "edge_contact": edge,
        "ef_evaluations": int(samples[:, 7].sum()),
        "wall_s": build_wall,
        "doe_wall_s": t_doe,
        "fit_wall_s": t_fit,
        "cpu_s_main_process": time.process_time() - cpu0,
        "workers": engine.workers,
        "engine": engine_report,
        "hertz_fit": {"rel_rms_residual_median": float(np.median(residuals)),
                      "rel_rms_residual_max": float(residuals.max()),
                      "onset_at_lightest_load": int(sum(p[3].onset_at_lightest_load for p in fits)),
                      "n_range": [float(values["n"].min()), float(values["n"].max())],
                      "fy_range": [float(fy_s.min()), float(fy_s.max())]},
        "loo": loo,
        "polyfourier_forms": {name: polyfourier_form(fams["polyfourier"][name], domain) for name in FIELDS},
        "holdout": holdout,
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max,
                   "fy_limit": domain.fy_limit},
        **extra,
    }
    if s.design == "adaptive":
        from .adaptive import write_learning_curve

        report["learning_curve_files"] = write_learning_curve(out, report)
    meta = {
        "binding": binding,
        "validation": _validation(cfg),
        "config": {k: cfg.to_dict()[k] for k in CONFIG_SECTIONS},
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max},
        "edge_contact": {k: v for k, v in edge.items() if k != "where"},
        "fields": list(FIELDS),
        "kriging_theta": {n: fams["kriging"][n].theta.tolist() for n in FIELDS},
        "report": report,
        "versions": _versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    px = np.array([p[1] for p in fits])
    pz = np.array([p[2] for p in fits])
    sample_arrays = {"x": samples[:, 0], "z_r": samples[:, 1], "load": samples[:, 2], "y": samples[:, 3],
                     "fx": samples[:, 4], "fy": samples[:, 5], "mz": samples[:, 6],
                     "evaluations": samples[:, 7], "edge_share": samples[:, 8], "design": np.asarray(pts),
                     **{f"field.{k}": v for k, v in values.items()}, "field.x": px, "field.z_r": pz,
                     **(domain.edge.to_arrays("edge.") if domain.edge.limited else {})}
    save_model(out, meta, fams, sample_arrays)
    return {**report, "reused": False, "model_dir": str(out)}


def reuse_or_rebuild(out: Path, binding: dict[str, Any], validation: dict[str, Any], rebuild: bool,
                     log: Callable[[str], None]) -> tuple[dict[str, Any] | None, str | None]:
    """The report of the model in ``out`` if it was built for ``binding`` and ``validation``
    (and not ``rebuild``), else None once ``out`` is writable; and the binding hash of the
    model found there (None if none), which lets its finished journal be started anew."""
    completed_hash = None
    if (out / "model.json").is_file():
        try:
            meta = read_metadata(out)
        except SurrogateError as e:
            log(f"{e}: rebuilding")
            meta = {}
        completed_hash = meta.get("binding", {}).get("hash")
        if not rebuild and completed_hash == binding["hash"] and meta.get("validation") == validation:
            return {**meta.get("report", {}), "reused": True, "model_dir": str(out)}, completed_hash
        if meta and not rebuild:
            log(f"config changed since {out} was built: rebuilding")
    ensure_writable_dir(out, "the model")
    return None, completed_hash


def _fit_all(cfg: Config, pts: np.ndarray, results: list[Result]):
    pf = point_fits(pts, results, cfg.contact.edge_share)
    fits, failed = pf.fits, pf.failed
    samples = np.array(pf.rows)
    n_ok = len(fits)
    if n_ok < 30:
        dropped = sum(e["dropped"] for e in pf.edge)
        raise SurrogateError(f"only {n_ok} of {len(pts)} design points gave a Hertz fit"
                             f"{f' ({dropped} dropped for edge contact)' if dropped else ''}; first failure: "
                             f"{failed[0]['reason'] if failed else '?'}")
    domain = make_domain(cfg, float(samples[:, 5].max()))
    domain = dataclasses.replace(domain, edge=edge_limits(domain, pf))
    values = field_values(fits)
    u = domain.scale(np.array([p[1] for p in fits]), np.array([p[2] for p in fits]))
    t1 = time.perf_counter()
    fams = fit_fields(u, values, cfg)
    return fams, domain, values, pf, samples, time.perf_counter() - t1


def polyfourier_form(model: PolyFourier, domain: Domain) -> dict[str, Any]:
    """Which form a poly-Fourier field took, its transition line in pose units if blended
    (flexion at the domain's middle x_t, slope d flexion / d x_t, width of the step)."""
    d = model.describe()
    out: dict[str, Any] = {"form": d["form"], "loo_rms": d["loo_rms"]}
    if d["form"] == "blended":
        c, s0, delta, d1, d2 = (float(v) for v in model.blend)
        hx, hz = 0.5 * (domain.x[1] - domain.x[0]), 0.5 * (domain.z_r[1] - domain.z_r[0])
        cx, cz = 0.5 * (domain.x[0] + domain.x[1]), 0.5 * (domain.z_r[0] + domain.z_r[1])
        out["transition"] = {"at_x_mm": cx * 1e3, "flexion_deg": math.degrees(cz + hz * s0),
                             "slope_deg_per_mm": math.degrees(c * hz / hx) * 1e-3,
                             "width_deg": math.degrees(delta * hz), "piece_degrees": [int(d1), int(d2)],
                             "scaled": [c, s0, delta]}
    return out


def holdout_design(cfg: Config) -> list[Task]:
    """Random poses inside the domain with random loads, one analysis each."""
    s = cfg.surrogate
    rng = np.random.default_rng(s.holdout_seed)
    lo_l, hi_l = s.loads_n[0], s.loads_n[-1]
    xs = rng.uniform(s.x_range_mm[0], s.x_range_mm[1], s.holdout_poses) * 1e-3
    zs = np.radians(rng.uniform(s.flexion_range_deg[0], s.flexion_range_deg[1], s.holdout_poses))
    loads = rng.uniform(lo_l, hi_l, s.holdout_poses)
    return [Task(float(x), float(z), (float(f),)) for x, z, f in zip(xs, zs, loads, strict=True)]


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


def holdout_errors(h: HoldoutData, surrogates: dict[str, SurrogateContact]) -> dict[str, Any]:
    """EF against each surrogate at the hold-out poses."""
    out: dict[str, Any] = {"poses": len(h.x), "failed": h.failed, "edge_contact": h.edge_contact,
                           "ef_fy_rms": float(np.sqrt(np.mean(h.fy**2))),
                           "ef_fx_rms": float(np.sqrt(np.mean(h.fx**2)))}
    for fam, sur in surrogates.items():
        b = sur.evaluate(h.x, h.y, h.z_r)
        out[fam] = {
            "fy_rel_rms": _rel_rms(b.fy, h.fy), "fx_rel_rms": _rel_rms(b.fx, h.fx),
            "mz_rel_rms": _rel_rms(b.mz, h.mz),
            "fy_rms_n": float(np.sqrt(np.mean((b.fy - h.fy) ** 2))),
            "fx_rms_n": float(np.sqrt(np.mean((b.fx - h.fx) ** 2))),
            "fy_max_abs_n": float(np.max(np.abs(b.fy - h.fy))),
        }
    return out


def validate_holdout(cfg: Config, surrogates: dict[str, SurrogateContact], workers: int = 1,
                     progress: bool = False) -> dict[str, Any]:
    """EF versus each surrogate at random poses inside the domain, random loads."""
    tasks = holdout_design(cfg)
    with Engine(cfg, model_config_hash(cfg), None, workers=workers, scheduler=cfg.surrogate.scheduler) as engine:
        with progress_bar(len(tasks), "hold-out", progress) as bar:
            res = engine.run(tasks, bar)
    return holdout_errors(HoldoutData.from_results(tasks, res, cfg.contact.edge_share), surrogates)


def _rel_rms(pred: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - ref) ** 2)) / max(np.sqrt(np.mean(ref**2)), 1e-300))


def _versions() -> dict[str, str]:
    import scipy

    from .. import __version__

    return {"knee_contact": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version()}


__all__ = ["build_surrogate", "design", "holdout_design", "holdout_errors", "model_config_hash", "polyfourier_form",
           "validate_holdout"]
