"""The six-DOF surrogate: the Hertzian form per condyle, over the condyle's own pose.

Each contact region (condyle) c has a reference point on the flexion axis at its centre,
``P_c = (0, 0, z_c)`` in the femoral frame (z_c: the middle of the region's z range), which
the pose puts at ``C_c = R(flexion, adduction, rotation) P_c + t`` in the insert frame::

    C_x = x_t + z_c cos(adduction) sin(rotation)     (the condyle's AP position)
    C_y = y_t - z_c sin(adduction)                   (its approach: the adduction lever)
    C_z = z_t + z_c cos(adduction) cos(rotation)     (its ML position)

The condyle's axial force is the paper's form along its approach,
``F_y,c = k_c (y_max,c - C_y)^n_c``, and the rest of its wrench follows through ratio and
arm fields, ``(F_x, F_z) = (ratio_x, ratio_z) F_y,c`` and ``M = (arm_x, arm_y, arm_z) F_y,c``
(about the femoral origin). The fields depend on the condyle's inputs
``s_c = (C_x, C_z - z_c, flexion, adduction, rotation)``. The approach takes up adduction's
lever across the condyles, but not all of adduction: a condyle off the centre of its dish
contacts up the dish's side, and tilting it there changes its load by ~12 %/deg at
1.4 mm off-centre (docs/design.md, section 5b), so adduction stays an input.

==========  ===============================================  ==================
field       meaning                                          transform fitted
==========  ===============================================  ==================
``log_f``   F_y,c at the reference penetration d_ref          log(k d_ref^n)
``n``       exponent n                                       n
``y_max``   contact onset of C_y (m)                         y_max
``ratio_x`` F_x / F_y of the condyle                         ratio_x
``ratio_z`` F_z / F_y                                        ratio_z
``arm_x``   M_x / F_y (m), about the femoral origin          arm_x
``arm_y``   M_y / F_y (m)                                    arm_y
``arm_z``   M_z / F_y (m)                                    arm_z
==========  ===============================================  ==================

The wrench is the sum over the condyles, with its analytic 6 x 6 Jacobian: the fields'
gradients through ds_c/dq and the approach's dC_y/dq. The fields are of one family per
surrogate: Kriging (fitted in the adaptive design's loop), or poly-Fourier (two quartic pieces
joined by a smooth step across a line in (C_x, flexion), :data:`CONDYLE_STEP_AXES`, fitted once
on the final design); a model directory holds both.

The planar surrogate is this one's restriction to the plane (z_t = adduction = rotation = 0):
there a condyle's inputs reduce to (C_x, flexion) = (x_t, flexion) and its approach to y_t, and
its fields ratio_x and arm_z are the planar ratio and arm. It is fitted per condyle in the same
way, over those two inputs, with its own design section (``surrogate``) and both families; the
two share the fitting code (:class:`~knee_contact.surrogate.fields.Kriging`), the
one evaluator of its fields (:class:`~knee_contact.surrogate.evaluate.KrigingStack`, a block per
condyle), the Hertz fit, the engine and the model-file format.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..packed import Pack
from ..pose import POSE6, check_pose, refuse_pose
from ..wrench import RegionWrench, Wrench, WrenchBatch
from .evaluate import (
    KrigingStack,
    PolyFourierStack,
    condyle_kernel,
    condyle_polyfourier_kernel,
    condyle_work_size,
    rhs6_kriging,
    rhs6_polyfourier,
)
from .fields import Kriging, PolyFourier, SurrogateError
from .model import (
    D_REF,
    LOAD_MARGIN,
    EdgeLimits,
    solve_static_y,
)

# Writes a pose's six doubles into a work pack's pose row (the hot path's).
_PUT_POSE = struct.Struct("6d").pack_into

CONDYLE_FIELDS = ("log_f", "n", "y_max", "ratio_x", "ratio_z", "arm_x", "arm_y", "arm_z")
CONDYLE_INPUTS = ("c_x", "c_z_offset", "flexion", "adduction", "rotation")
# The inputs a poly-Fourier field's step runs across: (C_x, flexion), as the planar (x_t, flexion).
CONDYLE_STEP_AXES = (0, 2)
# Pose box coordinates (x_t, z_t, flexion, adduction, rotation): indices into the pose q.
BOX_COORDS = (0, 2, 3, 4, 5)
BOX_NAMES = ("x_t", "z_t", "flexion", "adduction", "rotation")
BOX_UNITS = ("m", "m", "rad", "rad", "rad")


@dataclass(frozen=True)
class PoseBoxDomain:
    """The sampled domain: the pose box ``lo``/``hi`` (5,) over :data:`BOX_NAMES` (SI units),
    the heaviest load per condyle of the design (N), and per condyle where its design saw edge
    contact (``edge``: :class:`~knee_contact.surrogate.model.EdgeLimits` over the condyle's
    scaled inputs; None for a model built before that was recorded)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    fy_max: dict[str, float]
    edge: dict[str, EdgeLimits] | None = field(default=None, compare=False)

    def contains(self, q: np.ndarray) -> np.ndarray:
        """Poses q (n, 6) inside the box (n,) bool."""
        q = np.atleast_2d(q)
        eps = 1e-12
        inside = np.ones(len(q), bool)
        for k, i in enumerate(BOX_COORDS):
            inside &= (q[:, i] >= self.lo[k] - eps) & (q[:, i] <= self.hi[k] + eps)
        return inside

    def fy_limit(self, region: str) -> float:
        return (1.0 + LOAD_MARGIN) * self.fy_max[region]


def condyle_inputs(q: np.ndarray, z_c: float) -> tuple[np.ndarray, np.ndarray]:
    """Condyle inputs s (n, 5) = (C_x, C_z - z_c, flexion, adduction, rotation) and the
    approach C_y (n,) at poses q (n, 6)."""
    q = np.atleast_2d(np.asarray(q, float))
    ca, sa = np.cos(q[:, 4]), np.sin(q[:, 4])
    cr, sr = np.cos(q[:, 5]), np.sin(q[:, 5])
    s = np.stack([q[:, 0] + z_c * ca * sr, q[:, 2] + z_c * (ca * cr - 1.0), q[:, 3], q[:, 4], q[:, 5]], axis=1)
    return s, q[:, 1] - z_c * sa


@dataclass(frozen=True)
class Condyle:
    """One condyle's part of a six-DOF model: z_c (m) of its reference point, its fields' models
    of one family in :data:`CONDYLE_FIELDS` order (Kriging: one design, one theta), and the
    scaling of its inputs s (5,) to the fit's u = (s - centre) / half."""

    z_c: float
    models: tuple[Kriging, ...] | tuple[PolyFourier, ...]
    centre: np.ndarray
    half: np.ndarray


def condyle_stack(condyles: list[Condyle], gradient: bool = True) -> KrigingStack | PolyFourierStack:
    """The condyles' fields as one evaluator of their family: a :class:`KrigingStack` (a block per
    condyle; with the derivatives by every input unless not ``gradient``) or a
    :class:`PolyFourierStack` (its kernel gives the derivatives when asked)."""
    for c in condyles:
        m0 = c.models[0] if c.models else None
        dim = m0.dim if isinstance(m0, PolyFourier) else (m0.x.shape[1] if m0 is not None else 0)
        if len(c.models) != len(CONDYLE_FIELDS) or dim != len(CONDYLE_INPUTS):
            raise SurrogateError(f"a six-DOF condyle has {len(CONDYLE_FIELDS)} fields over "
                                 f"{len(CONDYLE_INPUTS)} inputs, got {len(c.models)} over {dim}")
    if all(isinstance(m, PolyFourier) for c in condyles for m in c.models):
        return PolyFourierStack([c.models for c in condyles], np.stack([c.centre for c in condyles]),
                                np.stack([c.half for c in condyles]))
    if not all(isinstance(m, Kriging) for c in condyles for m in c.models):
        raise SurrogateError("the condyles of a six-DOF surrogate need the fields of one family")
    axes = range(len(CONDYLE_INPUTS)) if gradient else ()
    return KrigingStack([c.models for c in condyles], np.stack([c.centre for c in condyles]),
                        np.stack([c.half for c in condyles]), tuple(axes))


def sum_regions(parts) -> np.ndarray:
    """The sum of per-region arrays one region after the other from zero: the order in which the
    compiled kernel sums the condyles too, and its consumers (the ROS service) use, so totals
    agree to the bit."""
    total = np.zeros_like(parts[0])
    for p in parts:
        total = total + p
    return total


class _KernelOut(NamedTuple):
    """:meth:`Surrogate6._kernel`'s arrays at n poses over c condyles."""

    s: np.ndarray  # (n, c, 5) the condyles' inputs
    val: np.ndarray  # (n, c, 8) their fields
    grad: np.ndarray | None  # (n, c, 8, 5) d/ds, with the Jacobian
    w: np.ndarray  # (n, c, 6) their wrenches
    jac: np.ndarray | None  # (n, c, 6, 6), with the Jacobian
    total: np.ndarray  # (n, 6)
    total_jac: np.ndarray | None  # (n, 6, 6), with the Jacobian


class Surrogate6:
    """The six-DOF surrogate of one model directory, one family (Kriging or poly-Fourier, as
    its condyles' fields are; :func:`~knee_contact.surrogate.files.load_surrogate`)."""

    dof = 6

    def __init__(self, domain: PoseBoxDomain, condyles: dict[str, Condyle], model_hash: str = "",
                 content_hash: str = "", binding_hash: str = "", pose_limits: tuple | None = None):
        self.domain = domain
        self.condyles = condyles
        self.names = tuple(condyles)
        self.model_hash, self.content_hash, self.binding_hash = model_hash, content_hash, binding_hash
        self.pose_limits = pose_limits
        self.stack = condyle_stack(list(condyles.values()))
        self.family = "polyfourier" if isinstance(self.stack, PolyFourierStack) else "kriging"
        self._compiled = condyle_polyfourier_kernel if self.family == "polyfourier" else condyle_kernel
        self._zc = np.array([c.z_c for c in condyles.values()])
        self._zc_list = self._zc.tolist()
        # The kernel's model arrays as one pack (knee_contact/packed.py, in the order of
        # evaluate.py's model packs), and one pose's work pack per Jacobian flag with its whole call.
        self._model = Pack([self._zc, *self.stack.arrays(), D_REF])
        self._one = {flag: self._work(np.zeros((1, 6)), flag) for flag in (False, True)}
        self._answer = self._answering(self._one, None)  # wrench's, on one pose's kept arrays
        self._kernel(np.zeros((1, 6)), True)  # compile (or load from numba's cache) the kernel now

    def _buffers(self, n: int, jacobian: bool) -> list[np.ndarray]:
        """The kernel's output arrays for n poses: s, cy, val, grad, w, jac, total, total_jac, and its
        scratch."""
        st, nc = self.stack, len(self._zc)
        nf, na = st.nfields, len(st.axes)
        return [np.empty((n, nc, na)), np.empty((n, nc)), np.empty((n, nc, nf)),
                np.empty((n, nc, nf, na) if jacobian else (1, 1, 1, 1)), np.empty((n, nc, 6)),
                np.empty((n, nc, 6, 6) if jacobian else (1, 1, 6, 6)), np.empty((n, 6)),
                np.empty((n, 6, 6) if jacobian else (1, 6, 6)), np.empty(condyle_work_size(st))]

    def _work(self, q: np.ndarray, jacobian: bool, box: np.ndarray | None = None) -> Pack:
        """The kernel's work pack at poses q (n, 6): q, then :meth:`_buffers`, then the pose box
        (6, 2) the kernel refuses poses outside of, and NaN poses (default: no box, (0, 2))."""
        return Pack([q, *self._buffers(len(q), jacobian), np.zeros((0, 2)) if box is None else box])

    def _answering(self, packs: dict[bool, Pack], limits: tuple | None) -> Callable[..., Wrench]:
        """:meth:`wrench` on one pose's work packs (per Jacobian flag), refusing a pose outside
        ``limits`` (``contact.pose_limits.si()``, the packs' box) or not finite, if given, with a
        :class:`~knee_contact.errors.ContactError` that names the coordinate. Without ``detail``
        the compiled kernel tests the box (twelve comparisons in Python cost ~0.3 us against a
        poly-Fourier pose's ~2.5 us), and struct writes the pose's six doubles into its row
        (~0.2 us against numpy's ~0.45 us for a tuple; struct.error for a pose of another length)."""
        hot = {flag: (memoryview(w.views[0][0]).cast("B"), (flag, *self._model.args, *w.args), w.views[7][0],
                      w.views[8][0] if flag else None) for flag, w in packs.items()}
        fn, detailed, put = self._compiled, self._detailed, _PUT_POSE

        def wrench(q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
            if not detail:
                row, call, total, total_jac = hot[jacobian]
                put(row, 0, *q)
                if fn(*call):
                    refuse_pose(q, limits)
                return Wrench(total.copy(), total_jac.copy() if jacobian else None)
            if limits is not None:
                check_pose(q, limits, POSE6)
            return detailed(q, jacobian)

        return wrench

    def _kernel(self, q: np.ndarray, jacobian: bool) -> _KernelOut:
        """The condyles' inputs, fields, wrenches and their total at poses q (n, 6), with the
        Jacobians if ``jacobian``: one compiled kernel, for one pose as for a batch. One pose's
        arrays are kept and reused (the hot path; the answers built on them copy what they keep),
        so an instance is not to be shared across threads."""
        q = np.asarray(q, dtype=float)
        if len(q) == 1:
            work = self._one[jacobian]
            work.views[0][...] = q
        else:
            work = self._work(q, jacobian)
        self._compiled(jacobian, *self._model.args, *work.args)
        _, s, _, val, grad, w, jac, total, tjac = work.views[:9]
        if not jacobian:
            return _KernelOut(s, val, None, w, None, total, None)
        return _KernelOut(s, val, grad, w, jac, total, tjac)

    # -- batches
    def evaluate(self, q: np.ndarray, jacobian: bool = True) -> WrenchBatch:
        """Wrenches, Jacobians (unless not ``jacobian``: then None) and per-region wrenches at
        poses q (n, 6)."""
        q = np.atleast_2d(np.asarray(q, float))
        if q.ndim != 2 or q.shape[1] != 6:
            raise SurrogateError(f"poses need shape (n, 6), got {q.shape}")
        regions, rjac, edge = {}, {}, {}
        inside = self.domain.contains(q)
        out = self._kernel(q, jacobian)
        for k, nm in enumerate(self.names):
            fy = out.w[:, k, 1]
            regions[nm] = out.w[:, k].copy()  # copies: one pose's arrays are the kernel's, reused
            inside &= fy <= self.domain.fy_limit(nm)
            if self.domain.edge is not None:
                edge[nm] = self._edge_exceeded(nm, out.s[:, k], fy)
                inside &= ~edge[nm]
            if out.jac is not None:
                rjac[nm] = out.jac[:, k].copy()
        edge_known = edge if self.domain.edge is not None else None  # None: built before edge contact was recorded
        if out.total_jac is None:
            return WrenchBatch(out.total.copy(), regions, inside, edge_known)
        return WrenchBatch(out.total.copy(), regions, inside, edge_known, out.total_jac.copy(), rjac)

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        """:meth:`evaluate` at poses q (n, 6) without the Jacobians: the protocol's batch."""
        return self.evaluate(q, jacobian=False)

    def _edge_exceeded(self, nm: str, s: np.ndarray, fy: np.ndarray) -> np.ndarray:
        """(n,) bool: condyle ``nm``'s F_y (n,) at its inputs s (n, 5) above its design's edge limits."""
        lim = (self.domain.edge or {}).get(nm)
        if lim is None:
            return np.zeros(len(fy), bool)
        cd = self.condyles[nm]
        return lim.exceeded((s - cd.centre) / cd.half, fy)

    # -- one pose (the dynamics' hot path)
    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        """The answer at one pose: the total wrench (6,), with ``jacobian`` its 6 x 6 Jacobian (the
        total the same bits either way), with ``detail`` each condyle's wrench (its Jacobian too
        with ``jacobian``; no pressure field: centres of pressure, areas, peaks NaN), its edge
        contact (above its design's edge limits) and in_domain: :meth:`evaluate`'s kernel at one
        pose (the same bits), without its batch bookkeeping (the dynamics' hot path)."""
        return self._answer(q, jacobian, detail)

    def _detailed(self, q: tuple[float, ...], jacobian: bool) -> Wrench:
        """:meth:`wrench` with ``detail``."""
        qa = np.array((q,), dtype=float)
        out = self._kernel(qa, jacobian)
        tjac = out.total_jac[0].copy() if out.total_jac is not None else None
        rw, rj = out.w[0], out.jac[0] if out.jac is not None else None
        edge = None
        if self.domain.edge is not None:
            edge = {nm: self._edge_exceeded(nm, out.s[:, k], out.w[:, k, 1]) for k, nm in enumerate(self.names)}
        nan3 = np.full(3, math.nan)
        regions = {nm: RegionWrench(rw[k, :3].copy(), rw[k, 3:].copy(), nan3.copy(), math.nan, math.nan,
                                    rj[k].copy() if rj is not None else None, math.nan,
                                    bool(edge[nm][0]) if edge is not None else False)
                   for k, nm in enumerate(self.names)}
        inside = bool(self.domain.contains(qa)[0]) and all(rw[k, 1] <= self.domain.fy_limit(nm)
                                                            for k, nm in enumerate(self.names))
        inside = inside and not (edge is not None and any(bool(f[0]) for f in edge.values()))
        return Wrench(out.total[0].copy(), tjac, regions, inside)

    def refusing(self, limits: tuple) -> Callable[..., Wrench]:
        """:meth:`wrench`, refusing a pose outside ``limits`` (``contact.pose_limits.si()``) or not
        finite (:meth:`_answering`, the kernel testing the box): the backends' answer on a
        six-DOF surrogate."""
        box = np.array([lim[1] for lim in limits], dtype=float)
        return self._answering({flag: self._work(np.zeros((1, 6)), flag, box) for flag in (False, True)}, limits)

    def compiled_rhs(self) -> tuple:
        """(function, model pack's arguments, work entries) of the six-DOF cycle's right-hand side
        fused with this surrogate's kernel (:func:`~knee_contact.surrogate.evaluate.rhs6_kriging`,
        ``rhs6_polyfourier``): the dynamics pack these work arrays (q, the outputs, the scratch
        and no box: the right-hand side tests the pose limits itself) and
        their own run entries; the wrench it computes is :meth:`wrench`'s, to the bit.
        GaitSimulation compiles it (or loads it from numba's cache) when it takes it, before a
        cycle's timing."""
        fn = rhs6_polyfourier if self.family == "polyfourier" else rhs6_kriging
        return fn, self._model.args, self._work(np.zeros((1, 6)), True).views

    def wrench_regions(self, q: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Per-region wrenches (c, 6) and Jacobians (c, 6, 6) at one pose, in :attr:`names`'
        order; :meth:`wrench` is their :func:`sum_regions`."""
        return self._regions(q)

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        """y_t (m) at which the condyles together carry ``load`` (N) at the rest of pose q
        (:func:`~knee_contact.surrogate.model.solve_static_y`, from the first condyle's onset)."""
        qa = np.array(q, float)[None, :]
        val = self._kernel(qa, False).val
        onset = max(float(val[0, k, 2]) + zc * math.sin(q[4]) for k, zc in enumerate(self._zc_list))
        qq = list(q)

        def fy(y: float) -> tuple[float, float]:
            qq[1] = y
            a = self.wrench(tuple(qq), jacobian=True, detail=False)
            return float(a.total[1]), float(a.jacobian[1, 1])

        return solve_static_y(load, onset, fy, str(tuple(q)))

    def _regions(self, q: tuple[float, ...], jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Per-region wrenches (c, 6) and Jacobians (c, 6, 6) (None unless ``jacobian``) at one
        pose: :meth:`evaluate`'s kernel (the same bits)."""
        out = self._kernel(np.array((q,), dtype=float), jacobian)
        return out.w[0].copy(), out.jac[0].copy() if out.jac is not None else None

    def check_pose(self, q) -> None:
        """Refuse NaN, infinite and (given the configuration's limits) out-of-limit poses."""
        check_pose(q, self.pose_limits, POSE6)


__all__ = ["CONDYLE_FIELDS", "CONDYLE_STEP_AXES", "Condyle", "PoseBoxDomain", "Surrogate6", "condyle_inputs",
           "condyle_stack"]
