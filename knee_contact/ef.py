"""Elastic-foundation (EF) contact model on a grid of the tibial insert.

Each region of the config is a regular grid of cells over (x, z) in the insert frame,
projected onto the insert surface: element ``i`` has a centroid ``P_i`` on the surface,
the outward unit normal ``n_i`` there, and the surface area ``A_i`` of its cell
(``dx dz / n_y``). For a femoral pose, the penetration ``d_i`` of the femoral surface
into the layer is measured along ``-n_i`` from ``P_i``, the pressure follows from the
linear or nonlinear law of Bei & Fregly (2004), and element loads ``p_i A_i n_i`` are
summed into the loads that the insert applies to the femoral component.

How ``d_i`` is computed (vectorised over all elements, no ray casting at run time):

1. ``P_i`` is mapped into the femoral frame, ``Q = R_z(-z_r) (P_i - t)``, and its polar
   coordinates (r, phi) about the femoral z axis are taken.
2. The femur's radial profile ``rho(phi)`` in the element's slice z_i (a table built
   once, at ``contact.angular_step_deg`` resolution, linearly interpolated in phi)
   gives the radial penetration ``delta = rho(phi) - r``.
3. ``delta`` is converted to the distance along the ray ``-n_i`` to the tangent plane of
   the femoral surface: ``d = delta / (m . (-n))`` with the surface gradient
   ``m = e_r - (rho_phi / r) e_phi - rho_z e_z`` (``|m . e_r| = 1``).

Step 3 is exact for a planar femoral surface; on a surface of radius R it differs from
a ray cast by ``d^2 tan^2(a) / (2 R)`` (a: angle between ``n_i`` and the radial
direction), below 1e-4 of d for the patches here. Step 2 adds the table's
interpolation error, ``rho'' dphi^2 / 8`` (about 1e-9 m at the default step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config import ContactConfig
from .errors import ContactError, GeometryError
from .geometry import FemoralSurface, InsertSurface

MM = 1e-3


class LayerExhaustedError(ContactError):
    """The penetration reaches the layer thickness: no finite pressure carries it."""


@dataclass(frozen=True)
class RegionLoads:
    fx: float
    fy: float
    contact_area: float
    peak_pressure: float


@dataclass(frozen=True)
class ContactLoads:
    """Loads that the insert applies to the femoral component, SI units.

    ``mz`` is about the femoral origin. The Jacobian entries are partial derivatives
    with respect to the femoral translation (x_t, y_t), in N/m.
    """

    fx: float
    fy: float
    mz: float
    contact_area: float
    peak_pressure: float
    max_penetration: float
    elements_in_contact: int
    regions: dict[str, RegionLoads] = field(default_factory=dict)
    dfx_dx: float = math.nan
    dfx_dy: float = math.nan
    dfy_dx: float = math.nan
    dfy_dy: float = math.nan

    def to_dict(self) -> dict[str, object]:
        d = {k: getattr(self, k) for k in (
            "fx", "fy", "mz", "contact_area", "peak_pressure", "max_penetration",
            "elements_in_contact", "dfx_dx", "dfx_dy", "dfy_dx", "dfy_dy")}
        d["regions"] = {k: vars(v) for k, v in self.regions.items()}
        return d


@dataclass(frozen=True)
class Grid:
    """Elements of all regions: centroids (n, 3) m, normals (n, 3), areas (n,) m^2."""

    centroids: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    region: np.ndarray  # (n,) index into names
    column: np.ndarray  # (n,) index into column_z
    column_z: np.ndarray  # (c,) slice z of each grid column, m
    names: tuple[str, ...]
    cell_dx: np.ndarray  # (n,) projected cell width along x, m


def build_grid(insert: InsertSurface, contact: ContactConfig) -> Grid:
    """Project each region's regular (x, z) grid onto the insert surface."""
    cents, norms, areas, regs, cols, colz, cdx = [], [], [], [], [], [], []
    for r_i, (name, reg) in enumerate(contact.regions.items()):
        (x0, x1), (z0, z1), (nx, nz) = reg.x_mm, reg.z_mm, reg.cells
        dx, dz = (x1 - x0) * MM / nx, (z1 - z0) * MM / nz
        xs = x0 * MM + dx * (np.arange(nx) + 0.5)
        zs = z0 * MM + dz * (np.arange(nz) + 0.5)
        xx, zz = np.meshgrid(xs, zs, indexing="ij")
        y, n = insert.project(xx.ravel(), zz.ravel())
        miss = ~np.isfinite(y) | ~np.all(np.isfinite(n), axis=1)
        if miss.any():
            bad = np.nonzero(miss)[0]
            raise GeometryError(
                f"region '{name}': {bad.size} of {y.size} grid points miss the tibial insert "
                f"(first at x = {xx.ravel()[bad[0]] / MM:.2f} mm, z = {zz.ravel()[bad[0]] / MM:.2f} mm); "
                f"fit contact.regions.{name} inside the insert")
        if np.any(n[:, 1] <= 0.05):
            raise GeometryError(f"region '{name}': the insert surface is too steep (normal y <= 0.05)")
        cents.append(np.stack([xx.ravel(), y, zz.ravel()], axis=1))
        norms.append(n)
        areas.append(np.full(y.size, dx * dz) / n[:, 1])
        regs.append(np.full(y.size, r_i))
        cdx.append(np.full(y.size, dx))
        base = sum(len(c) for c in colz)
        cols.append(base + np.tile(np.arange(nz), nx))
        colz.append(zs)
    return Grid(np.concatenate(cents), np.concatenate(norms), np.concatenate(areas),
                np.concatenate(regs), np.concatenate(cols), np.concatenate(colz),
                tuple(contact.regions), np.concatenate(cdx))


class EFModel:
    """Elastic-foundation contact between a femoral surface and an insert grid.

    Building samples the femoral radial profile once; :meth:`loads` is then a few
    vectorised passes over the elements (about a millisecond for 2 x 100 x 100).
    """

    def __init__(self, femur: FemoralSurface, insert: InsertSurface, contact: ContactConfig):
        self.contact = contact
        self.grid = build_grid(insert, contact)
        g = self.grid
        self.h = contact.layer_thickness
        self.k_agg = contact.aggregate_modulus
        self.linear = contact.law == "linear"
        self.limits = contact.pose_limits.si()
        # Radial profile table over phi in [-pi, pi], one row per grid column.
        nphi = math.ceil(360.0 / contact.angular_step_deg)
        self._phi = np.linspace(-math.pi, math.pi, nphi + 1)
        self._inv_dphi = nphi / (2 * math.pi)
        rho, rho_z = femur.radial_profile(self._phi, g.column_z)
        if not np.any(rho > 0):
            raise GeometryError("the femoral surface crosses no slice of the contact regions "
                                "(is its origin on the flexion axis, between the condyles?)")
        rho[:, -1] = rho[:, 0]  # periodic wrap
        rho_z[:, -1] = rho_z[:, 0]
        self._rho = np.ascontiguousarray(rho).ravel()
        self._rho_z = np.ascontiguousarray(rho_z).ravel()
        self._row = g.column * (nphi + 1)
        self._px = np.ascontiguousarray(g.centroids[:, 0])
        self._py = np.ascontiguousarray(g.centroids[:, 1])
        self._nphi = nphi
        self.cell_x = contact.quadrature == "cell_x"
        self._slope = -g.normals[:, 0] / g.normals[:, 1]  # dy/dx of the insert surface
        self._half_dx = 0.5 * g.cell_dx
        # Candidates: radial penetration above -margin; |d delta / d s| <= |m| sqrt(1 + slope^2).
        bound = 1.2 * np.sqrt(1.0 + self._slope**2).max()
        self._margin = -float(self._half_dx.max() * bound) if self.cell_x else 0.0

    @property
    def n_elements(self) -> int:
        return len(self.grid.areas)

    # ------------------------------------------------------------------ penetration
    def check_pose(self, x: float, y: float, zr: float) -> None:
        """Refuse NaN, infinite or out-of-limit poses with a ContactError."""
        for (name, (lo, hi), unit), v in zip(self.limits, (x, y, zr), strict=True):
            if not math.isfinite(v):
                raise ContactError(f"pose {name} = {v} is not a finite number")
            if not lo <= v <= hi:
                raise ContactError(f"pose {name} = {v:.6g} {unit} is outside contact.pose_limits "
                                   f"[{lo:.6g}, {hi:.6g}] {unit}")

    def _radial(self, x: float, y: float, zr: float):
        c, s = math.cos(zr), math.sin(zr)
        dx = self._px - x
        dy = self._py - y
        qx = c * dx + s * dy
        qy = c * dy - s * dx
        u = (np.arctan2(qy, qx) + math.pi) * self._inv_dphi
        k = np.minimum(u.astype(np.intp), self._nphi - 1)
        w = u - k
        i0 = self._row + k
        r0 = self._rho[i0]
        r1 = self._rho[i0 + 1]
        r = np.hypot(qx, qy)
        delta = r0 + w * (r1 - r0) - r
        return delta, (c, s, dx, dy, qx, qy, r, r0, r1, i0)

    def max_radial_penetration(self, x: float, y: float, zr: float) -> tuple[float, float]:
        """Largest radial penetration (m, negative = gap) and its d/dy_t there.

        With the cell_x quadrature a cell touches as soon as its edge does, so the
        penetration is taken at the cell edge (centroid value + half-width x slope).
        """
        delta, (c, s, _, _, qx, qy, r, r0, r1, _) = self._radial(x, y, zr)
        # Where a table cell spans the end of the surface (rho = 0 on one side) the
        # interpolated profile is no surface: such elements are out of contact, as in loads().
        delta = np.where((r0 > 0) & (r1 > 0), delta, -r)
        if self.cell_x:
            j0 = int(np.argmax(delta))
            cand = np.flatnonzero(delta > delta[j0] + 2 * self._margin)
        else:
            cand = np.array([int(np.argmax(delta))])
        rr = r[cand]
        rho_phi_r = (r1[cand] - r0[cand]) * (self._inv_dphi / rr)
        erx, ery = qx[cand] / rr, qy[cand] / rr
        mfx = erx + rho_phi_r * ery
        mfy = ery - rho_phi_r * erx
        mx = c * mfx - s * mfy
        my = s * mfx + c * mfy
        edge = delta[cand]
        if self.cell_x:
            edge = edge + np.abs(mx + my * self._slope[cand]) * self._half_dx[cand]
        j = int(np.argmax(edge))
        return float(edge[j]), float(my[j])

    # ------------------------------------------------------------------ loads
    def loads(self, x: float, y: float, zr: float, jacobian: bool = False,
              detail: bool = True) -> ContactLoads:
        """EF loads at the pose (x_t m, y_t m, z_r rad)."""
        e = self._elements(x, y, zr)
        if e is None:
            return self._empty(jacobian)
        idx, p, dp, frac, dmax, mx, my, nx, ny, denom, dx, dy = e
        a = self.grid.areas[idx]
        f = p * a
        a = a * frac
        fxs, fys = f * nx, f * ny
        fx, fy = float(fxs.sum()), float(fys.sum())
        mzz = float(np.dot(f, dx[idx] * ny - dy[idx] * nx))
        jac = {}
        if jacobian:
            g = dp * self.grid.areas[idx] / denom  # dF_i / d delta_i
            # d delta / d t = m (insert frame), from delta = rho(phi(Q)) - |Q|.
            jac = dict(dfx_dx=float(np.dot(g * nx, mx)), dfx_dy=float(np.dot(g * nx, my)),
                       dfy_dx=float(np.dot(g * ny, mx)), dfy_dy=float(np.dot(g * ny, my)))
        regions = {}
        if detail:
            reg = self.grid.region[idx]
            nreg = len(self.grid.names)
            rfx = np.bincount(reg, fxs, nreg)
            rfy = np.bincount(reg, fys, nreg)
            rarea = np.bincount(reg, a, nreg)
            rpeak = np.zeros(nreg)
            np.maximum.at(rpeak, reg, p)
            regions = {name: RegionLoads(float(rfx[i]), float(rfy[i]), float(rarea[i]), float(rpeak[i]))
                       for i, name in enumerate(self.grid.names)}
        return ContactLoads(fx=fx, fy=fy, mz=mzz, contact_area=float(a.sum()),
                            peak_pressure=float(p.max()), max_penetration=dmax,
                            elements_in_contact=int(idx.size), regions=regions, **jac)

    def _elements(self, x: float, y: float, zr: float):
        """The elements in contact at the pose and what loads() sums over them (None: no contact)."""
        self.check_pose(x, y, zr)
        delta, (c, s, dx, dy, qx, qy, r, r0, r1, i0) = self._radial(x, y, zr)
        idx = np.flatnonzero(delta > self._margin)
        # A table cell that spans the end of the surface (rho = 0 on one side) ramps from
        # no surface to the surface within 0.05 deg: that ramp is no surface either, and its
        # slope (rho_phi ~ 1e3 r) would give a penetration of metres. Out of contact.
        idx = idx[(r0[idx] > 0) & (r1[idx] > 0)]
        if idx.size == 0:
            return None
        dl, rr = delta[idx], r[idx]
        erx, ery = qx[idx] / rr, qy[idx] / rr
        rho_phi_r = (r1[idx] - r0[idx]) * (self._inv_dphi / rr)
        # Femoral surface gradient m in the femoral frame, then in the insert frame.
        mfx = erx + rho_phi_r * ery
        mfy = ery - rho_phi_r * erx
        mx = c * mfx - s * mfy
        my = s * mfx + c * mfy
        mz = -self._rho_z[i0[idx]]
        nrm = self.grid.normals[idx]
        nx, ny, nz = nrm[:, 0], nrm[:, 1], nrm[:, 2]
        denom = -(mx * nx + my * ny + mz * nz)
        # A grazing ray (denom -> 0) is where the surfaces are far from parallel: the
        # tangent-plane distance is meaningless there, so it is bounded.
        denom = np.maximum(denom, 0.2)
        d = dl / denom
        h = self.h
        if self.cell_x:
            # Penetration linear across the cell along x: d0 +- hw at the cell's edges.
            hw = np.abs(mx + my * self._slope[idx]) / denom * self._half_dx[idx]
            d_hi = d + hw
            keep = np.flatnonzero(d_hi > 0)
            if keep.size == 0:
                return None
            idx, d, hw, d_hi = idx[keep], d[keep], hw[keep], d_hi[keep]
            mx, my, nx, ny, denom = mx[keep], my[keep], nx[keep], ny[keep], denom[keep]
        dmax = float((d_hi if self.cell_x else d).max())
        if dmax >= h:
            raise LayerExhaustedError(
                f"penetration {dmax * 1e3:.3f} mm reaches the layer thickness "
                f"{h * 1e3:.3f} mm at pose x_t={x:.6g} m, y_t={y:.6g} m, z_r={zr:.6g} rad")
        if self.cell_x:
            p, dp, frac = self._cell_average(d, hw, d_hi)
        else:
            p, dp, frac = self._pressure(d), self._dpressure(d), 1.0
        return idx, p, dp, frac, dmax, mx, my, nx, ny, denom, dx, dy

    def pressures(self, x: float, y: float, zr: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-element pressure (Pa) and contact fraction at the pose, zero out of contact.

        The pressure is what :meth:`loads` integrates (the cell mean with the cell_x
        quadrature), so its maximum is ``loads(...).peak_pressure`` and ``sum(p * areas)``
        over the elements' normals gives the loads. For figures; not used in the hot path.
        """
        p_all = np.zeros(self.n_elements)
        frac_all = np.zeros(self.n_elements)
        e = self._elements(x, y, zr)
        if e is not None:
            idx, p, _, frac = e[:4]
            p_all[idx] = p
            frac_all[idx] = frac
        return p_all, frac_all

    def _pressure(self, d: np.ndarray) -> np.ndarray:
        if self.linear:
            return (self.k_agg / self.h) * d
        return -self.k_agg * np.log1p(-d / self.h)

    def _dpressure(self, d: np.ndarray) -> np.ndarray:
        if self.linear:
            return np.full_like(d, self.k_agg / self.h)
        return self.k_agg / (self.h - d)

    def _antiderivative(self, d: np.ndarray) -> np.ndarray:
        """Integral of p from 0 to d."""
        if self.linear:
            return (0.5 * self.k_agg / self.h) * d * d
        return self.k_agg * ((self.h - d) * np.log1p(-d / self.h) + d)

    def _cell_average(self, d: np.ndarray, hw: np.ndarray, d_hi: np.ndarray):
        """Mean pressure over a cell where d runs linearly from d - hw to d + hw.

        Returns the mean pressure, its derivative with respect to a shift of d, and the
        fraction of the cell in contact. Exact for a penetration linear in x, it removes
        the aliasing of the centroid rule as the patch slides over the grid.
        """
        d_lo = np.maximum(d - hw, 0.0)
        width = 2.0 * hw
        thin = width < 1e-9 * self.h
        w = np.where(thin, 1.0, width)
        p_mean = np.where(thin, self._pressure(np.maximum(d, 0.0)),
                          (self._antiderivative(d_hi) - self._antiderivative(d_lo)) / w)
        dp = np.where(thin, self._dpressure(np.maximum(d, 0.0)) * (d > 0),
                      (self._pressure(d_hi) - self._pressure(d_lo)) / w)
        frac = np.where(thin, (d > 0).astype(float), (d_hi - d_lo) / w)
        return p_mean, dp, frac

    def _empty(self, jacobian: bool) -> ContactLoads:
        zero = RegionLoads(0.0, 0.0, 0.0, 0.0)
        jac = dict(dfx_dx=0.0, dfx_dy=0.0, dfy_dx=0.0, dfy_dy=0.0) if jacobian else {}
        return ContactLoads(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0,
                            {n: zero for n in self.grid.names}, **jac)


def ef_model_from_config(cfg) -> EFModel:
    """The EF model of the implant and contact settings in a :class:`Config`."""
    from .geometry import load_implant

    base = None
    if cfg.source:
        from pathlib import Path

        base = Path(cfg.source).parent
    implant = load_implant(cfg.geometry, base)
    return EFModel(implant.femur, implant.insert, cfg.contact)
