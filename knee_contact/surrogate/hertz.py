"""Per-point fit of the Hertzian form F_y = k (y_max - y)^n (docs/design.md, section 5, eq. 1).

At one design point (x_t, z_r) the static analyses give pairs (y_i, F_i). Nonlinear
least squares (scipy.optimize.least_squares, trust-region reflective with bounds)
finds y_max, k and n; the residuals are absolute, in N, as the surrogate is judged on
absolute force errors, scaled by the largest load for conditioning.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from .evaluate import log_quadratic_forces
from .law import D_REF

# Bounds of the exponent: 1 is a flat punch's linear rise, 3 is far past the 2 of an
# elastic-foundation paraboloid and the 1.5 of a cylinder.
N_BOUNDS = (0.8, 3.5)
# y_max above the lightest load's y: at most 2 mm (contact onset lies micrometres above).
YMAX_SPAN = 2e-3


@dataclass(frozen=True)
class HertzFit:
    y_max: float
    k: float
    n: float
    rms_residual: float  # N
    rel_rms_residual: float  # RMS residual / RMS load
    ok: bool
    message: str
    onset_at_lightest_load: bool = False  # y_max held at the lightest load's y (its bound)

    def predict(self, y: np.ndarray) -> np.ndarray:
        d = np.maximum(self.y_max - np.asarray(y, float), 0.0)
        return self.k * d**self.n


def fit_hertz(y: np.ndarray, f: np.ndarray, max_rel_rms: float = 0.05) -> HertzFit:
    """Fit (y_max, k, n) to pairs y (m) and F_y (N); ``ok`` False with a reason if not.

    A fit depends on its pairs alone, and an adaptive design refits every point's fields after
    each batch: the fits of pairs met before are kept (bitwise the same pairs, the same answer;
    they were about half of a six-DOF build's fitting).
    """
    y, f = np.asarray(y, float), np.asarray(f, float)
    if y.ndim != 1 or y.shape != f.shape:
        return _fit_hertz(y, f, max_rel_rms)
    return _fit_hertz_kept(y.tobytes(), f.tobytes(), float(max_rel_rms))


@functools.lru_cache(maxsize=1 << 16)
def _fit_hertz_kept(yb: bytes, fb: bytes, max_rel_rms: float) -> HertzFit:
    return _fit_hertz(np.frombuffer(yb), np.frombuffer(fb), max_rel_rms)


def _fit_hertz(y: np.ndarray, f: np.ndarray, max_rel_rms: float) -> HertzFit:
    if y.shape != f.shape or y.size < 3 or not (np.all(np.isfinite(y)) and np.all(np.isfinite(f))):
        return HertzFit(math.nan, math.nan, math.nan, math.nan, math.nan, False,
                        "needs at least 3 finite (y, F_y) pairs")
    order = np.argsort(f)
    y, f = y[order], f[order]
    if np.any(f <= 0) or np.any(np.diff(y) >= 0):
        return HertzFit(math.nan, math.nan, math.nan, math.nan, math.nan, False,
                        "F_y must be positive and y must fall as the load grows")
    y_top = y[0]
    # Start: exponent 2 through the two lightest points gives the onset.
    q = math.sqrt(f[0] / f[1])
    d0 = max((y[0] - y[1]) * q / (1 - q), 1e-7)
    scale_f = float(f.max())
    s_um = 1e6  # y_max offset in micrometres

    def unpack(p: np.ndarray) -> tuple[float, float, float]:
        return y_top + p[0] / s_um, math.exp(p[1]), p[2]

    def resid(p: np.ndarray) -> np.ndarray:
        ym, k, n = unpack(p)
        return (k * (ym - y) ** n - f) / scale_f

    def jac(p: np.ndarray) -> np.ndarray:
        # Analytic: a difference Jacobian cost 4 residuals a step, and its error set the steps'
        # end at tolerances of 1e-14. d = y_max - y > 0 (y_max lies above the lightest load's y).
        ym, k, n = unpack(p)
        d = ym - y
        g = k * d**n / scale_f
        return np.stack([g * n / d / s_um, g, g * np.log(d)], axis=1)

    n0 = 2.0
    k0 = f[-1] / (d0 + y_top - y[-1]) ** n0
    p0 = np.array([d0 * s_um, math.log(k0), n0])
    lb = np.array([1e-6, -50.0, N_BOUNDS[0]])
    ub = np.array([YMAX_SPAN * s_um, 200.0, N_BOUNDS[1]])
    p0 = np.clip(p0, lb + 1e-9, ub - 1e-9)
    try:
        res = optimize.least_squares(resid, p0, jac=jac, bounds=(lb, ub), method="trf", x_scale="jac",
                                     xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
    except (ValueError, FloatingPointError) as e:
        return HertzFit(math.nan, math.nan, math.nan, math.nan, math.nan, False, f"least squares failed: {e}")
    ym, k, n = unpack(res.x)
    rms, rel, message, pinned = _judged(res, f, scale_f, max_rel_rms, _HERTZ_PARAMETERS, lb, ub)
    return HertzFit(ym, k, n, rms, rel, message == "ok", message, pinned)


# The fitted parameters' names, as a failure message names one at its bound (the first, the
# onset, is fitted in micrometres above the lightest load's y).
_HERTZ_PARAMETERS = ("the onset", "log k", "the exponent n")
_LOG_QUADRATIC_PARAMETERS = ("the onset", "the log penetration at the first reference load",
                             "the log of the log-penetration step to the second",
                             "the log of the log-penetration step to the third")


def _judged(res: optimize.OptimizeResult, f: np.ndarray, scale_f: float, max_rel_rms: float,
            names: tuple[str, ...], lb: np.ndarray, ub: np.ndarray) -> tuple[float, float, str, bool]:
    """A point fit's least-squares result ``res`` (onset first among its parameters, residuals
    scaled by ``scale_f``) against the loads f: RMS residual (N), relative RMS, "ok" or its
    problems, and whether the onset sits at its lower bound. ``names``, ``lb``, ``ub``: the
    parameters' names and bounds, as the message names one at its bound.

    y_max at its lower bound is the physical limit (contact at the lightest load's y: on a
    faceted mesh the first micrometres carry less than the curve through the heavier loads
    says); the residual judges that fit. Any other bound (the 2 mm span, n, the law's shape) is a
    failure."""
    r = res.fun * scale_f
    rms = float(np.sqrt(np.mean(r**2)))
    rel = rms / float(np.sqrt(np.mean(f**2)))
    problems = []
    if not res.success:
        problems.append(f"optimizer: {res.message}")
    at = [f"{names[0]} at its upper bound, {ub[0] * 1e-3:g} mm above the lightest load's y" if i == 0 else
          f"{names[i]} at its {'lower' if m == -1 else 'upper'} bound {(lb if m == -1 else ub)[i]:g}"
          for i, m in enumerate(res.active_mask) if m == 1 or (m == -1 and i > 0)]
    if at:
        problems.append("a parameter is at its bound: " + ", ".join(at))
    if rel > max_rel_rms:
        problems.append(f"relative RMS residual {rel:.3g} > {max_rel_rms}")
    return rms, rel, "; ".join(problems) or "ok", bool(res.active_mask[0] == -1)


@dataclass(frozen=True)
class LogQuadraticFit:
    """A log-quadratic law's fit (:func:`fit_log_quadratic`): the onset y_max and the approach
    y_t at each reference load ``y_ref`` (3,) m, on the start ``hertz``'s pairs."""

    y_max: float
    y_ref: tuple[float, float, float]
    rms_residual: float  # N
    rel_rms_residual: float  # RMS residual / RMS load
    ok: bool
    message: str
    hertz: HertzFit
    onset_at_lightest_load: bool = False


def fit_log_quadratic(y: np.ndarray, f: np.ndarray, loads_n: tuple[float, ...], start: HertzFit,
                      max_rel_rms: float = 0.05) -> LogQuadraticFit:
    """Fit the log-quadratic law (:func:`~knee_contact.surrogate.evaluate.log_quadratic`, the
    kernels' own, tails included) to pairs y (m) and F_y (N) from the Hertz fit ``start`` (its
    parameters, whether or not it met its own residual bound): the onset and the approach at the
    three reference loads ``loads_n`` (N). Absolute residuals scaled
    by the largest load, as :func:`fit_hertz`; the approaches are parametrised so that they fall
    as the load grows (log-penetrations l1 < l2 < l3)."""
    def failed(msg: str) -> LogQuadraticFit:
        nan = math.nan
        return LogQuadraticFit(nan, (nan, nan, nan), nan, nan, False, msg, start)

    if not (math.isfinite(start.k) and math.isfinite(start.n) and math.isfinite(start.y_max)):
        return failed(f"no Hertz start: {start.message}")  # bad pairs: too few, or not rising
    y, f = np.asarray(y, float), np.asarray(f, float)
    lf = np.log(np.asarray(loads_n, float))
    order = np.argsort(f)
    y, f = y[order], f[order]
    y_top, scale_f, s_um = y[0], float(f.max()), 1e6
    out, one = np.empty(len(y)), np.ones(len(y))

    def unpack(p: np.ndarray) -> tuple[float, float, float, float]:
        ym = y_top + p[0] / s_um
        ls = (p[1], p[1] + math.exp(p[2]), p[1] + math.exp(p[2]) + math.exp(p[3]))
        return ym, *(ym - D_REF * math.exp(v) for v in ls)  # type: ignore[return-value]

    def resid(p: np.ndarray) -> np.ndarray:
        ym, y1, y2, y3 = unpack(p)
        log_quadratic_forces(ym * one, y1 * one, y2 * one, y3 * one, lf, y, D_REF, out)
        return (out - f) / scale_f

    # Start: the Hertz law's approaches at the reference loads.
    lk = [(v - math.log(start.k)) / start.n - math.log(D_REF) for v in lf]
    p0 = np.array([(start.y_max - y_top) * s_um, lk[0], math.log(lk[1] - lk[0]), math.log(lk[2] - lk[1])])
    lb = np.array([1e-6, -30.0, -12.0, -12.0])
    ub = np.array([YMAX_SPAN * s_um, 30.0, 5.0, 5.0])
    p0 = np.clip(p0, lb + 1e-9, ub - 1e-9)
    try:
        res = optimize.least_squares(resid, p0, jac="3-point", bounds=(lb, ub), method="trf", x_scale="jac",
                                     xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=4000)
    except (ValueError, FloatingPointError) as e:
        return failed(f"least squares failed: {e}")
    ym, y1, y2, y3 = unpack(res.x)
    rms, rel, message, pinned = _judged(res, f, scale_f, max_rel_rms, _LOG_QUADRATIC_PARAMETERS, lb, ub)
    return LogQuadraticFit(ym, (y1, y2, y3), rms, rel, message == "ok", message, start, pinned)
