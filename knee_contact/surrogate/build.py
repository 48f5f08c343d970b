"""Building a surrogate from the EF model (docs/design.md, section 5): the stages in order.

The stages live in their own modules: designs (surrogate/design.py, and the adaptive loop of
adaptive.py), the engine that runs the EF analyses (engine.py), the fits (fit.py), the
evaluators (model.py, six.py) and the files (model.py writes, files.py loads). This module runs
them for a planar or a six-DOF model (:func:`build_surrogate`, ``dof``).

1. Design of experiments: a seeded Latin hypercube (scipy.stats.qmc) over the design box
   (planar: (x_t, z_r); six-DOF: the pose box), one task per point and condyle (analysed alone). Or an adaptive
   design (``design: adaptive``, surrogate/adaptive.py): a small hypercube, then batches where
   the Kriging predictive variance is largest.
2. Computational experiments: static EF analyses at each design point for every
   applied load, as Dask tasks (surrogate/engine.py), journalled in the model directory.
3. Fits: per condyle and point, (y_max, k, n) by nonlinear least squares and ratio (and arm) as
   means of quotients, over its loads without edge contact (a patch cut by a region's
   boundary); then each condyle's fields over its inputs (planar: (x_t, z_r), by Kriging and by
   poly-Fourier; six-DOF: the condyle's five, by Kriging). Where the design saw edge contact is kept
   (:class:`~knee_contact.surrogate.model.EdgeLimits`): an answer beyond it is out of the domain.

A hold-out set of random poses (random load, y_t from the EF static analysis) then
compares EF and each family at the same poses.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import MODEL_SECTIONS, Config
from ..fsutil import ensure_writable_dir
from .adaptive import AdaptiveRun, adaptive_space, compare_lhs, run_adaptive, write_learning_curve
from .design import by_region, design, design_section, holdout_design, planar_poses, region_tasks
from .engine import Engine, Journal, Result, Task, progress_bar
from .fields import SurrogateError, single_threaded_blas
from .fit import (
    condyle_polyfourier_form,
    edge_summary,
    fit_condyles,
    fit_condyles_polyfourier,
    fit_planar,
    holdout_errors,
    polyfourier_form,
    surrogate_from_fits,
)
from .model import FAMILIES, VERSION, SurrogateContact, read_metadata, save_model
from .six import BOX_NAMES, CONDYLE_FIELDS, CONDYLE_INPUTS


def model_config_hash(cfg: Config) -> str:
    """Hash of what determines a planar surrogate: geometry (mesh files by their bytes),
    contact and the surrogate's design and fits (:meth:`Config.model_hash`)."""
    return cfg.model_hash(MODEL_SECTIONS[3])


def _validation(cfg: Config, dof: int) -> dict[str, int]:
    """The hold-out settings: not part of the model, but of the report a reuse returns."""
    s = design_section(cfg, dof)
    return {"holdout_poses": s.holdout_poses, "holdout_seed": s.holdout_seed}


def build_surrogate(cfg: Config, out: Path, *, dof: int = 3, rebuild: bool = False, progress: bool = True,
                    log: Callable[[str], None] = lambda s: None, in_process: bool | None = None) -> dict[str, Any]:
    """Build (or reuse) the surrogate model directory ``out``; returns the report.

    ``dof`` 3: the planar surrogate (section ``surrogate``: Kriging and poly-Fourier fields
    over (x_t, z_r)); 6: the six-DOF one (section ``surrogate6``: Kriging fields per condyle).
    The static analyses run on :class:`~knee_contact.surrogate.engine.Engine` (Dask, or this
    process for one worker; ``in_process`` forces either; workers and scheduler are
    ``surrogate``'s for both) and are journalled in ``out``: a killed build, rerun, takes what
    was done from there.
    """
    out = Path(out)
    s = design_section(cfg, dof)
    binding = cfg.model_binding(MODEL_SECTIONS[dof])
    validation = _validation(cfg, dof)
    reused, finished = reuse_or_rebuild(out, binding, validation, rebuild, log)
    if reused is not None:
        return reused
    journal = Journal.open(out, cfg.analyses_hash(), fresh=rebuild, build_hash=binding["hash"], finished=finished)
    engine = Engine(cfg, journal, workers=cfg.surrogate.workers, scheduler=cfg.surrogate.scheduler,
                    in_process=in_process, log=log)
    regions = list(cfg.contact.regions)
    t0, cpu0 = time.perf_counter(), time.process_time()
    extra: dict[str, Any] = {}
    htasks = holdout_design(cfg, dof)
    ad: AdaptiveRun | None = None
    with engine:
        if journal.records:
            log(f"resuming: {len(journal.records)} analyses recorded in {journal.path}")
        if s.design == "lhs":
            pts, loads = design(cfg, dof=dof), tuple(s.loads_n)
            tasks = region_tasks(planar_poses(pts) if dof == 3 else pts, regions, loads)
            split = f" x {len(regions)} condyles"
            log(f"design: {len(pts)} points{split} x {len(loads)} loads = {len(tasks) * len(loads)} static analyses "
                f"on {engine.workers} {'processes' if not engine.in_process else 'process (in this one)'}")
            with progress_bar(len(tasks), "static analyses", progress) as bar:
                results = engine.run(tasks, bar)
        else:
            space = adaptive_space(cfg, htasks, dof)
            ad = run_adaptive(space, engine, log=log)
            loads = space.loads
            tasks = [t for g, q in ad.designs.items() for t in space.tasks(g, q)]
            results = [ad.results[t.key] for t in tasks]
            extra.update(learning_curve=ad.curve, adaptive=ad.summary)
        t_doe = time.perf_counter() - t0
        hres: list[Result] = []
        if htasks:
            log(f"hold-out: {s.holdout_poses} random poses, {len(htasks)} analyses")
            with progress_bar(len(htasks), "hold-out", progress) as bar:
                hres = engine.run(htasks, bar)  # the adaptive design's come from its journal
        if ad is not None and s.adaptive.compare_lhs:
            extra["learning_curve_lhs"], extra["comparison_analyses"] = compare_lhs(
                space, engine, [n for n, _ in ad.curve], hres, log)
        engine_report = engine.describe()
    computed = sum(len(t.loads) for t, r in zip(tasks, results, strict=True) if not r.resumed)
    resumed = sum(len(t.loads) for t, r in zip(tasks, results, strict=True) if r.resumed)
    if dof == 3:
        pts = ad.designs["joint"] if ad is not None else pts
        own, meta, fams, samples = _planar_model(cfg, pts, by_region(tasks, results, regions), computed + resumed,
                                                 htasks, hres, extra, log)
    else:
        if ad is None:
            fits, fit_s = _condyle_fits(cfg, pts, tasks, results)
        else:
            fits, fit_s = {nm: f.fit for nm, f in ad.fits.items()}, ad.fit_s
            extra["learning_curve_condyles"] = ad.curves
        own, meta, fams, samples = _condyle_model(cfg, fits, fit_s, htasks, hres, extra, log)
    report: dict[str, Any] = {
        "design": s.design, "static_analyses": computed, "resumed_analyses": resumed,
        "design_analyses": computed + resumed, "holdout_analyses": len(htasks),
        "design_points": len(pts) if ad is None else sum(len(q) for q in ad.designs.values()),
        "loads_per_point": len(loads),
        **own, "wall_s": time.perf_counter() - t0, "doe_wall_s": t_doe,
        "cpu_s_main_process": time.process_time() - cpu0, "workers": engine.workers, "engine": engine_report,
        **extra}
    if s.design == "adaptive":
        quantity = (() if dof == 3 else ("Kriging hold-out F_y relative RMS, the worse condyle",
                                         "hold-out F_y rel. RMS, worse condyle (Kriging)"))
        report["learning_curve_files"] = write_learning_curve(out, report, *quantity)
    meta = {**meta, "binding": binding, "validation": validation,
            "config": {k: cfg.to_dict()[k] for k in MODEL_SECTIONS[dof]}, "report": report,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    save_model(out, meta, fams, samples)
    return {**report, "reused": False, "model_dir": str(out)}


def _planar_model(cfg: Config, pts: np.ndarray, results: dict[str, list[Result]], analyses: int,
                  htasks: list[Task], hres: list[Result], extra: dict[str, Any], log: Callable[[str], None]):
    """The planar model of the design points ``pts`` and their results per region: the report's
    own entries (``extra``'s learning curve completed), model.json's own entries, the families'
    fields (family -> "region.field" -> model) and the sample arrays."""
    pl = fit_planar(cfg, pts, results)
    fams, domain, law = pl.fams, pl.domain, pl.law
    regions = list(pl.points)
    # Leave-one-out errors of every field, per family and region.
    loo: dict[str, dict[str, Any]] = {fam: {nm: {} for nm in regions} for fam in FAMILIES}
    for fam in FAMILIES:
        for nm in regions:
            for name in law.fields:
                with single_threaded_blas():  # thousands of small solves: threads only contend
                    r = fams[fam][nm][name].leave_one_out()
                spread = float(np.std(pl.values[nm][name])) or 1.0
                loo[fam][nm][name] = {"rms": float(np.sqrt(np.nanmean(r**2))),
                                            "max": float(np.nanmax(np.abs(r))),
                                            "rms_over_std": float(np.sqrt(np.nanmean(r**2)) / spread)}
    surrogates = {fam: SurrogateContact(fam, domain, fams[fam], law=law) for fam in FAMILIES}
    holdout = holdout_errors(htasks, hres, surrogates, cfg.contact.edge_share) if htasks else {}
    if "adaptive" in extra:
        extra["discarded_analyses"] = extra["adaptive"]["discarded_analyses"]
    curve = extra.get("learning_curve")
    if curve is not None and holdout and curve[-1][0] != analyses:
        curve.append([analyses, holdout["kriging"]["fy_rel_rms"]])  # with the batch still in flight
    per: dict[str, Any] = {}
    samples: dict[str, np.ndarray] = {"design": np.asarray(pts)}
    edge_all = []
    n_rows = 0
    for nm, pf in pl.points.items():
        rows = np.array(pf.rows)
        n_rows += len(rows)
        hertz = [p[3] if law.name == "hertz" else p[3].hertz for p in pf.fits]  # a log-quadratic fit's start
        residuals = np.array([h.rel_rms_residual for h in hertz])
        per[nm] = {"fitted_points": len(pf.fits), "failed_fits": pf.failed,
                   "hertz_fit": {"rel_rms_residual_median": float(np.median(residuals)),
                                 "rel_rms_residual_max": float(residuals.max()),
                                 "onset_at_lightest_load": int(sum(h.onset_at_lightest_load for h in hertz)),
                                 "n_range": [float(min(h.n for h in hertz)), float(max(h.n for h in hertz))],
                                 "fy_range": [float(rows[:, 5].min()), float(rows[:, 5].max())]},
                   **({} if law.name == "hertz" else {f"{law.name}_fit": _law_fit_summary(pf.fits)}),
                   "edge_contact": {"points": len(pf.edge), "analyses": sum(len(e["loads_n"]) for e in pf.edge),
                                    "dropped_points": sum(e["dropped"] for e in pf.edge),
                                    "limited_sites": domain.edge[nm].limited if domain.edge else 0},
                   "fy_max": domain.fy_max[nm]}
        edge_all += [{**e, "region": nm} for e in pf.edge]
        for k, col in (("x", 0), ("z_r", 1), ("load", 2), ("y", 3), ("fx", 4), ("fy", 5), ("mz", 6),
                       ("evaluations", 7), ("edge_share", 8)):
            samples[f"{nm}.{k}"] = rows[:, col]
        samples.update({f"{nm}.field.{k}": v for k, v in pl.values[nm].items()})
        samples[f"{nm}.field.x"] = np.array([p[1] for p in pf.fits])
        samples[f"{nm}.field.z_r"] = np.array([p[2] for p in pf.fits])
        if domain.edge and domain.edge[nm].limited:
            samples.update(domain.edge[nm].to_arrays(f"{nm}.edge."))
    limited = sum(e.limited for e in (domain.edge or {}).values())
    edge = edge_summary(edge_all, n_rows, cfg.contact.edge_share, cfg.contact.edge_ring_cells, limited)
    if edge_all:
        log(f"edge contact: {edge['analyses']} of {edge['of_analyses']} analyses at {edge['points']} condyle design "
            f"points (a patch cut by a region's boundary): not fitted, {edge['dropped_points']} points dropped")
    failed = [{**f, "region": nm} for nm, pf in pl.points.items() for f in pf.failed]
    report = {
        "regions": per,
        "fitted_points": sum(len(pf.fits) for pf in pl.points.values()),
        "failed_fits": failed,
        "edge_contact": edge,
        "ef_evaluations": int(sum(np.array(pf.rows)[:, 7].sum() for pf in pl.points.values())),
        "fit_wall_s": pl.fit_s,
        "loo": loo,
        "polyfourier_forms": {nm: {name: polyfourier_form(fams["polyfourier"][nm][name], domain) for name in law.fields}
                              for nm in regions},
        "holdout": holdout,
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max,
                   "fy_limit": {nm: domain.fy_limit(nm) for nm in regions}},
    }
    meta = {
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max},
        "edge_contact": {k: v for k, v in edge.items() if k != "where"},
        "regions": regions,  # the configuration's order (model.json's keys are sorted)
        "fields": list(law.fields),
        **({"law": law.to_meta()} if law.name != "hertz" else {}),  # absent: the Hertz law (older models)
        "kriging_theta": {nm: {n: fams["kriging"][nm][n].theta.tolist() for n in law.fields} for nm in regions},
        "versions": _versions(),
    }
    flat = {fam: {f"{nm}.{name}": m for nm, fields in fams[fam].items() for name, m in fields.items()}
            for fam in FAMILIES}
    return report, meta, flat, samples


def _law_fit_summary(fits: list) -> dict[str, Any]:
    """The per-point fits' residuals of a law other than Hertz (whose own are ``hertz_fit``)."""
    res = np.array([p[3].rel_rms_residual for p in fits])
    return {"rel_rms_residual_median": float(np.median(res)), "rel_rms_residual_max": float(res.max()),
            "onset_at_lightest_load": int(sum(p[3].onset_at_lightest_load for p in fits))}


def _condyle_fits(cfg: Config, q: np.ndarray, tasks: list[Task], results: list[Result]) -> tuple[dict[str, Any], float]:
    """Per condyle, the fields of a Latin hypercube's results
    (:func:`~knee_contact.surrogate.fit.fit_condyles`), and the time they took (s)."""
    per = by_region(tasks, results, list(cfg.contact.regions))
    t1 = time.perf_counter()
    fits = fit_condyles(cfg, q, per)
    return fits, time.perf_counter() - t1


def _condyle_model(cfg: Config, fits: dict[str, Any], fit_s: float, htasks: list[Task], hres: list[Result],
                   extra: dict[str, Any], log: Callable[[str], None]):
    """The six-DOF model of its condyles' fits: as :func:`_planar_model`."""
    log("fitting the poly-Fourier fields per condyle (transition lines by leave-one-out)")
    pf_s = fit_condyles_polyfourier(cfg, fits)
    surs = {fam: surrogate_from_fits(cfg, fits, fam) for fam in FAMILIES}
    sur = surs["kriging"]
    holdout = holdout_errors(htasks, hres, surs, cfg.contact.edge_share) if htasks else {}
    edge = {"edge_share": cfg.contact.edge_share, "ring_cells": cfg.contact.edge_ring_cells,
            "analyses": sum(f["edge_analyses"] for f in fits.values()),
            "points": sum(len(f["edge_points"]) for f in fits.values()),
            "dropped_points": sum(e["dropped"] for f in fits.values() for e in f["edge_points"]),
            "unfitted_analyses": sum(f["edge_unfitted"] for f in fits.values()),
            "limited_sites": {nm: f["edge"].limited for nm, f in fits.items()}}
    if edge["points"]:
        log(f"edge contact: {edge['analyses']} analyses at {edge['points']} condyle design points (a patch cut by "
            f"a region's boundary): not fitted, {edge['dropped_points']} points dropped")
    curve = extra.get("learning_curve")
    if curve is not None and holdout:
        curve[-1] = [curve[-1][0], holdout["fy_rel_rms_max"]]  # the final model's (after its last refit)
    report = {
        "dof": 6,
        "condyles": {nm: {"z_c_m": f["z_c"], "fitted_points": len(f["inputs"]), "failed_fits": f["failed"],
                          "fy_max": f["fy_max"], "theta": f["models"][0].theta.tolist(),
                          "n_range": [float(f["values"]["n"].min()), float(f["values"]["n"].max())],
                          "edge_contact": {"points": len(f["edge_points"]), "analyses": f["edge_analyses"],
                                           "dropped_points": sum(e["dropped"] for e in f["edge_points"]),
                                           "unfitted_analyses": f["edge_unfitted"], "where": f["edge_points"]}}
                     for nm, f in fits.items()},
        "edge_contact": edge,
        "fit_wall_s": fit_s,
        "polyfourier_fit_wall_s": pf_s,
        "polyfourier_forms": {nm: {name: condyle_polyfourier_form(m, f["centre"], f["half"])
                                   for name, m in zip(CONDYLE_FIELDS, f["polyfourier"], strict=True)}
                              for nm, f in fits.items()},
        "holdout": holdout,
        "domain": {"lo": list(sur.domain.lo), "hi": list(sur.domain.hi), "names": list(BOX_NAMES),
                   "fy_max": sur.domain.fy_max},
    }
    meta = {
        "dof": 6,
        "domain": {"lo": list(sur.domain.lo), "hi": list(sur.domain.hi), "fy_max": sur.domain.fy_max},
        "condyles": {nm: {"z_c": f["z_c"], "centre": f["centre"].tolist(), "half": f["half"].tolist()}
                     for nm, f in fits.items()},
        "edge_contact": edge,
        "regions": list(fits),  # the configuration's order (model.json's keys are sorted)
        "fields": list(CONDYLE_FIELDS),
        "inputs": list(CONDYLE_INPUTS),
    }
    fams = {fam: {f"{nm}.{name}": m for nm, f in fits.items()
                  for name, m in zip(CONDYLE_FIELDS, f["models" if fam == "kriging" else "polyfourier"], strict=True)}
            for fam in FAMILIES}
    samples = {**{f"{nm}.design": f["design"] for nm, f in fits.items()},
               **{f"{nm}.inputs": f["inputs"] for nm, f in fits.items()},
               **{f"{nm}.field.{k}": v for nm, f in fits.items() for k, v in f["values"].items()},
               **{k: v for nm, f in fits.items() if f["edge"].limited
                  for k, v in f["edge"].to_arrays(f"{nm}.edge.").items()}}
    return report, meta, fams, samples


def reuse_or_rebuild(out: Path, binding: dict[str, Any], validation: dict[str, Any], rebuild: bool,
                     log: Callable[[str], None]) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The report of the model in ``out`` if it was built for ``binding`` and ``validation``
    (and not ``rebuild``), else None once ``out`` is writable; and the binding recorded by the
    model found there (None if none), which tells its journal's analyses apart."""
    finished = None
    if (out / "model.json").is_file():
        try:
            meta = read_metadata(out)
        except SurrogateError as e:
            log(f"{e}: rebuilding")
            meta = {}
        finished = meta.get("binding") if isinstance(meta.get("binding"), dict) else None
        completed_hash = (finished or {}).get("hash")
        if meta and meta.get("dof") != 6 and meta.get("version", VERSION) < 3:
            log(f"{out} holds one Hertz law for the whole joint (format version {meta.get('version')}): "
                "rebuilding it per condyle")
            meta = {}
        if meta and meta.get("dof") == 6 and "polyfourier" not in meta.get("files", {}):
            log(f"{out} was built before the six-DOF poly-Fourier family: rebuilding it with both families "
                "(its analyses come from its journal)")
            meta = {}
        if not rebuild and completed_hash == binding["hash"] and meta.get("validation") == validation:
            return {**meta.get("report", {}), "reused": True, "model_dir": str(out)}, finished
        if meta and not rebuild:
            log(f"config changed since {out} was built: rebuilding (the analyses of the same implant and contact "
                "law come from its journal)")
    ensure_writable_dir(out, "the model")
    return None, finished


def validate_holdout(cfg: Config, surrogates: dict[str, SurrogateContact], workers: int = 1,
                     progress: bool = False) -> dict[str, Any]:
    """EF versus each planar surrogate at random poses inside the domain, random loads."""
    tasks = holdout_design(cfg)
    with Engine(cfg, None, workers=workers, scheduler=cfg.surrogate.scheduler) as engine:
        with progress_bar(len(tasks), "hold-out", progress) as bar:
            res = engine.run(tasks, bar)
    return holdout_errors(tasks, res, surrogates, cfg.contact.edge_share)


def _versions() -> dict[str, str]:
    import scipy

    from .. import __version__

    return {"knee_contact": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version()}


__all__ = ["build_surrogate", "model_config_hash", "reuse_or_rebuild", "validate_holdout"]
