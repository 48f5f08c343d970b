"""Static analysis: the y_t at which the EF axial force equals an applied load.

For fixed x_t and z_r, F_y(y_t) is zero above the contact onset y_c and grows
monotonically below it. The onset is found by Newton iteration on the largest radial
penetration; each load is then bracketed in the penetration ``delta = y_c - y_t`` and
solved with Brent's method on ``sqrt(F_y) - sqrt(load)``, which is close to linear in
delta for Hertz-like contact (F ~ delta^1.5 to delta^2), so few evaluations suffice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from scipy.optimize import brentq

from .ef import EFModel, LayerExhaustedError
from .errors import StaticAnalysisError


@dataclass(frozen=True)
class StaticResult:
    """Equilibrium of one applied load: pose y (m) and the EF loads there (N, N*m)."""

    x: float
    z_r: float
    load: float
    y: float
    fx: float
    fy: float
    mz: float
    evaluations: int

    def to_dict(self) -> dict[str, float | int]:
        return dict(vars(self))


def contact_onset(model: EFModel, x: float, zr: float, y0: float | None = None,
                  tol: float = 1e-10, max_iter: int = 50) -> tuple[float, int]:
    """The y_t (m) at which the femur first touches the insert, and evaluations used."""
    lo, hi = model.limits[1][1]
    y = 0.5 * (lo + hi) if y0 is None else y0
    model.check_pose(x, y, zr)
    for it in range(1, max_iter + 1):
        dmax, slope = model.max_radial_penetration(x, y, zr)
        # slope = d delta / d y_t, about -1 where the femur faces the insert; a
        # shallower value means the argmax sits on a flank: take a plain step then.
        step = dmax / max(-slope, 0.3)
        y = min(max(y + step, lo), hi)
        if abs(step) < tol:
            return y, it
    raise StaticAnalysisError(f"contact onset at x_t={x:.6g} m, z_r={zr:.6g} rad did not converge "
                              f"in {max_iter} iterations (does the femur face the insert?)")


def static_analysis(model: EFModel, x: float, zr: float, loads: Sequence[float],
                    xtol: float = 1e-12) -> list[StaticResult]:
    """Equilibria for the applied axial loads (N, > 0) at fixed x_t (m) and z_r (rad)."""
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
        out = model.loads(x, yc - delta, zr, detail=False)
        evals += counter[0] + 1
        results[load] = StaticResult(x=x, z_r=zr, load=load, y=yc - delta, fx=out.fx, fy=out.fy,
                                     mz=out.mz, evaluations=evals)
        prev = (delta, out.fy)
        evals = 0
    return [results[load] for load in loads]


def _cannot_carry(load: float, x: float, zr: float, h: float, delta: float,
                  force: float) -> StaticAnalysisError:
    return StaticAnalysisError(
        f"applied load {load:g} N cannot be carried at x_t={x:.6g} m, z_r={zr:.6g} rad: "
        f"no penetration below the layer thickness {h * 1e3:g} mm carries it (F_y reaches "
        f"{force:.6g} N at {delta * 1e3:.4g} mm below contact onset)")
