"""Placing a manufacturer's mesh pair in the project's frames (``knee-contact import-implant``).

Real femoral components and inserts come in their makers' frames and units. This module
finds what it can from the geometry alone (docs/design.md, section 3, "Importing an implant"):

* the **insert frame**: superior is the normal of the insert's base (its largest plane) or,
  for an articular surface alone, its thinnest principal direction, signed so that the dished
  side faces superior; medio-lateral is the long axis of its outline seen from above; the
  origin lies midway between the two dish bottoms;
* the **flexion axis** of the femoral component: in a sagittal slice through each condyle the
  posterior arc is found as the circle (robust fit, radius 8-80 mm) that carries the most of
  the slice's contour; the axis joins the two circles' centres, and the femoral origin is
  their midpoint;
* **regions** that cover each dish to the insert's rim: around each dish bottom, the bounding
  box of the articular surface connected to it that is less steep than :data:`MAX_SLOPE_DEG`
  and at most :data:`MAX_RISE` above the bottom, on its own side of the intercondylar ridge (the
  box's cells off the insert have no EF element: a contact patch is never cut by the region
  before the surface itself ends).

Anterior is the one direction that the surfaces do not fix by themselves: a pair that shares
one frame (the femur's medio-lateral axis within :data:`SHARED_FRAME_DEG` of the insert's)
takes the femur's (the side of the flexion axis away from the posterior arcs); otherwise each
mesh is signed on its own and the notes say so. What could not be decided is said in
``notes``, and a figure shows the outline, the regions and the fitted arcs for the user to check.

Geometric fitting of circles and planes on a mesh's sections is written here:
trimesh gives the sections, ray casts and facets, but no robust arc fitting.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy import ndimage, optimize, spatial

from .config import PLANAR_LAW_FIELDS, MeshFrameConfig
from .errors import GeometryError

MM = 1e-3
DEG = math.pi / 180
# A pair whose femoral and insert medio-lateral axes agree within this is taken as one frame.
SHARED_FRAME_DEG = 10.0
# A direction within this of a mesh coordinate axis is taken as that axis (CAD frames are
# axis-aligned; the surfaces' own estimate is a few tenths of a degree off on coarse facets).
SNAP_DEG = 3.0
# An articular surface alone fixes its superior axis only roughly (a raised anterior rim tilts its
# best plane by several degrees): a CAD axis this close is taken instead.
SNAP_SURFACE_DEG = 10.0
# Regions cover the articular surface where it is at most this steep: rims, where contact rides
# up, are in; walls are out.
MAX_SLOPE_DEG = 60.0
# ... and at most this (m) above their dish's floor: a condyle rides a few mm up its dish at most,
# so the rims are in while the intercondylar eminence's crest is out.
MAX_RISE = 5 * MM
# Dish bottoms are looked for this far (m) inside the insert's outline, as the centroid of the
# floor within this band (m) of the lowest point.
DISH_INSET = 5 * MM
FLOOR_BAND = 0.05 * MM
# Grid step (m) of the insert's height map, used for its outline, dish bottoms and regions.
MAP_STEP = 0.25 * MM
# Sagittal slices go through the condyles where their distal surface lies within this (m) of the
# lowest point.
DISTAL_BAND = 2 * MM
# Circles fitted to the sagittal sections: radii (m), inlier band (m), the least arc span.
ARC_RADIUS = (8 * MM, 80 * MM)
ARC_TOL = 0.08 * MM
ARC_MIN_SPAN_DEG = 45.0


@dataclass(frozen=True)
class ArcFit:
    """The posterior arc of one condyle's sagittal section, in the placed femoral frame (m)."""

    z: float                    # the slice's medio-lateral position
    centre: tuple[float, float]  # (x, y) of the arc's centre
    radius: float
    span_deg: float             # angle the inliers cover about the centre
    rms: float                  # inliers' RMS distance from the circle
    points: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))  # the section (k, 2)
    inliers: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, bool))


@dataclass
class Placement:
    """What :func:`place_implant` found: the two frames, regions and what it could not decide."""

    femoral_frame: MeshFrameConfig
    tibial_frame: MeshFrameConfig
    regions: dict[str, dict[str, Any]]       # name -> {x_mm, z_mm, cells}, in the insert frame
    dish_bottoms: dict[str, tuple[float, float, float]]  # name -> (x, y, z) m, insert frame
    arcs: list[ArcFit]
    shared_frame: bool
    notes: list[str]
    height_map: dict[str, np.ndarray] = field(repr=False, default_factory=dict)  # xs, zs, y, ok (insert frame)

    def summary(self) -> dict[str, Any]:
        """Plain JSON-able record of the placement (SI, degrees where the key says so)."""
        def frame(f: MeshFrameConfig) -> dict[str, Any]:
            return {"anterior": list(f.anterior), "superior": list(f.superior), "origin_mm": list(f.origin_mm)}

        return {
            "femoral_frame": frame(self.femoral_frame), "tibial_frame": frame(self.tibial_frame),
            "shared_frame": self.shared_frame, "regions": self.regions,
            "dish_bottoms": {k: list(v) for k, v in self.dish_bottoms.items()},
            "arcs": [{"z": a.z, "centre": list(a.centre), "radius": a.radius, "span_deg": a.span_deg, "rms": a.rms}
                     for a in self.arcs],
            "notes": list(self.notes)}


# ------------------------------------------------------------------------------ helpers
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _snap(v: np.ndarray, what: str, notes: list[str], within_deg: float = SNAP_DEG) -> np.ndarray:
    """``v`` (unit) or the signed coordinate axis within ``within_deg`` of it."""
    k = int(np.argmax(np.abs(v)))
    axis = np.zeros(3)
    axis[k] = math.copysign(1.0, v[k])
    angle = math.degrees(math.acos(min(1.0, abs(float(v[k])))))
    if angle <= within_deg:
        if angle > 0.01:
            notes.append(f"{what}: taken as the mesh's {'+-'[int(v[k] < 0)]}{'xyz'[k]} axis, {angle:.2f} deg from "
                         f"the surfaces' own estimate")
        return axis
    return v


def _frame(anterior: np.ndarray, superior: np.ndarray, origin: np.ndarray) -> MeshFrameConfig:
    """A frame config from unit directions and an origin (m), rounded for a readable file."""
    a = _unit(anterior)
    s = _unit(superior - (superior @ a) * a)
    return MeshFrameConfig(anterior=tuple(round(float(c), 9) for c in a),
                           superior=tuple(round(float(c), 9) for c in s),
                           origin_mm=tuple(round(float(c) / MM, 6) for c in origin))


def _height_map(mesh: trimesh.Trimesh, rot: np.ndarray, step: float = MAP_STEP) -> dict[str, np.ndarray]:
    """Top view of ``mesh`` in the frame whose rows are ``rot`` (x, y up, z): vertical rays from
    above on a grid of ``step``; returns xs (a,), zs (b,), y (a, b) (NaN where missed) and the
    normal's y component ny (a, b)."""
    v = mesh.vertices @ rot.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    xs = np.arange(lo[0] + step / 2, hi[0], step)
    zs = np.arange(lo[2] + step / 2, hi[2], step)
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    top = hi[1] + 0.01
    local = np.stack([xx.ravel(), np.full(xx.size, top), zz.ravel()], axis=1)
    origins = local @ rot  # back to mesh coordinates
    dirs = np.tile(-rot[1], (len(origins), 1))
    loc, iray, itri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    y = np.full(xx.size, np.nan)
    ny = np.full(xx.size, np.nan)
    y[iray] = (loc @ rot.T)[:, 1]
    ny[iray] = np.abs(mesh.face_normals[itri] @ rot[1])
    return {"xs": xs, "zs": zs, "y": y.reshape(xx.shape), "ny": ny.reshape(xx.shape)}


def _dishedness(hm: dict[str, np.ndarray]) -> float:
    """How much higher the outline's rim is than its interior, m (> 0: a dished side up)."""
    ok = np.isfinite(hm["y"])
    if ok.sum() < 16:
        return -math.inf
    inner = ok.copy()
    inner[1:-1, 1:-1] = ok[1:-1, 1:-1] & ok[:-2, 1:-1] & ok[2:, 1:-1] & ok[1:-1, :-2] & ok[1:-1, 2:]
    inner[0, :] = inner[-1, :] = False
    inner[:, 0] = inner[:, -1] = False
    rim = ok & ~inner
    if not inner.any() or not rim.any():
        return -math.inf
    return float(np.mean(hm["y"][rim]) - np.median(hm["y"][inner]))


# ------------------------------------------------------------------------------ the insert
def _insert_superior(mesh: trimesh.Trimesh, notes: list[str]) -> np.ndarray:
    """Unit superior direction of the insert, in mesh coordinates."""
    c = mesh.triangles_center
    w = mesh.area_faces
    mean = np.average(c, axis=0, weights=w)
    cov = ((c - mean) * w[:, None]).T @ (c - mean) / w.sum()
    _, vecs = np.linalg.eigh(cov)
    thin = vecs[:, 0]
    # A closed insert's base is its largest plane: its normal is the superior axis exactly.
    up, snap = thin, SNAP_SURFACE_DEG
    # A closed insert's base: one plane across the slab, a quarter of its area or more (top, base
    # and sides: the base is about a third of a default-sized insert's).
    big = int(np.argmax(mesh.facets_area)) if len(mesh.facets) else -1
    if (mesh.is_watertight and big >= 0 and mesh.facets_area[big] >= 0.25 * mesh.area
            and abs(float(mesh.facets_normal[big] @ thin)) > math.cos(10 * DEG)):
        up, snap = mesh.facets_normal[big], SNAP_DEG
    else:
        notes.append("insert: no base plane (not a closed slab with a flat base): superior is the "
                     "surface's thinnest principal direction")
    up = _unit(up)
    # Sign: the dished (articular) side faces superior.
    rot = _frame_rows(up)
    d_up, d_down = _dishedness(_height_map(mesh, rot, 1.0 * MM)), _dishedness(_height_map(mesh, _flip(rot), 1.0 * MM))
    if not max(d_up, d_down) > 0:
        raise GeometryError("tibial mesh: neither side of the insert is dished; is it a tibial insert?")
    return _snap(up if d_up >= d_down else -up, "insert superior axis", notes, snap)


def _frame_rows(up: np.ndarray, ml: np.ndarray | None = None) -> np.ndarray:
    """Rows (x, y, z) of a frame with y = ``up`` and z along ``ml`` (or any perpendicular)."""
    if ml is None:
        ml = np.eye(3)[int(np.argmin(np.abs(up)))]
    z = _unit(ml - (ml @ up) * up)
    return np.stack([np.cross(up, z), up, z])


def _flip(rot: np.ndarray) -> np.ndarray:
    return np.stack([rot[0], -rot[1], -rot[2]])


def _outline_ml(hm: dict[str, np.ndarray], rot: np.ndarray) -> np.ndarray:
    """Unit medio-lateral direction (mesh coordinates): the long axis of the outline seen from above."""
    ok = np.isfinite(hm["y"])
    xx, zz = np.meshgrid(hm["xs"], hm["zs"], indexing="ij")
    p = np.stack([xx[ok], zz[ok]], axis=1)
    p = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(p.T @ p)
    long = vecs[:, 1]  # (x, z) in the trial frame
    return _unit(long[0] * rot[0] + long[1] * rot[2])


def _dish_bottoms(hm: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(x, y, z) m of each dish's bottom, in the height map's frame: on each side of the
    outline's medio-lateral middle, at least :data:`DISH_INSET` inside the outline (a notch's
    floor at the edge can lie lower), the centroid of the floor within :data:`FLOOR_BAND` of the
    lowest point and connected to it (a flat-bottomed dish has no single lowest point)."""
    ok = np.isfinite(hm["y"])
    step = float(hm["xs"][1] - hm["xs"][0])
    inside = ndimage.binary_erosion(ok, iterations=max(1, round(DISH_INSET / step)))
    y = np.where(inside & (hm["ny"] > math.cos(MAX_SLOPE_DEG * DEG)), hm["y"], np.inf)
    cols = np.flatnonzero(ok.any(axis=0))
    mid = 0.5 * (hm["zs"][cols[0]] + hm["zs"][cols[-1]])
    xx, zz = np.meshgrid(hm["xs"], hm["zs"], indexing="ij")
    out = {}
    for name, side in (("medial", hm["zs"] < mid), ("lateral", hm["zs"] > mid)):
        ys = np.where(side[None, :], y, np.inf)
        if not np.isfinite(ys).any():
            raise GeometryError(f"tibial mesh: no articular surface on the {name} side of the outline")
        low = np.unravel_index(int(np.argmin(ys)), ys.shape)
        labels, _ = ndimage.label(ys <= ys[low] + FLOOR_BAND)
        floor = labels == labels[low]
        out[name] = np.array([xx[floor].mean(), hm["y"][floor].mean(), zz[floor].mean()])
    return out


def _nearest_cell(hm: dict[str, np.ndarray], p: np.ndarray) -> tuple[int, int]:
    return (int(np.argmin(np.abs(hm["xs"] - p[0]))), int(np.argmin(np.abs(hm["zs"] - p[2]))))


def _insert_frame(mesh: trimesh.Trimesh, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Rows (x, superior, medio-lateral) in mesh coordinates, x's sign still open (anterior or
    posterior), and the origin (m, mesh coordinates) midway between the dish bottoms."""
    up = _insert_superior(mesh, notes)
    rot = _frame_rows(up)
    ml = _snap(_outline_ml(_height_map(mesh, rot, 1.0 * MM), rot), "insert medio-lateral axis", notes)
    rot = _frame_rows(up, ml)
    pts = list(_dish_bottoms(_height_map(mesh, rot)).values())
    origin = 0.5 * (pts[0] + pts[1]) @ rot  # mesh coordinates
    return rot, origin


def _insert_anterior_sign(hm: dict[str, np.ndarray], notes: list[str]) -> float:
    """+1 when the frame's +x is anterior by the insert's own features, -1 when it is posterior,
    0 when they do not decide: the posterior notch between the condyles (outline missing at the
    middle of one AP end) and a raised anterior rim."""
    ok = np.isfinite(hm["y"])
    rows = np.flatnonzero(ok.any(axis=1))
    cols = np.flatnonzero(ok.any(axis=0))
    mid = slice(int(cols[0] + 0.4 * (cols[-1] - cols[0])), int(cols[0] + 0.6 * (cols[-1] - cols[0])) + 1)
    depth = max(1, int(0.15 * (rows[-1] - rows[0])))
    lo_fill = ok[rows[0]:rows[0] + depth, mid].mean()
    hi_fill = ok[rows[-1] - depth + 1:rows[-1] + 1, mid].mean()
    votes = []
    if abs(hi_fill - lo_fill) > 0.1:
        votes.append(1.0 if lo_fill < hi_fill else -1.0)  # the notch is posterior
    y = hm["y"]
    lo_rim = np.nanmax(y[rows[0]:rows[0] + depth]) if np.isfinite(y[rows[0]:rows[0] + depth]).any() else np.nan
    hi_rim = np.nanmax(y[rows[-1] - depth + 1:rows[-1] + 1]) if np.isfinite(y[rows[-1] - depth + 1:]).any() else np.nan
    if np.isfinite(lo_rim) and np.isfinite(hi_rim) and abs(hi_rim - lo_rim) > 0.5 * MM:
        votes.append(1.0 if hi_rim > lo_rim else -1.0)  # the higher rim is anterior
    if not votes or len(set(votes)) > 1:
        notes.append("insert anterior: the insert's own features (posterior notch, raised anterior rim) do not "
                     "decide it; check the figure, and swap the sign of tibial_frame.anterior if needed")
        return 0.0
    return votes[0]


# ------------------------------------------------------------------------------ the femur
def _femur_ml(mesh: trimesh.Trimesh) -> np.ndarray:
    """Unit direction most nearly perpendicular to the component's face normals: a J-curve's
    normals, and its box cuts', all lie in sagittal planes."""
    n, w = mesh.face_normals, mesh.area_faces
    _, vecs = np.linalg.eigh((n * w[:, None]).T @ n)
    return vecs[:, 0]


def _section(mesh: trimesh.Trimesh, rot: np.ndarray, origin: np.ndarray, z: float, step: float = 0.1 * MM):
    """Points (k, 2) m of the section z = const (frame rows ``rot`` about ``origin``), sampled
    every ``step`` along its segments, in the frame's (x, y)."""
    normal = rot[2]
    segs = trimesh.intersections.mesh_plane(mesh, normal, origin + z * normal)
    if len(segs) == 0:
        return np.zeros((0, 2))
    local = (segs - origin) @ rot.T  # (s, 2, 3)
    a, b = local[:, 0, :2], local[:, 1, :2]
    length = np.linalg.norm(b - a, axis=1)
    k = np.maximum(1, np.ceil(length / step).astype(int))
    t = np.concatenate([(np.arange(m) + 0.5) / m for m in k])
    i = np.repeat(np.arange(len(segs)), k)
    return a[i] + t[:, None] * (b[i] - a[i])


def _circle3(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 2) and radii (n,) of circles through point triples p (n, 3, 2)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    d = np.where(np.abs(d) < 1e-18, np.nan, d)
    aa, bb, cc = (q[:, 0] ** 2 + q[:, 1] ** 2 for q in (a, b, c))
    ux = (aa * (b[:, 1] - c[:, 1]) + bb * (c[:, 1] - a[:, 1]) + cc * (a[:, 1] - b[:, 1])) / d
    uy = (aa * (c[:, 0] - b[:, 0]) + bb * (a[:, 0] - c[:, 0]) + cc * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], axis=1)
    return centre, np.linalg.norm(a - centre, axis=1)


def _arc_cluster(points: np.ndarray, centre: np.ndarray, gap_deg: float = 5.0) -> tuple[np.ndarray, float]:
    """The points' largest contiguous run about ``centre`` (no gap over ``gap_deg``): a mask
    (k,) and the angle (deg) it spans."""
    ang = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    order = np.argsort(ang)
    a = ang[order]
    if len(a) < 2:
        return np.ones(len(points), bool), 0.0
    gaps = np.diff(np.r_[a, a[0] + 2 * math.pi])
    cut = np.flatnonzero(gaps > math.radians(gap_deg))
    mask = np.zeros(len(points), bool)
    if cut.size == 0:
        mask[:] = True
        return mask, 360.0
    # Runs between cuts, going round: run k spans from cut[k] + 1 to cut[k + 1] (indices into a
    # twice-round copy of the angles).
    unwrapped = np.r_[a, a + 2 * math.pi]
    first = cut + 1
    last = np.r_[cut[1:], cut[0] + len(a)]
    spans = unwrapped[last] - unwrapped[first]
    k = int(np.argmax(spans))
    mask[order[np.arange(first[k], last[k] + 1) % len(a)]] = True
    span = float(spans[k])
    return mask, math.degrees(span)


def fit_arc(points: np.ndarray, z: float, rng: np.random.Generator, trials: int = 3000) -> ArcFit | None:
    """The circle through the most of a section's contour (RANSAC on point triples, then a
    geometric least-squares refit on its inliers), or None when no arc of ARC_MIN_SPAN_DEG is there."""
    n = len(points)
    if n < 30:
        return None
    best, best_count = None, 0
    for _ in range(4):  # batches of trials, vectorised
        idx = rng.integers(0, n, size=(trials // 4, 3))
        centre, radius = _circle3(points[idx])
        good = np.isfinite(radius) & (radius > ARC_RADIUS[0]) & (radius < ARC_RADIUS[1])
        for c, r in zip(centre[good], radius[good], strict=True):
            count = int(np.count_nonzero(np.abs(np.hypot(*(points - c).T) - r) < ARC_TOL))
            if count > best_count:
                best, best_count = (c, r), count
    if best is None:
        return None
    c, r = best
    for _ in range(3):  # refit on the inliers, then take the inliers of the refit
        inl = np.abs(np.hypot(*(points - c).T) - r) < 2 * ARC_TOL
        sol = optimize.least_squares(lambda p, q=points[inl]: np.hypot(*(q - p[:2]).T) - p[2], np.r_[c, r])
        c, r = sol.x[:2], float(sol.x[2])
    inl = np.abs(np.hypot(*(points - c).T) - r) < 2 * ARC_TOL
    run, span = _arc_cluster(points[inl], c)
    inl[np.flatnonzero(inl)[~run]] = False
    if span < ARC_MIN_SPAN_DEG:
        return None
    rms = float(np.sqrt(np.mean((np.hypot(*(points[inl] - c).T) - r) ** 2)))
    return ArcFit(z, (float(c[0]), float(c[1])), r, span, rms, points, inl)


def _condyle_slices(mesh: trimesh.Trimesh, rot: np.ndarray, origin: np.ndarray) -> tuple[float, float]:
    """Medio-lateral positions (m, frame ``rot`` about ``origin``) of the two condyles' sagittal
    slices: the middle of each run of the component's width whose distal-most point lies within
    :data:`DISTAL_BAND` of the lowest (a condyle's distal surface)."""
    tri = ((mesh.vertices - origin) @ rot.T)[mesh.faces]  # (f, 3, 3)
    edges = np.arange(tri[..., 2].min(), tri[..., 2].max() + MM, MM)
    # Each facet marks every 1 mm bin it spans (coarse facets are wider than a bin).
    b0 = np.digitize(tri[..., 2].min(axis=1), edges) - 1
    b1 = np.digitize(tri[..., 2].max(axis=1), edges) - 1
    count = b1 - b0 + 1
    which = np.repeat(b0, count) + (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
    low = np.full(len(edges), np.inf)
    np.minimum.at(low, which, np.repeat(tri[..., 1].min(axis=1), count))
    labels, n = ndimage.label(low <= low.min() + DISTAL_BAND)
    runs = sorted((np.flatnonzero(labels == k) for k in range(1, n + 1)), key=len)[-2:]
    if len(runs) < 2:
        raise GeometryError("femoral mesh: its distal surface is not two condyles side by side along the "
                            "medio-lateral axis found; is it a femoral component?")
    zs = sorted(float(edges[r].mean() + 0.5 * MM) for r in runs)
    return zs[0], zs[1]


def _femur_posterior_sign(mesh: trimesh.Trimesh, rot: np.ndarray, origin: np.ndarray) -> float:
    """+1 when the frame's +x is posterior, -1 when anterior, 0 undecided: the intercondylar notch
    is open posteriorly, so the middle of the component's width stops short of the condyles there,
    while the trochlear flange spans it anteriorly."""
    v = (mesh.vertices - origin) @ rot.T
    z = v[:, 2]
    lo, hi = float(z.min()), float(z.max())
    mid = 0.5 * (lo + hi)
    band = np.abs(z - mid) < 0.1 * (hi - lo)
    condyles = np.abs(z - mid) > 0.25 * (hi - lo)
    if not band.any() or not condyles.any():
        return 0.0
    short_plus = v[condyles, 0].max() - v[band, 0].max()
    short_minus = v[band, 0].min() - v[condyles, 0].min()
    if short_plus > 2 * short_minus + 2 * MM:
        return 1.0
    if short_minus > 2 * short_plus + 2 * MM:
        return -1.0
    return 0.0


def _posterior_arc(mesh: trimesh.Trimesh, rot: np.ndarray, origin: np.ndarray, z: float, post: float,
                   rng: np.random.Generator) -> ArcFit | None:
    """The posterior condylar arc in the slice z: the circle fitted to the section posterior of its
    distal-most point (``post``: the sign of posterior along the frame's x; 0 for the whole section)."""
    pts = _section(mesh, rot, origin, z)
    if len(pts) == 0:
        return None
    keep = np.ones(len(pts), bool)
    if post:
        distal = pts[np.argmin(pts[:, 1])]
        keep = (pts[:, 0] - distal[0]) * post >= -1 * MM
    arc = fit_arc(pts[keep], z, rng)
    if arc is None:
        return None
    inliers = np.zeros(len(pts), bool)
    inliers[np.flatnonzero(keep)[arc.inliers]] = True
    return dataclasses.replace(arc, points=pts, inliers=inliers)  # the whole section, for the figure


# ------------------------------------------------------------------------------ regions
def _dish_box(ok: np.ndarray, seed: tuple[int, int], j_range: tuple[int, int]) -> tuple[int, int, int, int]:
    """The bounding box [i0, i1] x [j0, j1] of the cells of ``ok`` (a, b) connected to ``seed``
    (4-neighbourhood), its columns within ``j_range``: the whole dish around a bottom. The box's
    cells off the insert have no EF element (ef.build_grid), so the box may pass the outline."""
    if not ok[seed]:
        raise GeometryError("tibial mesh: the dish bottom is not on the articular surface")
    side = np.zeros_like(ok)
    side[:, j_range[0]:j_range[1] + 1] = ok[:, j_range[0]:j_range[1] + 1]
    labels, _ = ndimage.label(side)
    ii, jj = np.nonzero(labels == labels[seed])
    return int(ii.min()), int(ii.max()), int(jj.min()), int(jj.max())


def _regions(hm: dict[str, np.ndarray], bottoms: dict[str, tuple[int, int]],
             cells: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """Per condyle, a region inside the outline around its dish bottom, on its side of the ridge."""
    good = np.isfinite(hm["y"]) & (hm["ny"] > math.cos(MAX_SLOPE_DEG * DEG))
    (im, jm), (il, jl) = bottoms["medial"], bottoms["lateral"]
    # The ridge: the highest point between the dish bottoms, along the line joining them.
    js = np.arange(min(jm, jl), max(jm, jl) + 1)
    iline = np.rint(np.interp(js, [jm, jl], [im, il])).astype(int)
    line = np.where(np.isfinite(hm["y"][iline, js]), hm["y"][iline, js], -np.inf)
    crest = js[line >= line.max() - FLOOR_BAND]  # a flat-topped ridge: its middle
    ridge = int(crest[len(crest) // 2])
    gap = 2  # cells kept clear of the ridge's crest on each side
    ranges = {"medial": (0, ridge - gap), "lateral": (ridge + gap, good.shape[1] - 1)}
    out = {}
    for name, seed in bottoms.items():
        ok = good & (hm["y"] <= hm["y"][seed] + MAX_RISE)
        i0, i1, j0, j1 = _dish_box(ok, seed, ranges[name])
        # Region edges on the outermost dish cells' centres, rounded outwards to 0.1 mm (never past
        # the ridge's gap).
        x0, x1 = hm["xs"][i0], hm["xs"][i1]
        z0, z1 = hm["zs"][j0], hm["zs"][j1]
        zr = hm["zs"][ranges[name][0]], hm["zs"][ranges[name][1]]
        out[name] = {"x_mm": [math.floor(x0 / MM * 10) / 10, math.ceil(x1 / MM * 10) / 10],
                     "z_mm": [max(math.floor(z0 / MM * 10) / 10, math.ceil(zr[0] / MM * 10) / 10),
                              min(math.ceil(z1 / MM * 10) / 10, math.floor(zr[1] / MM * 10) / 10)],
                     "cells": list(cells)}
    return out


# ------------------------------------------------------------------------------ the pair
def place_implant(femur: trimesh.Trimesh, insert: trimesh.Trimesh, cells: tuple[int, int] = (100, 100),
                  seed: int = 1) -> Placement:
    """Find the femoral and insert frames and the contact regions of a mesh pair (vertices in m)."""
    notes: list[str] = []
    rng = np.random.default_rng(seed)
    thin_f, thin_t = (float(np.min(trimesh.bounds.oriented_bounds(m)[1])) for m in (femur, insert))
    if thin_t >= thin_f:
        raise GeometryError(f"the tibial mesh is {thin_t / MM:.1f} mm thick at its thinnest and the femoral mesh "
                            f"{thin_f / MM:.1f} mm: an insert is the thinner of the two; are the meshes swapped?")
    rot_t, origin_t = _insert_frame(insert, notes)
    ml_f = _unit(_femur_ml(femur))
    angle = math.degrees(math.acos(min(1.0, abs(float(ml_f @ rot_t[2])))))
    shared = angle <= SHARED_FRAME_DEG
    if shared:
        rot_f = rot_t  # the pair's own assembly frame: the component at zero flexion as designed
    else:
        notes.append(f"the femoral component's medio-lateral axis is {angle:.1f} deg from the insert's: the "
                     f"meshes are in different frames, and each is placed on its own")
        ml = _snap(ml_f, "femoral medio-lateral axis", notes)
        rot_f = _frame_rows(_snap(_femur_superior(femur, ml), "femoral superior axis", notes), ml)
        notes.append("femoral superior axis: estimated from the opening of the component's J-curve (a few degrees "
                     "at best); check the figure and set geometry.femoral_frame.superior if needed")
    ref = femur.vertices.mean(axis=0)
    post = _femur_posterior_sign(femur, rot_f, ref)
    arcs = []
    for z in _condyle_slices(femur, rot_f, ref):
        arc = _posterior_arc(femur, rot_f, ref, z, post, rng)
        if arc is None:
            raise GeometryError(f"femoral mesh: no circular posterior arc (radius {ARC_RADIUS[0] / MM:g}-"
                                f"{ARC_RADIUS[1] / MM:g} mm over {ARC_MIN_SPAN_DEG:g} deg or more) in the sagittal "
                                f"section at {z / MM:.1f} mm; is it a femoral component?")
        arcs.append(arc)
    if not post:
        # The notch did not decide: the arc found in the whole section is taken as the posterior one,
        # whose points lie posterior of its centre.
        post = math.copysign(1.0, sum(np.mean(a.points[a.inliers, 0]) - a.centre[0] for a in arcs))
        notes.append("femoral anterior: the intercondylar notch does not decide it; taken as the side away from "
                     "the condyles' best-fitting arcs (check the figure)")
    centres = [ref + a.centre[0] * rot_f[0] + a.centre[1] * rot_f[1] + a.z * rot_f[2] for a in arcs]
    origin_f = 0.5 * (centres[0] + centres[1])
    axis = _unit(centres[1] - centres[0])
    tilt = math.degrees(math.acos(min(1.0, abs(float(axis @ rot_f[2])))))
    if tilt > 0.5:
        notes.append(f"the fitted flexion axis is {tilt:.2f} deg from the {'pair' if shared else 'component'}'s "
                     f"medio-lateral axis; the frame keeps the latter")
    anterior = -post * rot_f[0]
    femoral = _frame(anterior, rot_f[1], origin_f)
    if shared:
        tibial = _frame(anterior, rot_t[1], origin_t)
    else:
        s_t = _insert_anterior_sign(_height_map(insert, rot_t), notes) or 1.0
        tibial = _frame(s_t * rot_t[0], rot_t[1], origin_t)
    return _finish(femoral, tibial, insert, arcs, rot_f, ref, cells, shared, notes)


def _femur_superior(mesh: trimesh.Trimesh, ml: np.ndarray) -> np.ndarray:
    """A rough superior direction, perpendicular to ``ml``: from the component's sagittal outline's
    vertices towards the centroid of their convex hull, which the J-curve leaves open superiorly."""
    axis = np.eye(3)[int(np.argmin(np.abs(ml)))]  # any direction far from ml, made perpendicular to it
    rot = _frame_rows(_unit(axis - (axis @ ml) * ml), ml)
    p = (mesh.vertices @ rot.T)[:, :2]
    h = p[spatial.ConvexHull(p).vertices]  # counter-clockwise
    q = np.roll(h, -1, axis=0)
    cross = h[:, 0] * q[:, 1] - q[:, 0] * h[:, 1]
    centroid = ((h + q) * cross[:, None]).sum(axis=0) / (3.0 * cross.sum())
    d = centroid - p.mean(axis=0)
    return _unit(d[0] * rot[0] + d[1] * rot[1])


def _finish(femoral: MeshFrameConfig, tibial: MeshFrameConfig, insert: trimesh.Trimesh, arcs: list[ArcFit],
            rot_f: np.ndarray, ref: np.ndarray, cells: tuple[int, int], shared: bool, notes: list[str]) -> Placement:
    """Regions and dish bottoms in the final insert frame; the arcs in the final femoral frame."""
    rt = tibial.rotation()
    placed = insert.copy()
    placed.vertices = (placed.vertices - np.asarray(tibial.origin_mm) * MM) @ rt.T
    hm = _height_map(placed, np.eye(3))
    bottoms = _dish_bottoms(hm)
    if bottoms["medial"][2] > bottoms["lateral"][2]:  # z is lateral for a right knee
        bottoms = {"medial": bottoms["lateral"], "lateral": bottoms["medial"]}
    regions = _regions(hm, {k: _nearest_cell(hm, p) for k, p in bottoms.items()}, cells)
    hm["ok"] = np.isfinite(hm["y"]) & (hm["ny"] > math.cos(MAX_SLOPE_DEG * DEG))
    rf = femoral.rotation()
    o_f = np.asarray(femoral.origin_mm) * MM
    placed_arcs = []
    for arc in arcs:
        pts = ref + arc.points[:, :1] * rot_f[0] + arc.points[:, 1:2] * rot_f[1] + arc.z * rot_f[2]
        cen = ref + arc.centre[0] * rot_f[0] + arc.centre[1] * rot_f[1] + arc.z * rot_f[2]
        loc, cl = (pts - o_f) @ rf.T, (cen - o_f) @ rf.T
        placed_arcs.append(ArcFit(float(cl[2]), (float(cl[0]), float(cl[1])), arc.radius, arc.span_deg, arc.rms,
                                  loc[:, :2], arc.inliers))
    dish = {k: tuple(float(c) for c in v) for k, v in bottoms.items()}
    return Placement(femoral, tibial, regions, dish, placed_arcs, shared, notes, hm)


def read_mesh(path: Path, units: str, role: str) -> tuple[trimesh.Trimesh, str]:
    """A mesh in metres and the units it was read in (``auto``: by its size, mm or m)."""
    from .geometry import EXTENT_RANGE_M, load_mesh

    if units == "auto":
        if not path.is_file():
            raise GeometryError(f"{role} mesh '{path}' does not exist")
        raw = trimesh.load(str(path), force="mesh", process=False)
        extent = float(np.max(raw.extents)) if isinstance(raw, trimesh.Trimesh) and len(raw.faces) else 0.0
        units = "m" if EXTENT_RANGE_M[0] <= extent <= EXTENT_RANGE_M[1] else "mm"
    return load_mesh(path, 1e-3 if units == "mm" else 1.0, role), units


# ------------------------------------------------------------------------------ design ranges
# Margins of a design range around the motion of a run: (least margin, share of the run's range).
RANGE_MARGINS = {"x_range_mm": (2.0, 0.25), "z_range_mm": (1.0, 0.25), "flexion_range_deg": (2.0, 0.05),
                 "adduction_range_deg": (0.7, 0.25), "rotation_range_deg": (2.0, 0.25)}


def _padded(lo: float, hi: float, key: str) -> list[float]:
    least, share = RANGE_MARGINS[key]
    m = max(least, share * (hi - lo))
    # Outwards to 0.1 (of mm or deg), after rounding away float noise (-57.000000000000007 is -57).
    return [math.floor(round((lo - m) * 10, 6)) / 10, math.ceil(round((hi + m) * 10, 6)) / 10]


def ranges_from_run(traj: Any) -> dict[str, dict[str, list[float]]]:
    """Surrogate design ranges that cover a run's motion with a margin (:data:`RANGE_MARGINS`), as
    Lin et al. sampled where the motion goes: ``surrogate`` (x_t, flexion) from any run, and
    ``surrogate6`` (x_t, z_t, flexion, adduction, rotation) from a six-DOF run."""
    x = np.asarray(traj.x) / MM
    fl = np.degrees(np.asarray(traj.z_r))
    planar = {"x_range_mm": _padded(x.min(), x.max(), "x_range_mm"),
              "flexion_range_deg": _padded(fl.min(), fl.max(), "flexion_range_deg")}
    out = {"surrogate": planar}
    if getattr(traj, "z_t", None) is not None:
        z = np.asarray(traj.z_t) / MM
        ad, ro = np.degrees(np.asarray(traj.adduction)), np.degrees(np.asarray(traj.rotation))
        out["surrogate6"] = {**planar, "z_range_mm": _padded(z.min(), z.max(), "z_range_mm"),
                             "adduction_range_deg": _padded(ad.min(), ad.max(), "adduction_range_deg"),
                             "rotation_range_deg": _padded(ro.min(), ro.max(), "rotation_range_deg")}
    return out


def with_ranges(cfg: Any, ranges: dict[str, dict[str, list[float]]]) -> Any:
    """``cfg`` with the design ranges of :func:`ranges_from_run` in its surrogate sections (validated)."""
    import dataclasses

    for sec, keys in ranges.items():
        part = dataclasses.replace(getattr(cfg, sec), **{k: tuple(v) for k, v in keys.items()})
        part.validate(sec)
        cfg = dataclasses.replace(cfg, **{sec: part})
    return cfg


def pilot_ranges(cfg: Any, notes: list[str]) -> dict[str, dict[str, list[float]]]:
    """Design ranges from pilot EF cycles of ``cfg``'s gait, planar and six-DOF: what each run gives
    (a six-DOF run's x_t range serves both sections); a cycle that fails is said in ``notes``."""
    from .backends import EFBackend, insert_width, run_gait
    from .dynamics import FREE, PLANE, GaitSimulation
    from .ef import ef_model_from_config
    from .errors import KneeContactError

    out: dict[str, dict[str, list[float]]] = {}
    try:
        backend = EFBackend(ef_model_from_config(cfg))
        gait = run_gait(cfg)
    except KneeContactError as e:
        notes.append(f"pilot cycle: the EF model of the imported implant cannot be built ({e}); design ranges "
                     f"left at their defaults")
        return out
    for sim, what in ((lambda: GaitSimulation(backend, gait, cfg.dynamics, free=PLANE), "planar"),
                      (lambda: GaitSimulation(backend, gait, cfg.dynamics, insert_width(cfg), FREE), "six-DOF")):
        try:
            traj = sim().run()
        except KneeContactError as e:
            notes.append(f"pilot cycle: the {what} EF cycle failed ({e}); its design ranges are left at their defaults")
            continue
        r = ranges_from_run(traj)
        if what == "planar":
            out["surrogate"] = r["surrogate"]
        else:
            out["surrogate6"] = r["surrogate6"]
    return out


# ------------------------------------------------------------------------------ output
def implant_config(placement: Placement, femur: Path, insert: Path, units: str, out: Path) -> dict[str, Any]:
    """The configuration (a plain mapping for YAML) that the placement gives, mesh paths relative
    to ``out``'s folder when they can be."""
    import os

    def rel(p: Path) -> str:
        try:
            return os.path.relpath(p.resolve(), out.resolve().parent)
        except ValueError:  # another drive
            return str(p.resolve())

    s = placement.summary()
    # A manufacturer's mesh: each condyle's force rises unlike one power law over its first tens of
    # micrometres (facets, a second curvature), which the log-quadratic law follows and the paper's
    # Hertz law leaves a few per cent off (docs/design.md, section 5b).
    law = {"law": "log_quadratic", "kriging": {"shared_length_scales": [list(PLANAR_LAW_FIELDS["log_quadratic"])]}}
    return {"geometry": {"femoral_mesh": rel(femur), "tibial_mesh": rel(insert), "mesh_units": units,
                         "femoral_frame": s["femoral_frame"], "tibial_frame": s["tibial_frame"]},
            "contact": {"regions": s["regions"]}, "surrogate": law}


def write_config(data: dict[str, Any], notes: list[str], out: Path) -> None:
    """Write ``data`` as YAML to ``out``, ``notes`` as a comment block at the top."""
    import yaml

    head = ["# knee_contact implant configuration written by `knee-contact import-implant`.",
            "# Check implant.png beside it; what could not be decided:" if notes else "# Everything was decided."]
    head += [f"#   - {n}" for n in notes]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def plot_placement(placement: Placement, path: Path) -> None:
    """implant.png: the insert from above (height, outline, regions, dish bottoms) and the femoral
    component's sagittal sections with their fitted posterior arcs and the flexion axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    hm = placement.height_map
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(13, 6.0))
    ext = [hm["zs"][0] / MM, hm["zs"][-1] / MM, hm["xs"][0] / MM, hm["xs"][-1] / MM]
    im = a0.imshow(np.where(np.isfinite(hm["y"]), hm["y"] / MM, np.nan), origin="lower", extent=ext,
                   cmap="viridis", aspect="equal")
    a0.contour(hm["zs"] / MM, hm["xs"] / MM, np.isfinite(hm["y"]).astype(float), levels=[0.5], colors="k")
    for name, reg in placement.regions.items():
        (x0, x1), (z0, z1) = reg["x_mm"], reg["z_mm"]
        a0.add_patch(Rectangle((z0, x0), z1 - z0, x1 - x0, fill=False, ec="w", lw=1.5))
        a0.text(0.5 * (z0 + z1), x1, name, color="w", ha="center", va="bottom")
    for p in placement.dish_bottoms.values():
        a0.plot(p[2] / MM, p[0] / MM, "r+", ms=12, mew=2)
    a0.set_xlabel("z (mm, lateral for a right knee)")
    a0.set_ylabel("x (mm, anterior)")
    a0.set_title("insert from above: height (mm), regions, dish bottoms (+)", fontsize=10)
    fig.colorbar(im, ax=a0, shrink=0.8)
    for arc, colour in zip(placement.arcs, ("tab:blue", "tab:orange"), strict=False):
        p = arc.points / MM
        a1.plot(p[:, 0], p[:, 1], ".", ms=1, color="0.6")
        a1.plot(p[arc.inliers, 0], p[arc.inliers, 1], ".", ms=2, color=colour,
                label=f"z {arc.z / MM:.1f} mm: R {arc.radius / MM:.2f} mm over {arc.span_deg:.0f} deg")
        a1.add_patch(Circle((arc.centre[0] / MM, arc.centre[1] / MM), arc.radius / MM, fill=False, ec=colour, lw=0.8))
        a1.plot(arc.centre[0] / MM, arc.centre[1] / MM, "+", color=colour, ms=10)
    a1.plot(0, 0, "kx", ms=10, label="femoral origin (flexion axis)")
    a1.set_aspect("equal")
    a1.set_xlabel("x (mm, anterior)")
    a1.set_ylabel("y (mm, superior)")
    a1.set_title("femoral component: sagittal sections, posterior arcs", fontsize=10)
    a1.legend(loc="upper right", fontsize=8)
    low = min(0.45, 0.03 * len(placement.notes))
    fig.tight_layout(rect=(0, low, 1, 1))
    if placement.notes:
        fig.text(0.01, 0.01, "\n".join(f"- {n}" for n in placement.notes), fontsize=7, va="bottom")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
