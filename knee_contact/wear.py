"""Wear of the tibial insert on the EF grid: Archard's law per element, cross-shear, and the
insert surface's evolution over millions of cycles (docs/design.md, section 6b).

Per element i of the EF grid (centroid P_i, unit normal n_i, area A_i; :class:`~knee_contact.ef.Grid`),
at each recorded pose q = (t, angles) and its rates (the integrator's state, not differences of
positions), the femoral material point at P_i moves with

    v_i = t' + omega x (P_i - t),   omega = joint_axes(angles)^T angles'

(the insert is fixed), and slides with its tangential part v_s,i = v_i - (v_i . n_i) n_i (the
normal part compresses the layer). Archard's law gives the depth rate k p_i |v_s,i|, p_i the EF
pressure at the pose (the cell mean that the loads integrate). Over the cycle, by the
trapezoidal rule on the recorded times:

    depth_i   = k_i int p_i |v_s,i| dt        (m per cycle)
    sliding_i = int_{p_i > 0} |v_s,i| dt     (m per cycle, while loaded)
    V         = sum_i A_i depth_i            (m^3 per cycle)

p_i A_i is element i's normal load, so V = k sum_i int F_i |v_s,i| dt: k F s for a pin on a flat.

Cross-shear (Wang 2001; Kang et al. 2008): element i's frictional work along a direction e of
its tangent plane is W(e) = int p_i |v_s,i . e| dt (the friction coefficient and the area are
common factors). The principal molecular orientation e* is the direction of the largest W, and
the cross-shear ratio CS = W(e*_perp) / (W(e*) + W(e*_perp)) lies in [0, 0.5]: 0 for sliding
along one line, 0.5 for a circle or a square path. With ``wear.law: cross_shear`` each element's
wear factor is the table ``wear.cross_shear_k`` read at its CS.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .bag import pose_rates
from .config import Config, WearConfig
from .ef import EFModel, ef_model_from_config, write_wear_state
from .errors import KneeContactError
from .fsutil import ensure_writable_dir
from .pose import joint_axes
from .trajectory import Trajectory

K_SI = 1e-9  # a wear factor in mm^3/(N m), in m^3/(N m)
MC = 1e6  # cycles in a million
# Directions of the tangent plane over which W(e) is maximised: 3 deg apart, so e* is within
# 1.5 deg and W(e*) within (1.5 deg)^2 / 2 = 3.4e-4 relative (W is smooth at its maximum).
DIRECTIONS = 60


class WearError(KneeContactError):
    """A wear computation that cannot be made: a run without poses, a layer worn through."""


@dataclass(frozen=True)
class CycleWear:
    """One cycle's wear of every grid element, arrays (n,) in SI units.

    ``work`` is the Archard integral int p |v_s| dt (Pa m), ``k`` the element's wear factor
    (m^3/(N m)), ``depth`` = k work (m per cycle), ``sliding`` the distance slid while loaded (m),
    ``cross_shear`` the cross-shear ratio (NaN where the element never slid under load); ``areas``
    (m^2), ``region`` (index into ``names``) are the grid's.
    """

    depth: np.ndarray
    sliding: np.ndarray
    work: np.ndarray
    cross_shear: np.ndarray
    k: np.ndarray
    areas: np.ndarray
    region: np.ndarray
    names: tuple[str, ...]

    @property
    def volume(self) -> float:
        """Wear volume per cycle (m^3)."""
        return float(np.dot(self.areas, self.depth))

    def region_volume(self, name: str) -> float:
        """One region's wear volume per cycle (m^3)."""
        sel = self.region == self.names.index(name)
        return float(np.dot(self.areas[sel], self.depth[sel]))


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (n, 3) each spanning every element's tangent plane: e1 along the insert's
    x (anterior) projected on the plane, e2 = n x e1. (The insert's normals have n_y > 0.05, so x
    is never normal to the plane.)"""
    ex = np.zeros_like(normals)
    ex[:, 0] = 1.0
    e1 = ex - normals[:, :1] * normals
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(normals, e1)


def trapezoid_weights(t: np.ndarray) -> np.ndarray:
    """(n,) weights of the trapezoidal rule on the sample times t (n,), s."""
    t = np.asarray(t, float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
        raise WearError(f"a run for wear needs at least 2 samples at increasing times, got {t.size}")
    w = np.zeros_like(t)
    dt = np.diff(t)
    w[:-1] += 0.5 * dt
    w[1:] += 0.5 * dt
    return w


def cycle_wear(model: EFModel, t: np.ndarray, q: np.ndarray, v: np.ndarray, wear: WearConfig) -> CycleWear:
    """The wear of one cycle given by its samples: times t (n,) s, poses q (n, 6) and their rates
    v (n, 6) (:data:`~knee_contact.pose.POSE6` order, SI), with the EF pressure of ``model`` at each
    pose and the wear law of ``wear``."""
    q, v = np.asarray(q, float), np.asarray(v, float)
    wt = trapezoid_weights(t)
    if q.shape != (wt.size, 6) or v.shape != q.shape:
        raise WearError(f"poses {q.shape} and rates {v.shape}: expected ({wt.size}, 6) each")
    g = model.grid
    n = model.n_elements
    work, sliding = np.zeros(n), np.zeros(n)
    dirs = np.linspace(0.0, math.pi, DIRECTIONS, endpoint=False)
    cos, sin = np.cos(dirs), np.sin(dirs)
    w_dir = np.zeros((n, DIRECTIONS))  # W(e) per element and direction
    e1, e2 = tangent_basis(g.normals)
    for j in range(wt.size):
        if wt[j] == 0.0:
            continue
        idx, p = model.contact_pressures(tuple(q[j]))
        if idx.size == 0:
            continue
        r = g.centroids[idx] - q[j, :3]
        omega = joint_axes(*q[j, 3:]).T @ v[j, 3:]
        vel = v[j, :3] + np.cross(omega, r)
        nrm = g.normals[idx]
        vs = vel - np.sum(vel * nrm, axis=1, keepdims=True) * nrm
        speed = np.linalg.norm(vs, axis=1)
        work[idx] += wt[j] * p * speed
        sliding[idx] += wt[j] * speed * (p > 0)
        a = wt[j] * p * np.sum(vs * e1[idx], axis=1)
        b = wt[j] * p * np.sum(vs * e2[idx], axis=1)
        w_dir[idx] += np.abs(a[:, None] * cos + b[:, None] * sin)
    cs = cross_shear_ratio(w_dir)
    k = wear_factor(cs, wear)
    return CycleWear(k * work, sliding, work, cs, k, g.areas, g.region, tuple(g.names))


def cross_shear_ratio(w_dir: np.ndarray) -> np.ndarray:
    """CS (n,) from the frictional work W (n, D) along D directions evenly over [0, pi): W across
    the direction of the largest W, over the sum of both; NaN where W is 0 in every direction."""
    d = w_dir.shape[1]
    rows = np.arange(w_dir.shape[0])
    j = np.argmax(w_dir, axis=1)
    par, perp = w_dir[rows, j], w_dir[rows, (j + d // 2) % d]
    tot = par + perp
    return np.divide(perp, tot, out=np.full(len(tot), np.nan), where=tot > 0)


def wear_factor(cs: np.ndarray, wear: WearConfig) -> np.ndarray:
    """Each element's wear factor (n,) m^3/(N m): ``k_mm3_per_nm`` for Archard's law, the table
    ``cross_shear_k`` read at CS (linear, held at its ends) for the cross-shear law (an element
    that never slid takes CS 0: its wear is 0 either way)."""
    if wear.law == "archard":
        return np.full(len(cs), wear.k_mm3_per_nm * K_SI)
    table = np.asarray(wear.cross_shear_k, float)
    return np.interp(np.nan_to_num(cs, nan=0.0), table[:, 0], table[:, 1]) * K_SI


def run_wear(model: EFModel, run: Trajectory, wear: WearConfig) -> CycleWear:
    """:func:`cycle_wear` of a recorded run (any backend: the EF pressure at the run's poses)."""
    return cycle_wear(model, run.t, run.pose(), pose_rates(run), wear)


class EvolutionStopped(WearError):
    """A surface evolution whose cycle could not be rerun on the worn insert: what it reached
    (``points`` to ``mc``, the total wear ``depth`` (n,) m there) and why."""

    def __init__(self, message: str, mc: float, points: list[EvolutionPoint], depth: np.ndarray):
        super().__init__(message)
        self.mc, self.points, self.depth = mc, points, depth


@dataclass(frozen=True)
class EvolutionPoint:
    """The insert after ``mc`` million cycles: wear volume (m^3), deepest wear (m), and the
    volume rate of the cycle run on that surface (m^3 per cycle; NaN at the last point)."""

    mc: float
    volume: float
    max_depth: float
    rate: float
    regions: dict[str, float]  # each region's wear volume (m^3)


def step_sizes(step_mc: tuple[float, ...], to_mc: float) -> list[float]:
    """The steps (million cycles) from 0 to ``to_mc``: ``step_mc`` in order, its last repeating,
    the final one cut at ``to_mc``."""
    if to_mc <= 0 or not step_mc or any(s <= 0 for s in step_mc):
        raise WearError(f"surface evolution to {to_mc} Mc in steps {list(step_mc)}: expected a positive total "
                        "and positive steps")
    out, mc, i = [], 0.0, 0
    while mc < to_mc * (1 - 1e-12):
        s = min(step_mc[min(i, len(step_mc) - 1)], to_mc - mc)
        out.append(s)
        mc = round(mc + s, 12)  # 0.1 Mc steps sum to 5 Mc, not 4.999999999999998
        i += 1
    return out


def evolve(model: EFModel, first: CycleWear, wear: WearConfig, to_mc: float, step_mc: tuple[float, ...],
           rerun: Callable[[EFModel], Trajectory],
           on_step: Callable[[EvolutionPoint], None] | None = None) -> tuple[np.ndarray, list[EvolutionPoint]]:
    """Wear the insert over ``to_mc`` million cycles, updating its surface between steps.

    Each step runs at the wear rate of the cycle on the surface at its start (explicit Euler in
    cycles, as Zhao et al. 2008 and Fregly et al. 2005 step): ``first`` is the cycle on
    ``model``'s surface as it is; after each step the accumulated depths lower the insert
    (:meth:`~knee_contact.ef.EFModel.set_wear_depth`) and ``rerun(model)`` simulates the cycle on
    it. The model is left worn to ``to_mc``. Returns the total wear depth (n,) m (with any wear
    the model had) and the points 0, step 1, ... ``to_mc``; a rerun that fails raises
    :class:`EvolutionStopped` with what was reached.
    """
    base = np.zeros(model.n_elements) if model.wear_depth is None else model.wear_depth.copy()
    depth = np.zeros(model.n_elements)
    cw = first
    mc = 0.0
    points = []
    steps = step_sizes(step_mc, to_mc)
    def point(rate: float) -> EvolutionPoint:
        regions = {nm: float(np.dot(cw.areas[cw.region == r], depth[cw.region == r])) for r, nm in enumerate(cw.names)}
        return EvolutionPoint(mc, float(np.dot(cw.areas, depth)), float(depth.max()), rate, regions)

    for i, s in enumerate(steps):
        points.append(point(cw.volume))
        if on_step is not None:
            on_step(points[-1])
        worn, mc_next = depth + cw.depth * (s * MC), round(mc + s, 12)  # rounded as step_sizes sums them
        total = base + worn
        if total.max() >= model.h:  # what it reached is this step's start
            raise EvolutionStopped(f"the insert is worn through at {mc_next:g} Mc: wear depth "
                                   f"{total.max() * 1e3:.3f} mm reaches the layer thickness {model.h * 1e3:.3f} mm",
                                   mc, points, base + depth)
        depth, mc = worn, mc_next
        model.set_wear_depth(total)
        if i + 1 < len(steps):
            try:
                cw = run_wear(model, rerun(model), wear)
            except KneeContactError as e:
                points.append(point(math.nan))
                raise EvolutionStopped(f"the cycle could not be rerun on the insert worn to {mc:g} Mc: {e}", mc,
                                       points, total) from e
    points.append(point(math.nan))
    if on_step is not None:
        on_step(points[-1])
    return base + depth, points


def summary(cw: CycleWear, wear: WearConfig) -> dict[str, Any]:
    """The JSON summary of one cycle's wear (mm, mm^3, Mc; SI where a key says m)."""
    loaded = cw.work > 0
    out: dict[str, Any] = {
        "law": wear.law, "k_mm3_per_nm": wear.k_mm3_per_nm,
        "volume_mm3_per_cycle": cw.volume * 1e9,
        "volume_mm3_per_mc": cw.volume * 1e9 * MC,
        "max_depth_mm_per_mc": float(cw.depth.max()) * 1e3 * MC,
        "max_sliding_mm": float(cw.sliding.max()) * 1e3,
        "worn_area_mm2": float(cw.areas[loaded].sum()) * 1e6,
        "mean_cross_shear": _weighted_cs(cw, np.ones(len(cw.depth), bool)),
        "regions": {},
    }
    for i, nm in enumerate(cw.names):
        sel = cw.region == i
        out["regions"][nm] = {
            "volume_mm3_per_cycle": cw.region_volume(nm) * 1e9,
            "volume_mm3_per_mc": cw.region_volume(nm) * 1e9 * MC,
            "max_depth_mm_per_mc": float(cw.depth[sel].max(initial=0.0)) * 1e3 * MC,
            "max_sliding_mm": float(cw.sliding[sel].max(initial=0.0)) * 1e3,
            "mean_cross_shear": _weighted_cs(cw, sel),
        }
    return out


def run_summary(backend: Any, run: Trajectory, cfg: Config) -> dict[str, Any]:
    """The :func:`summary` of a run just made with ``backend`` (its own EF model if it is the EF,
    else one built from ``cfg``), with ``wear_cpu_s``: what ``simulate --wear`` and dynamics_node
    ``wear:=true`` record on /knee/wear."""
    model = getattr(backend, "model", None)
    if not isinstance(model, EFModel):
        model = ef_model_from_config(cfg)
    cpu = time.process_time()
    out = summary(run_wear(model, run, cfg.wear), cfg.wear)
    out["wear_cpu_s"] = time.process_time() - cpu
    return out


def _weighted_cs(cw: CycleWear, sel: np.ndarray) -> float | None:
    """The cross-shear ratio averaged over the elements in ``sel``, weighted by their Archard
    volume (A work): the CS that the wear sees; None without wear there."""
    w = cw.areas[sel] * cw.work[sel]
    if not np.any(w > 0):
        return None
    cs = np.nan_to_num(cw.cross_shear[sel], nan=0.0)
    return float(np.dot(w, cs) / w.sum())


def analyse_run(run: Trajectory, cfg: Config, out: Path, to_mc: float | None = None,
                steps: tuple[float, ...] | None = None, gait_file: str | None = None, progress: bool = False,
                label: str = "") -> dict[str, Any]:
    """What ``knee-contact wear`` computes and writes for a run: the wear of its cycle on ``cfg``'s
    insert (with ``cfg.wear``'s law) and, with ``to_mc``, the surface evolution in ``steps``; in
    ``out`` wear.json (the returned summary), wear.npz (per element), wear_map.png,
    wear_cycles.png and, evolved, wear_state.npz. ``gait_file``: the reruns' gait (default the
    run's own gait file, else the configuration's)."""
    from .backends import EFBackend, insert_width, run_gait
    from .contact_maps import insert_outline, plot_wear_cycles, plot_wear_map
    from .dynamics import simulation

    ensure_writable_dir(out, "the wear results")
    model = ef_model_from_config(cfg)
    t0 = time.process_time()
    cw = run_wear(model, run, cfg.wear)
    obj: dict[str, Any] = {"run": label, "backend": run.info.get("backend"), "dof": run.dof,
                           **summary(cw, cfg.wear), "wear_cpu_s": time.process_time() - t0}
    obj["max_depth_mm"], obj["depth_basis_mc"] = obj["max_depth_mm_per_mc"], 1.0
    depth_map, basis = cw.depth * MC, "after 1 Mc at this cycle's rate"
    text = {nm: f"{r['volume_mm3_per_mc']:.3g} mm³/Mc, deepest {r['max_depth_mm_per_mc']:.3g} mm/Mc (one cycle's rate)"
            for nm, r in obj["regions"].items()}
    unworn = model.wear_depth
    stopped: EvolutionStopped | None = None
    if to_mc is not None:
        steps = steps or cfg.wear.step_mc
        if gait_file is None and Path(str(run.info.get("gait", ""))).is_file():
            gait_file = run.info["gait"]
        gait = run_gait(cfg, gait_file)
        width = insert_width(cfg) if cfg.dynamics.dof == 6 else None  # once: of a mesh insert, its extent

        def rerun(m: EFModel) -> Trajectory:
            return simulation(EFBackend(m), gait, cfg.dynamics, width).run()

        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=to_mc, desc="surface evolution", unit="Mc", file=sys.stderr, leave=False)
        t1 = time.process_time()
        try:
            total, points = evolve(model, cw, cfg.wear, to_mc, steps, rerun,
                                   None if bar is None else lambda pt: bar.update(pt.mc - bar.n))
        except EvolutionStopped as e:  # nothing is lost: what it reached is written, then the error
            stopped, total, points = e, e.depth, e.points
            to_mc = e.mc
        finally:
            if bar is not None:
                bar.close()
        obj["evolution"] = [{"mc": p.mc, "volume_mm3": p.volume * 1e9, "max_depth_mm": p.max_depth * 1e3,
                             "regions": {nm: {"volume_mm3": v * 1e9} for nm, v in p.regions.items()}}
                            for p in points]
        obj["evolution_cpu_s"] = time.process_time() - t1
        obj["step_mc"], obj["to_mc"] = list(steps), to_mc
        if stopped is not None:
            obj["stopped"] = str(stopped)
        obj["max_depth_mm"], obj["depth_basis_mc"] = points[-1].max_depth * 1e3, to_mc
        obj["volume_mm3"] = points[-1].volume * 1e9
        depth_map, basis = total - (0.0 if unworn is None else unworn), f"after {to_mc:g} Mc, surface evolved"
        model.set_wear_depth(unworn)  # the contact paths drawn are the run's, on the insert it ran on
        state = out / "wear_state.npz"
        write_wear_state(state, total, cfg.contact, {"mc": to_mc, "volume_mm3": obj["volume_mm3"], "run": label,
                                                     "step_mc": list(steps)}, model.grid)
        obj["wear_state"] = str(state)
        mc = np.array([p.mc for p in points])
        plot_wear_cycles(mc, np.array([p.volume for p in points]) * 1e9,
                         np.array([p.max_depth for p in points]) * 1e3, out / "wear_cycles.png",
                         f"Wear of the insert, surface evolved in steps of {list(steps)} Mc", linear=False)
        sel = [model.grid.region == i for i in range(len(model.grid.names))]
        text = {nm: f"{v['volume_mm3']:.3g} mm³, deepest {depth_map[sel[i]].max() * 1e3:.3g} mm after {to_mc:g} Mc"
                for i, (nm, v) in enumerate(obj["evolution"][-1]["regions"].items())}
    else:
        mc = np.linspace(0.0, cfg.wear.to_mc, 11)
        plot_wear_cycles(mc, mc * cw.volume * 1e9 * MC, mc * float(cw.depth.max()) * 1e3 * MC,
                         out / "wear_cycles.png",
                         "Wear of the insert at this cycle's rate (no surface evolution: --to-mc)", linear=True)
    plot_wear_map(model, depth_map, run, insert_outline(cfg), out / "wear_map.png",
                  f"Wear depth {basis} ({cfg.wear.law}, k = {cfg.wear.k_mm3_per_nm:g} mm³/(N m))\n"
                  f"{run.info.get('backend', '?')} run, EF pressure at its poses", text)
    np.savez(out / "wear.npz", depth_m_per_cycle=cw.depth, sliding_m=cw.sliding, cross_shear=cw.cross_shear,
             k_m3_per_nm=cw.k, archard_pa_m=cw.work, centroids_m=model.grid.centroids, areas_m2=model.grid.areas,
             region=model.grid.region, region_names=np.array(model.grid.names))
    obj["files"] = {k: str(out / k) for k in ("wear.json", "wear.npz", "wear_map.png", "wear_cycles.png")}
    (out / "wear.json").write_text(json.dumps(obj, indent=2))
    if stopped is not None:
        raise WearError(f"surface evolution stopped: {stopped}; the insert worn to {to_mc:g} Mc and the evolution "
                        f"to there are in {out / 'wear_state.npz'} and {out / 'wear.json'}")
    return obj
