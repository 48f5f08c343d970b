"""The one answer of every contact backend at a pose: :class:`Wrench` (no positional tuples).

The EF model, the planar and six-DOF surrogates and the service client all answer
``wrench(q, jacobian=False, detail=True)`` with it (:mod:`knee_contact.backends`). Poses are
the six coordinates of :data:`knee_contact.pose.POSE6`; wrenches are [F; M] in the insert
frame with M about the femoral origin, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class RegionWrench:
    """One region's share of the loads on the femoral component, SI units, insert frame.

    ``moment`` is about the femoral origin; ``center_of_pressure`` is the load-weighted
    mean of the element centroids in contact (NaN without contact, or from a backend without
    a pressure field); ``jacobian`` (6, 6) is d(force, moment) / d(pose) when it was asked for.
    ``edge_share``: the share of the region's normal force (sum of p A) carried by its outermost
    ``contact.edge_ring_cells`` of cells; ``edge_contact``: the patch runs into the region's
    boundary (EF: that share above ``contact.edge_share``; a surrogate: the load is above what
    its design carried without edge contact near the pose), so the answer is not to be trusted.
    """

    force: np.ndarray
    moment: np.ndarray
    center_of_pressure: np.ndarray
    contact_area: float
    peak_pressure: float
    jacobian: np.ndarray | None = None
    edge_share: float = 0.0
    edge_contact: bool = False

    @property
    def total(self) -> np.ndarray:
        """(6,) [F; M]."""
        return np.concatenate([self.force, self.moment])

    def to_dict(self) -> dict[str, object]:
        d: dict[str, object] = {
            "force": self.force.tolist(), "moment": self.moment.tolist(),
            "center_of_pressure": self.center_of_pressure.tolist(),
            "contact_area": self.contact_area, "peak_pressure": self.peak_pressure,
            "edge_share": self.edge_share, "edge_contact": self.edge_contact}
        if self.jacobian is not None:
            d["jacobian"] = self.jacobian.tolist()
        return d


@dataclass(slots=True)
class Wrench:
    """Loads that the insert applies to the femoral component at a six-coordinate pose.

    ``total`` (6,): force (N) and moment (N m) about the femoral origin, insert frame.
    ``jacobian`` (6, 6) when asked for: rows fx, fy, fz, mx, my, mz; columns x_t, y_t, z_t (per
    m), flexion, adduction, rotation (per rad). A planar backend knows only the plane's block
    (F_x, F_y by x_t, y_t): its other entries are NaN. ``regions`` per region (with ``detail``;
    a planar surrogate has one law for the whole joint and no regions). ``in_domain``: the pose
    and load inside the backend's validated domain (with ``detail``; None when not evaluated).
    ``contact_area`` (m^2), ``peak_pressure`` (Pa), ``max_penetration`` (m) and
    ``elements_in_contact``: where the backend has a pressure field (the EF), else NaN and -1.
    """

    total: np.ndarray
    jacobian: np.ndarray | None = None
    regions: dict[str, RegionWrench] = field(default_factory=dict)
    in_domain: bool | None = None
    contact_area: float = math.nan
    peak_pressure: float = math.nan
    max_penetration: float = math.nan
    elements_in_contact: int = -1

    @property
    def force(self) -> np.ndarray:
        """(3,) N."""
        return self.total[:3]

    @property
    def moment(self) -> np.ndarray:
        """(3,) N m about the femoral origin."""
        return self.total[3:]

    @property
    def edge_contact(self) -> bool:
        """Any region's patch cut by its boundary (known with ``detail`` only: no regions, False)."""
        return any(r.edge_contact for r in self.regions.values())

    def to_dict(self) -> dict[str, object]:
        d: dict[str, object] = {
            "force": self.force.tolist(), "moment": self.moment.tolist(),
            "contact_area": self.contact_area, "peak_pressure": self.peak_pressure,
            "max_penetration": self.max_penetration, "elements_in_contact": self.elements_in_contact,
            "edge_contact": self.edge_contact,
            "regions": {k: v.to_dict() for k, v in self.regions.items()}}
        if self.in_domain is not None:
            d["in_domain"] = self.in_domain
        if self.jacobian is not None:
            d["jacobian"] = self.jacobian.tolist()
        return d


_PLANE_JACOBIAN = np.full((6, 6), math.nan)


def plane_wrench(fx: float, fy: float, mz: float, dfx_dx: float, dfx_dy: float, dfy_dx: float, dfy_dy: float,
                 jacobian: bool = True, in_domain: bool | None = None) -> Wrench:
    """The answer of a planar model (one law for the joint, at a planar pose): what it knows is
    F_x, F_y, M_z and the plane's block of the Jacobian (F_x, F_y by x_t, y_t); F_z, M_x, M_y and
    the rest of the Jacobian are NaN, not zero. ``jacobian`` False leaves the Jacobian out."""
    jac = None
    if jacobian:
        jac = _PLANE_JACOBIAN.copy()
        jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1] = dfx_dx, dfx_dy, dfy_dx, dfy_dy
    return Wrench(np.array((fx, fy, math.nan, math.nan, math.nan, mz)), jac, {}, in_domain)


@dataclass(slots=True)
class WrenchBatch:
    """Answers at n poses (a backend's ``wrenches``, a surrogate's ``evaluate``): ``total`` (n, 6),
    ``regions`` {name: (n, 6)}, ``in_domain`` (n,) bool, ``edge`` {name: (n,) bool} (the region's
    patch cut by its boundary, or for a surrogate its load above what its design carried without
    edge contact near there; None when not known), and where asked for ``jacobian`` (n, 6, 6) and
    ``region_jacobians`` {name: (n, 6, 6)}."""

    total: np.ndarray
    regions: dict[str, np.ndarray]
    in_domain: np.ndarray
    edge: dict[str, np.ndarray] | np.ndarray | None = None
    jacobian: np.ndarray | None = None
    region_jacobians: dict[str, np.ndarray] | None = None


__all__ = ["RegionWrench", "Wrench", "WrenchBatch", "plane_wrench"]
