"""Building a surrogate from the EF model (docs/design.md, section 5).

1. Design of experiments: a seeded Latin hypercube (scipy.stats.qmc) over (x_t, z_r).
2. Computational experiments: static EF analyses at each design point for every
   applied load, in parallel over processes, with a progress bar.
3. Fits: per point, (y_max, k, n) by nonlinear least squares and ratio (and arm) as
   means of quotients; then each field over the pose by Kriging and by poly-Fourier.

A hold-out set of random poses (random load, y_t from the EF static analysis) then
compares EF and each family at the same poses.
"""

from __future__ import annotations

import math
import os
import platform
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

from ..config import Config
from ..ef import EFModel, ef_model_from_config
from ..errors import KneeContactError
from ..fsutil import ensure_writable_dir
from .fields import Kriging, PolyFourier, SurrogateError, single_threaded_blas
from .hertz import fit_hertz
from .model import D_REF, FAMILIES, FIELDS, Domain, SurrogateContact, read_metadata, save_model

CONFIG_SECTIONS = ("geometry", "contact", "surrogate")

_worker_model: EFModel | None = None


def model_config_hash(cfg: Config) -> str:
    """Hash of what determines a surrogate: geometry (mesh files by their bytes), contact and
    the surrogate's design and fits (:meth:`Config.model_hash`)."""
    return cfg.model_hash(CONFIG_SECTIONS)


def _validation(cfg: Config) -> dict[str, int]:
    """The hold-out settings: not part of the model, but of the report a reuse returns."""
    return {"holdout_poses": cfg.surrogate.holdout_poses, "holdout_seed": cfg.surrogate.holdout_seed}


def _init_worker(cfg: Config) -> None:
    global _worker_model
    _worker_model = ef_model_from_config(cfg)


def _point_task(args: tuple[int, float, float, tuple[float, ...]]) -> tuple[int, list[tuple[float, ...]], str]:
    """Static analyses at one design point: rows (load, y, fx, fy, mz, evaluations)."""
    from ..static import static_analysis

    i, x, zr, loads = args
    assert _worker_model is not None
    try:
        res = static_analysis(_worker_model, x, zr, list(loads))
    except KneeContactError as e:
        return i, [], str(e)
    return i, [(r.load, r.y, r.fx, r.fy, r.mz, r.evaluations) for r in res], ""


def design(cfg: Config) -> np.ndarray:
    """Latin hypercube design (points, 2): columns x_t (m), z_r (rad)."""
    s = cfg.surrogate
    lhs = qmc.LatinHypercube(d=2, rng=np.random.default_rng(s.seed), optimization="random-cd")
    unit = lhs.random(s.points)
    lo = np.array([s.x_range_mm[0] * 1e-3, math.radians(s.flexion_range_deg[0])])
    hi = np.array([s.x_range_mm[1] * 1e-3, math.radians(s.flexion_range_deg[1])])
    return qmc.scale(unit, lo, hi)


def _run_parallel(cfg: Config, tasks: list, workers: int, desc: str, progress: bool) -> list:
    from tqdm import tqdm

    out = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc=desc, unit="pt", disable=not progress, file=sys.stderr, leave=False)
    if workers <= 1:
        _init_worker(cfg)
        for t in tasks:
            i, rows, err = _point_task(t)
            out[i] = (rows, err)
            bar.update()
    else:
        import multiprocessing as mp

        ctx = mp.get_context("fork") if sys.platform.startswith("linux") else mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(cfg,)) as ex:
            for i, rows, err in ex.map(_point_task, tasks, chunksize=2):
                out[i] = (rows, err)
                bar.update()
    bar.close()
    return out


def fit_fields(u: np.ndarray, values: dict[str, np.ndarray], cfg: Config) -> dict[str, dict[str, Any]]:
    """Fit every field with both families at scaled inputs u (m, 2)."""
    fams: dict[str, dict[str, Any]] = {f: {} for f in FAMILIES}
    kopt = cfg.surrogate.kriging
    with single_threaded_blas():
        for group in kopt.shared_length_scales:
            for name, model in zip(group, Kriging.fit_shared(u, [values[g] for g in group], kopt), strict=True):
                fams["kriging"][name] = model
        for name in FIELDS:
            if name not in fams["kriging"]:
                fams["kriging"][name] = Kriging(kopt).fit(u, values[name])
    pf = PolyFourier.fit_many(u, [values[name] for name in FIELDS], cfg.surrogate.polyfourier)
    fams["polyfourier"] = dict(zip(FIELDS, pf, strict=True))
    return {fam: {name: fams[fam][name] for name in FIELDS} for fam in FAMILIES}


def build_surrogate(cfg: Config, out: Path, *, rebuild: bool = False, progress: bool = True,
                    log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Build (or reuse) the surrogate model directory ``out``; returns the report."""
    out = Path(out)
    binding = cfg.model_binding(CONFIG_SECTIONS)
    if (out / "model.json").is_file() and not rebuild:
        try:
            meta = read_metadata(out)
        except SurrogateError as e:
            log(f"{e}: rebuilding")
            meta = {}
        if meta.get("binding", {}).get("hash") == binding["hash"] and meta.get("validation") == _validation(cfg):
            return {**meta.get("report", {}), "reused": True, "model_dir": str(out)}
        if meta:
            log(f"config changed since {out} was built: rebuilding")
    ensure_writable_dir(out, "the model")
    s = cfg.surrogate
    workers = s.workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    pts = design(cfg)
    tasks = [(i, float(x), float(z), s.loads_n) for i, (x, z) in enumerate(pts)]
    log(f"design: {len(pts)} points x {len(s.loads_n)} loads = {len(pts) * len(s.loads_n)} static analyses "
        f"on {workers} processes")
    results = _run_parallel(cfg, tasks, workers, "static analyses", progress)
    t_doe = time.perf_counter() - t0

    # Raw samples, one row per analysis; then per-point Hertz fits.
    rows, failed, point_fits = [], [], []
    for i, ((rws, err), (x, z)) in enumerate(zip(results, pts, strict=True)):
        if err:
            failed.append({"point": i, "x_t": x, "z_r": z, "reason": f"static analysis: {err}"})
            continue
        arr = np.array(rws)
        rows += [(x, z, *r) for r in rws]
        fit = fit_hertz(arr[:, 1], arr[:, 3])
        ratio = float(np.mean(arr[:, 2] / arr[:, 3]))
        arm = float(np.mean(arr[:, 4] / arr[:, 3]))
        if not fit.ok:
            failed.append({"point": i, "x_t": x, "z_r": z, "reason": f"hertz fit: {fit.message}"})
            continue
        point_fits.append((i, x, z, fit, ratio, arm))
    samples = np.array(rows)
    n_ok = len(point_fits)
    if n_ok < 30:
        raise SurrogateError(f"only {n_ok} of {len(pts)} design points gave a Hertz fit; first failure: "
                             f"{failed[0]['reason'] if failed else '?'}")
    domain = Domain(x=(s.x_range_mm[0] * 1e-3, s.x_range_mm[1] * 1e-3),
                    z_r=(math.radians(s.flexion_range_deg[0]), math.radians(s.flexion_range_deg[1])),
                    fy_max=float(samples[:, 5].max()))
    px = np.array([p[1] for p in point_fits])
    pz = np.array([p[2] for p in point_fits])
    values = {"log_f": np.array([math.log(p[3].k) + p[3].n * math.log(D_REF) for p in point_fits]),
              "n": np.array([p[3].n for p in point_fits]),
              "y_max": np.array([p[3].y_max for p in point_fits]),
              "ratio": np.array([p[4] for p in point_fits]), "arm": np.array([p[5] for p in point_fits])}
    u = domain.scale(px, pz)
    t1 = time.perf_counter()
    fams = fit_fields(u, values, cfg)
    t_fit = time.perf_counter() - t1
    build_wall = time.perf_counter() - t0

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

    holdout = {}
    if s.holdout_poses > 0:
        log(f"hold-out: {s.holdout_poses} random poses")
        holdout = validate_holdout(cfg, surrogates, workers, progress)

    residuals = np.array([p[3].rel_rms_residual for p in point_fits])
    fy_s = samples[:, 5]
    report: dict[str, Any] = {
        "static_analyses": len(samples),
        "design_points": len(pts),
        "fitted_points": n_ok,
        "failed_fits": failed,
        "ef_evaluations": int(samples[:, 7].sum()),
        "wall_s": build_wall,
        "doe_wall_s": t_doe,
        "fit_wall_s": t_fit,
        "cpu_s_main_process": time.process_time() - cpu0,
        "workers": workers,
        "hertz_fit": {"rel_rms_residual_median": float(np.median(residuals)),
                      "rel_rms_residual_max": float(residuals.max()),
                      "onset_at_lightest_load": int(sum(p[3].onset_at_lightest_load for p in point_fits)),
                      "n_range": [float(values["n"].min()), float(values["n"].max())],
                      "fy_range": [float(fy_s.min()), float(fy_s.max())]},
        "loo": loo,
        "polyfourier_forms": {name: polyfourier_form(fams["polyfourier"][name], domain) for name in FIELDS},
        "holdout": holdout,
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max,
                   "fy_limit": domain.fy_limit},
    }
    meta = {
        "binding": binding,
        "validation": _validation(cfg),
        "config": {k: cfg.to_dict()[k] for k in CONFIG_SECTIONS},
        "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max},
        "fields": list(FIELDS),
        "kriging_theta": {n: fams["kriging"][n].theta.tolist() for n in FIELDS},
        "report": report,
        "versions": _versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    sample_arrays = {"x": samples[:, 0], "z_r": samples[:, 1], "load": samples[:, 2], "y": samples[:, 3],
                     "fx": samples[:, 4], "fy": samples[:, 5], "mz": samples[:, 6],
                     "evaluations": samples[:, 7], "design": pts,
                     **{f"field.{k}": v for k, v in values.items()}, "field.x": px, "field.z_r": pz}
    save_model(out, meta, fams, sample_arrays)
    return {**report, "reused": False, "model_dir": str(out)}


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


def validate_holdout(cfg: Config, surrogates: dict[str, SurrogateContact], workers: int,
                     progress: bool) -> dict[str, Any]:
    """EF versus each surrogate at random poses inside the domain, random loads."""
    s = cfg.surrogate
    rng = np.random.default_rng(s.holdout_seed)
    lo_l, hi_l = s.loads_n[0], s.loads_n[-1]
    xs = rng.uniform(s.x_range_mm[0], s.x_range_mm[1], s.holdout_poses) * 1e-3
    zs = np.radians(rng.uniform(s.flexion_range_deg[0], s.flexion_range_deg[1], s.holdout_poses))
    loads = rng.uniform(lo_l, hi_l, s.holdout_poses)
    tasks = [(i, float(x), float(z), (float(f),)) for i, (x, z, f) in enumerate(zip(xs, zs, loads, strict=True))]
    res = _run_parallel(cfg, tasks, workers, "hold-out", progress)
    ok = [i for i, (rows, err) in enumerate(res) if not err]
    ys = np.array([res[i][0][0][1] for i in ok])
    ef_fx = np.array([res[i][0][0][2] for i in ok])
    ef_fy = np.array([res[i][0][0][3] for i in ok])
    ef_mz = np.array([res[i][0][0][4] for i in ok])
    out: dict[str, Any] = {"poses": len(ok), "failed": len(res) - len(ok),
                           "ef_fy_rms": float(np.sqrt(np.mean(ef_fy**2))),
                           "ef_fx_rms": float(np.sqrt(np.mean(ef_fx**2)))}
    for fam, sur in surrogates.items():
        b = sur.evaluate(xs[ok], ys, zs[ok])
        out[fam] = {
            "fy_rel_rms": _rel_rms(b.fy, ef_fy), "fx_rel_rms": _rel_rms(b.fx, ef_fx),
            "mz_rel_rms": _rel_rms(b.mz, ef_mz),
            "fy_rms_n": float(np.sqrt(np.mean((b.fy - ef_fy) ** 2))),
            "fx_rms_n": float(np.sqrt(np.mean((b.fx - ef_fx) ** 2))),
            "fy_max_abs_n": float(np.max(np.abs(b.fy - ef_fy))),
        }
    return out


def _rel_rms(pred: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - ref) ** 2)) / max(np.sqrt(np.mean(ref**2)), 1e-300))


def _versions() -> dict[str, str]:
    import scipy

    from .. import __version__

    return {"knee_contact": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version()}


__all__ = ["build_surrogate", "design", "model_config_hash", "polyfourier_form", "validate_holdout"]
