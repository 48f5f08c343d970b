"""Designs of experiments: where the EF's static analyses are run, as engine tasks.

One design box per DOF: the planar one over (x_t, z_r) (section ``surrogate``), the six-DOF one
over the pose box (x_t, z_t, flexion, adduction, rotation) (section ``surrogate6``), one task
per pose and condyle in both (the condyle analysed alone). Both are filled the same way: a
seeded Latin hypercube, or a scrambled Halton sequence for the adaptive design's candidates
(scipy.stats.qmc). The hold-out sets are random poses with a random load (planar: the joint,
both condyles together; six-DOF: per condyle). The adaptive design (surrogate/adaptive.py)
starts from these and adds batches.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.stats import qmc

from ..config import MODEL_SECTIONS, Config
from .engine import Task
from .fields import SurrogateError
from .six import BOX_COORDS


def design_section(cfg: Config, dof: int) -> Any:
    """The design section of a DOF: ``cfg.surrogate`` (3) or ``cfg.surrogate6`` (6)."""
    if dof not in MODEL_SECTIONS:
        raise SurrogateError(f"surrogate DOF {dof!r}: expected 3 (planar) or 6")
    return getattr(cfg, MODEL_SECTIONS[dof][-1])


def design_box(cfg: Config, dof: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the design box in SI units: planar (2,) over x_t (m), z_r
    (rad); six-DOF (5,) over :data:`~knee_contact.surrogate.six.BOX_NAMES`."""
    s = design_section(cfg, dof)
    mm, deg = (s.x_range_mm, s.z_range_mm) if dof == 6 else (s.x_range_mm,), (s.flexion_range_deg,)
    if dof == 6:
        deg += (s.adduction_range_deg, s.rotation_range_deg)
    # In BOX_NAMES' order: the translations (mm) first, then the angles (deg).
    lo = np.array([r[0] * 1e-3 for r in mm] + [math.radians(r[0]) for r in deg])
    hi = np.array([r[1] * 1e-3 for r in mm] + [math.radians(r[1]) for r in deg])
    return lo, hi


def design(cfg: Config, points: int | None = None, seed: int | None = None, *, dof: int = 3,
           kind: str = "lhs") -> np.ndarray:
    """``points`` (default: the section's ``points``) filling the DOF's design box: a Latin
    hypercube (``lhs``) or a scrambled Halton sequence (``halton``), seeded (default: the
    section's ``seed``). Planar: (points, 2), columns x_t (m), z_r (rad); six-DOF: poses
    (points, 6), y_t 0 (each analysis finds its own)."""
    s = design_section(cfg, dof)
    n = s.points if points is None else points
    lo, hi = design_box(cfg, dof)
    rng = np.random.default_rng(s.seed if seed is None else seed)
    gen = (qmc.LatinHypercube(d=len(lo), rng=rng, optimization="random-cd") if kind == "lhs"
           else qmc.Halton(d=len(lo), scramble=True, rng=rng))
    filled = qmc.scale(gen.random(n), lo, hi)
    if dof == 3:
        return filled
    q = np.zeros((n, 6))
    q[:, list(BOX_COORDS)] = filled
    return q


def planar_poses(pts: np.ndarray) -> np.ndarray:
    """Planar design points (m, 2) (x_t (m), z_r (rad)) as poses (m, 6) in the plane."""
    q = np.zeros((len(pts), 6))
    q[:, 0], q[:, 3] = np.asarray(pts)[:, 0], np.asarray(pts)[:, 1]
    return q


def by_region(tasks: list[Task], results: list, regions: list[str]) -> dict[str, list]:
    """Results of region tasks split per region (each in the tasks' order)."""
    return {nm: [r for t, r in zip(tasks, results, strict=True) if t.region == nm] for nm in regions}


def region_tasks(q: np.ndarray, regions: list[str], loads: tuple[float, ...]) -> list[Task]:
    """One task per pose and region (condyle): its analyses at all the loads, the region alone
    (the planar design's poses are in the plane, :func:`planar_poses`)."""
    return [Task(float(p[0]), float(p[3]), loads, float(p[2]), float(p[4]), float(p[5]), nm)
            for p in q for nm in regions]


def region_centres(cfg: Config) -> dict[str, float]:
    """z_c (m) per contact region: the middle of its z range."""
    return {nm: 0.5e-3 * (r.z_mm[0] + r.z_mm[1]) for nm, r in cfg.contact.regions.items()}


def holdout_design(cfg: Config, dof: int = 3) -> list[Task]:
    """The hold-out analyses: ``holdout_poses`` random poses inside the design box (planar:
    (x_t, z_r); six-DOF: the whole box, adduction too), each with a random load (six-DOF: per
    condyle), seeded by ``holdout_seed``."""
    s = design_section(cfg, dof)
    rng = np.random.default_rng(s.holdout_seed)
    if dof == 3:
        xs = rng.uniform(s.x_range_mm[0], s.x_range_mm[1], s.holdout_poses) * 1e-3
        zs = np.radians(rng.uniform(s.flexion_range_deg[0], s.flexion_range_deg[1], s.holdout_poses))
        loads = rng.uniform(s.loads_n[0], s.loads_n[-1], s.holdout_poses)
        return [Task(float(x), float(z), (float(f),)) for x, z, f in zip(xs, zs, loads, strict=True)]
    lo, hi = design_box(cfg, dof)
    q = np.zeros((s.holdout_poses, 6))
    q[:, list(BOX_COORDS)] = rng.uniform(lo, hi, (s.holdout_poses, 5))
    tasks = []
    for p in q:
        for nm in cfg.contact.regions:
            load = float(rng.uniform(s.loads_n[0], s.loads_n[-1]))
            tasks.append(Task(float(p[0]), float(p[3]), (load,), float(p[2]), float(p[4]), float(p[5]), nm))
    return tasks
