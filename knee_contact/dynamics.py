"""Gait dynamics of the femoral component on the fixed insert: one simulator, in six DOF or restricted to the plane.

:class:`GaitSimulation` integrates the knee-simulator cycle in the manner of ISO 14243-1 with
any contact backend (:mod:`knee_contact.backends`): flexion prescribed, the other five
coordinates free (``dynamics.dof: 6``), or only x_t and y_t free with z_t, adduction and
rotation held at 0 (``dynamics.dof: 3``, the planar cycle), as a planar joint is modelled on a
3D plant. Restricted to the plane the equations are::

    m x'' = F_x(x, y, z_r(t)) + F_ap(t) - k_ap (x - x_0) - c_x x'
    m y'' = F_y(x, y, z_r(t)) - F_axial(t)              - c_y y'

and the planar trajectory is the projection of that run (x_t, y_t, flexion; F_x, F_y, M_z).

The system is stiff (contact stiffness ~4e7 N/m against a 5 kg mass), so it is
integrated with an implicit method and the Jacobian from the backend's partial
derivatives: by default LSODA (ODEPACK through ``scipy.integrate.odeint``: BDF while the
problem is stiff, Adams while it is not), or scipy's ``solve_ivp`` BDF or Radau
(``dynamics.method``). The run starts from static equilibrium at t = 0. A backend that
refuses a pose or returns a non-finite force, or a solver that fails, ends the run with
a DynamicsError naming the time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import optimize
from scipy.integrate import odeint, solve_ivp

from .backends import EDGE_BASIS_NONE, ContactBackend
from .config import DynamicsConfig
from .errors import KneeContactError
from .gait import Gait
from .packed import Pack
from .pose import joint_axes
from .rhs6 import LOAD_LINE, SIX_COMPONENTS, TILTED, generalized5, generalized5_jac, state_jacobian
from .trajectory import Trajectory, applied_about_origin


class DynamicsError(KneeContactError):
    """The integration failed or could not start."""


def edge_info(flags: dict[str, np.ndarray] | np.ndarray | None, basis: str) -> dict[str, Any]:
    """The run info's edge contact on the output grid, from per-region (n,) flags (a dict), flags
    of any region (an array) or None (not known): ``edge_contact`` (any sample), its
    ``edge_contact_fraction`` of the samples, per region ``edge_contact_regions`` (fractions;
    empty when only 'any region' is known) and ``edge_contact_basis`` (how they were found)."""
    if flags is None:
        return {"edge_contact": None, "edge_contact_fraction": None, "edge_contact_regions": {},
                "edge_contact_basis": basis}
    per = flags if isinstance(flags, dict) else {}
    if isinstance(flags, dict):
        any_ = np.any(np.stack(list(per.values())), axis=0) if per else np.zeros(0, bool)
    else:
        any_ = np.asarray(flags, bool)
    return {"edge_contact": bool(np.any(any_)), "edge_contact_fraction": float(np.mean(any_)) if any_.size else 0.0,
            "edge_contact_regions": {nm: float(np.mean(f)) for nm, f in per.items()},
            "edge_contact_basis": basis}


# The coordinates the cycle may free (flexion is always prescribed): all of them in six DOF, x_t
# and y_t in the plane (z_t, adduction and rotation held at 0).
FREE = ("x_t", "y_t", "z_t", "adduction", "rotation")
PLANE = ("x_t", "y_t")
# Displacement control (ISO 14243-3 manner): the coordinates prescribed beside flexion, whose AP force
# and IE torque the run gives as outputs, in that order (in the plane x_t alone).
PRESCRIBED = ("x_t", "rotation")
_Q_INDEX = {"x_t": 0, "y_t": 1, "z_t": 2, "adduction": 4, "rotation": 5}


class GaitSimulation:
    """One force- or displacement-controlled knee-simulator cycle (ISO 14243 manner), driven by a
    contact backend.

    Flexion is prescribed; the free coordinates (:data:`FREE` for ``dynamics.dof`` 6, :data:`PLANE`
    for 3, or ``free``) follow::

        m x'' = F_x + F_ap(t) - k_ap (x - x_0) - c_x x'
        m y'' = F_y - F_axial(t)              - c_y y'
        m z'' = F_z                           - c_z z'
        I_a a'' = (M + M_axial) . e_a                  - c_a a'
        I_r r'' = (M + M_axial) . e_y + T(t) - k_ie (r - r_0)  - c_r r'

    F, M: the contact wrench (M about the femoral origin); e_a the floating (adduction)
    axis and e_y the IE axis (:func:`knee_contact.pose.joint_axes`), so that M . e_k is the
    moment's generalized force on coordinate k. The applied loads act on lines that follow
    the flexion axis in AP and height and are fixed in the insert medio-laterally: the axial
    force along -y ``offset`` medial (-z) of the insert's centre, the AP force in its midplane
    z = 0. About (x_t, y_t, 0) their moment is (F_axial z_off, T, 0), constant in the pose;
    about the femoral origin it gains (0, 0, -z_t) x F (:func:`applied_about_origin`):
    M_axial = (F_axial (z_off - z_t), -z_t F_ap, 0); with ``dynamics.axial_tilt_deg`` = a the
    axial force is F_axial (0, -cos a, -sin a), its line tilted laterally for a > 0 as the shaft of
    a valgus femur is (section 6c: a study's adduction offset). A gait with six-component loads
    (``gait.applied_wrench``) replaces (F_ap, -F_axial, 0) by its (fx, fy, fz) and (F_axial z_off, T, 0)
    by its (mx, my, mz), about the same point; the restraints stay. The
    rotational inertias are effective values of the moving fixture, diagonal in the joint
    coordinates; like the translational mass they set time scales far below the gait's, so
    the motion is quasi-static and the values matter little.

    Displacement control (``dynamics.control: displacement``, ISO 14243-3 manner): x_t and
    rotation follow the gait's curves (:data:`PRESCRIBED`; in the plane x_t alone, rotation held),
    the others are free, and the AP force and IE torque become the unknowns that balance the x
    and rotation equations (without their restraints), recorded as the applied ones
    (:meth:`_generalized_prescribed`).

    Restricted to the plane (:data:`PLANE`) the equations are the planar ones of the module's
    docstring, and the run's Trajectory is their projection (``dof`` 3).
    """

    def __init__(self, backend: ContactBackend, gait: Gait, dyn: DynamicsConfig, insert_width: float | None = None,
                 free: tuple[str, ...] | None = None):
        if free is None:
            free = FREE if dyn.dof == 6 else PLANE
        plane = all(c in PLANE for c in free)
        if gait.applied_wrench is not None and plane:
            raise DynamicsError(f"gait '{gait.source}' gives six-component loads (fx, fy, fz, mx, my, mz), which "
                                "only the six-DOF cycle applies (--dof 6); for a planar run give axial and ap")
        self.control = dyn.control
        if dyn.control == "displacement" and "x_t" not in gait.prescribed:
            raise DynamicsError(f"displacement control (dynamics.control) needs the gait's AP translation, but gait "
                                f"'{gait.source}' prescribes none (read it with control displacement: columns "
                                "ap_mm and ie_deg, or export-sto's knee_tx and knee_rotation)")
        if gait.prescribed and gait.applied_wrench is not None:
            raise DynamicsError(f"gait '{gait.source}' prescribes {', '.join(gait.prescribed)} and gives six-component "
                                "loads: displacement control applies the axial force alone")
        if dyn.control == "force" and gait.prescribed:
            raise DynamicsError(f"gait '{gait.source}' prescribes {', '.join(gait.prescribed)} (displacement "
                                "control): run it with --control displacement (dynamics.control: displacement)")
        if not plane and backend.dof != 6:
            raise DynamicsError(f"backend '{backend.name}' gives planar loads only; a six-DOF cycle needs the EF "
                                "backend or a six-DOF surrogate (build-surrogate --dof 6)")
        if not plane and insert_width is None:
            raise DynamicsError("a six-DOF cycle needs the insert's width (dynamics.insert_width_mm)")
        self.backend = backend
        self.gait = gait
        self.dyn = dyn
        self.m = dyn.mass_kg
        self.k_ap = dyn.ap_stiffness_n_per_mm * 1e3
        self.x0 = dyn.ap_neutral_mm * 1e-3
        self._cx, self._cy = dyn.damping_x_ns_per_m, dyn.damping_y_ns_per_m
        self.evaluations = 0
        self.t_last = 0.0  # time of the latest right-hand side, for error messages
        self._sampler = gait.sampler()
        # Displacement control: x_t (and off the plane rotation) follow the gait's curves; their AP
        # force and IE torque are what the generalized forces on them need (_generalized_prescribed).
        self.prescribed = (("x_t",) if plane else PRESCRIBED) if self.control == "displacement" else ()
        if "rotation" in self.prescribed and "rotation" not in gait.prescribed:
            raise DynamicsError(f"displacement control in six DOF needs the gait's IE rotation, but gait "
                                f"'{gait.source}' has none (column ie_deg, or export-sto's knee_rotation)")
        free = tuple(c for c in free if c not in self.prescribed)
        bad = [c for c in free if c not in FREE]
        if bad or "y_t" not in free or ("x_t" not in free and "x_t" not in self.prescribed):
            raise DynamicsError(f"free coordinates {free}: expected x_t (unless prescribed), y_t and any of z_t, "
                                "adduction, rotation")
        self.free = tuple(c for c in FREE if c in free)
        # z_t, adduction and rotation held at 0: the planar restriction, whose output is projected.
        self.dof = 3 if plane else 6
        self.qi = [_Q_INDEX[c] for c in self.free]
        self.nf = len(self.free)
        self.pi = [_Q_INDEX[c] for c in self.prescribed]
        if self.prescribed:
            motion = gait.sampler(motion=True)
            order = [motion.prescribed.index(c) for c in self.prescribed]
            self._motion = lambda t: [m[k] for m in (motion.motion(t),) for k in order]
            self.generalized = self._generalized_prescribed  # type: ignore[method-assign]
        self._last_motion: list[tuple[float, float, float]] = []
        self.needed = (0.0, 0.0)  # the latest right-hand side's AP force (N) and IE torque (N m)
        # The axial line's medial offset enters only the adduction equation and the recorded applied
        # moment, neither of which a planar run has.
        self.z_off = -dyn.axial_offset_medial_fraction * insert_width if insert_width is not None else 0.0
        self.k_ie = math.degrees(dyn.ie_stiffness_nm_per_deg)  # N m/rad
        self.r0 = math.radians(dyn.ie_neutral_deg)  # the IE restraint's neutral rotation
        mass = {"x_t": dyn.mass_kg, "y_t": dyn.mass_kg, "z_t": dyn.mass_kg,
                "adduction": dyn.inertia_adduction_kgm2, "rotation": dyn.inertia_rotation_kgm2}
        damp = {"x_t": dyn.damping_x_ns_per_m, "y_t": dyn.damping_y_ns_per_m, "z_t": dyn.damping_z_ns_per_m,
                "adduction": dyn.damping_adduction_nms_per_rad, "rotation": dyn.damping_rotation_nms_per_rad}
        self.mass = np.array([mass[c] for c in self.free])
        self.damp = np.array([damp[c] for c in self.free])
        self.mass_p = np.array([mass[c] for c in self.prescribed])
        self.damp_p = np.array([damp[c] for c in self.prescribed])
        self._rows_p = [_FREE_ROW[c] for c in self.prescribed]
        self._rows_f = [_FREE_ROW[c] for c in self.free]
        # wrench(q, jacobian): the right-hand side needs no Jacobian (the integrator asks for
        # ~1 per 10 right-hand sides), and a backend may leave it out then.
        self._backend_wrench = backend.wrench
        # The extra signals' samplers: the IE torque's, or the six given components' (the compiled
        # right-hand side reads their tables too).
        self._extra = gait.sampler(applied_wrench=True) if gait.applied_wrench is not None else gait.sampler(ie=True)
        self._ie = self._extra.ie_torque
        self._applied_wrench = self._extra.extra if gait.applied_wrench is not None else None
        # The axial load's line tilted in the frontal plane by dynamics.axial_tilt_deg (a component
        # mounted in varus-valgus against the axial actuator): F_axial (0, -cos, -sin) on the femur.
        self._tilt: tuple[float, float] | None = None
        if dyn.axial_tilt_deg:
            if self.dof != 6 or self._applied_wrench is not None:
                raise DynamicsError(f"dynamics.axial_tilt_deg = {dyn.axial_tilt_deg:g} tilts the axial load line of a "
                                    "six-DOF cycle: expected 0 with the planar cycle or a six-component gait")
            th = math.radians(dyn.axial_tilt_deg)
            self._tilt = (math.cos(th), math.sin(th))
        self._key: tuple[float, ...] = ()
        self._val: tuple[np.ndarray, np.ndarray | None] = (np.zeros(6), np.zeros((6, 6)))
        if self.free == PLANE:
            # The planar restriction in plain floats (the same operations as :meth:`generalized`'s, so
            # the same bits): a planar cycle's evaluation costs ~10 us, and numpy calls ~1 us each.
            self.rhs = self._rhs_plane  # type: ignore[method-assign]
            self.jac = self._jac_plane  # type: ignore[method-assign]
            self._px = self._py = self._pz = math.nan
            self._pf: tuple[float, float] = (math.nan, math.nan)
            self._pj: np.ndarray | None = None
        # The compiled right-hand side's constants (knee_contact/rhs6.py): the restraints, the axial
        # line's offset and tilt, the masses and dampings of the free coordinates.
        c, s = self._tilt if self._tilt is not None else (1.0, 0.0)
        self._par = np.array([self.k_ap, self.x0, self.k_ie, self.r0, self.z_off, c, s, *self.mass, *self.damp])
        compiled = getattr(backend, "compiled_rhs", None)
        if compiled is not None and self.free == FREE and not self.prescribed and backend.dof == 6:
            self._compile_rhs(compiled)
        elif compiled is not None and self.free == PLANE and backend.dof == 3:
            self._compile_rhs_plane(compiled)

    def _compile_rhs(self, compiled: Callable[[], tuple]) -> None:
        """Take the compiled right-hand side (:mod:`~knee_contact.rhs6`) fused with the backend's
        kernel: the six-DOF force-controlled cycle on a compiled surrogate. The gait's tables are
        its samplers', the dynamics' constants this simulation's; the same operations as the
        Python path's, so the same bits."""
        g = self.gait
        mode = SIX_COMPONENTS if self._applied_wrench is not None else TILTED if self._tilt is not None else LOAD_LINE
        extra = self._extra
        fn, model, work = compiled()
        entries = [float(g.period), np.array(self._sampler.knots), np.array(self._sampler.coef),
                   np.array(extra.knots), np.array(extra.coef), np.zeros(2, dtype=np.int64), mode, self._par,
                   self.backend.box, np.zeros(6), np.zeros(5), np.zeros((5, 6))]
        self._take_compiled(fn, model, entries, work, 10)
        # and the Python path's generalized forces, which the equilibrium at t = 0 takes, loaded now too
        # (pose and applied wrench as arrays, as the right-hand side passes them: one compiled version)
        z6 = np.zeros(6)
        generalized5(z6, z6, z6, 0.0, 0.0, 0.0, 0.0)
        generalized5_jac(z6, z6, np.zeros((6, 6)), z6, 0.0, 0.0, 0.0, 0.0, np.empty(5), np.empty((5, 6)))

    def _take_compiled(self, fn: Callable, model: tuple, entries: list, work: list, n: int) -> None:
        """Use the compiled right-hand side ``fn(t, state, want_jac, *model, *work, *run)`` (n
        states), compiling it (or loading it from numba's cache) now with one call of each kind:
        not in a cycle's timing, and only where a cycle runs (a build or a service that loads a
        model compiles none). ``model``: the backend's model pack (its arguments); ``work``: the
        kernel's work entries; the run pack (knee_contact/packed.py) is ``entries``, then the rates
        out (n,) and their Jacobian out_jac (n, n) (the orders of surrogate/evaluate.py's packs)."""
        wk = Pack(work)
        run = Pack([*entries, np.zeros(n), np.zeros((n, n))])
        self._compiled = (fn, *model, *wk.args, *run.args, run.views[-2], run.views[-1])
        for want_jac in (False, True):
            fn(0.0, np.zeros(n), want_jac, *model, *wk.args, *run.args)
        _blas_controller()
        self._rhs_python, self._jac_python = self.rhs, self.jac
        self.rhs = self._rhs_compiled  # type: ignore[method-assign]
        self.jac = self._jac_compiled  # type: ignore[method-assign]

    def _compile_rhs_plane(self, compiled: Callable[[], tuple]) -> None:
        """:meth:`_compile_rhs` for the planar cycle on a planar compiled surrogate: the same
        operations as :meth:`_rhs_plane` and :meth:`_jac_plane`, so the same bits."""
        fn, model, work = compiled()
        par = np.array([self.k_ap, self.x0, self.m, self._cx, self._cy])
        entries = [float(self.gait.period), np.array(self._sampler.knots), np.array(self._sampler.coef),
                   np.zeros(1, dtype=np.int64), par, self.backend.box]
        self._take_compiled(fn, model, entries, work, 4)

    def _rhs_compiled(self, t: float, s) -> np.ndarray:
        self.t_last = t
        fn, mf, mi, mh, wf, wi, wh, rf, ri, rh, out, _ = self._compiled
        if fn(t, s, False, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # a pose outside the limits or a non-finite
            return self._rhs_python(t, s)                       # wrench: the Python path says which
        self.evaluations += 1
        return out.copy()

    def _jac_compiled(self, t: float, s) -> np.ndarray:
        fn, mf, mi, mh, wf, wi, wh, rf, ri, rh, _, out_jac = self._compiled
        if fn(t, s, True, mf, mi, mh, wf, wi, wh, rf, ri, rh):
            return self._jac_python(t, s)
        self.evaluations += 1
        return out_jac.copy()

    # ---------------------------------------------------------------- generalized forces
    def _pose(self, t: float, qf, drive: tuple[float, float] | None = None
              ) -> tuple[tuple[float, ...], list[float]]:
        """The pose at time t with free coordinates qf (the prescribed ones from the gait's curves,
        kept in ``_last_motion`` with their rates) and the applied wrench on the femur [F; M about
        the femoral origin]. ``drive``: the AP force and IE torque instead of the gait's
        (displacement control, where they are unknowns)."""
        zr, _, fap, fy_applied = self._sampler(t)
        q = [0.0, 0.0, 0.0, zr, 0.0, 0.0]
        for i, v in zip(self.qi, qf, strict=True):
            q[i] = float(v)
        if self.pi:
            self._last_motion = self._motion(t)
            for i, m in zip(self.pi, self._last_motion, strict=True):
                q[i] = m[0]
        ie = self._ie(t)
        if drive is not None:
            fap, ie = drive
        return tuple(q), self._applied(t, q, fap, fy_applied, ie)

    def _applied(self, t: float, q, fap: float, fy_applied: float, ie: float) -> list[float]:
        """The applied wrench on the femur [F; M about the femoral origin] at time t and pose q,
        with AP force ``fap``, applied F_y ``fy_applied`` (minus the axial force) and IE torque ``ie``."""
        if self._applied_wrench is not None:
            f0, f1, f2, m0, m1, m2 = self._applied_wrench(t)
        elif self._tilt is not None:
            c, s = self._tilt
            f0, f1, f2, m0, m1, m2 = fap, fy_applied * c, fy_applied * s, -fy_applied * c * self.z_off, ie, 0.0
        else:
            f0, f1, f2, m0, m1, m2 = fap, fy_applied, 0.0, -fy_applied * self.z_off, ie, 0.0
        # Given about the flexion axis's point in the sagittal midplane, (x_t, y_t, 0); about the
        # femoral origin M + (0, 0, -z_t) x F (see applied_about_origin).
        z = q[2]
        return [f0, f1, f2, m0 + z * f1, m1 - z * f0, m2]

    def _wrench(self, q: tuple[float, ...], jacobian: bool = True) -> tuple[np.ndarray, np.ndarray]:
        if q != self._key or (jacobian and self._val[1] is None):
            a = self._backend_wrench(q, jacobian, False)
            w = a.total
            v = w.tolist()
            # One float test for several: a NaN or an infinity makes the sum non-finite. In the
            # plane only F_x and F_y are used (a planar backend has no F_z, M_x, M_y: NaN).
            if not math.isfinite(v[0] + v[1] if self.dof == 3 else sum(v)):
                raise DynamicsError(f"backend {self.backend.name} gave a non-finite load {v} at pose {q}")
            self._key, self._val = q, (w, a.jacobian)
            self.evaluations += 1
        return self._val

    # ------------------------------------------------- the planar restriction (x_t, y_t free)
    def _plane(self, x: float, y: float, zr: float, jacobian: bool) -> None:
        """Evaluate the backend at the planar pose unless it was the last one (with its Jacobian if
        asked): F_x, F_y kept as floats in ``_pf``, the Jacobian in ``_pj`` (None if not given)."""
        if x != self._px or y != self._py or zr != self._pz or (jacobian and self._pj is None):
            a = self._backend_wrench((x, y, 0.0, zr, 0.0, 0.0), jacobian, False)
            f0, f1 = a.total.item(0), a.total.item(1)
            if not math.isfinite(f0 + f1):  # a NaN or an infinity makes the sum non-finite
                raise DynamicsError(f"backend {self.backend.name} gave a non-finite load {a.total.tolist()} at "
                                    f"pose {(x, y, 0.0, zr, 0.0, 0.0)}")
            self._px, self._py, self._pz, self._pf, self._pj = x, y, zr, (f0, f1), a.jacobian
            self.evaluations += 1

    def _rhs_plane(self, t: float, s) -> list[float]:
        self.t_last = t
        zr, _, fap, fay = self._sampler(t)
        x, y, vx, vy = s.tolist()
        self._plane(x, y, zr, False)
        f0, f1 = self._pf
        return [vx, vy, (f0 + fap - self.k_ap * (x - self.x0) - self._cx * vx) / self.m,
                (f1 + fay - self._cy * vy) / self.m]

    def _jac_plane(self, t: float, s) -> list[list[float]]:
        zr = self._sampler(t)[0]
        x, y = s[:2].tolist()
        self._plane(x, y, zr, True)
        (j00, j01), (j10, j11) = self._pj[:2, :2].tolist()
        m = self.m
        return [[0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [(j00 - self.k_ap) / m, j01 / m, -self._cx / m, 0.0],
                [j10 / m, j11 / m, 0.0, -self._cy / m]]

    def generalized(self, t: float, qf, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Generalized forces on the free coordinates (nf,) and their Jacobian (nf, nf) at time t
        (None unless ``jacobian``: the right-hand side needs none, and the forces are the same
        to the bit either way)."""
        q, (a0, a1, a2, a3, a4, a5) = self._pose(t, qf)
        w, jw = self._wrench(q, jacobian)
        if not jacobian and self.nf == 5:
            # The forces below, all five coordinates free, by the compiled right-hand side's own
            # function: the same operations (M . e_a as the same 3-vector dot product, M . e_y = M_y
            # exactly), so the same bits.
            return np.array(generalized5(np.array(q), w, np.array((a0, a1, a2, a3, a4, a5)), self.k_ap, self.x0,
                                         self.k_ie, self.r0)), None
        if self.nf == 5:  # all five free: the compiled right-hand side's own function (the same bits)
            gen, jg = np.empty(5), np.empty((5, 6))
            generalized5_jac(np.array(q), w, jw, np.array((a0, a1, a2, a3, a4, a5)), self.k_ap, self.x0, self.k_ie,
                             self.r0, gen, jg)
            return gen, jg[:, self.qi]
        axes = joint_axes(q[3], q[4], q[5])
        moment = w[3:] + np.array([a3, a4, a5])
        # Rows of the full generalized force on (x, y, z, adduction, rotation) and their derivatives.
        gen = np.array([w[0] + a0 - self.k_ap * (q[0] - self.x0), w[1] + a1, w[2] + a2,
                        moment @ axes[1], moment @ axes[2] - self.k_ie * (q[5] - self.r0)])
        rows = [_FREE_ROW[c] for c in self.free]
        if not jacobian:
            return gen[rows], None
        jm = jw[3:].copy()
        jm[0, 2] += a1  # d/dz_t of the applied moment about the femoral origin: (F_y, -F_x, 0)
        jm[1, 2] -= a0
        d_axes_a = np.array([-math.sin(q[5]), 0.0, -math.cos(q[5])])  # d e_a / d rotation
        jg = np.vstack([jw[:3], axes[1] @ jm, axes[2] @ jm])  # (5, 6) over the six coordinates
        jg[0, 0] -= self.k_ap
        jg[3, 5] += moment @ d_axes_a
        jg[4, 5] -= self.k_ie
        return gen[rows], jg[np.ix_(rows, self.qi)]

    def _generalized_prescribed(self, t: float, qf, jacobian: bool = True, w6=None
                                ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`generalized` in displacement control: the forces on the free coordinates with the
        AP force and IE torque u that hold x_t and rotation on their curves (kept in ``needed``).

        The generalized forces g (on x, y, z, adduction, rotation; no restraint on a prescribed
        coordinate) are linear in u: g = g0 + B u, B from the applied wrench per unit AP force and
        unit IE torque. u solves the prescribed rows' balance, m_p q_p'' + c_p q_p' = g_p (with
        q_p', q_p'' the curves' derivatives). ``w6``: the contact wrench (6,) to use instead of
        evaluating the backend (the output grid's)."""
        q, a0 = self._pose(t, qf, (0.0, 0.0))
        motion = self._last_motion
        # The applied wrench per unit AP force and unit IE torque (_applied is linear in them; a
        # displacement gait has no six given components): the AP force along x in the midplane,
        # so -z_t about the femoral origin's y, and the IE torque about y.
        a1 = [1.0, 0.0, 0.0, 0.0, -q[2], 0.0]
        a2 = [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        if w6 is None:
            w, jw = self._wrench(q, jacobian)
        else:
            w, jw = np.asarray(w6, float), None
        sg, cg = math.sin(q[5]), math.cos(q[5])

        def gen(v) -> list[float]:  # a wrench's generalized forces on x, y, z, adduction, rotation
            return [v[0], v[1], v[2], v[3] * cg - v[5] * sg, v[4]]

        g0 = gen([wk + ak for wk, ak in zip(w.tolist(), a0, strict=True)])
        b1, b2 = gen(a1), gen(a2)
        if "x_t" in self.free:
            g0[0] -= self.k_ap * (q[0] - self.x0)
        if "rotation" in self.free:
            g0[4] -= self.k_ie * (q[5] - self.r0)
        rows_p = self._rows_p
        if len(rows_p) == 1:  # the plane: x_t alone (rotation held), u = (AP force, 0)
            r0, m0, c0 = rows_p[0], self.mass_p.item(), self.damp_p.item()
            (_, v0, acc0), = motion
            u0, u1 = (m0 * acc0 + c0 * v0 - g0[r0]) / b1[r0], 0.0
        else:
            # The two prescribed rows (x_t, rotation): a 2 x 2 system for u, by Cramer's rule.
            (r0, r1), (m0, m1), (c0, c1) = rows_p, self.mass_p.tolist(), self.damp_p.tolist()
            (_, v0, acc0), (_, v1, acc1) = motion
            h0 = m0 * acc0 + c0 * v0 - g0[r0]
            h1 = m1 * acc1 + c1 * v1 - g0[r1]
            det = b1[r0] * b2[r1] - b2[r0] * b1[r1]
            u0 = (h0 * b2[r1] - b2[r0] * h1) / det
            u1 = (b1[r0] * h1 - h0 * b1[r1]) / det
        self.needed = (u0, u1)
        rows_f = self._rows_f
        out = np.array([g0[r] + b1[r] * u0 + b2[r] * u1 for r in rows_f])
        if not jacobian:
            return out, None
        axes = joint_axes(q[3], q[4], q[5])
        jm = jw[3:].copy()
        jm[0, 2] += a0[1]  # d/dz_t of the applied moment about the femoral origin: (F_y, -F_x, 0)
        jm[1, 2] -= u0
        jg = np.vstack([jw[:3], axes[1] @ jm, axes[2] @ jm])  # (5, 6); the prescribed columns are not needed
        if "rotation" in self.free:
            moment = w[3:] + np.array(a0[3:]) + np.array(a1[3:]) * u0 + np.array(a2[3:]) * u1
            jg[3, 5] += moment @ np.array([-sg, 0.0, -cg])
            jg[4, 5] -= self.k_ie
        if "x_t" in self.free:
            jg[0, 0] -= self.k_ap
        # u moves with the free coordinates through g0's prescribed rows (B taken as constant).
        b = np.array([b1, b2][:len(rows_p)]).T  # (5, prescribed)
        du = -np.linalg.solve(b[rows_p], jg[np.ix_(rows_p, self.qi)])
        return out, jg[np.ix_(rows_f, self.qi)] + b[rows_f] @ du

    def rhs(self, t: float, s) -> np.ndarray:
        self.t_last = t
        nf = self.nf
        g, _ = self.generalized(t, s[:nf], jacobian=False)
        return np.concatenate([s[nf:], (g - self.damp * s[nf:]) / self.mass])

    def jac(self, t: float, s) -> np.ndarray:
        nf = self.nf
        _, jg = self.generalized(t, s[:nf])
        if nf == 5 and not self.prescribed:  # the compiled right-hand side's own assembly (the same bits)
            out = np.empty((10, 10))
            full = np.zeros((5, 6))
            full[:, self.qi] = jg
            state_jacobian(full, self._par, out)
            return out
        out = np.zeros((2 * nf, 2 * nf))
        out[:nf, nf:] = np.eye(nf)
        out[nf:, :nf] = jg / self.mass[:, None]
        out[nf:, nf:] = np.diag(-self.damp / self.mass)
        return out

    def equilibrium(self, t: float = 0.0) -> np.ndarray:
        """The free coordinates in static equilibrium at time t, zero velocity."""
        zr, _, axial = self._inputs(t)
        axial = -axial
        start = {"x_t": self.x0, **{c: m[0] for c, m in zip(self.prescribed, self._motion(t) if self.pi else [],
                                                          strict=True)}}
        q_start = (start["x_t"], 0.0, 0.0, zr, 0.0, start.get("rotation", 0.0))
        q0 = np.array([start.get(c, 0.0) for c in self.free])
        q0[self.free.index("y_t")] = self.backend.static_y(q_start, max(axial, 1.0))

        def res(p: np.ndarray) -> np.ndarray:
            return self.generalized(t, p, jacobian=False)[0]

        def jac(p: np.ndarray) -> np.ndarray:
            return self.generalized(t, p)[1]

        # Forces to 1e-6 of the load, moments to that times a 5 cm lever.
        tol = (1e-6 * max(1.0, axial) + 1e-6) * np.array([0.05 if c in ("adduction", "rotation") else 1.0
                                                           for c in self.free])
        # MINPACK's default first step bound (factor 100), then cautious ones (0.1, 0.01): on a worn
        # insert the light start load sits in a pocket where the tilt stiffness is 1e-5 of the
        # axial, and the bold first step left the pose limits (adduction -18 deg) where 0.1
        # converges; on the default insert worn to 4.6 Mc at k 3.5e-6 (170 N at t = 0) factors 100
        # and 1 leave the limits, 0.1 stalls ("not making good progress") and 0.01 converges.
        why = ""
        for factor in (100.0, 0.1, 0.01):
            try:
                sol = optimize.root(res, q0, jac=jac, method="hybr", options={"xtol": 1e-13, "factor": factor})
            except KneeContactError as e:
                why = str(e)
                continue
            r = res(sol.x)
            if np.all(np.abs(r) <= tol):
                return sol.x
            why = f"{sol.message} (residual {r.tolist()})"
        raise DynamicsError(f"no static equilibrium at t = {t:g} s: {why}")

    def _inputs(self, t: float) -> tuple[float, float, float]:
        zr, _, fax, fay = self._sampler(t)
        return zr, fax, fay

    def _integrate(self, s0: np.ndarray, atol: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """One cycle from state s0 on the output grid with ``dynamics.method``; a backend's or the
        solver's failure becomes a DynamicsError naming the time."""
        dyn = self.dyn
        t_eval = np.linspace(0.0, self.gait.period, round(self.gait.period / dyn.output_step_s) + 1)
        try:
            return _INTEGRATORS[dyn.method](self, s0, t_eval, atol)
        except DynamicsError as e:
            if str(e).startswith("solver "):
                raise
            raise DynamicsError(f"integration stopped near t = {self.t_last:.6g} s: {e}") from None
        except KneeContactError as e:
            raise DynamicsError(f"integration stopped near t = {self.t_last:.6g} s: {e}") from None

    def run(self, initial=None) -> Trajectory:
        """Integrate one cycle from static equilibrium at t = 0 (or ``initial``: the free
        coordinates then their rates)."""
        # BLAS on one thread: a cycle is thousands of small products, which its threads do not
        # speed up, and their spinning between calls was 40 % of the six-DOF surrogate cycle's CPU time.
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._run(initial)

    def _run(self, initial) -> Trajectory:
        dyn, g = self.dyn, self.gait
        cpu0, wall0 = time.process_time(), time.perf_counter()
        nf = self.nf
        if initial is None:
            s0 = np.concatenate([self.equilibrium(0.0), np.zeros(nf)])
        else:
            s0 = np.asarray(initial, float)
        tol_q = {"x_t": dyn.atol_m, "y_t": dyn.atol_m, "z_t": dyn.atol_m, "adduction": dyn.atol_rad,
                 "rotation": dyn.atol_rad}
        tol_v = {"x_t": dyn.atol_m_per_s, "y_t": dyn.atol_m_per_s, "z_t": dyn.atol_m_per_s,
                 "adduction": dyn.atol_rad_per_s, "rotation": dyn.atol_rad_per_s}
        atol = np.array([tol_q[c] for c in self.free] + [tol_v[c] for c in self.free])
        t_out, states, stats = self._integrate(s0, atol)
        integ_evals = self.evaluations
        n = len(t_out)
        zr = np.asarray(g.z_r(t_out))
        q = np.zeros((n, 6))
        q[:, 3] = zr
        for k, i in enumerate(self.qi):
            q[:, i] = states[k]
        vel = {c: states[nf + k] for k, c in enumerate(self.free)}
        tt = np.mod(t_out, g.period)
        for c, i in zip(self.prescribed, self.pi, strict=True):  # the curves and their derivatives
            q[:, i] = g.prescribed[c](tt)
            vel[c] = g.prescribed[c](tt, 1)
        out = self.backend.wrenches(q)
        wr = out.total
        # A planar backend has no F_z, M_x, M_y (NaN); the plane's projection does not use them.
        if not np.all(np.isfinite(wr[:, [0, 1, 5]] if self.dof == 3 else wr)):
            raise DynamicsError(f"backend {self.backend.name} gave a non-finite load on the output grid")
        regions, in_domain, edge = out.regions, out.in_domain, out.edge
        basis = self.backend.edge_basis if edge is not None else EDGE_BASIS_NONE
        self.evaluations += n
        afx, afy = g.applied(t_out)
        applied_ie = np.asarray(g.ie_torque(t_out), float) + np.zeros(n)
        if g.applied_wrench is not None:
            applied = applied_about_origin(np.stack([sp(np.mod(t_out, g.period)) for sp in g.applied_wrench], axis=1),
                                           q[:, 2])
        elif self.prescribed:
            # The needed AP force and IE torque at each output sample, from its recorded contact
            # wrench, and the applied wrench they make with the axial load.
            applied = np.zeros((n, 6))
            afx, applied_ie = np.zeros(n), np.zeros(n)
            for i in range(n):
                qf = [q[i, j] for j in self.qi]
                self._generalized_prescribed(float(t_out[i]), qf, jacobian=False, w6=wr[i])
                afx[i], applied_ie[i] = self.needed
                applied[i] = self._pose(float(t_out[i]), qf, self.needed)[1]
        else:
            if self._tilt is None:
                given = np.stack([afx, afy, np.zeros(n), -afy * self.z_off, applied_ie, np.zeros(n)], axis=1)
            else:
                c, s = self._tilt
                given = np.stack([afx, afy * c, afy * s, -afy * c * self.z_off, applied_ie, np.zeros(n)], axis=1)
            applied = applied_about_origin(given, q[:, 2])
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        info = {
            "backend": self.backend.name,
            "model_hash": getattr(self.backend, "model_hash", ""),
            "model_binding": getattr(self.backend, "model_binding", ""),
            "dof": self.dof, "free": list(self.free),
            "cpu_s": cpu, "wall_s": wall,
            "force_evaluations": self.evaluations,
            "integration_evaluations": integ_evals,
            **stats,
            "solver": dyn.method,
            "samples": n,
            "in_domain": bool(np.all(in_domain)), "in_domain_fraction": float(np.mean(in_domain)),
            **edge_info(edge, basis),
            "initial_state": {c: float(q[0, _Q_INDEX[c]]) for c in FREE if c in self.free or c in self.prescribed},
            "gait": g.source,
            "control": self.control, "prescribed": list(self.prescribed),
        }
        vz = np.asarray(g.z_r(t_out, 1))
        afx, afy = np.asarray(afx, float), np.asarray(afy, float)
        if self.dof == 3:  # the plane's projection: x_t, y_t, flexion and F_x, F_y, M_z
            return Trajectory(t_out, q[:, 0], q[:, 1], zr, vel["x_t"], vel["y_t"], vz, wr[:, 0], wr[:, 1], wr[:, 5],
                              afx, afy, info)
        info["axial_offset_m"] = self.z_off
        info["applied_loads"] = "six-component" if g.applied_wrench is not None else "load line"
        zero = np.zeros(n)
        return Trajectory(t_out, q[:, 0], q[:, 1], zr, vel["x_t"], vel["y_t"], vz,
                          wr[:, 0], wr[:, 1], wr[:, 5], afx, afy, info,
                          z_t=q[:, 2], adduction=q[:, 4], rotation=q[:, 5], fz=wr[:, 2], mx=wr[:, 3], my=wr[:, 4],
                          applied_ie=applied_ie, regions=regions or None,
                          applied=applied,
                          extra_rates=np.stack([vel.get(c, zero) for c in ("z_t", "adduction", "rotation")], axis=1))


_BLAS: list = []


def _blas_controller() -> Any:
    """One threadpoolctl controller for the process, made at the first cycle (on a compiled
    surrogate when the simulation takes its right-hand side, outside the cycle's timing): making
    one scans the loaded libraries (/proc/self/maps), 5-30 ms, up to the whole of a compiled
    surrogate's cycle in a ROS node's process (166 libraries)."""
    if not _BLAS:
        from threadpoolctl import ThreadpoolController

        _BLAS.append(ThreadpoolController())
    return _BLAS[0]


_FREE_ROW = {"x_t": 0, "y_t": 1, "z_t": 2, "adduction": 3, "rotation": 4}


def _solve_ivp(sim: GaitSimulation, s0: np.ndarray, t_eval: np.ndarray, atol: np.ndarray):
    dyn = sim.dyn
    sol = solve_ivp(sim.rhs, (t_eval[0], t_eval[-1]), s0, method=dyn.method, t_eval=t_eval, jac=sim.jac,
                    rtol=dyn.rtol, atol=atol, max_step=dyn.max_step_s)
    if sol.status != 0:
        raise DynamicsError(f"solver {dyn.method} failed at t = {sol.t[-1]:.6g} s: {sol.message}")
    return sol.t, sol.y, {"rhs_calls": int(sol.nfev), "jacobian_calls": int(sol.njev),
                          "solver_status": int(sol.status), "solver_message": str(sol.message)}


def _lsoda(sim: GaitSimulation, s0: np.ndarray, t_eval: np.ndarray, atol: np.ndarray):
    """ODEPACK's LSODA (scipy.integrate.odeint): BDF while the problem is stiff, Adams
    while it is not, with the analytic Jacobian; the whole output grid in one call.

    (scipy's other compiled BDF, ``ode``/VODE, reads a full Jacobian transposed in scipy
    1.17 -- scipy issue 24933 -- so it is not offered.)
    """
    dyn = sim.dyn
    states, info = odeint(sim.rhs, s0, t_eval, Dfun=sim.jac, tfirst=True, rtol=dyn.rtol, atol=atol,
                          hmax=dyn.max_step_s, mxstep=1_000_000, full_output=True, printmessg=False)
    if info["message"] != "Integration successful.":
        bad = int(np.argmax(info["tcur"] < t_eval[1:] - 1e-12)) if np.any(info["tcur"] < t_eval[1:] - 1e-12) else -1
        raise DynamicsError(f"solver LSODA failed near t = {info['tcur'][bad]:.6g} s: {info['message']}")
    modes = np.asarray(info["mused"])
    return t_eval, states.T, {"rhs_calls": int(info["nfe"][-1]), "jacobian_calls": int(info["nje"][-1]),
                              "solver_status": 0, "solver_message": str(info["message"]),
                              "stiff_fraction": float(np.mean(modes == 2))}


_INTEGRATORS = {"BDF": _solve_ivp, "Radau": _solve_ivp, "LSODA": _lsoda}


def simulation(backend: ContactBackend, gait: Gait, dyn: DynamicsConfig,
               insert_width: float | Callable[[], float] | None = None) -> GaitSimulation:
    """The cycle of ``dyn.dof``: six-DOF (6) or its planar restriction (3). A six-DOF cycle needs
    the insert's medio-lateral width (m), for the axial load line's medial offset: a number, or a
    function that gives it (asked only then)."""
    if dyn.dof == 6 and callable(insert_width):
        insert_width = insert_width()
    return GaitSimulation(backend, gait, dyn, insert_width if dyn.dof == 6 else None)


def simulate(backend: ContactBackend, gait: Gait, dyn: DynamicsConfig,
             insert_width: float | Callable[[], float] | None = None) -> Trajectory:
    """Integrate one cycle (``dyn.dof`` 3 or 6, :func:`simulation`); raises DynamicsError with
    the solver's message on failure."""
    return simulation(backend, gait, dyn, insert_width).run()


