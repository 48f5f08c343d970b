"""The force-controlled cycle's right-hand side, compiled: the gait's inputs, the applied wrench
and the generalized forces on (x_t, y_t, z_t, adduction, rotation), and their rates; and the
planar restriction's (x_t, y_t free), :func:`plane_rates`.

:class:`~knee_contact.dynamics.GaitSimulation` evaluates one right-hand side per integrator call.
In Python its bookkeeping (the gait's pieces, the pose, the applied wrench, the forces) costs
~35 us, several times what a six-DOF surrogate's wrench costs. A surrogate with a compiled
kernel therefore runs the whole right-hand side in one compiled call
(:func:`~knee_contact.surrogate.evaluate.rhs6_kriging`, ``rhs6_polyfourier``), built from the
functions here; the EF, whose wrench is Python, calls :func:`generalized5` from the Python
right-hand side. Every operation is the Python path's, in its order (IEEE doubles, no fused
multiply-add), so the two give the same bits (test_dynamics6.py).

The gait's inputs come from :class:`~knee_contact.gait.GaitSampler`'s own tables (the cubic
pieces on merged breakpoints): ``knots`` (K + 1,), ``coef`` (K, S, 4) = [c3, c2, c1, c0] per
piece and signal. ``par`` (17,) holds the dynamics: k_ap, x0, k_ie, r0, z_off, the axial line's
tilt (cos, sin), then the five masses and the five dampings.
"""

from __future__ import annotations

import math

from numba import njit

# Applied-load modes: the load line (AP force, axial force, IE torque), the same with the axial
# line tilted in the frontal plane, or six given components.
LOAD_LINE, TILTED, SIX_COMPONENTS = 0, 1, 2


@njit("int64(float64[::1], float64, int64[::1], int64)", cache=True, nogil=True)  # one version (see signal)
def _piece(knots, tt, last, j):  # pragma: no cover - compiled
    """The piece of tt in [0, period): last[j] if it still holds, else by bisection (clamped),
    as GaitSampler._piece (kept in last[j])."""
    i = last[j]
    if not (knots[i] <= tt < knots[i + 1]):
        lo, hi = 0, knots.shape[0]
        while lo < hi:  # bisect_right
            mid = (lo + hi) // 2
            if tt < knots[mid]:
                hi = mid
            else:
                lo = mid + 1
        i = min(max(lo - 1, 0), knots.shape[0] - 2)
        last[j] = i
    return i


# One signature: without it numba compiles a version per literal signal index k (nine for a
# six-component cycle), each a pass of its own in a first call.
@njit("float64(float64[:, :, ::1], int64, int64, float64)", cache=True, nogil=True)
def signal(coef, i, k, h):  # pragma: no cover - compiled
    """Signal k of piece i at h past the piece's start: the sampler's Horner steps."""
    return ((coef[i, k, 0] * h + coef[i, k, 1]) * h + coef[i, k, 2]) * h + coef[i, k, 3]


@njit(cache=True, nogil=True)
def pose_and_load(t, st, period, knots, coef, kx, cx, last, mode, par, q, a):  # pragma: no cover - compiled
    """The pose q (6,) at time t and state st (10,) (flexion from the gait) and the applied wrench
    a (6,) on the femur, [F; M] about the femoral origin, as GaitSimulation._pose and _applied.
    (knots, coef): the main sampler's (flexion, AP force, axial force); (kx, cx): the extra
    signals' sampler (the IE torque, or the six components); last (2,): their piece caches."""
    tt = t % period
    i = _piece(knots, tt, last, 0)
    h = tt - knots[i]
    zr = signal(coef, i, 0, h)
    fap = signal(coef, i, 1, h)
    fy = -signal(coef, i, 2, h)
    q[0], q[1], q[2], q[3], q[4], q[5] = st[0], st[1], st[2], zr, st[3], st[4]
    ie = 0.0
    f0 = f1 = f2 = m0 = m1 = m2 = 0.0
    if cx.shape[1] > 3:
        j = _piece(kx, tt, last, 1)
        hx = tt - kx[j]
        if mode == SIX_COMPONENTS:
            f0, f1, f2 = signal(cx, j, 3, hx), signal(cx, j, 4, hx), signal(cx, j, 5, hx)
            m0, m1, m2 = signal(cx, j, 6, hx), signal(cx, j, 7, hx), signal(cx, j, 8, hx)
        else:
            ie = signal(cx, j, 3, hx)
    if mode == TILTED:
        c, s = par[5], par[6]
        f0, f1, f2, m0, m1, m2 = fap, fy * c, fy * s, -fy * c * par[4], ie, 0.0
    elif mode == LOAD_LINE:
        f0, f1, f2, m0, m1, m2 = fap, fy, 0.0, -fy * par[4], ie, 0.0
    z = q[2]
    a[0], a[1], a[2], a[3], a[4], a[5] = f0, f1, f2, m0 + z * f1, m1 - z * f0, m2


@njit(cache=True, nogil=True)
def generalized5(q, w, a, k_ap, x0, k_ie, r0):  # pragma: no cover - compiled
    """Generalized forces on (x_t, y_t, z_t, adduction, rotation) of the contact wrench w (6,) and
    the applied wrench a (6,) at pose q (6,), the restraints included: the adduction row is the
    moment about the adduction axis e_a = (cos r, 0, -sin r), the rotation row M_y."""
    sg, cg = math.sin(q[5]), math.cos(q[5])
    ea = (w[3] + a[3]) * cg + (w[4] + a[4]) * 0.0 + (w[5] + a[5]) * -sg
    return (w[0] + a[0] - k_ap * (q[0] - x0), w[1] + a[1], w[2] + a[2], ea, w[4] + a[4] - k_ie * (q[5] - r0))


@njit(cache=True, nogil=True)
def generalized5_jac(q, w, jw, a, k_ap, x0, k_ie, r0, gen, jg):  # pragma: no cover - compiled
    """:func:`generalized5` into gen (5,) and its Jacobian jg (5, 6) over the six coordinates from
    the contact wrench's jw (6, 6): the moment rows through the axes e_a = (cos r, 0, -sin r) and
    e_y, the applied moment's d/dz_t ((F_y, -F_x, 0) about the femoral origin), d e_a / d rotation,
    and the restraints. Products in numpy's order (a vector times a matrix: a_0 J_0k + a_1 J_1k +
    a_2 J_2k, left to right), so the same bits as the array path it replaces."""
    sg, cg = math.sin(q[5]), math.cos(q[5])
    m0, m1, m2 = w[3] + a[3], w[4] + a[4], w[5] + a[5]
    gen[0] = w[0] + a[0] - k_ap * (q[0] - x0)
    gen[1] = w[1] + a[1]
    gen[2] = w[2] + a[2]
    gen[3] = m0 * cg + m1 * 0.0 + m2 * -sg
    gen[4] = m0 * 0.0 + m1 * 1.0 + m2 * 0.0 - k_ie * (q[5] - r0)
    for k in range(6):
        j0, j1, j2 = jw[3, k], jw[4, k], jw[5, k]
        if k == 2:  # d/dz_t of the applied moment about the femoral origin
            j0 += a[1]
            j1 -= a[0]
        for r in range(3):
            jg[r, k] = jw[r, k]
        jg[3, k] = cg * j0 + 0.0 * j1 + -sg * j2
        jg[4, k] = 0.0 * j0 + 1.0 * j1 + 0.0 * j2
    jg[0, 0] -= k_ap
    jg[3, 5] += m0 * -math.sin(q[5]) + m1 * 0.0 + m2 * -math.cos(q[5])
    jg[4, 5] -= k_ie


@njit(cache=True, nogil=True)
def state_jacobian(jg, par, out):  # pragma: no cover - compiled
    """The state's Jacobian out (10, 10) from the generalized forces' jg (5, 6) (its columns of the
    free coordinates x_t, y_t, z_t, adduction, rotation: 0, 1, 2, 4, 5), the masses and dampings."""
    cols = (0, 1, 2, 4, 5)
    for r in range(10):
        for c in range(10):
            out[r, c] = 0.0
    for k in range(5):
        out[k, 5 + k] = 1.0
        m = par[7 + k]
        for j in range(5):
            out[5 + k, j] = jg[k, cols[j]] / m
        out[5 + k, 5 + k] = -par[12 + k] / m


@njit(cache=True, nogil=True)
def rates(st, g, par, out):  # pragma: no cover - compiled
    """The state's rates out (10,): the velocities, then (g - damping v) / mass per coordinate."""
    for k in range(5):
        out[k] = st[5 + k]
    for k in range(5):
        out[5 + k] = (g[k] - par[12 + k] * st[5 + k]) / par[7 + k]


@njit(cache=True, nogil=True)
def plane_inputs(t, period, knots, coef, last):  # pragma: no cover - compiled
    """(z_r, applied F_x, applied F_y) at time t: GaitSampler.__call__'s."""
    tt = t % period
    i = _piece(knots, tt, last, 0)
    h = tt - knots[i]
    return signal(coef, i, 0, h), signal(coef, i, 1, h), -signal(coef, i, 2, h)


@njit(cache=True, nogil=True)
def plane_rates(st, f0, f1, fap, fay, par, out):  # pragma: no cover - compiled
    """The planar state's rates out (4,) = (v_x, v_y, a_x, a_y) with the contact's F_x, F_y and the
    applied fap, fay; par (5,) = k_ap, x0, mass, c_x, c_y (GaitSimulation._rhs_plane's operations)."""
    x, vx, vy = st[0], st[2], st[3]
    out[0], out[1] = vx, vy
    out[2] = (f0 + fap - par[0] * (x - par[1]) - par[3] * vx) / par[2]
    out[3] = (f1 + fay - par[4] * vy) / par[2]


@njit(cache=True, nogil=True)
def plane_jacobian(j00, j01, j10, j11, par, out):  # pragma: no cover - compiled
    """The planar state's Jacobian out (4, 4) from the contact's dF_x/dx, dF_x/dy, dF_y/dx,
    dF_y/dy (GaitSimulation._jac_plane's)."""
    m = par[2]
    for r in range(4):
        for c in range(4):
            out[r, c] = 0.0
    out[0, 2], out[1, 3] = 1.0, 1.0
    out[2, 0], out[2, 1], out[2, 2] = (j00 - par[0]) / m, j01 / m, -par[3] / m
    out[3, 0], out[3, 1], out[3, 3] = j10 / m, j11 / m, -par[4] / m


@njit(cache=True, nogil=True)
def inside(q, box):  # pragma: no cover - compiled
    """Whether pose q (6,) is within box (6, 2) (NaN is not)."""
    for k in range(6):
        if not (box[k, 0] <= q[k] <= box[k, 1]):
            return False
    return True


__all__ = ["LOAD_LINE", "SIX_COMPONENTS", "TILTED", "generalized5", "generalized5_jac", "inside", "plane_inputs",
           "plane_jacobian", "plane_rates", "pose_and_load", "rates", "signal", "state_jacobian"]
