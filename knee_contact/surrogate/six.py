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
gradients (Kriging) through ds_c/dq and the approach's dC_y/dq.

Why not the planar surrogate restricted: the planar family is kept as it is (its fields
are over (x_t, flexion) of the whole joint, and its models, hashes and figures stay valid);
the six-DOF family is per condyle, with its own design section (``surrogate6``) and model
files, and the two share the fitting code (:class:`~knee_contact.surrogate.fields.Kriging`),
the Hertz fit, the engine and the model-file format.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ContactError
from ..pose import POSE6, check_pose
from ..wrench import RegionWrench, Wrench, WrenchBatch
from .fields import Kriging, SurrogateError
from .model import (
    D_REF,
    LOAD_MARGIN,
    EdgeLimits,
)

CONDYLE_FIELDS = ("log_f", "n", "y_max", "ratio_x", "ratio_z", "arm_x", "arm_y", "arm_z")
CONDYLE_INPUTS = ("c_x", "c_z_offset", "flexion", "adduction", "rotation")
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


def _input_jacobian(q: np.ndarray, z_c: float) -> tuple[np.ndarray, np.ndarray]:
    """ds/dq (n, 5, 6) and dC_y/dq (n, 6) of :func:`condyle_inputs`."""
    n = len(q)
    ca, sa = np.cos(q[:, 4]), np.sin(q[:, 4])
    cr, sr = np.cos(q[:, 5]), np.sin(q[:, 5])
    ds = np.zeros((n, 5, 6))
    ds[:, 0, 0] = 1.0
    ds[:, 0, 4] = -z_c * sa * sr
    ds[:, 0, 5] = z_c * ca * cr
    ds[:, 1, 2] = 1.0
    ds[:, 1, 4] = -z_c * sa * cr
    ds[:, 1, 5] = -z_c * ca * sr
    ds[:, 2, 3] = 1.0
    ds[:, 3, 4] = 1.0
    ds[:, 4, 5] = 1.0
    dy = np.zeros((n, 6))
    dy[:, 1] = 1.0
    dy[:, 4] = -z_c * ca
    return ds, dy


class CondyleStack:
    """One condyle's eight Kriging fields (one design, one theta) evaluated together.

    Inputs are scaled as u = (s - centre) / half. With r_j = exp(-sum_d theta_d (u_d - U_jd)^2):
    field = mean + std (f(u)^T beta + r^T gamma), and d field / du_d = std (f_d(u)^T beta
    + 2 theta_d r^T (gamma U_d) - 2 theta_d u_d r^T gamma). The products are one matrix
    product with pre-scaled weights over [r, monomials] (physical units, per unit of s).
    """

    def __init__(self, models: list[Kriging], centre: np.ndarray, half: np.ndarray):
        k0 = models[0]
        for k in models[1:]:
            if not (np.array_equal(k.x, k0.x) and np.array_equal(k.theta, k0.theta)):
                raise SurrogateError("a condyle's kriging fields must share their points and length scales")
        self.centre, self.half = np.asarray(centre, float), np.asarray(half, float)
        xt, th = k0.x, k0.theta  # (m, dim), (dim,)
        m, dim = xt.shape
        self.theta = th
        self.exps = k0.exps
        self.deg = int(self.exps.sum(axis=1).max())
        gamma = np.stack([k.gamma for k in models], axis=1)  # (m, f)
        beta = np.stack([k.beta for k in models], axis=1)  # (p, f)
        self.mean = np.array([k.mean for k in models])
        self.std = np.array([k.std for k in models])
        nf = len(models)
        self.nf = nf
        # Exponent of r_j as one product: features [u_1^2 .. u_dim^2, u_1 .. u_dim, 1].
        self.w_exp = np.ascontiguousarray(np.hstack([np.tile(-th, (m, 1)), 2.0 * th * xt,
                                                     -(xt**2) @ th[:, None]]))
        p = len(self.exps)
        ds = 1.0 / self.half  # du/ds
        w = np.zeros((m + p, nf * (2 + dim)))
        w[:m, :nf] = gamma
        w[m:, :nf] = beta
        w[:m, nf:2 * nf] = gamma
        dcoef = _derivative_coefficients(beta, self.exps)
        for d in range(dim):
            cols = slice((2 + d) * nf, (3 + d) * nf)
            w[:m, cols] = 2.0 * th[d] * gamma * xt[:, d:d + 1] * ds[d]
            w[m:, cols] = dcoef[d] * ds[d]
        w[:, : nf] *= self.std
        w[:, nf:] *= np.tile(self.std, 1 + dim)
        const = [tuple(e) for e in self.exps.tolist()].index((0,) * dim)
        w[m + const, :nf] += self.mean
        self.w_t = np.ascontiguousarray(w.T)
        self.two_theta_ds = 2.0 * th * ds  # for -2 theta_d u_d S0, per unit of s
        self.m, self.p, self.dim = m, p, dim
        # Monomials from a power table: flat indices of u_d^e_d in the (dim, deg + 1) table.
        self.pidx = [d * (self.deg + 1) + self.exps[:, d] for d in range(dim)]

    def __call__(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fields (n, f) and their gradients d/ds (n, f, dim) at condyle inputs s (n, dim)."""
        u = (np.atleast_2d(s) - self.centre) / self.half
        n = len(u)
        feat = np.hstack([u * u, u, np.ones((n, 1))])
        arg = feat @ self.w_exp.T  # (n, m)
        np.maximum(arg, -60.0, out=arg)  # exp(-60) of a weight is negligible, and keeps exp fast
        r = np.exp(arg)
        pw = np.ones((n, self.dim, self.deg + 1))
        if self.deg:
            pw[:, :, 1:] = u[:, :, None]
            np.cumprod(pw[:, :, 1:], axis=2, out=pw[:, :, 1:])
        pw = pw.reshape(n, -1)
        mono = pw[:, self.pidx[0]]
        for idx in self.pidx[1:]:
            mono = mono * pw[:, idx]
        t = np.hstack([r, mono]) @ self.w_t.T  # (n, f (2 + dim))
        nf = self.nf
        val = t[:, :nf]
        s0 = t[:, nf:2 * nf]
        grad = t[:, 2 * nf:].reshape(n, self.dim, nf) - (self.two_theta_ds * u)[:, :, None] * s0[:, None, :]
        return val, grad.transpose(0, 2, 1)


def _derivative_coefficients(beta: np.ndarray, exps: np.ndarray) -> list[np.ndarray]:
    """Per input d, the coefficients (p, f) of d/du_d of sum_k beta_k u^e_k on the same
    monomials (a total-degree set is closed under differentiation)."""
    index = {tuple(int(v) for v in e): k for k, e in enumerate(exps)}
    out = []
    for d in range(exps.shape[1]):
        c = np.zeros_like(beta)
        for k, e in enumerate(exps):
            up = list(int(v) for v in e)
            up[d] += 1
            src = index.get(tuple(up))
            if src is not None:
                c[k] = up[d] * beta[src]
        out.append(c)
    return out


def sum_regions(parts) -> np.ndarray:
    """The sum of per-region arrays one region after the other from zero: the one order both
    of the surrogate's paths and its consumers (the ROS service) use, so totals agree to the bit."""
    total = np.zeros_like(parts[0])
    for p in parts:
        total = total + p
    return total


def _exp(v: float) -> float:
    """math.exp, infinite where it overflows (far outside the domain), as numpy's exp gives it."""
    try:
        return math.exp(v)
    except OverflowError:
        return math.inf


class _HotPath:
    """:meth:`Surrogate6.wrench` for the dynamics: one pose, all condyles in a few array
    operations (each numpy call costs ~1 us here, so the count of calls is what matters)."""

    def __init__(self, condyles: list[tuple[float, CondyleStack]]):
        self.zc = np.array([zc for zc, _ in condyles])
        self.stacks = [st for _, st in condyles]
        st0 = self.stacks[0]
        self.dim, self.deg, self.nf = st0.dim, st0.deg, st0.nf
        if self.dim != len(CONDYLE_INPUTS) or self.nf != len(CONDYLE_FIELDS):
            raise SurrogateError(f"a six-DOF condyle has {len(CONDYLE_FIELDS)} fields over "
                                 f"{len(CONDYLE_INPUTS)} inputs, got {self.nf} over {self.dim}")
        for st in self.stacks[1:]:
            if (st.dim, st.deg, st.nf) != (self.dim, self.deg, self.nf) or not np.array_equal(st.exps, st0.exps):
                raise SurrogateError("the condyles' kriging fields must have the same trend")
        nc = len(condyles)
        self.centre = np.stack([st.centre for st in self.stacks])  # (c, dim)
        self.inv = 1.0 / np.stack([st.half for st in self.stacks])
        self.tt = np.stack([st.two_theta_ds for st in self.stacks])  # (c, dim)
        # Flat indices of u_{c,d}^e into the (c, dim, deg + 1) power table, per monomial.
        k = self.deg + 1
        self.pidx = [(np.arange(nc)[:, None] * self.dim * k + d * k + st0.exps[:, d][None, :]).ravel()
                     for d in range(self.dim)]
        self.m = [st.m for st in self.stacks]
        self.p = st0.p
        self.z = [np.empty(st.m + st.p) for st in self.stacks]
        self.w_exp = [st.w_exp for st in self.stacks]
        # The values' rows and the gradients' rows as two products, so that a value is the same
        # product (and the same bits) whether or not the Jacobian is asked for.
        self.w_val = [np.ascontiguousarray(st.w_t[: st.nf]) for st in self.stacks]
        self.w_grad = [np.ascontiguousarray(st.w_t[st.nf:]) for st in self.stacks]
        self.ones = np.ones((nc, 1))
        self.pw = np.ones((nc, self.dim, k))
        self._scal = [(float(zc), tuple(self.centre[c].tolist()), tuple(self.inv[c].tolist()))
                      for c, zc in enumerate(self.zc)]

    def _monomials(self, u: np.ndarray) -> np.ndarray:
        """The trend's monomials (c, p) at scaled inputs u (c, dim), from a power table."""
        pw = self.pw
        pw[:, :, 1:] = u[:, :, None]
        np.cumprod(pw[:, :, 1:], axis=2, out=pw[:, :, 1:])
        flat = pw.ravel()
        mono = flat[self.pidx[0]]
        for idx in self.pidx[1:]:
            mono *= flat[idx]
        return mono.reshape(len(u), -1)

    def _values(self, q: tuple[float, ...]) -> np.ndarray:
        """Per-region wrenches (c, 6) alone: the same products as with the Jacobian (the same
        bits), the few scalars around them in plain floats."""
        x, y, z, fl, a, r = q
        ca, sa, cr, sr = math.cos(a), math.sin(a), math.cos(r), math.sin(r)
        rows = []
        for zc, (c0, c1, c2, c3, c4), (i0, i1, i2, i3, i4) in self._scal:
            rows.append(((x + zc * (ca * sr) - c0) * i0, (z + zc * (ca * cr - 1.0) - c1) * i1, (fl - c2) * i2,
                         (a - c3) * i3, (r - c4) * i4))
        u = np.array(rows)
        mono = self._monomials(u)
        out = []
        for c, (zc, _, _) in enumerate(self._scal):
            zz, m = self.z[c], self.m[c]
            u0, u1, u2, u3, u4 = rows[c]
            np.dot(self.w_exp[c], np.array([u0 * u0, u1 * u1, u2 * u2, u3 * u3, u4 * u4, u0, u1, u2, u3, u4, 1.0]),
                   out=zz[:m])
            np.maximum(zz[:m], -60.0, out=zz[:m])
            np.exp(zz[:m], out=zz[:m])
            zz[m:] = mono[c]
            logf, n, ymax, rx, rz, ax, ay, az = (self.w_val[c] @ zz).tolist()
            d = ymax - (y - zc * sa)
            if d <= 0.0:
                out.append((0.0,) * 6)
                continue
            fy = _exp(logf + n * math.log(d * (1.0 / D_REF)))
            out.append((rx * fy, fy, rz * fy, ax * fy, ay * fy, az * fy))
        return np.array(out)

    def __call__(self, q: tuple[float, ...], jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Per-region wrenches (c, 6) and Jacobians (c, 6, 6) (None unless ``jacobian``) at one pose."""
        if not jacobian:
            return self._values(q), None
        x, y, z, fl, a, r = q
        ca, sa, cr, sr = math.cos(a), math.sin(a), math.cos(r), math.sin(r)
        zc = self.zc
        nf, dim, nc = self.nf, self.dim, len(zc)
        s = np.empty((nc, dim))
        s[:, 0] = x + zc * (ca * sr)
        s[:, 1] = z + zc * (ca * cr - 1.0)
        s[:, 2], s[:, 3], s[:, 4] = fl, a, r
        u = (s - self.centre) * self.inv
        feat = np.hstack([u * u, u, self.ones])
        mono = self._monomials(u)
        val = np.empty((nc, nf))
        t = np.empty((nc, nf * (1 + dim)))
        for c in range(nc):
            zz, m = self.z[c], self.m[c]
            np.dot(self.w_exp[c], feat[c], out=zz[:m])
            np.maximum(zz[:m], -60.0, out=zz[:m])
            np.exp(zz[:m], out=zz[:m])
            zz[m:] = mono[c]
            np.dot(self.w_val[c], zz, out=val[c])
            np.dot(self.w_grad[c], zz, out=t[c])
        d = val[:, 2] - (y - zc * sa)
        touch = d > 0.0
        if not touch.any():
            return np.zeros((nc, 6)), np.zeros((nc, 6, 6))
        dd = np.where(touch, d, 1.0)
        # math's log and exp, as in _values (numpy's may differ from them in the last bit).
        lr = np.array([math.log(v * (1.0 / D_REF)) for v in dd.tolist()])
        fy = np.array([_exp(f + n * v) if t else 0.0
                       for f, n, v, t in zip(val[:, 0].tolist(), val[:, 1].tolist(), lr.tolist(), touch.tolist(),
                                             strict=True)])
        g = np.empty((nc, 6))
        g[:, 0], g[:, 1], g[:, 2:] = val[:, 3], 1.0, val[:, 4:8]
        grad = t[:, nf:].reshape(nc, dim, nf) - (self.tt * u)[:, :, None] * t[:, None, :nf]  # (c, dim, f)
        dfy_dd = fy * val[:, 1] / dd
        dfs = fy[:, None] * (grad[:, :, 0] + lr[:, None] * grad[:, :, 1]) + dfy_dd[:, None] * grad[:, :, 2]  # (c, dim)
        # ds/dq and dC_y/dq (c, dim, 6): the nonzero entries.
        ds = np.zeros((nc, dim, 6))
        ds[:, 0, 0] = 1.0
        ds[:, 0, 4] = -zc * (sa * sr)
        ds[:, 0, 5] = zc * (ca * cr)
        ds[:, 1, 2] = 1.0
        ds[:, 1, 4] = -zc * (sa * cr)
        ds[:, 1, 5] = -zc * (ca * sr)
        ds[:, 2, 3] = ds[:, 3, 4] = ds[:, 4, 5] = 1.0
        # One batched product: rows [dF/ds; F dg/ds] (c, 7, dim) times ds/dq (c, dim, 6).
        a7 = np.zeros((nc, 7, dim))
        a7[:, 0] = dfs
        a7[:, 1] = grad[:, :, 3]
        a7[:, 3:] = grad[:, :, 4:8].transpose(0, 2, 1)
        a7[:, 1:] *= fy[:, None, None]
        prod = a7 @ ds  # (c, 7, 6)
        dfq = prod[:, 0]
        dfq[:, 1] -= dfy_dd
        dfq[:, 4] += dfy_dd * zc * ca
        return fy[:, None] * g, g[:, :, None] * dfq[:, None, :] + prod[:, 1:]


class Surrogate6:
    """The six-DOF Kriging surrogate of one model directory (:func:`~knee_contact.surrogate.files.load_surrogate`)."""

    dof = 6
    family = "kriging"

    def __init__(self, domain: PoseBoxDomain, condyles: dict[str, tuple[float, CondyleStack]], model_hash: str = "",
                 content_hash: str = "", binding_hash: str = "", pose_limits: tuple | None = None):
        self.domain = domain
        self.condyles = condyles  # name -> (z_c, stack)
        self.names = tuple(condyles)
        self.model_hash, self.content_hash, self.binding_hash = model_hash, content_hash, binding_hash
        self.pose_limits = pose_limits
        self._hot = _HotPath(list(condyles.values()))

    # -- batches
    def evaluate(self, q: np.ndarray, jacobian: bool = True) -> WrenchBatch:
        """Wrenches, Jacobians (unless not ``jacobian``: then None) and per-region wrenches at
        poses q (n, 6)."""
        q = np.atleast_2d(np.asarray(q, float))
        if q.ndim != 2 or q.shape[1] != 6:
            raise SurrogateError(f"poses need shape (n, 6), got {q.shape}")
        n = len(q)
        regions, rjac, edge = {}, {}, {}
        inside = self.domain.contains(q)
        for nm, (zc, st) in self.condyles.items():
            s, cy = condyle_inputs(q, zc)
            val, grad = st(s)  # (n, f), (n, f, dim)
            logf, nn, ymax = val[:, 0], val[:, 1], val[:, 2]
            d = ymax - cy
            touch = d > 0
            dd = np.where(touch, d, 1.0)
            lr = np.log(dd / D_REF)
            with np.errstate(over="ignore"):  # only far outside the domain (flagged)
                fy = np.where(touch, np.exp(logf + nn * lr), 0.0)
            g = np.stack([val[:, 3], np.ones(n), val[:, 4], val[:, 5], val[:, 6], val[:, 7]], axis=1)  # (n, 6)
            regions[nm] = g * fy[:, None]
            inside &= fy <= self.domain.fy_limit(nm)
            if self.domain.edge is not None:
                edge[nm] = self._edge_exceeded(nm, s, fy)
                inside &= ~edge[nm]
            if not jacobian:
                continue
            dfy_dd = np.where(touch, nn * fy / dd, 0.0)
            ds, dcy = _input_jacobian(q, zc)
            # dF/ds through log_f, n and y_max; dF/dq = dF/ds ds/dq - dF/dd dC_y/dq.
            dfy_ds = fy[:, None] * (grad[:, 0] + lr[:, None] * grad[:, 1]) + dfy_dd[:, None] * grad[:, 2]
            dfy_dq = np.einsum("nk,nkj->nj", dfy_ds, ds) - dfy_dd[:, None] * dcy
            dg_ds = np.zeros((n, 6, grad.shape[2]))
            dg_ds[:, [0, 2, 3, 4, 5]] = grad[:, 3:8]
            rjac[nm] = g[:, :, None] * dfy_dq[:, None, :] + fy[:, None, None] * (dg_ds @ ds)
        edge_known = edge if self.domain.edge is not None else None  # None: built before edge contact was recorded
        if not jacobian:
            return WrenchBatch(sum_regions(list(regions.values())), regions, inside, edge_known)
        return WrenchBatch(sum_regions(list(regions.values())), regions, inside, edge_known,
                           sum_regions(list(rjac.values())), rjac)

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        """:meth:`evaluate` at poses q (n, 6) without the Jacobians: the protocol's batch."""
        return self.evaluate(q, jacobian=False)

    def _edge_exceeded(self, nm: str, s: np.ndarray, fy: np.ndarray) -> np.ndarray:
        """(n,) bool: condyle ``nm``'s F_y (n,) at its inputs s (n, 5) above its design's edge limits."""
        lim = (self.domain.edge or {}).get(nm)
        if lim is None:
            return np.zeros(len(fy), bool)
        st = self.condyles[nm][1]
        return lim.exceeded((s - st.centre) / st.half, fy)

    def edge_exceeded(self, q: np.ndarray, fy: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
        """Per condyle (n,) bool: its F_y ``fy[name]`` (n,) at poses q (n, 6) above what its design
        carried without edge contact near there; None for a model without an edge record."""
        if self.domain.edge is None:
            return None
        q = np.atleast_2d(np.asarray(q, float))
        return {nm: self._edge_exceeded(nm, condyle_inputs(q, zc)[0], np.asarray(fy[nm], float))
                for nm, (zc, _) in self.condyles.items()}

    # -- one pose (the dynamics' hot path)
    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        """The answer at one pose: the total wrench (6,), with ``jacobian`` its 6 x 6 Jacobian (the
        total the same bits either way), with ``detail`` each condyle's wrench (its Jacobian too
        with ``jacobian``; no pressure field: centres of pressure, areas, peaks NaN), its edge
        contact (above its design's edge limits) and in_domain. :meth:`evaluate`'s formulas on
        small arrays over the condyles (no batch bookkeeping): the dynamics' hot path."""
        if not detail:
            wr, jr = self._hot(q, jacobian)
            return Wrench(sum_regions(wr), sum_regions(jr) if jacobian else None)
        rw, rj = self._hot(q)
        qa = np.array(q, float)[None, :]
        edge = self.edge_exceeded(qa, {nm: rw[k:k + 1, 1] for k, nm in enumerate(self.names)})
        nan3 = np.full(3, math.nan)
        regions = {nm: RegionWrench(rw[k, :3].copy(), rw[k, 3:].copy(), nan3.copy(), math.nan, math.nan,
                                    rj[k] if jacobian else None, math.nan,
                                    bool(edge[nm][0]) if edge is not None else False)
                   for k, nm in enumerate(self.names)}
        inside = bool(self.domain.contains(qa)[0]) and all(rw[k, 1] <= self.domain.fy_limit(nm)
                                                            for k, nm in enumerate(self.names))
        inside = inside and not (edge is not None and any(bool(f[0]) for f in edge.values()))
        return Wrench(sum_regions(rw), sum_regions(rj) if jacobian else None, regions, inside)

    def wrench_regions(self, q: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Per-region wrenches (c, 6) and Jacobians (c, 6, 6) at one pose, in :attr:`names`'
        order; :meth:`wrench` is their :func:`sum_regions`."""
        return self._hot(q)

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        """y_t (m) at which the condyles together carry ``load`` (N) at the rest of pose q.

        Newton on log F_y(y_t) = log load from just below the first contact: log F_y is
        concave in the penetration, so the steps approach the root from one side.
        """
        if not (math.isfinite(load) and load > 0):
            raise ContactError(f"applied load {load!r} N: expected a finite load > 0 N")
        qa = np.array(q, float)[None, :]
        onset = max(float(st(condyle_inputs(qa, zc)[0])[0][0, 2]) + zc * math.sin(q[4])
                    for zc, st in self.condyles.values())
        qq = list(q)
        y = onset - 1e-6
        for _ in range(200):
            qq[1] = y
            a = self.wrench(tuple(qq), jacobian=True, detail=False)
            w, j = a.total, a.jacobian
            if w[1] <= 0.0 or j[1, 1] >= 0.0:
                y -= 1e-6
                continue
            step = (math.log(w[1]) - math.log(load)) * w[1] / j[1, 1]
            y -= step
            if abs(step) < 1e-13:
                return y
        raise ContactError(f"no y_t carries {load:g} N at pose {tuple(q)} with the six-DOF surrogate")

    def check_pose(self, q) -> None:
        """Refuse NaN, infinite and (given the configuration's limits) out-of-limit poses."""
        check_pose(q, self.pose_limits, POSE6)


__all__ = ["CONDYLE_FIELDS", "CondyleStack", "PoseBoxDomain", "Surrogate6", "condyle_inputs"]
