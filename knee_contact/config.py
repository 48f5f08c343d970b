"""Typed, validated configuration loaded from YAML.

``config/default.yaml`` is the one source of defaults. A user file given with
``--config`` (or a node's ``config_file`` parameter) is merged over it key by key, so it
needs to hold only what it changes. Unknown keys, wrong types and out-of-range values
are refused with a :class:`~knee_contact.errors.ConfigError` that names the key.

Keys are SI unless their name says otherwise (``_mm``, ``_deg``); the properties of the
config classes give the SI values the numerical core uses.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import numpy as np
import yaml

from .errors import ConfigError, GeometryError, ModelMismatchError

PACKAGE = "knee_contact"
# The fewest fitted design points a planar condyle's fields are made from: a plain Latin
# hypercube's, and an adaptive design's at each of its fits.
PLANAR_MIN_POINTS = 30
PLANAR_MIN_POINTS_ADAPTIVE = 16


# ----------------------------------------------------------------------------- classes
@dataclass(frozen=True)
class ImplantConfig:
    """The built-in parametric cruciate-retaining implant (docs/design.md, section 3)."""

    distal_radius_mm: float = 42.0
    posterior_radius_mm: float = 20.0
    transition_flexion_deg: float = 15.0
    anterior_limit_deg: float = -40.0
    posterior_limit_deg: float = 150.0
    frontal_radius_mm: float = 22.0
    condyle_width_mm: float = 26.0
    condyle_spacing_mm: float = 42.0
    insert_sagittal_radius_mm: float = 80.0
    insert_frontal_radius_mm: float = 27.0
    insert_ap_mm: float = 54.0
    insert_ml_mm: float = 80.0
    insert_thickness_mm: float = 10.0
    mesh_step_mm: float = 0.5

    def validate(self, path: str) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_deg"):
                continue
            _require(v > 0, f"{path}.{f.name}", v, "a positive length")
        _require(
            self.distal_radius_mm > self.posterior_radius_mm,
            f"{path}.distal_radius_mm",
            self.distal_radius_mm,
            f"larger than posterior_radius_mm ({self.posterior_radius_mm}) for a J-curve",
        )
        _require(
            self.anterior_limit_deg < self.transition_flexion_deg < self.posterior_limit_deg,
            f"{path}.transition_flexion_deg",
            self.transition_flexion_deg,
            "between anterior_limit_deg and posterior_limit_deg",
        )
        _require(
            self.condyle_width_mm < 2 * self.frontal_radius_mm,
            f"{path}.condyle_width_mm",
            self.condyle_width_mm,
            f"less than twice frontal_radius_mm ({2 * self.frontal_radius_mm})",
        )
        _require(
            self.condyle_spacing_mm > self.condyle_width_mm,
            f"{path}.condyle_spacing_mm",
            self.condyle_spacing_mm,
            f"more than condyle_width_mm ({self.condyle_width_mm}) so condyles do not overlap",
        )
        _require(
            self.insert_sagittal_radius_mm > self.posterior_radius_mm
            and self.insert_frontal_radius_mm > self.frontal_radius_mm,
            f"{path}.insert_frontal_radius_mm",
            self.insert_frontal_radius_mm,
            "insert radii larger than the femoral ones (a less conforming insert)",
        )
        _require(
            2 * self.insert_sagittal_radius_mm > self.insert_ap_mm,
            f"{path}.insert_ap_mm",
            self.insert_ap_mm,
            "less than twice insert_sagittal_radius_mm",
        )


@dataclass(frozen=True)
class MeshFrameConfig:
    """Where a mesh's own (CAD) frame puts the project's frame (docs/design.md, section 2).

    ``anterior`` and ``superior`` are directions in the mesh's coordinates; lateral (for a
    right knee) completes the right-handed frame, anterior x superior. ``origin_mm`` is the
    frame's origin in the mesh's coordinates, in mm whatever ``mesh_units`` says: on the
    flexion axis midway between the condyles for the femoral component, midway between the
    dish bottoms for the insert. A mesh point p (m) maps to ``R (p - origin)``, with the rows of
    R the unit anterior, superior and lateral directions.
    """

    anterior: tuple[float, float, float] = (1.0, 0.0, 0.0)
    superior: tuple[float, float, float] = (0.0, 1.0, 0.0)
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # Two directions further than this from perpendicular (|cos|) are a mistake, not rounding.
    MAX_COS = 1e-3

    def validate(self, path: str) -> None:
        for key in ("anterior", "superior"):
            v = getattr(self, key)
            _require(math.hypot(*v) > 0, f"{path}.{key}", list(v), "a non-zero direction [x, y, z]")
        a, s = (np.asarray(getattr(self, k)) / math.hypot(*getattr(self, k)) for k in ("anterior", "superior"))
        _require(abs(float(a @ s)) <= self.MAX_COS, f"{path}.superior", list(self.superior),
                 f"a direction perpendicular to anterior {list(self.anterior)} (|cos| <= {self.MAX_COS})")

    def rotation(self) -> np.ndarray:
        """(3, 3) whose rows are the unit anterior, superior and lateral directions in mesh
        coordinates: ``R @ (p - origin)`` is p in the project's frame. Superior is made exactly
        perpendicular to anterior (it is within MAX_COS already)."""
        a = np.asarray(self.anterior, float)
        a = a / np.linalg.norm(a)
        s = np.asarray(self.superior, float)
        s = s - (s @ a) * a
        s = s / np.linalg.norm(s)
        return np.stack([a, s, np.cross(a, s)])


@dataclass(frozen=True)
class GeometryConfig:
    femoral_mesh: str | None = None
    tibial_mesh: str | None = None
    mesh_units: Literal["mm", "m"] = "mm"
    femoral_frame: MeshFrameConfig | None = None  # null: the mesh is in the femoral frame already
    tibial_frame: MeshFrameConfig | None = None   # null: the mesh is in the insert frame already
    insert_feature_angle_deg: float = 30.0
    implant: ImplantConfig = field(default_factory=ImplantConfig)

    def validate(self, path: str) -> None:
        _require(
            (self.femoral_mesh is None) == (self.tibial_mesh is None),
            f"{path}.tibial_mesh" if self.tibial_mesh is None else f"{path}.femoral_mesh",
            None,
            "both femoral_mesh and tibial_mesh set, or both null for the built-in implant",
        )
        for key in ("femoral_frame", "tibial_frame"):
            _require(getattr(self, key) is None or self.femoral_mesh is not None, f"{path}.{key}", "a frame",
                     "null for the built-in implant (a frame places a mesh)")
        _require(0.0 <= self.insert_feature_angle_deg <= 180.0, f"{path}.insert_feature_angle_deg",
                 self.insert_feature_angle_deg,
                 "an angle in 0..180 degrees (0: every facet flat, 180: smooth across every edge)")

    @property
    def mesh_scale(self) -> float:
        """Factor from the STL files' units to metres."""
        return 1e-3 if self.mesh_units == "mm" else 1.0

    @property
    def insert_feature_angle(self) -> float:
        """The insert mesh's feature angle, rad."""
        return math.radians(self.insert_feature_angle_deg)


@dataclass(frozen=True)
class RegionConfig:
    """A regular grid over the insert, projected onto its articular surface."""

    x_mm: tuple[float, float]
    z_mm: tuple[float, float]
    cells: tuple[int, int] = (100, 100)

    def validate(self, path: str) -> None:
        for key in ("x_mm", "z_mm"):
            lo, hi = getattr(self, key)
            _require(lo < hi, f"{path}.{key}", [lo, hi], "[lo, hi] with lo < hi")
        for n in self.cells:
            _require(1 <= n <= 2000, f"{path}.cells", list(self.cells), "two integers in 1..2000")


@dataclass(frozen=True)
class PoseLimitsConfig:
    """Poses outside these limits are refused rather than evaluated."""

    x_mm: tuple[float, float] = (-50.0, 50.0)
    y_mm: tuple[float, float] = (-50.0, 100.0)
    flexion_deg: tuple[float, float] = (-30.0, 150.0)
    z_mm: tuple[float, float] = (-10.0, 10.0)
    adduction_deg: tuple[float, float] = (-10.0, 10.0)
    rotation_deg: tuple[float, float] = (-30.0, 30.0)

    def validate(self, path: str) -> None:
        for key in ("x_mm", "y_mm", "flexion_deg", "z_mm", "adduction_deg", "rotation_deg"):
            lo, hi = getattr(self, key)
            _require(lo < hi, f"{path}.{key}", [lo, hi], "[lo, hi] with lo < hi")
        for key in ("z_mm", "adduction_deg", "rotation_deg"):
            lo, hi = getattr(self, key)
            _require(lo <= 0 <= hi, f"{path}.{key}", [lo, hi], "[lo, hi] containing 0 (the planar pose)")
        for key in ("adduction_deg", "rotation_deg"):
            lo, hi = getattr(self, key)
            _require(-45 <= lo and hi <= 45, f"{path}.{key}", [lo, hi],
                     "limits within [-45, 45] deg (the radial-profile contact model reads the femur about "
                     "its flexion axis; beyond that the condyles' sides would face the insert)")

    def si(self) -> tuple[tuple[str, tuple[float, float], str], ...]:
        """(name, (lo, hi) in SI, unit) for the six pose coordinates (:data:`knee_contact.pose.POSE6`);
        the planar pose's three are :func:`knee_contact.pose.planar_limits` of them."""
        mm = [(a * 1e-3, b * 1e-3) for a, b in (self.x_mm, self.y_mm, self.z_mm)]
        rad = [(math.radians(a), math.radians(b)) for a, b in (self.flexion_deg, self.adduction_deg, self.rotation_deg)]
        return (("x_t", mm[0], "m"), ("y_t", mm[1], "m"), ("z_t", mm[2], "m"),
                ("flexion", rad[0], "rad"), ("adduction", rad[1], "rad"), ("rotation", rad[2], "rad"))


def _default_regions() -> dict[str, RegionConfig]:
    return {
        "medial": RegionConfig(x_mm=(-26.0, 26.0), z_mm=(-34.0, -8.0)),
        "lateral": RegionConfig(x_mm=(-26.0, 26.0), z_mm=(8.0, 34.0)),
    }


@dataclass(frozen=True)
class ContactConfig:
    law: Literal["linear", "nonlinear"] = "linear"
    elastic_modulus_pa: float = 463.0e6
    poisson_ratio: float = 0.46
    layer_thickness_mm: float = 6.0
    regions: dict[str, RegionConfig] = field(default_factory=_default_regions)
    angular_step_deg: float = 0.05
    quadrature: Literal["cell_x", "centroid"] = "cell_x"
    pose_limits: PoseLimitsConfig = field(default_factory=PoseLimitsConfig)
    # Edge contact (docs/design.md, section 4): a region whose outermost edge_ring_cells of
    # cells carry more than edge_share of its normal force has its patch cut by its boundary.
    edge_share: float = 0.01
    edge_ring_cells: int = 1
    # A worn insert (docs/design.md, section 6b): the wear depth of each grid element, as
    # `knee-contact wear --to-mc` writes it (one .npz: the depths and JSON metadata); null: unworn.
    wear_state_file: str | None = None

    def validate(self, path: str) -> None:
        _require(self.elastic_modulus_pa > 0, f"{path}.elastic_modulus_pa",
                 self.elastic_modulus_pa, "a positive modulus in Pa")
        _require(0 <= self.poisson_ratio < 0.5, f"{path}.poisson_ratio",
                 self.poisson_ratio, "a value in [0, 0.5)")
        _require(self.layer_thickness_mm > 0, f"{path}.layer_thickness_mm",
                 self.layer_thickness_mm, "a positive thickness in mm")
        _require(len(self.regions) >= 1, f"{path}.regions", {}, "at least one region")
        _require(0.001 <= self.angular_step_deg <= 1.0, f"{path}.angular_step_deg",
                 self.angular_step_deg, "a step in 0.001..1 degrees")
        _require(0.0 <= self.edge_share <= 1.0, f"{path}.edge_share", self.edge_share,
                 "a share of the region's force in [0, 1] (1: never flagged)")
        _require(self.edge_ring_cells >= 1, f"{path}.edge_ring_cells", self.edge_ring_cells,
                 "a ring of at least 1 cell")
        for name, reg in self.regions.items():
            _require(2 * self.edge_ring_cells < min(reg.cells), f"{path}.edge_ring_cells", self.edge_ring_cells,
                     f"a ring narrower than half of region '{name}' (cells {list(reg.cells)})")

    @property
    def layer_thickness(self) -> float:
        """Layer thickness h in m."""
        return self.layer_thickness_mm * 1e-3

    @property
    def aggregate_modulus(self) -> float:
        """K = (1 - nu) E / ((1 + nu)(1 - 2 nu)) in Pa (Bei & Fregly 2004)."""
        nu, e = self.poisson_ratio, self.elastic_modulus_pa
        return (1.0 - nu) * e / ((1.0 + nu) * (1.0 - 2.0 * nu))


# The planar laws' fields (knee_contact/surrogate/law.py, which takes them from here: the
# configuration is checked without the surrogate package).
PLANAR_LAW_FIELDS: dict[str, tuple[str, ...]] = {"hertz": ("log_f", "n", "y_max", "ratio", "arm"),
                                                 "log_quadratic": ("y_max", "y_lo", "y_mid", "y_hi", "ratio", "arm")}
ALL_PLANAR_FIELDS = tuple(dict.fromkeys(f for v in PLANAR_LAW_FIELDS.values() for f in v))


@dataclass(frozen=True)
class KrigingConfig:
    """Universal Kriging of each surrogate field (inputs scaled to [-1, 1])."""

    trend_degree: int = 4
    theta0: float = 1.0
    theta_bounds: tuple[float, float] = (1e-3, 1e3)
    nugget: float = 1e-10
    starts: int = 4
    shared_length_scales: tuple[tuple[str, ...], ...] = (("log_f", "n", "y_max", "ratio", "arm"),)

    def validate(self, path: str = "surrogate.kriging", fields: tuple[str, ...] = ALL_PLANAR_FIELDS) -> None:
        seen: set[str] = set()
        for group in self.shared_length_scales:
            for name in group:
                _require(name in fields and name not in seen, f"{path}.shared_length_scales", name,
                         f"field names from {', '.join(fields)}, each in one group at most")
                seen.add(name)
        _require(0 <= self.trend_degree <= 6, f"{path}.trend_degree", self.trend_degree, "an integer in 0..6")
        lo, hi = self.theta_bounds
        _require(0 < lo < hi, f"{path}.theta_bounds", [lo, hi], "[lo, hi] with 0 < lo < hi")
        _require(lo <= self.theta0 <= hi, f"{path}.theta0", self.theta0, "a value inside theta_bounds")
        _require(0 <= self.nugget < 1, f"{path}.nugget", self.nugget, "a value in [0, 1)")
        _require(1 <= self.starts <= 50, f"{path}.starts", self.starts, "an integer in 1..50")


@dataclass(frozen=True)
class PolyFourierConfig:
    """Poly-Fourier model of each surrogate field (inputs scaled to [-1, 1])."""

    poly_degree: int = 3
    harmonics: int = 1
    period: float = 2.0
    fit_frequency: bool = True
    ridge: float = 1e-12
    # Two polynomial pieces joined by a smooth step across a transition line, chosen per
    # field by leave-one-out against the single global form ("auto"), or never ("none").
    transition: Literal["auto", "none"] = "auto"
    piece_degree: int = 5
    # A piece's degree is the highest (up to piece_degree) with at least this many of the design's
    # points per term on its side of the line (fewer leave it free in corners it has no points in).
    piece_points_per_term: float = 2.0

    def validate(self, path: str = "surrogate.polyfourier") -> None:
        _require(0 <= self.poly_degree <= 8, f"{path}.poly_degree", self.poly_degree, "an integer in 0..8")
        _require(1 <= self.piece_degree <= 8, f"{path}.piece_degree", self.piece_degree, "an integer in 1..8")
        _require(0 <= self.harmonics <= 8, f"{path}.harmonics", self.harmonics, "an integer in 0..8")
        _require(self.period > 0, f"{path}.period", self.period, "a positive period")
        _require(0 <= self.ridge < 1, f"{path}.ridge", self.ridge, "a value in [0, 1)")
        _require(1.0 <= self.piece_points_per_term <= 10.0, f"{path}.piece_points_per_term",
                 self.piece_points_per_term, "a number of points per term in [1, 10]")


@dataclass(frozen=True)
class AdaptiveConfig:
    """Adaptive design (``surrogate.design: adaptive``): a small Latin hypercube, then batches
    of points where the Kriging predictive variance of the fields is largest, until the
    hold-out F_y error meets ``tolerance_fy_rel`` or ``max_analyses`` are spent."""

    initial_points: int = 16
    batch_points: int = 5
    tolerance_fy_rel: float = 0.0075
    max_analyses: int = 700  # both condyles: 6 analyses a point with 3 loads
    candidates: int = 2048
    # Batches on the workers at once: 2 fits the older while the newer computes (a batch is then
    # chosen from a fit one batch old); 1 waits for each batch before choosing the next.
    in_flight: int = 2
    # Loads per design point of the adaptive design (null: surrogate.loads_n). Fewer loads buy
    # more poses for the same analyses; the Hertz fit needs three.
    loads_n: tuple[float, ...] | None = None
    # Also fit plain Latin hypercubes of the same sizes for learning_curve.png (their analyses
    # are counted apart, as comparison_analyses).
    compare_lhs: bool = True

    def validate(self, path: str = "surrogate.adaptive") -> None:
        _require(10 <= self.initial_points <= 5000, f"{path}.initial_points", self.initial_points,
                 "an integer in 10..5000")
        _require(1 <= self.batch_points <= 1000, f"{path}.batch_points", self.batch_points, "an integer in 1..1000")
        _require(0 < self.tolerance_fy_rel < 1, f"{path}.tolerance_fy_rel", self.tolerance_fy_rel,
                 "a relative error in (0, 1)")
        _require(1 <= self.max_analyses <= 1_000_000, f"{path}.max_analyses", self.max_analyses,
                 "an integer in 1..1000000")
        _require(self.in_flight in (1, 2, 3, 4), f"{path}.in_flight", self.in_flight, "an integer in 1..4")
        _require(100 <= self.candidates <= 100_000, f"{path}.candidates", self.candidates,
                 "an integer in 100..100000")
        if self.loads_n is not None:
            _require(len(self.loads_n) >= 3 and all(v > 0 for v in self.loads_n)
                     and list(self.loads_n) == sorted(set(self.loads_n)),
                     f"{path}.loads_n", list(self.loads_n), "null or at least 3 increasing loads > 0 N")


@dataclass(frozen=True)
class SurrogateConfig:
    """Design of experiments and fits of the Hertzian-form surrogate (docs/design.md, section 5)."""

    x_range_mm: tuple[float, float] = (-6.0, 3.0)
    flexion_range_deg: tuple[float, float] = (-2.0, 62.0)
    loads_n: tuple[float, ...] = (10.0, 510.0, 1010.0, 1510.0, 2010.0, 2510.0, 3010.0)
    # Each region's F_y over its penetration: the paper's power law (hertz), or log F quadratic
    # in log penetration through the approaches at three reference loads law_loads_n
    # (log_quadratic; knee_contact/surrogate/law.py).
    law: Literal["hertz", "log_quadratic"] = "hertz"
    law_loads_n: tuple[float, float, float] = (300.0, 1500.0, 3000.0)
    points: int = 150
    seed: int = 2005
    workers: int = 0
    # Address of a running Dask scheduler (tcp://HOST:PORT); null: a local cluster of `workers`.
    scheduler: str | None = None
    design: Literal["lhs", "adaptive"] = "lhs"
    adaptive: AdaptiveConfig = field(default_factory=AdaptiveConfig)
    holdout_poses: int = 200
    holdout_seed: int = 7
    kriging: KrigingConfig = field(default_factory=KrigingConfig)
    polyfourier: PolyFourierConfig = field(default_factory=PolyFourierConfig)

    def validate(self, path: str) -> None:
        for key in ("x_range_mm", "flexion_range_deg"):
            lo, hi = getattr(self, key)
            _require(lo < hi, f"{path}.{key}", [lo, hi], "[lo, hi] with lo < hi")
        _require(len(self.loads_n) >= 3 and all(v > 0 for v in self.loads_n)
                 and list(self.loads_n) == sorted(set(self.loads_n)),
                 f"{path}.loads_n", list(self.loads_n), "at least 3 increasing loads > 0 N")
        if self.law == "log_quadratic":
            # Four parameters per point (onset and three approaches): more loads than that, so that a
            # fit has a residual to judge it by, around the reference loads.
            key, fitted = ("adaptive.loads_n", self.adaptive.loads_n) if (
                self.design == "adaptive" and self.adaptive.loads_n) else ("loads_n", self.loads_n)
            _require(len(fitted) >= 5, f"{path}.{key}", list(fitted),
                     "at least 5 loads with law log_quadratic (its fit has four parameters)")
            lo, mid, hi = self.law_loads_n
            _require(0 < lo < mid < hi and fitted[0] <= lo and hi <= fitted[-1], f"{path}.law_loads_n",
                     list(self.law_loads_n), f"3 increasing loads within {key}'s [{fitted[0]:g}, {fitted[-1]:g}] N")
        fields = PLANAR_LAW_FIELDS[self.law]
        for group in self.kriging.shared_length_scales:
            for name in group:
                _require(name in fields, f"{path}.kriging.shared_length_scales", name,
                         f"field names of law {self.law}: {', '.join(fields)}")
        _require(10 <= self.points <= 5000, f"{path}.points", self.points, "an integer in 10..5000")
        _require(self.design != "lhs" or self.points >= PLANAR_MIN_POINTS, f"{path}.points", self.points,
                 f"at least {PLANAR_MIN_POINTS} with design lhs (each condyle's fields are fitted on that many points)")
        _require(0 <= self.workers <= 256, f"{path}.workers", self.workers, "0 (all cores) or a count")
        _require(0 <= self.holdout_poses <= 100000, f"{path}.holdout_poses", self.holdout_poses,
                 "an integer in 0..100000")
        _require(self.scheduler is None or re.fullmatch(r"(tcp|tls|inproc|ws|wss)://\S+", self.scheduler) is not None,
                 f"{path}.scheduler", self.scheduler, "null or an address such as tcp://HOST:PORT")
        terms = (self.kriging.trend_degree + 1) * (self.kriging.trend_degree + 2) // 2
        _require(self.adaptive.initial_points > terms, f"{path}.adaptive.initial_points", self.adaptive.initial_points,
                 f"more points than the Kriging trend's {terms} terms")
        _require(self.design == "lhs" or self.holdout_poses > 0, f"{path}.holdout_poses", self.holdout_poses,
                 "at least 1 with design adaptive (its stopping rule is the hold-out error)")


@dataclass(frozen=True)
class Kriging6Config:
    """Universal Kriging of the six-DOF fields. A condyle's fields share one set of length
    scales, fitted by their joint likelihood (the planar ``shared_length_scales`` with one group)."""

    trend_degree: int = 4
    theta0: float = 1.0
    theta_bounds: tuple[float, float] = (1e-3, 1e3)
    nugget: float = 1e-10
    starts: int = 4

    def options(self) -> KrigingConfig:
        return KrigingConfig(trend_degree=self.trend_degree, theta0=self.theta0, theta_bounds=self.theta_bounds,
                             nugget=self.nugget, starts=self.starts, shared_length_scales=())

    def validate(self, path: str = "surrogate6.kriging") -> None:
        self.options().validate(path)


@dataclass(frozen=True)
class Adaptive6Config:
    """Adaptive design of the six-DOF surrogate (``surrogate6.design: adaptive``), per condyle:
    a Latin hypercube, then batches where the Kriging variance of log_f weighted by the
    leave-one-out F_y error is largest, until the condyle's hold-out F_y error meets
    ``tolerance_fy_rel`` or the design has spent ``max_analyses`` (both condyles together)."""

    initial_points: int = 160
    batch_points: int = 40
    tolerance_fy_rel: float = 0.015
    max_analyses: int = 5000
    candidates: int = 4096
    loads_n: tuple[float, ...] = (10.0, 1010.0, 2020.0)
    # Full likelihood maximisation of the length scales when a condyle's points have grown by
    # this factor since the last one (and at the end); in between, the last length scales.
    refit_growth: float = 1.5
    # Off by default here, unlike the planar design's: the comparison computes 2.5 times the
    # design's analyses (11,280 against 4560 on the default implant, docs/design.md section 5b).
    compare_lhs: bool = False

    def validate(self, path: str = "surrogate6.adaptive") -> None:
        _require(10 <= self.initial_points <= 20000, f"{path}.initial_points", self.initial_points,
                 "an integer in 10..20000")
        _require(1 <= self.batch_points <= 5000, f"{path}.batch_points", self.batch_points, "an integer in 1..5000")
        _require(0 < self.tolerance_fy_rel < 1, f"{path}.tolerance_fy_rel", self.tolerance_fy_rel,
                 "a relative error in (0, 1)")
        _require(1 <= self.max_analyses <= 1_000_000, f"{path}.max_analyses", self.max_analyses,
                 "an integer in 1..1000000")
        _require(100 <= self.candidates <= 100_000, f"{path}.candidates", self.candidates,
                 "an integer in 100..100000")
        _require(len(self.loads_n) >= 3 and all(v > 0 for v in self.loads_n)
                 and list(self.loads_n) == sorted(set(self.loads_n)),
                 f"{path}.loads_n", list(self.loads_n), "at least 3 increasing loads > 0 N")
        _require(self.refit_growth > 1.0, f"{path}.refit_growth", self.refit_growth, "a factor > 1")


@dataclass(frozen=True)
class Surrogate6Config:
    """Design and fits of the six-DOF surrogate (build-surrogate --dof 6; docs/design.md, section 5b).

    The design box is over the pose (x_t, z_t, flexion, adduction, rotation); the design
    points lie at adduction 0, since adduction enters the per-condyle fields only through
    each condyle's reference point (its approach and position), and the hold-out samples
    the whole box, adduction included, to check that.
    """

    x_range_mm: tuple[float, float] = (-6.0, 3.0)
    z_range_mm: tuple[float, float] = (-1.5, 1.5)
    flexion_range_deg: tuple[float, float] = (-2.0, 62.0)
    adduction_range_deg: tuple[float, float] = (-1.0, 1.0)
    rotation_range_deg: tuple[float, float] = (-7.0, 3.0)
    loads_n: tuple[float, ...] = (10.0, 680.0, 1350.0, 2020.0)
    points: int = 400
    seed: int = 2006
    design: Literal["lhs", "adaptive"] = "adaptive"
    adaptive: Adaptive6Config = field(default_factory=Adaptive6Config)
    holdout_poses: int = 500
    holdout_seed: int = 8
    kriging: Kriging6Config = field(default_factory=lambda: Kriging6Config())
    # Two quartic pieces in the five inputs joined across a line in (C_x, flexion), the line by
    # leave-one-out per field (the planar blended form in 5-D; docs/design.md, section 5b).
    polyfourier: PolyFourierConfig = field(default_factory=lambda: PolyFourierConfig(
        poly_degree=2, piece_degree=4, piece_points_per_term=1.5))

    def validate(self, path: str) -> None:
        for key in ("x_range_mm", "z_range_mm", "flexion_range_deg", "adduction_range_deg", "rotation_range_deg"):
            lo, hi = getattr(self, key)
            _require(lo < hi, f"{path}.{key}", [lo, hi], "[lo, hi] with lo < hi")
        for key in ("adduction_range_deg", "rotation_range_deg"):
            lo, hi = getattr(self, key)
            _require(-45.0 <= lo and hi <= 45.0, f"{path}.{key}", [lo, hi], "a range within [-45, 45] deg")
        _require(len(self.loads_n) >= 3 and all(v > 0 for v in self.loads_n)
                 and list(self.loads_n) == sorted(set(self.loads_n)),
                 f"{path}.loads_n", list(self.loads_n), "at least 3 increasing loads > 0 N (per condyle)")
        terms = math.comb(self.kriging.trend_degree + 5, 5)
        _require(terms < self.points <= 20000, f"{path}.points", self.points,
                 f"an integer in {terms + 1}..20000 (more than the 5-D Kriging trend's {terms} terms)")
        _require(0 <= self.holdout_poses <= 100000, f"{path}.holdout_poses", self.holdout_poses,
                 "an integer in 0..100000")
        _require(self.design == "lhs" or self.holdout_poses > 0, f"{path}.holdout_poses", self.holdout_poses,
                 "at least 1 with design adaptive (its stopping rule is the hold-out error)")
        _require(self.adaptive.initial_points > terms, f"{path}.adaptive.initial_points",
                 self.adaptive.initial_points, f"more points than the 5-D Kriging trend's {terms} terms")
        pf_terms = math.comb(self.polyfourier.poly_degree + 5, 5) + 8 * self.polyfourier.harmonics
        points = self.points if self.design == "lhs" else self.adaptive.initial_points
        _require(points > pf_terms, f"{path}.{'points' if self.design == 'lhs' else 'adaptive.initial_points'}", points,
                 f"more points than the 5-D poly-Fourier global form's {pf_terms} terms (polyfourier.poly_degree "
                 f"{self.polyfourier.poly_degree}, harmonics {self.polyfourier.harmonics})")


CONTROL_MODES = ("force", "displacement")  # dynamics.control


@dataclass(frozen=True)
class DynamicsConfig:
    """Planar gait dynamics of the femoral component (docs/design.md, section 6)."""

    gait_file: str | None = None
    gait_loads_file: str | None = None
    gait_columns: dict[str, str | float] = field(default_factory=dict)
    gait_close: Literal["none", "blend"] = "none"
    gait_close_fraction: float = 0.1
    cycle_s: float = 1.0
    # force: flexion prescribed, the AP force and IE torque applied (ISO 14243-1 manner);
    # displacement: flexion, AP translation and IE rotation prescribed, the AP force and IE
    # torque they need are outputs (ISO 14243-3 manner; docs/design.md, section 6).
    control: Literal["force", "displacement"] = "force"
    mass_kg: float = 5.0
    ap_stiffness_n_per_mm: float = 30.0
    ap_neutral_mm: float = 0.0
    damping_x_ns_per_m: float = 1000.0
    damping_y_ns_per_m: float = 10000.0
    # Six DOF (dof: 6): the ISO 14243-1-type knee-simulator cycle (docs/design.md, section 6).
    dof: Literal[3, 6] = 3
    axial_offset_medial_fraction: float = 0.07
    axial_tilt_deg: float = 0.0
    insert_width_mm: float | None = None
    ie_stiffness_nm_per_deg: float = 0.6
    ie_neutral_deg: float = 0.0
    damping_z_ns_per_m: float = 1000.0
    inertia_adduction_kgm2: float = 0.01
    inertia_rotation_kgm2: float = 0.01
    damping_adduction_nms_per_rad: float = 10.0
    damping_rotation_nms_per_rad: float = 1.0
    atol_rad: float = 1e-7
    atol_rad_per_s: float = 1e-4
    method: Literal["LSODA", "BDF", "Radau"] = "LSODA"
    rtol: float = 1e-6
    atol_m: float = 1e-9
    atol_m_per_s: float = 1e-6
    max_step_s: float = 0.01
    output_step_s: float = 0.001

    def validate(self, path: str) -> None:
        for key in ("cycle_s", "mass_kg", "output_step_s", "max_step_s", "rtol", "atol_m", "atol_m_per_s"):
            _require(getattr(self, key) > 0, f"{path}.{key}", getattr(self, key), "a positive value")
        for key in ("ap_stiffness_n_per_mm", "damping_x_ns_per_m", "damping_y_ns_per_m", "ie_stiffness_nm_per_deg",
                    "damping_z_ns_per_m", "damping_adduction_nms_per_rad", "damping_rotation_nms_per_rad"):
            _require(getattr(self, key) >= 0, f"{path}.{key}", getattr(self, key), "a value >= 0")
        for key in ("inertia_adduction_kgm2", "inertia_rotation_kgm2", "atol_rad", "atol_rad_per_s"):
            _require(getattr(self, key) > 0, f"{path}.{key}", getattr(self, key), "a positive value")
        _require(self.dof in (3, 6), f"{path}.dof", self.dof, "3 (planar) or 6")
        _require(-20.0 <= self.axial_tilt_deg <= 20.0, f"{path}.axial_tilt_deg", self.axial_tilt_deg,
                 "a tilt in [-20, 20] degrees")
        _require(-45.0 <= self.ie_neutral_deg <= 45.0, f"{path}.ie_neutral_deg", self.ie_neutral_deg,
                 "a rotation in [-45, 45] degrees")
        _require(self.control in CONTROL_MODES, f"{path}.control", self.control,
                 "force (ISO 14243-1 manner) or displacement (ISO 14243-3 manner)")
        _require(-0.5 < self.axial_offset_medial_fraction < 0.5, f"{path}.axial_offset_medial_fraction",
                 self.axial_offset_medial_fraction, "a fraction of the insert width in (-0.5, 0.5) (< 0: lateral)")
        _require(self.insert_width_mm is None or self.insert_width_mm > 0, f"{path}.insert_width_mm",
                 self.insert_width_mm, "null (from the insert's geometry) or a width in mm > 0")
        _require(self.output_step_s <= self.cycle_s / 10, f"{path}.output_step_s", self.output_step_s,
                 "at most a tenth of cycle_s")
        _require(self.rtol < 0.1, f"{path}.rtol", self.rtol, "a tolerance below 0.1")
        _require(0 < self.gait_close_fraction <= 0.5, f"{path}.gait_close_fraction", self.gait_close_fraction,
                 "a fraction of the cycle in (0, 0.5]")
        _require(self.gait_loads_file is None or self.gait_file is not None, f"{path}.gait_loads_file",
                 self.gait_loads_file, "null unless dynamics.gait_file is set (its columns join the gait file's)")
        if self.gait_columns:
            from .gait import column_problem

            bad = column_problem(self.gait_columns)
            if bad is not None:
                _require(False, f"{path}.gait_columns.{bad[0]}", self.gait_columns[bad[0]], bad[1])


@dataclass(frozen=True)
class WearConfig:
    """Wear of the insert (docs/design.md, section 6b): Archard's law on the EF grid, the wear
    factor constant or a function of each element's cross-shear over the cycle."""

    law: Literal["archard", "cross_shear"] = "archard"
    k_mm3_per_nm: float = 3.5e-6  # Saikko 2017: conventional UHMWPE on CoCr (docs/design.md, 6b)
    # law cross_shear: the wear factor against the cross-shear ratio, [[cs, k_mm3_per_nm], ...],
    # cs ascending in [0, 0.5], read by linear interpolation (a pin-on-plate table of the user's material).
    cross_shear_k: tuple[tuple[float, float], ...] | None = None
    to_mc: float = 5.0
    step_mc: tuple[float, ...] = (0.25,)

    def validate(self, path: str) -> None:
        _require(self.law in ("archard", "cross_shear"), f"{path}.law", self.law, "archard or cross_shear")
        _require(self.k_mm3_per_nm > 0, f"{path}.k_mm3_per_nm", self.k_mm3_per_nm,
                 "a positive wear factor in mm^3/(N m)")
        _require(self.to_mc > 0, f"{path}.to_mc", self.to_mc, "a positive number of million cycles")
        _require(len(self.step_mc) >= 1 and all(s > 0 for s in self.step_mc), f"{path}.step_mc",
                 list(self.step_mc), "a list of positive steps in million cycles (the last repeats)")
        t = self.cross_shear_k
        if self.law == "cross_shear":
            _require(t is not None and len(t) >= 2, f"{path}.cross_shear_k", t,
                     "a table [[cs, k_mm3_per_nm], ...] of at least 2 rows for law cross_shear")
        if t is not None:
            cs = [r[0] for r in t]
            _require(all(0 <= c <= 0.5 for c in cs) and bool(np.all(np.diff(cs) > 0)),
                     f"{path}.cross_shear_k", [list(r) for r in t],
                     "rows [cs, k] with cs ascending in [0, 0.5]")
            _require(all(r[1] >= 0 for r in t), f"{path}.cross_shear_k", [list(r) for r in t],
                     "wear factors k >= 0 in mm^3/(N m)")


@dataclass(frozen=True)
class RosConfig:
    """ROS 2 layer: the contact service and the nodes' time-outs (docs/design.md, section 7)."""

    service: str = "/knee_contact/compute_loads"
    service6: str = "/knee_contact/compute_wrench"
    model_topic: str = "/knee_contact/model"
    contact_mode: Literal["model", "service"] = "model"
    max_batch: int = 5000
    service_timeout_s: float = 10.0
    service_retry_s: float = 60.0
    startup_timeout_s: float = 30.0

    def validate(self, path: str) -> None:
        _require(self.service.startswith("/") and " " not in self.service, f"{path}.service", self.service,
                 "an absolute ROS name such as /knee_contact/compute_loads")
        _require(self.service6.startswith("/") and " " not in self.service6, f"{path}.service6", self.service6,
                 "an absolute ROS name such as /knee_contact/compute_wrench")
        _require(self.service6 != self.service, f"{path}.service6", self.service6,
                 f"a name other than ros.service ({self.service}): the two services have different types")
        _require(self.model_topic.startswith("/") and " " not in self.model_topic, f"{path}.model_topic",
                 self.model_topic, "an absolute ROS name such as /knee_contact/model")
        _require(self.contact_mode in ("model", "service"), f"{path}.contact_mode", self.contact_mode,
                 "'model' (evaluate the contact node's model in process) or 'service' (one request per "
                 "evaluation)")
        _require(1 <= self.max_batch <= 1_000_000, f"{path}.max_batch", self.max_batch, "an integer in 1..1e6")
        _require(self.service_timeout_s > 0, f"{path}.service_timeout_s", self.service_timeout_s, "a positive time")
        _require(self.startup_timeout_s > 0, f"{path}.startup_timeout_s", self.startup_timeout_s, "a positive time")
        _require(self.service_retry_s >= 0, f"{path}.service_retry_s", self.service_retry_s, "a time >= 0")


# The sections that determine a surrogate model, per DOF: the implant, the contact law and the
# DOF's own design section (build-surrogate --dof 6 has surrogate6, not the planar one); and the
# keys of them that do not: the number of worker processes, the hold-out validation (a report,
# not the model) and the pose limits (which poses a consumer accepts, checked by every consumer
# against its own configuration).
MODEL_SECTIONS: dict[int, tuple[str, ...]] = {3: ("geometry", "contact", "surrogate"),
                                              6: ("geometry", "contact", "surrogate6")}
NOT_DETERMINING: dict[str, tuple[str, ...]] = {"contact": ("pose_limits",),
                                                "surrogate": ("workers", "scheduler", "holdout_poses",
                                                              "holdout_seed"),
                                                "surrogate6": ("holdout_poses", "holdout_seed")}
# Keys added after models were built, left out of a model's binding while at their defaults
# (a dotted key names a key of a subsection),
# so that models built before them keep their hash and still load (they carry no edge-contact
# record: their in_domain is as it was); any other value is part of the binding.
ADDED_KEYS: dict[str, tuple[str, ...]] = {"contact": ("edge_share", "edge_ring_cells", "wear_state_file"),
                                          "surrogate": ("polyfourier.piece_points_per_term", "law", "law_loads_n"),
                                          "surrogate6": ("polyfourier",)}


@dataclass(frozen=True)
class Config:
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    surrogate6: Surrogate6Config = field(default_factory=Surrogate6Config)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    wear: WearConfig = field(default_factory=WearConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    source: str = field(default="", compare=False)

    def with_dof(self, dof: int) -> Config:
        """This configuration with the dynamics in ``dof`` (3: the planar cycle, 6: six DOF)."""
        return dataclasses.replace(self, dynamics=dataclasses.replace(self.dynamics, dof=dof))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict, as it would appear in YAML (without ``source``)."""
        d = _to_plain(self)
        d.pop("source", None)
        return d

    def hash(self, sections: tuple[str, ...] | None = None) -> str:
        """SHA-256 of the canonical JSON of the given sections (all by default)."""
        d = self.to_dict()
        if sections is not None:
            d = {k: d[k] for k in sections}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def determining(self, sections: tuple[str, ...] = MODEL_SECTIONS[3]) -> dict[str, Any]:
        """What determines a model built from ``sections``, as plain data.

        A mesh file stands for its bytes (SHA-256 and size), not its path: a moved copy is the
        same implant and an edited file another one; the parametric implant's keys go unused
        then and are left out. Keys that change how a model is built or checked but not what
        it computes (:data:`NOT_DETERMINING`) are left out too.
        """
        d = self.to_dict()
        out: dict[str, Any] = {}
        for sec in sections:
            if sec not in d:
                raise ConfigError(f"unknown config section '{sec}' (expected one of: {', '.join(d)})")
            skip = NOT_DETERMINING.get(sec, ())
            if sec == "surrogate" and self.surrogate.design == "adaptive":
                skip = ("workers", "scheduler")  # the hold-out decides where an adaptive design stops
            if sec == "surrogate6" and self.surrogate6.design == "adaptive":
                skip = ()
            part = {k: v for k, v in d[sec].items() if k not in skip}
            defaults = Config(**{sec: type(getattr(self, sec))()}).to_dict()[sec]  # as plain data
            for key in ADDED_KEYS.get(sec, ()):
                *outer, last = key.split(".")  # a dotted key: one of a subsection's keys
                sub, ref = part, defaults
                for k in outer:
                    sub, ref = sub.get(k, {}), ref[k]
                if last in sub and sub[last] == ref[last]:
                    sub.pop(last)
            if sec == "surrogate6" and self.surrogate6.design == "lhs":
                part.pop("adaptive", None)  # unused by a Latin hypercube
            elif sec == "surrogate6":
                part["adaptive"] = {k: v for k, v in part["adaptive"].items() if k != "compare_lhs"}  # a report
            if sec == "surrogate" and self.surrogate.design == "lhs":
                # The adaptive keys do not touch a Latin hypercube model: left out, so that an
                # LHS model keeps the hash it had before the adaptive design existed.
                part.pop("design", None)
                part.pop("adaptive", None)
            if sec == "geometry":
                # Frames left null are left out, so a model keeps the hash it had before frames existed.
                for key in ("femoral_frame", "tibial_frame"):
                    if part.get(key) is None:
                        part.pop(key, None)
            if sec == "contact" and part.get("wear_state_file") is not None:
                # A worn insert stands for its wear depths' bytes: a model of the unworn insert
                # (or of another wear state) is refused on it.
                part["wear_state_file"] = _file_digest(self.resolve_path(part["wear_state_file"]), "wear state")
            if sec == "geometry" and self.geometry.femoral_mesh is None:
                part.pop("insert_feature_angle_deg", None)  # acts on mesh inserts only
            if sec == "geometry" and self.geometry.femoral_mesh is not None:
                part.pop("implant", None)
                for key, role in (("femoral_mesh", "femoral mesh"), ("tibial_mesh", "tibial mesh")):
                    part[key] = _file_digest(self.resolve_path(part[key]), role)
            out[sec] = part
        return out

    def model_binding(self, sections: tuple[str, ...] = MODEL_SECTIONS[3]) -> dict[str, Any]:
        """The record a model keeps of the configuration it was built for: ``hash`` over
        ``sections`` (one hash per section), and ``determined_by`` (:meth:`determining`)."""
        det = self.determining(sections)
        per = {sec: _digest(v) for sec, v in det.items()}
        return {"hash": _digest(per), "sections": per, "determined_by": det}

    def model_hash(self, sections: tuple[str, ...] = MODEL_SECTIONS[3]) -> str:
        """SHA-256 of what determines a model built from ``sections`` (mesh files by content)."""
        return self.model_binding(sections)["hash"]

    def analyses_hash(self) -> str:
        """SHA-256 of what a static EF analysis depends on besides its task (pose, loads,
        region): the implant and the contact law (:data:`VALIDITY_SECTIONS`). A build's journal
        is bound to it, so a build with other design or fit options takes the analyses it shares."""
        return self.model_hash(VALIDITY_SECTIONS)

    def resolve_path(self, p: str) -> Path:
        """A path from the config, relative to the user file that gave it."""
        return resolve_relative(p, self.source)


def resolve_relative(p: str, source: str) -> Path:
    """A path given in the file ``source`` ('' if none): ``~`` expanded, relative paths taken from
    that file's directory (a configuration's, a study spec's)."""
    path = Path(os.path.expanduser(p))
    if not path.is_absolute() and source:
        path = Path(source).parent / path
    return path


# ----------------------------------------------------------------------------- model binding
def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _file_digest(path: Path, role: str) -> dict[str, Any]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise GeometryError(f"{role} '{path}' does not exist") from None
    except OSError as e:
        raise GeometryError(f"{role} '{path}' cannot be read: {e.strerror or e}") from None
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


REBUILD_HINT = "rebuild it with build-surrogate, or use the configuration it was built for"
# What makes a model valid for the configuration in use: the implant and the contact law. How
# its design was chosen (the surrogate/surrogate6 section: LHS or adaptive, seeds, batch sizes,
# ranges) is recorded in the model and shown, not checked: the model carries its own domain,
# and in_domain is judged against it. (build-surrogate's reuse of a model compares the whole
# binding: another design there is another build.)
VALIDITY_SECTIONS = ("geometry", "contact")


def recorded_analyses_hash(recorded: Any) -> str | None:
    """:meth:`Config.analyses_hash` of the configuration a model's recorded binding was made
    from (its per-section digests), or None if the record lacks them."""
    try:
        return _digest({sec: recorded["sections"][sec] for sec in VALIDITY_SECTIONS})
    except (TypeError, KeyError):
        return None


def check_model_binding(recorded: Any, cfg: Config, what: str, hint: str = REBUILD_HINT) -> None:
    """Refuse a model built for another implant or contact law than ``cfg``'s.

    ``recorded`` is the model's :meth:`Config.model_binding` record (a surrogate's over
    :data:`MODEL_SECTIONS` of its DOF, an EF model's over geometry and
    contact); of it the sections of :data:`VALIDITY_SECTIONS` are compared, each by its own
    digest, so a model answers with the configuration given to any design (the command line
    that built it included). ``what`` names the model in the message (e.g. ``"surrogate model
    'out/model'"``) and ``hint`` ends it. Raises :class:`~knee_contact.errors.ModelMismatchError`
    with one line naming both hashes and the first section (and key) that differs.
    """
    if not (isinstance(recorded, dict) and isinstance(recorded.get("hash"), str)
            and isinstance(recorded.get("sections"), dict)):
        raise ModelMismatchError(f"{what} records no configuration hash: {hint}")
    sections = tuple(recorded["sections"])
    checked = tuple(sec for sec in sections if sec in VALIDITY_SECTIONS)
    if len(checked) != len(VALIDITY_SECTIONS):
        missing = [sec for sec in VALIDITY_SECTIONS if sec not in checked]
        raise ModelMismatchError(f"{what} records no {' or '.join(missing)} binding: {hint}")
    mine = cfg.model_binding(sections)
    differ = [sec for sec in checked if recorded["sections"].get(sec) != mine["sections"][sec]]
    if not differ:
        return
    theirs = (recorded.get("determined_by") or {}).get(differ[0])
    key = _first_difference(theirs, mine["determined_by"][differ[0]], differ[0]) if theirs is not None else ""
    raise ModelMismatchError(
        f"{what} was built for another configuration: model hash {recorded['hash'][:12]}, this configuration's "
        f"{mine['hash'][:12]}; {', '.join(differ)} differ{'s' if len(differ) == 1 else ''}"
        f"{f' (first at {key})' if key else ''}; {hint}")


def _first_difference(a: Any, b: Any, path: str) -> str:
    """Dotted path of the first key where two plain trees differ ('' if unknown)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{path}.{k}")
        return ""
    return path


# ----------------------------------------------------------------------------- loading
class _Loader(yaml.SafeLoader):
    """SafeLoader that reads YAML 1.2 floats such as ``463.0e6`` (YAML 1.1 needs ``e+6``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d[\d_]*\.?[\d_]*|\.\d[\d_]*)(?:[eE][-+]?\d+)?$|^[-+]?\.(?:inf|Inf|INF)$"
               r"|^\.(?:nan|NaN|NAN)$"),
    list("-+0123456789."),
)


def default_config_path() -> Path:
    """config/default.yaml from a source checkout, an install prefix or the ament index."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "config" / "default.yaml"]
    prefixes = [sys.prefix, *os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)]
    candidates += [Path(p) / "share" / PACKAGE / "config" / "default.yaml" for p in prefixes if p]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"config/default.yaml not found (looked in {', '.join(map(str, candidates))})")


def load_config(path: str | os.PathLike[str] | None = None,
                overrides: dict[str, Any] | None = None) -> Config:
    """Load the defaults, merge the YAML file ``path`` and then ``overrides`` over them."""
    data = _read_yaml(default_config_path())
    source = ""
    if path is not None:
        user = _read_yaml(Path(path))
        _merge(data, user, "")
        source = str(Path(path).resolve())
    if overrides:
        _merge(data, copy.deepcopy(overrides), "")
    cfg = _build(Config, data, "")
    return dataclasses.replace(cfg, source=source)


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror or e}") from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"config file {path} is not valid YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of sections, got {type(data).__name__}")
    return data


def _merge(base: dict[str, Any], over: dict[str, Any], path: str) -> None:
    for k, v in over.items():
        key = f"{path}.{k}" if path else str(k)
        if k == "regions" and path == "contact":
            # A user's regions replace the default ones as a whole: merging would
            # keep a default 'lateral' region beside a user's single 'all' region.
            base[k] = v
        elif isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v, key)
        else:
            base[k] = v


def _require(ok: bool, key: str, value: Any, expected: str) -> None:
    if not ok:
        raise ConfigError(f"config key '{key.lstrip('.')}' = {value!r}: expected {expected}")


def build_typed(cls: type, data: Any, path: str) -> Any:
    """A frozen dataclass ``cls`` from plain data (YAML), converted and validated as the
    configuration's sections are: an unknown key, a wrong type or a value its ``validate``
    refuses raises one line naming the key under ``path`` (a study spec uses it too)."""
    return _build(cls, data, path)


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{path or '<root>'}' must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    unknown = sorted(set(map(str, data)) - names)
    if unknown:
        where = f"{path}.{unknown[0]}".lstrip(".")
        raise ConfigError(f"unknown config key '{where}' (expected one of: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"config key '{path}.{f.name}' is missing".replace("'.", "'"))
            continue
        kwargs[f.name] = _convert(hints[f.name], data[f.name], f"{path}.{f.name}".lstrip("."))
    obj = cls(**kwargs)
    if hasattr(obj, "validate"):
        obj.validate(path)
    return obj


def _convert(tp: Any, v: Any, path: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, path)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], v, path)
        for a in inner:  # str | float: the first that fits
            try:
                return _convert(a, v, path)
            except ConfigError:
                pass
        raise ConfigError(f"config key '{path}' = {v!r}: expected {' or '.join(_TYPE_NAMES[a] for a in inner)}")
    if origin is Literal:
        if v not in get_args(tp):
            choices = " | ".join(map(str, get_args(tp)))
            raise ConfigError(f"config key '{path}' = {v!r}: expected one of {choices}")
        return v
    if origin is tuple and len(get_args(tp)) == 2 and get_args(tp)[1] is Ellipsis:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"config key '{path}' = {v!r}: expected a list of numbers")
        return tuple(_convert(get_args(tp)[0], x, path) for x in v)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(v, (list, tuple)) or len(v) != len(args):
            raise ConfigError(f"config key '{path}' = {v!r}: expected a list of {len(args)} numbers")
        return tuple(_convert(a, x, path) for a, x in zip(args, v, strict=True))
    if origin is dict:
        _, vt = get_args(tp)
        if not isinstance(v, dict):
            raise ConfigError(f"config key '{path}' = {v!r}: expected a mapping")
        return {str(k): _convert(vt, x, f"{path}.{k}") for k, x in v.items()}
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"config key '{path}' = {v!r}: expected a finite number")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"config key '{path}' = {v!r}: expected an integer")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"config key '{path}' = {v!r}: expected true or false")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"config key '{path}' = {v!r}: expected a string")
        return v
    raise TypeError(f"unsupported config type {tp} at {path}")  # a bug, not user input


_TYPE_NAMES = {str: "a string", float: "a number", int: "an integer", bool: "true or false"}


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj
