"""A simulated cycle on its output grid (:class:`Trajectory`) and the applied wrench's moment
about the femoral origin: the run's data, apart from the simulator that makes it
(:mod:`knee_contact.dynamics`), so that reading, writing and plotting runs (bags, replay,
compare, the recorder node) need none of the integrator's imports (scipy.integrate,
scipy.optimize, numba: ~1 s of a process's start)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Trajectory:
    """A simulated cycle on the output grid; arrays (n,) in SI units."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z_r: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    vz: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    mz: np.ndarray
    applied_fx: np.ndarray
    applied_fy: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    # Six-DOF runs (dof 6) also carry these, (n,) each, SI units; None in planar runs.
    z_t: np.ndarray | None = None
    adduction: np.ndarray | None = None
    rotation: np.ndarray | None = None
    fz: np.ndarray | None = None
    mx: np.ndarray | None = None
    my: np.ndarray | None = None
    applied_ie: np.ndarray | None = None
    regions: dict[str, np.ndarray] | None = None  # region -> (n, 6) wrench [F; M about the femoral origin]
    # (n, 6) the applied load on the femur [F; M about the femoral origin], insert frame (six-DOF runs)
    applied: np.ndarray | None = None
    extra_rates: np.ndarray | None = None  # (n, 3) rates of z_t, adduction, rotation

    @property
    def dof(self) -> int:
        return 3 if self.z_t is None else 6

    def pose(self) -> np.ndarray:
        """(n, 6) poses (x_t, y_t, z_t, flexion, adduction, rotation); zeros off the plane in planar runs."""
        zero = np.zeros_like(self.x)
        return np.stack([self.x, self.y, zero if self.z_t is None else self.z_t, self.z_r,
                         zero if self.adduction is None else self.adduction,
                         zero if self.rotation is None else self.rotation], axis=1)



def applied_about_origin(wrench: np.ndarray, z_t: np.ndarray | float) -> np.ndarray:
    """An applied wrench [F; M] (..., 6), its moment M about the flexion axis's point in the
    sagittal midplane (x_t, y_t, 0), as the same wrench with its moment about the femoral
    origin (x_t, y_t, z_t): M + (0, 0, -z_t) x F = M + (z_t F_y, -z_t F_x, 0).

    A knee simulator's loads act on lines fixed in the tibia medio-laterally (ISO 14243-1: the
    axial force 0.07 w medial of the insert's centre, the AP force in its midplane) while they
    follow the femur's flexion axis in AP and height, so about that point they are constant in
    the pose, and a given load (``gait.applied_wrench``) equals the load-line cycle's exactly."""
    w = np.array(wrench, float)
    z = np.asarray(z_t, float)
    w[..., 3] = w[..., 3] + z * w[..., 1]
    w[..., 4] = w[..., 4] - z * w[..., 0]
    return w
