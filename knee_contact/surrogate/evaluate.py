"""The surrogates' compiled evaluators: the Kriging fields (:class:`KrigingStack`), the loads
built on them (:func:`planar_kernel`, :func:`condyle_kernel`), the planar poly-Fourier model
(:func:`polyfourier_kernel`) and the six-DOF one (:class:`PolyFourierStack`,
:func:`condyle_polyfourier_kernel`), each the one code path of one pose and of a batch. The two
six-DOF kernels share the condyles' inputs and the Hertz law, wrench and Jacobian on their fields
(:func:`_condyle_wrenches`).

Every Kriging surrogate evaluates its fields here, one pose or many: each planar condyle's five
fields over (x_t, flexion) and each six-DOF condyle's eight over its inputs. A *block* is a
set of fields that share their design sites and length scales (a planar condyle's
``shared_length_scales`` group; one six-DOF condyle); a stack holds blocks with one trend (the same
monomials), each evaluated at its own input s_b (dim,) in physical units, scaled as the
block's fit was: ``u = (s - centre) / half``. With
``r_j = exp(-sum_d theta_d (u_d - U_jd)^2)`` over the block's sites U (m, dim):

    field_f(s)          = mean_f + std_f (f(u)^T beta_f + r^T gamma_f)
    d field_f / d s_a   = std_f / half_a (f_a(u)^T beta_f + 2 theta_a (r^T (gamma_f U_a) - u_a r^T gamma_f))

for the derivative inputs ``axes`` a (the planar model needs d/dx_t only; a condyle all five).

Why compiled: the dynamics evaluate one pose per right-hand side, and with numpy each of the
~20 small array operations of one evaluation costs about 1 us; the numba kernel is one call,
and a batch is the same kernel over its points, so a batch equals its poses one by one to the
bit. ``exp`` arguments are clamped at -60 (a weight of ~1e-26 of a far site's coefficient:
negligible, and it keeps the exponent of 2^k in range), and the exponentials are computed by a
vectorised series (:func:`_exp_clamped`). Every pass runs over contiguous rows: the sites per
input, the weights per column, so that each field is two vectorised sums (:func:`_dot`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from ..packed import c_view, fscalar, fview1, fview2, fview3, fview4, iscalar, iview1, iview2
from ..rhs6 import (
    generalized5,
    generalized5_jac,
    inside,
    plane_inputs,
    plane_jacobian,
    plane_rates,
    pose_and_load,
    rates,
    state_jacobian,
)
from .fields import Kriging, PolyFourier, SurrogateError, monomial_exponents

# exp(x) = 2^k exp(f), k = round(x / ln 2), |f| <= ln 2 / 2: Cody and Waite's reduction (ln 2 in
# two parts) and the Taylor series to degree 13 (its remainder below 4e-18 relative). Written out
# because numba's exp is a scalar libm call: without Intel's SVML (absent from the PyPI llvmlite)
# nothing vectorises it, and the Kriging exponentials were a third of a six-DOF evaluation's time.
# These three passes have no call and no float-to-int conversion, so LLVM vectorises them
# (about 3x faster); within 1 ulp of libm's exp on [-60, 0] (test_evaluate).
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_ROUND = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer held in the low bits
_E = tuple(1.0 / math.factorial(i) for i in range(14))


# The site passes may contract a * b + c into one fused multiply-add (the one rounding is no worse),
# but never reassociate: the exponential's rounding to an integer (x / ln 2 + 1.5 2^52 - 1.5 2^52)
# needs its additions in the written order.
_CONTRACT = {"contract"}


@njit(cache=True, nogil=True, fastmath=_CONTRACT)
def _exp_clamped(r, m, t):  # pragma: no cover - compiled; via _kriging_kernel
    """r[:m] = exp(max(r[:m], -60)) in place (r[:m] <= 0); t (>= m,) scratch."""
    e3, e4, e5, e6, e7 = _E[3], _E[4], _E[5], _E[6], _E[7]
    e8, e9, e10, e11, e12, e13 = _E[8], _E[9], _E[10], _E[11], _E[12], _E[13]
    for j in range(m):
        x = max(r[j], -60.0)
        tj = x * _INV_LN2 + _ROUND
        t[j] = tj
        k = tj - _ROUND
        f = (x - k * _LN2_HI) - k * _LN2_LO
        r[j] = 1.0 + f * (1.0 + f * (0.5 + f * (e3 + f * (e4 + f * (e5 + f * (e6 + f * (e7 + f * (
            e8 + f * (e9 + f * (e10 + f * (e11 + f * (e12 + f * e13))))))))))))
    bits = t.view(np.int64)
    for j in range(m):  # 2^k: k + 1023 in the exponent field (the low bits of t hold k)
        bits[j] = (bits[j] + 1023) << 52
    for j in range(m):
        r[j] *= t[j]


# The inputs a correlation pass takes (a six-DOF condyle's five); a block of fewer has its sites'
# and length scales' rows beyond its inputs zero (the planar blocks' two: three idle multiply-adds
# per site, on tens of sites).
SITE_ROWS = 5


@njit(cache=True, nogil=True, fastmath=_CONTRACT)
def _correlations(u, sites, theta, ssq, m, r, t):  # pragma: no cover - compiled; via _kriging_kernel
    """r[:m] = exp(-sum_d theta_d (u_d - sites[d, j])^2) for one block's sites (5, M), u (5,)
    and theta (5,) (rows beyond the block's inputs zero). The exponent is expanded as
    c + sum_d (2 theta_d u_d) U_dj - ssq_j, with c = -sum_d theta_d u_d^2 and ssq_j = sum_d
    theta_d U_dj^2 (the fit's, :class:`KrigingStack`): one pass of five multiply-adds per site
    (a pass per input and its differences took 1.6x as long), then the exponentials. The
    expansion's rounding is that of terms up to ~sum theta (~40 here): ~1e-14 relative on r."""
    c = 0.0
    for d in range(SITE_ROWS):
        c -= theta[d] * u[d] * u[d]
    a0, a1, a2 = 2.0 * theta[0] * u[0], 2.0 * theta[1] * u[1], 2.0 * theta[2] * u[2]
    a3, a4 = 2.0 * theta[3] * u[3], 2.0 * theta[4] * u[4]
    s0, s1, s2, s3, s4 = sites[0], sites[1], sites[2], sites[3], sites[4]
    for j in range(m):
        r[j] = (c - ssq[j]) + a0 * s0[j] + a1 * s1[j] + a2 * s2[j] + a3 * s3[j] + a4 * s4[j]
    _exp_clamped(r, m, t)


# A sum may be reassociated: LLVM then vectorises it (a vector of partial sums, combined at the end).
# The order is fixed by the compiled loop, so one pose and a batch, and a field with or without its
# gradient, still sum alike to the bit; it may differ between CPUs of other vector widths.
@njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _dot(x, w, m):  # pragma: no cover - compiled; via _kriging_kernel
    """sum_j x[j] w[j] over j < m."""
    t = 0.0
    for j in range(m):
        t += x[j] * w[j]
    return t


@njit(cache=True, nogil=True)
def _kriging_kernel(s, centre, inv, sites, nsites, theta, ssq, wsite, wtrend, parent, var, axes,
                    want_grad, val, grad, work):  # pragma: no cover - compiled; tested through KrigingStack
    """Fields val (n, B, F) and, when ``want_grad``, d/ds grad (n, B, F, A) at inputs s (n, B, dim).

    Per block b: centre, inv = 1 / half (B, dim); sites (B, 5, M) (the first nsites[b] used) and
    theta (B, 5), their rows beyond dim zero; ssq (B, M) = sum_d theta_d sites_d^2; wsite
    (B, (1 + A) F, M): per column its weight on each site, [gamma, gamma U_a for a in axes], and
    wtrend (B, (1 + A) F, P) on each monomial, [beta, d/ds_a coefficients], all scaled by std
    (the trend's derivatives by std / half_a, the mean on the constant monomial); monomial k is
    monomial parent[k] times u[var[k]] (monomial 0 is 1); axes (A,) the derivative inputs. Each
    column is two sums over contiguous rows (the monomials and the sites, :func:`_dot`); a
    field's value is the same sums with or without the gradient. work: scratch of at least
    :attr:`KrigingStack.work_size` (a call allocates nothing: ~60 ns an array in numba, against a
    pose's few microseconds).
    """
    n, nb, dim = s.shape
    p = parent.shape[0]
    nf = val.shape[2]
    na = axes.shape[0]
    ms = sites.shape[2]
    u = work[:SITE_ROWS]
    u[:] = 0.0  # the inputs beyond dim stay zero
    r = work[SITE_ROWS:SITE_ROWS + ms]
    ebits = work[SITE_ROWS + ms:SITE_ROWS + 2 * ms]
    mono = work[SITE_ROWS + 2 * ms:SITE_ROWS + 2 * ms + p]
    sv = work[SITE_ROWS + 2 * ms + p:SITE_ROWS + 2 * ms + p + nf]  # the fields' site sums
    for i in range(n):
        for b in range(nb):
            for d in range(dim):
                u[d] = (s[i, b, d] - centre[b, d]) * inv[b, d]
            m = nsites[b]
            _correlations(u, sites[b], theta[b], ssq[b], m, r, ebits)
            mono[0] = 1.0
            for k in range(1, p):
                mono[k] = mono[parent[k]] * u[var[k]]
            ws, wt = wsite[b], wtrend[b]
            for f in range(nf):
                sv[f] = _dot(r, ws[f], m)
                val[i, b, f] = _dot(mono, wt[f], p) + sv[f]
            if want_grad:
                for a in range(na):
                    ax = axes[a]
                    c2 = 2.0 * theta[b, ax] * inv[b, ax]
                    ua = u[ax]
                    for f in range(nf):
                        c = (1 + a) * nf + f
                        grad[i, b, f, a] = _dot(mono, wt[c], p) + c2 * (_dot(r, ws[c], m) - ua * sv[f])


# -- Packs (knee_contact/packed.py). Every kernel called from Python takes the model's arrays as
# one pack (mf, mi, mh) and the call's arrays as another (wf, wi, wh), and a cycle's right-hand
# side the dynamics' arrays as a third (rf, ri, rh): numba unboxes each array argument of a call
# from Python (~85 ns), and a six-DOF right-hand side had 41. Each kernel views its entries in
# these orders (one view per line: a function returning a tuple of arrays compiles for seconds):
# - six-DOF Kriging model: zc, centre, inv, sites, nsites, theta, ssq, wsite, wtrend, parent,
#   var, axes, d_ref (the arrays of :class:`KrigingStack` after zc);
# - six-DOF poly-Fourier model: zc, centre, inv, tabv, tabg, parent, var, blend, blended, harm,
#   omega, iu, iv, d_ref (:class:`PolyFourierStack`);
# - planar Kriging model: centre ... axes of a KrigingStack, idx (each region's law fields in
#   the blocks' fields, block * fields + column), d_ref, the law's reference loads' logs;
# - planar poly-Fourier model: centre, inv, tab, exps, deg, blend, blended, harm, omega, d_ref,
#   the law's reference loads' logs, idx (each region's law fields);
# - six-DOF work: q, s, cy, val, grad, w, jac, total, total_jac, work, box (6, 2) (a pose outside
#   it, or NaN, is not evaluated: the kernel returns 1, else 0; (0, 2): no box); planar Kriging work: x,
#   y, zr, s, val, grad, reg, out, work; planar poly-Fourier work: x, y, zr, val, grad, reg, out,
#   work (work the kernel's scratch: :func:`condyle_work_size`, :attr:`KrigingStack.work_size`,
#   :func:`planar_polyfourier_work_size`);
# - six-DOF run: period, knots, coef, kx, cx, last, mode, par, box, a, gen, jg, out, out_jac;
#   planar run: period, knots, coef, last, par, box, out, out_jac.


@njit(cache=True, nogil=True)
def condyle_kernel(want_jac, mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled; via Surrogate6
    """The six-DOF Kriging surrogate at poses q (n, 6): every condyle's inputs s (n, c, 5) and
    approach cy (n, c), its fields val (n, c, 8) (and, with ``want_jac``, grad (n, c, 8, 5)), its
    wrench w (n, c, 6) and Jacobian jac (n, c, 6, 6), for the condyles at z_c ``zc`` (c,), and
    their sums total (n, 6) and total_jac (n, 6, 6), from zero one condyle after the other (the
    order of :func:`~knee_contact.surrogate.six.sum_regions`); the rest as :func:`_kriging_kernel`.
    One pose or a batch, the same operations per pose. The model and work packs as above."""
    zc, centre, inv = fview1(mf, mh, 0), fview2(mf, mh, 1), fview2(mf, mh, 2)
    sites, nsites = fview3(mf, mh, 3), iview1(mi, mh, 4)
    theta, ssq = fview2(mf, mh, 5), fview2(mf, mh, 6)
    wsite, wtrend = fview3(mf, mh, 7), fview3(mf, mh, 8)
    parent, var, axes = iview1(mi, mh, 9), iview1(mi, mh, 10), iview1(mi, mh, 11)
    d_ref = fscalar(mf, mh, 12)
    q, s, cy = fview2(wf, wh, 0), fview3(wf, wh, 1), fview2(wf, wh, 2)
    val, grad, w, jac = fview3(wf, wh, 3), fview4(wf, wh, 4), fview3(wf, wh, 5), fview4(wf, wh, 6)
    total, total_jac, work = fview2(wf, wh, 7), fview3(wf, wh, 8), fview1(wf, wh, 9)
    n = q.shape[0]
    if not _all_inside(q, fview2(wf, wh, 10)):
        return 1
    ds, dfs, dfq, g, rest = _wrench_work(work)
    for i in range(n):
        ca, sa, cr, sr = _condyle_inputs(q, i, zc, s, cy)
        gi = grad[i:i + 1] if want_jac else grad
        _kriging_kernel(s[i:i + 1], centre, inv, sites, nsites, theta, ssq, wsite, wtrend, parent, var, axes,
                        want_jac, val[i:i + 1], gi, rest)
        _condyle_wrenches(i, zc, ca, sa, cr, sr, cy, val, grad, d_ref, want_jac, w, jac, total, total_jac, ds, dfs,
                          dfq, g)
    return 0


@njit(cache=True, nogil=True)
def _all_inside(q, box):  # pragma: no cover - compiled
    """Whether every pose of q (n, 6) is within box (6, 2) (NaN is not); True for an empty box
    (0, 2): no box, every pose evaluated (a NaN one to no contact, as the wrenches have it)."""
    if box.shape[0] == 0:
        return True
    for i in range(q.shape[0]):
        if not inside(q[i], box):
            return False
    return True


# The scratch of the condyles' wrenches (_condyle_wrenches: ds (5, 6), dfs (5,), dfq (6,), g (6,))
# at the head of a six-DOF kernel's work array.
_WRENCH_WORK = 47


@njit(cache=True, nogil=True)
def _wrench_work(work):  # pragma: no cover - compiled
    """ds (5, 6) zeroed, dfs (5,), dfq (6,), g (6,) and the rest of a six-DOF kernel's work array."""
    ds = c_view(work, 0, (5, 6))
    ds[:, :] = 0.0
    return ds, work[30:35], work[35:41], work[41:_WRENCH_WORK], work[_WRENCH_WORK:]


@njit(cache=True, nogil=True)
def _rhs6(t, st, wf, wh, rf, ri, rh):  # pragma: no cover - compiled
    """The six-DOF right-hand side's first half: the pose into the work pack's q (1, 6) and the
    applied wrench; False for a pose outside the box."""
    q = fview2(wf, wh, 0)[0]
    pose_and_load(t, st, fscalar(rf, rh, 0), fview1(rf, rh, 1), fview3(rf, rh, 2), fview1(rf, rh, 3),
                  fview3(rf, rh, 4), iview1(ri, rh, 5), iscalar(ri, rh, 6), fview1(rf, rh, 7), q, fview1(rf, rh, 9))
    return inside(q, fview2(rf, rh, 8))


@njit(cache=True, nogil=True)
def _rates6(st, want_jac, wf, wh, rf, rh):  # pragma: no cover - compiled
    """The six-DOF right-hand side's second half, on the wrench in the work pack."""
    return _state_rates(st, fview2(wf, wh, 0)[0], fview2(wf, wh, 7)[0], fview3(wf, wh, 8)[0], fview1(rf, rh, 9),
                        fview1(rf, rh, 7), fview1(rf, rh, 10), fview2(rf, rh, 11), want_jac, fview1(rf, rh, 12),
                        fview2(rf, rh, 13))


@njit(cache=True, nogil=True)
def rhs6_kriging(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover - compiled
    """The six-DOF force-controlled cycle's right-hand side on a Kriging surrogate, in one call:
    the pose and applied wrench (:func:`~knee_contact.rhs6.pose_and_load`), the wrench
    (:func:`condyle_kernel`), the generalized forces and the state's rates into the run pack's
    out (10,), or with ``want_jac`` the state's Jacobian into out_jac (10, 10). Returns 0, or 1
    for a pose outside the box (6, 2) and 2 for a non-finite wrench (the caller's Python path
    then says which)."""
    if not _rhs6(t, st, wf, wh, rf, ri, rh):
        return 1
    condyle_kernel(want_jac, mf, mi, mh, wf, wi, wh)
    return _rates6(st, want_jac, wf, wh, rf, rh)


@njit(cache=True, nogil=True)
def rhs6_polyfourier(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover - compiled
    """:func:`rhs6_kriging` on a poly-Fourier surrogate (:func:`condyle_polyfourier_kernel`)."""
    if not _rhs6(t, st, wf, wh, rf, ri, rh):
        return 1
    condyle_polyfourier_kernel(want_jac, mf, mi, mh, wf, wi, wh)
    return _rates6(st, want_jac, wf, wh, rf, rh)


@njit(cache=True, nogil=True)
def _rhs2(t, st, wf, wh, rf, ri, rh):  # pragma: no cover - compiled
    """The planar right-hand side's first half: the pose into the work pack's x, y, zr (1,) each;
    (inside the box, the gait's AP and axial forces)."""
    zr, fap, fay = plane_inputs(t, fscalar(rf, rh, 0), fview1(rf, rh, 1), fview3(rf, rh, 2), iview1(ri, rh, 3))
    fview1(wf, wh, 0)[0], fview1(wf, wh, 1)[0], fview1(wf, wh, 2)[0] = st[0], st[1], zr
    box = fview2(rf, rh, 5)
    return (box[0, 0] <= st[0] <= box[0, 1] and box[1, 0] <= st[1] <= box[1, 1] and box[2, 0] <= zr <= box[2, 1],
            fap, fay)


@njit(cache=True, nogil=True)
def rhs2_kriging(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover - compiled
    """The planar cycle's right-hand side on a planar Kriging surrogate, in one call: the gait's
    inputs, the loads (:func:`planar_kernel`) and the rates into the run pack's out (4,), or with
    ``want_jac`` the Jacobian into out_jac (4, 4); the box (3, 2) bounds x_t, y_t and flexion.
    Returns as :func:`rhs6_kriging`."""
    ok, fap, fay = _rhs2(t, st, wf, wh, rf, ri, rh)
    if not ok:
        return 1
    planar_kernel(mf, mi, mh, wf, wi, wh)
    return _plane_state(st, fview2(wf, wh, 7)[0], fap, fay, fview1(rf, rh, 4), want_jac, fview1(rf, rh, 6),
                        fview2(rf, rh, 7))


@njit(cache=True, nogil=True)
def rhs2_polyfourier(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover - compiled
    """:func:`rhs2_kriging` on a planar poly-Fourier surrogate (:func:`polyfourier_kernel`)."""
    ok, fap, fay = _rhs2(t, st, wf, wh, rf, ri, rh)
    if not ok:
        return 1
    polyfourier_kernel(True, mf, mi, mh, wf, wi, wh)
    return _plane_state(st, fview2(wf, wh, 6)[0], fap, fay, fview1(rf, rh, 4), want_jac, fview1(rf, rh, 6),
                        fview2(rf, rh, 7))


@njit(cache=True, nogil=True)
def rhs2_kriging_log_quadratic(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover
    """:func:`rhs2_kriging` with the log-quadratic law (:func:`planar_kernel_log_quadratic`)."""
    ok, fap, fay = _rhs2(t, st, wf, wh, rf, ri, rh)
    if not ok:
        return 1
    planar_kernel_log_quadratic(mf, mi, mh, wf, wi, wh)
    return _plane_state(st, fview2(wf, wh, 7)[0], fap, fay, fview1(rf, rh, 4), want_jac, fview1(rf, rh, 6),
                        fview2(rf, rh, 7))


@njit(cache=True, nogil=True)
def rhs2_polyfourier_log_quadratic(t, st, want_jac, mf, mi, mh, wf, wi, wh, rf, ri, rh):  # pragma: no cover
    """:func:`rhs2_polyfourier` with the log-quadratic law (:func:`polyfourier_kernel_log_quadratic`)."""
    ok, fap, fay = _rhs2(t, st, wf, wh, rf, ri, rh)
    if not ok:
        return 1
    polyfourier_kernel_log_quadratic(True, mf, mi, mh, wf, wi, wh)
    return _plane_state(st, fview2(wf, wh, 6)[0], fap, fay, fview1(rf, rh, 4), want_jac, fview1(rf, rh, 6),
                        fview2(rf, rh, 7))


@njit(cache=True, nogil=True)
def _plane_state(st, c, fap, fay, par, want_jac, out, out_jac):  # pragma: no cover - compiled
    if not math.isfinite(c[0] + c[1]):  # as the Python path tests F_x + F_y
        return 2
    if want_jac:
        plane_jacobian(c[3], c[4], c[5], c[6], par, out_jac)
    else:
        plane_rates(st, c[0], c[1], fap, fay, par, out)
    return 0


@njit(cache=True, nogil=True)
def _state_rates(st, q, tw, tj, a, par, gen, jg, want_jac, out, out_jac):  # pragma: no cover - compiled
    for k in range(6):
        if not math.isfinite(tw[k]):
            return 2
    if want_jac:
        generalized5_jac(q, tw, tj, a, par[0], par[1], par[2], par[3], gen, jg)
        state_jacobian(jg, par, out_jac)
    else:
        rates(st, generalized5(q, tw, a, par[0], par[1], par[2], par[3]), par, out)
    return 0


@njit(cache=True, nogil=True)
def _condyle_wrenches(i, zc, ca, sa, cr, sr, cy, val, grad, d_ref, want_jac, w, jac, total, total_jac, ds, dfs, dfq,
                      g):  # pragma: no cover - compiled; via the condyle kernels
    """Pose i's condyle wrenches w[i] and Jacobians jac[i] from their fields val[i] (c, 8) and
    d/ds grad[i] (c, 8, 5) at approach cy[i], and their sums total[i], total_jac[i] (see
    :func:`condyle_kernel`); ds, dfs, dfq, g are work arrays (5, 6), (5,), (6,), (6,)."""
    nc = zc.shape[0]
    comp_field = (0, 3), (2, 4), (3, 5), (4, 6), (5, 7)  # wrench component, its ratio/arm field
    for k in range(nc):
        d = val[i, k, 2] - cy[i, k]
        if not d > 0.0:  # no contact (and a NaN approach: none either, as the batch's d > 0 had it)
            for c in range(6):
                w[i, k, c] = 0.0
            if want_jac:
                for c in range(6):
                    for j in range(6):
                        jac[i, k, c, j] = 0.0
            continue
        lr = math.log(d * (1.0 / d_ref))
        fy = math.exp(val[i, k, 0] + val[i, k, 1] * lr)
        g[0], g[1], g[2] = val[i, k, 3], 1.0, val[i, k, 4]
        g[3], g[4], g[5] = val[i, k, 5], val[i, k, 6], val[i, k, 7]
        for c in range(6):
            w[i, k, c] = g[c] * fy
        if not want_jac:
            continue
        z = zc[k]
        dfy_dd = fy * val[i, k, 1] / d
        for a in range(5):
            dfs[a] = fy * (grad[i, k, 0, a] + lr * grad[i, k, 1, a]) + dfy_dd * grad[i, k, 2, a]
        # ds/dq (5, 6): the nonzero entries.
        ds[0, 0] = 1.0
        ds[0, 4] = -z * (sa * sr)
        ds[0, 5] = z * (ca * cr)
        ds[1, 2] = 1.0
        ds[1, 4] = -z * (sa * cr)
        ds[1, 5] = -z * (ca * sr)
        ds[2, 3] = 1.0
        ds[3, 4] = 1.0
        ds[4, 5] = 1.0
        for j in range(6):
            t = 0.0
            for a in range(5):
                t += dfs[a] * ds[a, j]
            dfq[j] = t
        dfq[1] -= dfy_dd
        dfq[4] += dfy_dd * z * ca
        for j in range(6):
            jac[i, k, 1, j] = dfq[j]
        for c, f in comp_field:
            for j in range(6):
                t = 0.0
                for a in range(5):
                    t += grad[i, k, f, a] * ds[a, j]
                jac[i, k, c, j] = g[c] * dfq[j] + fy * t
    _sum_regions(w[i], total[i])
    if want_jac:
        for c in range(6):
            _sum_regions(jac[i, :, c, :], total_jac[i, c])


@njit(cache=True, nogil=True)
def _condyle_inputs(q, i, zc, s, cy):  # pragma: no cover - compiled; via the condyle kernels
    """Pose i's condyle inputs s[i] (c, 5) and approaches cy[i] (c,); returns the cosines and
    sines of its adduction and rotation."""
    ca, sa = math.cos(q[i, 4]), math.sin(q[i, 4])
    cr, sr = math.cos(q[i, 5]), math.sin(q[i, 5])
    for k in range(zc.shape[0]):
        s[i, k, 0] = q[i, 0] + zc[k] * (ca * sr)
        s[i, k, 1] = q[i, 2] + zc[k] * (ca * cr - 1.0)
        s[i, k, 2] = q[i, 3]
        s[i, k, 3] = q[i, 4]
        s[i, k, 4] = q[i, 5]
        cy[i, k] = q[i, 1] - zc[k] * sa
    return ca, sa, cr, sr


@njit(cache=True, nogil=True)
def condyle_polyfourier_kernel(want_jac, mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled; via Surrogate6
    """The six-DOF poly-Fourier surrogate at poses q (n, 6), as :func:`condyle_kernel` with the
    fields of :func:`_polyfourier_point` per condyle c: centre, inv (C, 5), tabv (C, 2 F, P),
    tabg (C, 10 F, P), blend (C, F, 3), blended (C, F), harm (C, H, 8, F), omega (C, F, 2); the
    monomials by parent and var (P,). The model and work packs as above."""
    zc, centre, inv = fview1(mf, mh, 0), fview2(mf, mh, 1), fview2(mf, mh, 2)
    tabv, tabg = fview3(mf, mh, 3), fview3(mf, mh, 4)
    parent, var = iview1(mi, mh, 5), iview1(mi, mh, 6)
    blend, blended, harm, omega = fview3(mf, mh, 7), iview2(mi, mh, 8), fview4(mf, mh, 9), fview3(mf, mh, 10)
    iu, iv, d_ref = iscalar(mi, mh, 11), iscalar(mi, mh, 12), fscalar(mf, mh, 13)
    q, s, cy = fview2(wf, wh, 0), fview3(wf, wh, 1), fview2(wf, wh, 2)
    val, grad, w, jac = fview3(wf, wh, 3), fview4(wf, wh, 4), fview3(wf, wh, 5), fview4(wf, wh, 6)
    total, total_jac, work = fview2(wf, wh, 7), fview3(wf, wh, 8), fview1(wf, wh, 9)
    n = q.shape[0]
    if not _all_inside(q, fview2(wf, wh, 10)):
        return 1
    dim = s.shape[2]
    ds, dfs, dfq, g, rest = _wrench_work(work)
    p, nt, ng = parent.shape[0], tabv.shape[1], tabg.shape[1]
    u, mono = rest[:dim], rest[dim:dim + p]
    t, tg = rest[dim + p:dim + p + nt], rest[dim + p + nt:dim + p + nt + ng]
    for i in range(n):
        ca, sa, cr, sr = _condyle_inputs(q, i, zc, s, cy)
        for k in range(zc.shape[0]):
            gk = grad[i, k] if want_jac else grad[0, 0]  # (1, 1, 1, 1) without the Jacobian: not written
            _polyfourier_point(s[i, k], centre[k], inv[k], tabv[k], tabg[k], parent, var, blend[k], blended[k],
                               harm[k], omega[k], iu, iv, want_jac, u, mono, t, tg, val[i, k], gk)
        _condyle_wrenches(i, zc, ca, sa, cr, sr, cy, val, grad, d_ref, want_jac, w, jac, total, total_jac, ds, dfs,
                          dfq, g)
    return 0


@njit(cache=True, nogil=True)
def _polyfourier_point(s, centre, inv, tabv, tabg, parent, var, blend, blended, harm, omega, iu, iv, want_grad, u,
                       mono, t, tg, val, grad):  # pragma: no cover - compiled; via condyle_polyfourier_kernel
    """Poly-Fourier fields val (F,) and, with ``want_grad``, d/ds grad (F, dim) at one input s
    (dim,), u = (s - centre) * inv. Each field on one graded monomial set as ``A + w B`` from
    tabv (2 F, P) = [A, B] and tabg (2 F dim, P) = [dA/du_a, dB/du_a for a] (std-scaled, the mean
    on A's constant; a row per column, each column a vectorised sum over the monomials),
    with a blended field's step w = (1 + tanh((u_iv - c u_iu - s_0) / delta)) / 2
    (blend (F, 3) = (c, s_0, delta)) and a global field's harmonics in u_iu, u_iv (harm (H, 8, F),
    std-scaled, at frequencies h omega (F, 2)). Monomial k is monomial parent[k] times
    u[var[k]] (one product each; monomial 0 is 1). u, mono, t, tg: work arrays."""
    dim = s.shape[0]
    nf = val.shape[0]
    for d in range(dim):
        u[d] = (s[d] - centre[d]) * inv[d]
    p = parent.shape[0]
    mono[0] = 1.0
    for k in range(1, p):
        mono[k] = mono[parent[k]] * u[var[k]]
    for c in range(tabv.shape[0]):
        t[c] = _dot(mono, tabv[c], p)
    if want_grad:
        for c in range(tabg.shape[0]):
            tg[c] = _dot(mono, tabg[c], p)
    uu, vv = u[iu], u[iv]
    nh = harm.shape[0]
    for f in range(nf):
        a = t[f]
        if blended[f]:
            c0, s0, delta = blend[f, 0], blend[f, 1], blend[f, 2]
            th = math.tanh((vv - c0 * uu - s0) / delta)
            wt = 0.5 * (1.0 + th)
            b = t[nf + f]
            val[f] = a + wt * b
            if want_grad:
                dw = 0.5 * (1.0 - th * th) / delta
                for d in range(dim):
                    gd = tg[(2 * d) * nf + f] + wt * tg[(2 * d + 1) * nf + f]
                    if d == iu:
                        gd -= c0 * dw * b
                    elif d == iv:
                        gd += dw * b
                    grad[f, d] = gd * inv[d]
        else:
            du = 0.0
            dv = 0.0
            for h in range(1, nh + 1):
                hv, hu, hw = _harmonic(harm[h - 1, :, f], h * omega[f, 0], h * omega[f, 1], uu, vv)
                a += hv
                du += hu
                dv += hw
            val[f] = a
            if want_grad:
                for d in range(dim):
                    gd = tg[(2 * d) * nf + f]
                    if d == iu:
                        gd += du
                    elif d == iv:
                        gd += dv
                    grad[f, d] = gd * inv[d]


@njit(cache=True, nogil=True)
def _planar_fields(mf, mi, mh, wf, wh):  # pragma: no cover - compiled; via the planar Kriging kernels
    """The planar Kriging fields at poses (x_t, y_t, z_r) (n,): every block's at s = (x_t, z_r),
    into the work pack's val and grad (their d/dx_t)."""
    centre, inv, sites, nsites = fview2(mf, mh, 0), fview2(mf, mh, 1), fview3(mf, mh, 2), iview1(mi, mh, 3)
    theta, ssq = fview2(mf, mh, 4), fview2(mf, mh, 5)
    wsite, wtrend = fview3(mf, mh, 6), fview3(mf, mh, 7)
    parent, var, axes = iview1(mi, mh, 8), iview1(mi, mh, 9), iview1(mi, mh, 10)
    x, zr = fview1(wf, wh, 0), fview1(wf, wh, 2)
    s, val, grad, work = fview3(wf, wh, 3), fview3(wf, wh, 4), fview4(wf, wh, 5), fview1(wf, wh, 8)
    n = x.shape[0]
    nb = s.shape[1]
    for i in range(n):
        for b in range(nb):
            s[i, b, 0] = x[i]
            s[i, b, 1] = zr[i]
    # True, but a run-time bool: a literal True would compile _kriging_kernel a second time,
    # beside the bool version KrigingStack calls from Python (seconds of a first call).
    want_grad = n >= 0
    _kriging_kernel(s, centre, inv, sites, nsites, theta, ssq, wsite, wtrend, parent, var, axes, want_grad, val,
                    grad, work)


# One kernel per law and family (surrogate/law.py picks it): a model compiles only its own law.
# Each is its family's fields, then its law's loop over the regions, which both families share.
@njit(cache=True, nogil=True)
def planar_kernel(mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled; via SurrogateContact
    """The planar Kriging surrogate at poses (x_t, y_t, z_r) (n,): fields at s = (x_t, z_r) of
    every block (:func:`_planar_fields`), then per region the Hertz law of its fields log_f, n,
    y_max, ratio, arm (:func:`_hertz_regions`; their places idx (R, 5) in the blocks' fields,
    block * fields + column) into reg (n, R, 7) and their sum out (n, 7). One pose or a batch,
    the same operations per pose. The model and work packs as above."""
    _planar_fields(mf, mi, mh, wf, wh)
    val, grad = fview3(wf, wh, 4), fview4(wf, wh, 5)
    n, m = val.shape[0], val.shape[1] * val.shape[2]
    _hertz_regions(fview1(wf, wh, 1), val.reshape((n, m)), grad.reshape((n, m)), iview2(mi, mh, 11),
                   fscalar(mf, mh, 12), fview3(wf, wh, 6), fview2(wf, wh, 7))


@njit(cache=True, nogil=True)
def planar_kernel_log_quadratic(mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled; via SurrogateContact
    """:func:`planar_kernel` with the log-quadratic law (:func:`_log_quadratic_regions`) of the
    fields y_max, y_lo, y_mid, y_hi, ratio, arm (idx (R, 6)) and the reference loads' logs (model
    pack entry 13)."""
    _planar_fields(mf, mi, mh, wf, wh)
    val, grad = fview3(wf, wh, 4), fview4(wf, wh, 5)
    n, m = val.shape[0], val.shape[1] * val.shape[2]
    _log_quadratic_regions(fview1(wf, wh, 1), val.reshape((n, m)), grad.reshape((n, m)), iview2(mi, mh, 11),
                           fscalar(mf, mh, 12), fview1(mf, mh, 13), fview3(wf, wh, 6), fview2(wf, wh, 7))


@njit(cache=True, nogil=True)
def _hertz_regions(y, val, grad, idx, d_ref, reg, out):  # pragma: no cover - compiled; via the planar kernels
    """Per pose i (of y (n,)) and region r the Hertz law reg[i, r] (7,) (:func:`hertz_plane`) of
    the fields val[i, idx[r]] (log_f, n, y_max, ratio, arm; val, grad (n, F)) and their d/dx_t
    grad[i, idx[r]], and the regions' sum out[i] (:func:`_sum_regions`)."""
    for i in range(y.shape[0]):
        for r in range(idx.shape[0]):
            ix = idx[r]
            hertz_plane(val[i, ix[0]], val[i, ix[1]], val[i, ix[2]], val[i, ix[3]], val[i, ix[4]], grad[i, ix[0]],
                        grad[i, ix[1]], grad[i, ix[2]], grad[i, ix[3]], y[i], d_ref, reg[i, r])
        _sum_regions(reg[i], out[i])


@njit(cache=True, nogil=True)
def _log_quadratic_regions(y, val, grad, idx, d_ref, lf, reg, out):  # pragma: no cover - compiled
    """:func:`_hertz_regions` with the log-quadratic law (:func:`log_quadratic_plane`) of the fields
    y_max, y_lo, y_mid, y_hi, ratio, arm (idx (R, 6)) and the reference loads' logs lf (3,)."""
    for i in range(y.shape[0]):
        for r in range(idx.shape[0]):
            ix = idx[r]
            log_quadratic_plane(val[i, ix[0]], val[i, ix[1]], val[i, ix[2]], val[i, ix[3]], val[i, ix[4]],
                                val[i, ix[5]], grad[i, ix[0]], grad[i, ix[1]], grad[i, ix[2]], grad[i, ix[3]],
                                grad[i, ix[4]], y[i], d_ref, lf, reg[i, r])
        _sum_regions(reg[i], out[i])


@njit(cache=True, nogil=True)
def _sum_regions(reg, out):  # pragma: no cover - compiled
    """out (7,) = the sum of reg (R, 7) from zero, one region after the other."""
    for c in range(out.shape[0]):
        t = 0.0
        for r in range(reg.shape[0]):
            t = t + reg[r, c]
        out[c] = t


@njit(cache=True, nogil=True)
def hertz_plane(logf, nn, ymax, ratio, arm, dlogf, dn, dymax, dratio, y, d_ref, out):  # pragma: no cover
    """The planar Hertz law at one pose: out (7,) = (F_x, F_y, M_z, dF_x/dx, dF_x/dy, dF_y/dx,
    dF_y/dy) from the fields log_f, n, y_max, ratio, arm and the d/dx_t of the first four, at y_t."""
    d = ymax - y
    if d <= 0.0:
        for c in range(7):
            out[c] = 0.0
        return
    lr = math.log(d / d_ref)
    fy = math.exp(logf + nn * lr)
    dfy_dd = nn * fy / d
    dfy_dx = fy * (dlogf + lr * dn) + dfy_dd * dymax
    out[0] = ratio * fy
    out[1] = fy
    out[2] = arm * fy
    out[3] = dratio * fy + ratio * dfy_dx
    out[4] = -ratio * dfy_dd
    out[5] = dfy_dx
    out[6] = -dfy_dd


# The planar laws of one region's F_y over its penetration d = y_max - y_t (surrogate/law.py):
# hertz_plane (the paper's, F = k d^n) and log_quadratic_plane (log F quadratic in log d).
# A log-quadratic law's tails (beyond its lightest and heaviest reference loads) rise as power laws
# of at least this exponent: interpolated fields can make the parabola's end slope small or
# negative (a force that barely grows, or falls, as the bodies approach), which no contact of an
# elastic layer does and which leaves a light-load pose nearly free (docs/design.md, section 5b).
TAIL_EXPONENT_FLOOR = 1.0
# Reference penetrations below this (m) are taken as this; and each reference load's log d at
# least far enough above the lighter one's that the law's secant exponent between them is at most
# SECANT_EXPONENT_MAX: fields interpolated out of order (or nearly) still give a force that rises
# as a contact's does (the Grand Challenge pair's fitted secants reach 4.3).
_D_MIN = 1e-9
SECANT_EXPONENT_MAX = 8.0


@njit(cache=True, nogil=True)
def log_quadratic(lf, l1, l2, l3, lg):  # pragma: no cover - compiled; via log_quadratic_plane
    """The log-quadratic law in logs: G = log F at lg = log(d / d_ref), through (l_k, lf[k]) for the
    three reference loads F_k = exp(lf[k]) at l1 < l2 < l3, the parabola between l1 and l3 and a
    power law beyond each end with the parabola's end slope (at least TAIL_EXPONENT_FLOOR). Returns
    (G, dG/dlg, dG/dl1, dG/dl2, dG/dl3)."""
    h12, h23, h13 = l2 - l1, l3 - l2, l3 - l1
    s12 = (lf[1] - lf[0]) / h12
    s23 = (lf[2] - lf[1]) / h23
    c = (s23 - s12) / h13
    s12_1, s12_2 = s12 / h12, -s12 / h12
    s23_2, s23_3 = s23 / h23, -s23 / h23
    c_1, c_2, c_3 = (c - s12_1) / h13, (s23_2 - s12_2) / h13, (s23_3 - c) / h13
    if lg < l1 or lg > l3:
        if lg < l1:  # the slope of the parabola at l1: s12 - c h12
            m, m_1, m_2, m_3 = s12 - c * h12, s12_1 - c_1 * h12 + c, s12_2 - c_2 * h12 - c, -c_3 * h12
            base, at, e1, e3 = lf[0], l1, 1.0, 0.0
        else:  # at l3: s12 + c (2 l3 - l1 - l2)
            k = 2.0 * l3 - l1 - l2
            m, m_1, m_2, m_3 = s12 + c * k, s12_1 + c_1 * k - c, s12_2 + c_2 * k - c, c_3 * k + 2.0 * c
            base, at, e1, e3 = lf[2], l3, 0.0, 1.0
        if m < TAIL_EXPONENT_FLOOR:
            m, m_1, m_2, m_3 = TAIL_EXPONENT_FLOOR, 0.0, 0.0, 0.0
        t = lg - at
        return base + m * t, m, m_1 * t - e1 * m, m_2 * t, m_3 * t - e3 * m
    a1, a2 = lg - l1, lg - l2
    return (lf[0] + a1 * s12 + c * a1 * a2, s12 + c * (a1 + a2), -s12 + a1 * s12_1 + c_1 * a1 * a2 - c * a2,
            a1 * s12_2 + c_2 * a1 * a2 - c * a1, c_3 * a1 * a2)


@njit(cache=True, nogil=True)
def _log_penetration(ymax, yk, dymax, dyk, d_ref, below, dbelow, gap):  # pragma: no cover - compiled
    """log((y_max - y_k) / d_ref) of a reference load and its d/dx_t, at least ``below`` + ``gap``
    (``dbelow`` its d/dx_t; below = -inf for the lightest load)."""
    d = ymax - yk
    if d <= _D_MIN:
        lk, dlk = math.log(_D_MIN / d_ref), 0.0
    else:
        lk, dlk = math.log(d / d_ref), (dymax - dyk) / d
    if lk < below + gap:
        return below + gap, dbelow
    return lk, dlk


@njit(cache=True, nogil=True)
def log_quadratic_plane(ymax, ylo, ymid, yhi, ratio, arm, dymax, dylo, dymid, dyhi, dratio, y, d_ref, lf,
                        out):  # pragma: no cover - compiled
    """The planar log-quadratic law at one pose: out (7,) as :func:`hertz_plane`, from the fields
    y_max, y_lo, y_mid, y_hi (the approach y_t at the reference loads exp(lf) (3,) N), ratio, arm
    and the d/dx_t of the first five, at y_t (:func:`log_quadratic`)."""
    d = ymax - y
    if d <= 0.0:
        for c in range(7):
            out[c] = 0.0
        return
    l1, dl1 = _log_penetration(ymax, ylo, dymax, dylo, d_ref, -math.inf, 0.0, 0.0)
    l2, dl2 = _log_penetration(ymax, ymid, dymax, dymid, d_ref, l1, dl1, (lf[1] - lf[0]) / SECANT_EXPONENT_MAX)
    l3, dl3 = _log_penetration(ymax, yhi, dymax, dyhi, d_ref, l2, dl2, (lf[2] - lf[1]) / SECANT_EXPONENT_MAX)
    g0, g1, g2, g3, g4 = log_quadratic(lf, l1, l2, l3, math.log(d / d_ref))
    fy = math.exp(g0)
    dfy_dd = g1 * fy / d
    dfy_dx = fy * (g2 * dl1 + g3 * dl2 + g4 * dl3) + dfy_dd * dymax
    out[0] = ratio * fy
    out[1] = fy
    out[2] = arm * fy
    out[3] = dratio * fy + ratio * dfy_dx
    out[4] = -ratio * dfy_dd
    out[5] = dfy_dx
    out[6] = -dfy_dd


@njit(cache=True, nogil=True)
def log_quadratic_forces(ymax, ylo, ymid, yhi, lf, y, d_ref, out):  # pragma: no cover - compiled
    """F_y (n,) of log-quadratic laws at y_t (n,) m, each with its own fields (n,) each (the
    per-point fits and the adaptive design's leave-one-out errors: the kernel's own law)."""
    o = np.empty(7)
    for i in range(y.shape[0]):
        log_quadratic_plane(ymax[i], ylo[i], ymid[i], yhi[i], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, y[i], d_ref, lf,
                            o)
        out[i] = o[1]


@njit(cache=True, nogil=True)
def _harmonic(k8, wu, wv, u, v):  # pragma: no cover - compiled; via the poly-Fourier kernels
    """One harmonic's part of a global poly-Fourier field at (u, v) with frequencies (wu, wv) and
    its eight coefficients k8 (std-scaled) on cos/sin(wu u), cos/sin(wv v) and their four
    products: (value, d/du, d/dv)."""
    cu, su, cv, sv = math.cos(wu * u), math.sin(wu * u), math.cos(wv * v), math.sin(wv * v)
    pp = k8[0] + k8[4] * cv + k8[5] * sv
    qq = k8[1] + k8[6] * cv + k8[7] * sv
    return (cu * pp + su * qq + k8[2] * cv + k8[3] * sv, wu * (cu * qq - su * pp),
            wv * (cu * (k8[5] * cv - k8[4] * sv) + su * (k8[7] * cv - k8[6] * sv) + k8[3] * cv - k8[2] * sv))


@njit(cache=True, nogil=True)
def _polyfourier_fields(mf, mi, mh, wf, wh):  # pragma: no cover - compiled; via the planar poly-Fourier kernels
    """The planar poly-Fourier fields val (n, f) and their d/dx_t grad (n, f) at poses (x_t, y_t,
    z_r) (n,), into the work pack, at u = (s - centre) * inv. Per field, over one monomial set (exps
    (p, 2), deg): ``A + w B`` from tab (p, 4 f) = [A, dA/du, B, dB/du] (std-scaled, the mean on A's
    constant), a blended field's step w = (1 + tanh((v - c u - s_0) / delta)) / 2 with blend (f, 3)
    = (c, s_0, delta), and a global field's harmonics harm (H, 8, f) (std-scaled) at frequencies
    h omega (f, 2). The model and work packs as above."""
    centre, inv, tab, exps = fview1(mf, mh, 0), fview1(mf, mh, 1), fview2(mf, mh, 2), iview2(mi, mh, 3)
    deg, blend, blended = iscalar(mi, mh, 4), fview2(mf, mh, 5), iview1(mi, mh, 6)
    harm, omega = fview3(mf, mh, 7), fview2(mf, mh, 8)
    x, zr = fview1(wf, wh, 0), fview1(wf, wh, 2)
    val, grad, work = fview2(wf, wh, 3), fview2(wf, wh, 4), fview1(wf, wh, 7)
    n = x.shape[0]
    nf = blend.shape[0]
    p = exps.shape[0]
    nh = harm.shape[0]
    pu, pv, t = work[:deg + 1], work[deg + 1:2 * deg + 2], work[2 * deg + 2:2 * deg + 2 + 4 * nf]
    for i in range(n):
        u = (x[i] - centre[0]) * inv[0]
        v = (zr[i] - centre[1]) * inv[1]
        pu[0] = 1.0
        pv[0] = 1.0
        for e in range(1, deg + 1):
            pu[e] = pu[e - 1] * u
            pv[e] = pv[e - 1] * v
        for c in range(4 * nf):
            t[c] = 0.0
        for k in range(p):
            m = pu[exps[k, 0]] * pv[exps[k, 1]]
            for c in range(4 * nf):
                t[c] += m * tab[k, c]
        for f in range(nf):
            a, da = t[f], t[nf + f]
            if blended[f]:
                c0, s0, delta = blend[f, 0], blend[f, 1], blend[f, 2]
                th = math.tanh((v - c0 * u - s0) / delta)
                w = 0.5 * (1.0 + th)
                b = t[2 * nf + f]
                a += w * b
                da += w * t[3 * nf + f] - 0.5 * c0 / delta * (1.0 - th * th) * b
            else:
                for h in range(1, nh + 1):
                    hv, hu, _ = _harmonic(harm[h - 1, :, f], h * omega[f, 0], h * omega[f, 1], u, v)
                    a += hv
                    da += hu
            val[i, f] = a
            grad[i, f] = da * inv[0]


@njit(cache=True, nogil=True)
def polyfourier_kernel(want_loads, mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled; via SurrogateContact
    """The planar poly-Fourier surrogate at poses (x_t, y_t, z_r) (n,): its fields
    (:func:`_polyfourier_fields`) and with ``want_loads`` per region the Hertz law of its fields
    (idx (R, 5), model pack entry 11: log_f, n, y_max, ratio, arm) into reg (n, R, 7) and their sum
    out (n, 7), as :func:`planar_kernel`."""
    _polyfourier_fields(mf, mi, mh, wf, wh)
    if want_loads:
        _hertz_regions(fview1(wf, wh, 1), fview2(wf, wh, 3), fview2(wf, wh, 4), iview2(mi, mh, 11),
                       fscalar(mf, mh, 9), fview3(wf, wh, 5), fview2(wf, wh, 6))


@njit(cache=True, nogil=True)
def polyfourier_kernel_log_quadratic(want_loads, mf, mi, mh, wf, wi, wh):  # pragma: no cover - compiled
    """:func:`polyfourier_kernel` with the log-quadratic law (idx (R, 6): y_max, y_lo, y_mid, y_hi,
    ratio, arm; :func:`_log_quadratic_regions`) and the reference loads' logs (model pack entry 10)."""
    _polyfourier_fields(mf, mi, mh, wf, wh)
    if want_loads:
        _log_quadratic_regions(fview1(wf, wh, 1), fview2(wf, wh, 3), fview2(wf, wh, 4), iview2(mi, mh, 11),
                               fscalar(mf, mh, 9), fview1(mf, mh, 10), fview3(wf, wh, 5), fview2(wf, wh, 6))


def condyle_work_size(stack: KrigingStack | PolyFourierStack) -> int:
    """The scratch (floats) of a six-DOF kernel (:func:`condyle_kernel`,
    :func:`condyle_polyfourier_kernel`) on ``stack``: the wrenches' and the fields'."""
    return _WRENCH_WORK + stack.work_size


def planar_polyfourier_work_size(deg: int, nfields: int) -> int:
    """The scratch (floats) of :func:`polyfourier_kernel` of degree ``deg`` over ``nfields`` fields."""
    return 2 * (deg + 1) + 4 * nfields


def _derivative_coefficients(beta: np.ndarray, exps: np.ndarray, axis: int) -> np.ndarray:
    """Coefficients (p, f) of d/du_axis of sum_k beta_k u^e_k on the same monomials (a
    total-degree set is closed under differentiation)."""
    index = {tuple(int(v) for v in e): k for k, e in enumerate(exps)}
    out = np.zeros_like(beta)
    for k, e in enumerate(exps):
        up = [int(v) for v in e]
        up[axis] += 1
        src = index.get(tuple(up))
        if src is not None:
            out[k] = up[axis] * beta[src]
    return out


def _parents(exps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each monomial of a graded set exps (P, dim) as an earlier one times one input: parent, var
    (P,) with monomial k = monomial parent[k] times u[var[k]] (one product each; monomial 0 is 1)."""
    index = {tuple(int(v) for v in row): k for k, row in enumerate(exps)}
    p = len(exps)
    parent, var = np.zeros(p, dtype=np.int64), np.zeros(p, dtype=np.int64)
    if p == 0 or any(exps[0]):
        raise SurrogateError("monomials must start with the constant one")
    for k, row in enumerate(exps[1:], start=1):
        a = int(np.flatnonzero(row)[0])
        up = [int(v) for v in row]
        up[a] -= 1
        src = index.get(tuple(up))
        if src is None or src >= k:
            raise SurrogateError(f"monomial {row.tolist()}: its parent {up} must come before it (a graded set)")
        parent[k], var[k] = src, a
    return parent, var


class KrigingStack:
    """Blocks of Kriging fields evaluated together (see the module's docstring).

    ``blocks``: per block its fields' fitted models (one sites array and one theta within a
    block, one trend across blocks); ``centre``, ``half`` (B, dim): each block's input scaling;
    ``axes``: the inputs whose derivatives are wanted. Fields beyond a block's own count (blocks
    of unequal size) are zero.
    """

    def __init__(self, blocks: Sequence[Sequence[Kriging]], centre: np.ndarray, half: np.ndarray,
                 axes: Sequence[int]):
        if not blocks or not all(blocks):
            raise SurrogateError("a kriging stack needs at least one field in every block")
        k0 = blocks[0][0]
        dim = k0.x.shape[1]
        self.dim = dim
        # Writable copies (a broadcast view is read-only: numba would compile the kernel once more
        # for the fields' own calls, ~2 s, than for the loads built on them).
        self.centre = np.array(np.broadcast_to(np.asarray(centre, float), (len(blocks), dim)))
        self.half = np.array(np.broadcast_to(np.asarray(half, float), (len(blocks), dim)))
        self.axes = np.array(axes, dtype=np.int64)
        if self.axes.size and (self.axes.min() < 0 or self.axes.max() >= dim):
            raise SurrogateError(f"derivative inputs {list(axes)}: expected indices in [0, {dim})")
        self.exps = np.ascontiguousarray(k0.exps, dtype=np.int64)
        self.parent, self.var = _parents(self.exps)
        nb, mmax, nf = len(blocks), max(len(b[0].x) for b in blocks), max(len(b) for b in blocks)
        p, na = len(self.exps), len(self.axes)
        self.nsites = np.array([len(b[0].x) for b in blocks], dtype=np.int64)
        if dim > SITE_ROWS:
            raise SurrogateError(f"a kriging stack of {dim} inputs: at most {SITE_ROWS} expected")
        self.sites = np.zeros((nb, SITE_ROWS, mmax))  # the kernel's layouts: a row per input, per column
        self.theta = np.zeros((nb, SITE_ROWS))
        self.wsite = np.zeros((nb, (1 + na) * nf, mmax))
        self.wtrend = np.zeros((nb, (1 + na) * nf, p))
        const = [tuple(e) for e in self.exps.tolist()].index((0,) * dim)
        for b, models in enumerate(blocks):
            first = models[0]
            for k in models:
                if not (k.x.shape == first.x.shape and np.array_equal(k.x, first.x)
                        and np.array_equal(k.theta, first.theta)):
                    raise SurrogateError("the kriging fields of one block must share their sites and length scales")
                if not np.array_equal(k.exps, self.exps):
                    raise SurrogateError("the kriging fields of one stack must have the same trend")
            m, f = len(first.x), len(models)
            self.sites[b, :dim, :m] = first.x.T
            self.theta[b, :dim] = first.theta
            std = np.array([k.std for k in models])
            beta = np.stack([k.beta for k in models], axis=1) * std  # (p, f)
            gamma = np.stack([k.gamma for k in models], axis=1) * std  # (m, f)
            self.wsite[b, :f, :m] = gamma.T
            for a, ax in enumerate(self.axes):
                cols = slice((1 + a) * nf, (1 + a) * nf + f)
                self.wsite[b, cols, :m] = (gamma * first.x[:, ax:ax + 1]).T
                dcoef = _derivative_coefficients(beta, self.exps, int(ax))
                self.wtrend[b, cols] = dcoef.T / self.half[b, ax]
            beta[const] += np.array([k.mean for k in models])
            self.wtrend[b, :f] = beta.T
        self.ssq = np.einsum("bd,bdm->bm", self.theta, self.sites ** 2)
        self.inv = 1.0 / self.half
        self.nfields = nf
        self.work_size = SITE_ROWS + 2 * mmax + p + nf  # the kernel's scratch: u, r, 2^k, monomials, site sums
        self._args = (self.centre, self.inv, self.sites, self.nsites, self.theta, self.ssq, self.wsite, self.wtrend,
                      self.parent, self.var, self.axes)

    def arrays(self) -> tuple:
        """The kernel's arguments after the inputs: centre, inv, sites, nsites, theta, ssq, wsite,
        wtrend, parent, var, axes (for the compiled loads built on the fields)."""
        return self._args

    @property
    def blocks(self) -> int:
        return len(self.nsites)

    def __call__(self, s: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Fields (n, B, F) and, with ``gradient``, their derivatives d/ds (n, B, F, A) at block
        inputs s (n, B, dim) (or (B, dim) for one point, or (n, dim) for a one-block stack)."""
        s = np.asarray(s, float)
        if s.ndim == 2 and self.blocks == 1 and s.shape[1] == self.dim:
            s = s[:, None, :]
        elif s.ndim == 2:
            s = s[None]
        if s.ndim != 3 or s.shape[1:] != (self.blocks, self.dim):
            raise SurrogateError(f"kriging stack inputs: expected shape (n, {self.blocks}, {self.dim}), got {s.shape}")
        s = np.ascontiguousarray(s)
        n = len(s)
        val = np.empty((n, self.blocks, self.nfields))
        grad = np.empty((n, self.blocks, self.nfields, len(self.axes)) if gradient else (1, 1, 1, 1))
        _kriging_kernel(s, *self._args, gradient, val, grad, np.empty(self.work_size))
        return val, grad if gradient else None

    def point(self, s: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Fields (B, F) and derivatives (B, F, A) at one point s (B, dim), a C-contiguous float
        array (not checked: the dynamics' hot path); the same kernel as a batch."""
        nb, nf = self.blocks, self.nfields
        val = np.empty((1, nb, nf))
        grad = np.empty((1, nb, nf, len(self.axes)) if gradient else (1, 1, 1, 1))
        _kriging_kernel(s[None], *self._args, gradient, val, grad, np.empty(self.work_size))
        return val[0], grad[0] if gradient else None


class PolyFourierStack:
    """Condyles' poly-Fourier fields on one monomial set, as :func:`condyle_polyfourier_kernel`
    takes them: per condyle its fields (``condyles``, one list per condyle in one field order,
    over the same inputs and step axes) and their input scaling ``centre``, ``half`` (C, dim).

    Each field is written as ``A + w B`` plus its harmonics, on the monomials of the larger of
    the global and the piece degree: a global field has B = 0 (w unused), a blended one
    ``A = P_1``, ``B = P_2 - P_1`` and no harmonics, which is ``(1 - w) P_1 + w P_2`` rearranged
    (the planar model's arrangement, :class:`~knee_contact.surrogate.model.SurrogateContact`).
    """

    def __init__(self, condyles: Sequence[Sequence[PolyFourier]], centre: np.ndarray, half: np.ndarray):
        if not condyles or not all(condyles):
            raise SurrogateError("a poly-Fourier stack needs at least one field in every condyle")
        p0 = condyles[0][0]
        dim, (iu, iv), opts = p0.dim, p0.step_axes, p0.options
        for models in condyles:
            for m in models:
                if m.dim != dim or m.step_axes != p0.step_axes or m.options != opts:
                    raise SurrogateError("the poly-Fourier fields of one stack must share their inputs, step axes "
                                         "and options")
            if len(models) != len(condyles[0]):
                raise SurrogateError("every condyle of a poly-Fourier stack needs the same fields")
        self.dim, self.iu, self.iv = dim, iu, iv
        self.deg = max(opts.poly_degree, opts.piece_degree)
        e = monomial_exponents(self.deg, dim)
        index = {tuple(int(v) for v in row): k for k, row in enumerate(e)}
        nc, nf, p, nh = len(condyles), len(condyles[0]), len(e), opts.harmonics
        tabv = np.zeros((nc, p, 2 * nf))
        tabg = np.zeros((nc, p, 2 * nf * dim))
        self.blend = np.tile([0.0, 0.0, 1.0], (nc, nf, 1))
        self.blended = np.zeros((nc, nf), dtype=np.bool_)
        self.harm = np.zeros((nc, nh, 8, nf))
        self.omega = np.zeros((nc, nf, 2))
        const = index[(0,) * dim]
        for c, models in enumerate(condyles):
            a_coef, b_coef = np.zeros((p, nf)), np.zeros((p, nf))
            for f, m in enumerate(models):
                if m.form == "blended":
                    r1, r2 = ([index[tuple(int(v) for v in row)] for row in monomial_exponents(int(d), dim)]
                              for d in m.blend[3:])
                    a_coef[r1, f] = m.coef[: len(r1)]
                    b_coef[r2, f] = m.coef[len(r1):]
                    b_coef[r1, f] -= m.coef[: len(r1)]
                    self.blend[c, f], self.blended[c, f] = m.blend[:3], True
                else:
                    rows = [index[tuple(int(v) for v in row)] for row in m.exps]
                    a_coef[rows, f] = m.coef[: len(rows)]
                    if nh:
                        self.harm[c, :, :, f] = m.coef[len(rows):].reshape(nh, 8) * m.std
                self.omega[c, f] = m.omega
            std = np.array([m.std for m in models])
            a_s, b_s = a_coef * std, b_coef * std
            tabv[c] = np.concatenate([a_s, b_s], axis=1)
            tabv[c, const, :nf] += np.array([m.mean for m in models])
            for d in range(dim):
                tabg[c, :, 2 * d * nf:(2 * d + 1) * nf] = _derivative_coefficients(a_s, e, d)
                tabg[c, :, (2 * d + 1) * nf:(2 * d + 2) * nf] = _derivative_coefficients(b_s, e, d)
        # The kernel's layout: a row per column (value or derivative), contiguous over the monomials.
        self.tabv = np.ascontiguousarray(tabv.transpose(0, 2, 1))
        self.tabg = np.ascontiguousarray(tabg.transpose(0, 2, 1))
        self.exps = np.ascontiguousarray(e, dtype=np.int64)
        self.parent, self.var = _parents(e)
        self.centre = np.ascontiguousarray(np.asarray(centre, float).reshape(nc, dim))
        self.inv = 1.0 / np.ascontiguousarray(np.asarray(half, float).reshape(nc, dim))
        self.nfields = nf
        self.axes = np.arange(dim)
        self.work_size = dim + p + self.tabv.shape[1] + self.tabg.shape[1]  # scratch: u, monomials, table sums

    def arrays(self) -> tuple:
        """The kernel's arguments after the poses and z_c, up to d_ref: centre, inv, tabv, tabg,
        parent, var, blend, blended, harm, omega, iu, iv."""
        return (self.centre, self.inv, self.tabv, self.tabg, self.parent, self.var, self.blend, self.blended, self.harm,
                self.omega, self.iu, self.iv)


__all__ = ["KrigingStack", "PolyFourierStack", "condyle_kernel", "condyle_polyfourier_kernel", "condyle_work_size",
           "hertz_plane", "planar_kernel", "planar_polyfourier_work_size", "polyfourier_kernel"]
