"""Static analysis: the y_t at which the EF axial force equals an applied load.

For fixed x_t and z_r, F_y(y_t) is zero above the contact onset y_c and grows
monotonically below it. The onset is bracketed on the largest radial penetration (Newton
steps supply the points, a scan from the upper pose limit backs them up) and narrowed
inside its bracket; each load is then bracketed in the penetration ``delta = y_c - y_t`` and
solved with Brent's method on ``sqrt(F_y) - sqrt(load)``, which is close to linear in
delta for Hertz-like contact (F ~ delta^1.5 to delta^2), so few evaluations suffice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from scipy.optimize import brentq

from .ef import EFModel, LayerExhaustedError, RestrictedModel
from .errors import StaticAnalysisError

# Largest step of F_y across the load (relative) accepted as the solution of a static analysis.
JUMP_TOLERANCE = 0.02


@dataclass(frozen=True)
class StaticResult:
    """Equilibrium of one applied load: pose y (m) and the EF loads there (N, N*m).

    ``edge_share`` is the largest over the regions of the share of a region's normal force on
    its boundary ring, and ``edge_contact`` whether any region's exceeds ``contact.edge_share``
    (its patch is cut by the region's boundary: the surrogate's design does not fit it).
    """

    x: float
    z_r: float
    load: float
    y: float
    fx: float
    fy: float
    mz: float
    evaluations: int
    edge_share: float = 0.0
    edge_contact: bool = False

    def to_dict(self) -> dict[str, float | int]:
        return dict(vars(self))


def _held(model: EFModel | RestrictedModel) -> RestrictedModel:
    """The planar interface (x_t, y_t, z_r) of an EF model: as given if it is one with the other
    three coordinates held (:meth:`EFModel.at`), else the model on the plane."""
    return model.at() if isinstance(model, EFModel) else model


def contact_onset(model: EFModel | RestrictedModel, x: float, zr: float, y0: float | None = None,
                  tol: float = 1e-10, newton_iter: int = 12) -> tuple[float, int]:
    """The y_t (m) at which the femur first touches the insert, and evaluations used, for an EF
    model on the plane or one with z_t, adduction and rotation held (:meth:`EFModel.at`).

    g(y) = the largest penetration (negative: the gap) is negative far above the insert
    and positive once the femur is in it. Newton steps on g (fast where g is smooth) only
    supply points; the onset is then the sign change of g bracketed between the highest
    point found in contact and a point above it clear of the insert (at worst the upper
    pose limit), narrowed by Illinois regula falsi. If Newton found no point in contact, a downward
    scan from the upper pose limit finds one: it cannot fail where the femur reaches the
    insert within ``contact.pose_limits``. The y_t returned is the bracket's clear end, so
    F_y there is 0, and F_y > 0 within ``tol`` below it.
    """
    model = _held(model)
    lo, hi = model.limits[1][1]
    model.check_pose(x, hi, zr)
    evals = [0]

    def g(y: float) -> tuple[float, float]:
        evals[0] += 1
        return model.max_radial_penetration(x, y, zr)

    def clear_at_top() -> None:
        g_hi = g(hi)[0]
        if g_hi >= 0:
            raise StaticAnalysisError(f"contact onset at x_t={x:.6g} m, z_r={zr:.6g} rad: the femur is in the "
                                      f"insert even at the upper pose limit y_t={hi:.6g} m (contact.pose_limits.y_mm)")
        seen.append((hi, g_hi))

    seen: list[tuple[float, float]] = []
    y = min(max(0.5 * (lo + hi) if y0 is None else y0, lo), hi)
    for _ in range(newton_iter):
        dmax, slope = g(y)
        seen.append((y, dmax))
        # slope = d delta / d y_t, about -1 where the femur faces the insert; a
        # shallower value means the argmax sits on a flank: take a plain step then.
        step = dmax / max(-slope, 0.3)
        if abs(step) < tol:
            break
        y = min(max(y + step, lo), hi)
    inside = [p for p in seen if p[1] > 0]
    if not inside:
        # Converged from above, as Newton usually does on a convex profile: one probe below.
        y_c = min(seen, key=lambda p: abs(p[1]))[0]
        probe = y_c - 1e3 * tol
        if probe >= lo:
            gp = g(probe)[0]
            seen.append((probe, gp))
            if gp > 0:
                inside = [(probe, gp)]
    if not inside:
        clear_at_top()
        inside = _scan_for_contact(g, lo, hi, seen)
        if not inside:
            raise StaticAnalysisError(
                f"contact onset at x_t={x:.6g} m, z_r={zr:.6g} rad: the femur does not reach the insert for any "
                f"y_t in contact.pose_limits.y_mm [{lo * 1e3:g}, {hi * 1e3:g}] mm (does the femur face the insert?)")
    y_in, g_in = max(inside)
    if not any(p[1] <= 0 and p[0] > y_in for p in seen):
        clear_at_top()  # the upper pose limit closes the bracket
    y_out, g_out = min((p for p in seen if p[1] <= 0 and p[0] > y_in), key=lambda p: p[0])
    # Illinois regula falsi on the bracket: superlinear where g is smooth, and every step
    # stays inside the bracket, which shrinks to ``tol`` whatever g does.
    # Done when the bracket is narrower than tol, or when the clear end is within tol of
    # contact by Newton's measure (the criterion of the Newton steps above).
    side = 0
    for _ in range(200):
        if y_out - y_in <= tol or -g_out <= 0.3 * tol:
            break
        y = y_out - g_out * (y_out - y_in) / (g_out - g_in)
        if not y_in < y < y_out:
            y = 0.5 * (y_in + y_out)
        gy = g(y)[0]
        if gy > 0:
            y_in, g_in = y, gy
            g_out = 0.5 * g_out if side == -1 else g_out
            side = -1
        else:
            y_out, g_out = y, gy
            g_in = 0.5 * g_in if side == 1 else g_in
            side = 1
    return y_out, evals[0]


def _scan_for_contact(g, lo: float, hi: float, seen: list[tuple[float, float]],
                      step: float = 5e-4) -> list[tuple[float, float]]:
    """Walk down from the upper pose limit until the femur is in the insert.

    The region in contact spans at least the femur's thickness along y_t (centimetres),
    so a 0.5 mm step cannot jump over it.
    """
    y = hi - step
    while y >= lo:
        gy = g(y)[0]
        seen.append((y, gy))
        if gy > 0:
            return [(y, gy)]
        y -= step
    return []


def static_analysis(model: EFModel | RestrictedModel, x: float, zr: float, loads: Sequence[float],
                    xtol: float = 1e-12) -> list[StaticResult]:
    """Equilibria for the applied axial loads (N, > 0) at fixed x_t (m) and z_r (rad), for an EF
    model on the plane or one with z_t, adduction and rotation held (:meth:`EFModel.at`)."""
    model = _held(model)
    for load in loads:
        if not (math.isfinite(load) and load > 0):
            raise StaticAnalysisError(f"applied load {load!r} N: expected a finite load > 0 N")
    yc, evals = contact_onset(model, x, zr)
    h = model.h
    y_floor = model.limits[1][1][0]
    results: dict[float, StaticResult] = {}
    prev: tuple[float, float] | None = None  # (delta, load) of the last solution
    counter = [0]

    def fy_at(delta: float) -> float:
        counter[0] += 1
        return model.loads(x, yc - delta, zr, detail=False).fy

    for load in sorted(set(loads)):
        counter[0] = 0
        # Bracket: delta_lo carries less than the load, delta_hi at least the load.
        d_lo, f_lo = (prev if prev else (0.0, 0.0))
        guess = d_lo * math.sqrt(load / f_lo) if f_lo > 0 else 5e-5 * math.sqrt(load / 1000.0)
        d_cap = min(h, yc - y_floor)  # deepest delta that might still be evaluated
        d_try = min(max(guess, d_lo * 1.0001 + 1e-9), 0.999 * d_cap)
        d_hi = f_hi = None
        while d_hi is None:
            try:
                f = fy_at(d_try)
            except LayerExhaustedError:
                d_cap = d_try
                if d_cap - d_lo < 1e-9:
                    raise _cannot_carry(load, x, zr, h, d_lo, f_lo) from None
                d_try = 0.5 * (d_lo + d_cap)
                continue
            if f >= load:
                d_hi, f_hi = d_try, f
            else:
                d_lo, f_lo = d_try, f
                nxt = d_try * (math.sqrt(load / f) * 1.05 if f > 0 else 2.0)
                d_try = min(max(nxt, d_try * 1.05), 0.5 * (d_try + d_cap))
                if d_cap - d_lo < 1e-9:
                    raise _cannot_carry(load, x, zr, h, d_lo, f_lo)
        sl = math.sqrt(load)
        if f_hi == load:
            delta = d_hi
        else:
            delta = brentq(lambda dd, sl=sl: math.sqrt(fy_at(dd)) - sl, d_lo, d_hi, xtol=xtol, rtol=1e-12)
        out = model.loads(x, yc - delta, zr)  # with the per-region sums: its edge contact
        if abs(out.fy - load) > JUMP_TOLERANCE * load:
            # Brent converges to a sign change, and on a faceted mesh F_y steps a little where
            # the tangent plane of a penetrating element turns at a facet edge (0.2 % of 10 N
            # measured): the result is the crossing, with its own F_y. A large step is no mesh.
            raise StaticAnalysisError(
                f"applied load {load:g} N at x_t={x:.6g} m, z_r={zr:.6g} rad: F_y jumps past it at "
                f"y_t={yc - delta:.9g} m ({out.fy:.6g} N there); is the femoral mesh smooth where it touches?")
        evals += counter[0] + 1
        edge = max((r.edge_share for r in out.regions.values()), default=0.0)
        results[load] = StaticResult(x=x, z_r=zr, load=load, y=yc - delta, fx=out.fx, fy=out.fy,
                                     mz=out.mz, evaluations=evals, edge_share=edge, edge_contact=out.edge_contact)
        prev = (delta, out.fy)
        evals = 0
    return [results[load] for load in loads]


def _cannot_carry(load: float, x: float, zr: float, h: float, delta: float,
                  force: float) -> StaticAnalysisError:
    return StaticAnalysisError(
        f"applied load {load:g} N cannot be carried at x_t={x:.6g} m, z_r={zr:.6g} rad: "
        f"no penetration below the layer thickness {h * 1e3:g} mm carries it (F_y reaches "
        f"{force:.6g} N at {delta * 1e3:.4g} mm below contact onset)")
