"""Scalar field models over scaled inputs: universal Kriging and poly-Fourier.

Both follow one small interface, after SMT: construct with validated options,
``fit(x, y)`` on training inputs ``x`` (m, dim) and outputs ``y`` (m,), then
``predict(x)`` (n,) and ``predict_gradient(x)`` (n, dim): the planar fields have two inputs
(x_t, flexion), a six-DOF condyle's five. Inputs are used as given; the
caller scales them (to [-1, 1] here) so that options mean the same on any domain.
Both can be written to and read from plain arrays (``to_arrays`` / ``from_arrays``).

Why a Kriging of our own: the paper's Kriging has a quartic polynomial trend with a
Gaussian correlation and maximum-likelihood length scales (universal Kriging, as in the
DACE toolbox). scikit-learn's GaussianProcessRegressor has no polynomial trend, and
SMT's KRG offers constant, linear and quadratic trends only, so this module implements
the DACE formulation (Lophaven, Nielsen & Sondergaard 2002) in about a hundred lines,
tested against its defining properties.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import linalg, optimize
from threadpoolctl import threadpool_limits

from ..config import KrigingConfig as KrigingOptions
from ..config import PolyFourierConfig as PolyFourierOptions
from ..errors import ConfigError, KneeContactError


class SurrogateError(KneeContactError):
    """A surrogate cannot be fitted, or a model file is invalid."""


def single_threaded_blas() -> threadpool_limits:
    """Context: BLAS on one thread. The fits are thousands of small products and solves
    (150 x 42); OpenBLAS's threads cost more than they save there, and on a loaded
    2-core machine the poly-Fourier fit took 32 s with them against 1.4 s without."""
    return threadpool_limits(limits=1, user_api="blas")


def monomial_exponents(degree: int, dim: int = 2) -> np.ndarray:
    """Exponents (p, dim) of all monomials of total degree <= ``degree``, graded order."""
    exps = [e for d in range(degree + 1) for e in itertools.product(range(d + 1), repeat=dim) if sum(e) == d]
    return np.array(exps, dtype=np.int64)


def monomials(x: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Monomial basis (n, p) at points x (n, dim)."""
    return np.prod(x[:, None, :] ** exps[None, :, :], axis=2)


def correlation(a: np.ndarray, b: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Gaussian correlation (n, m) between points a (n, dim) and b (m, dim):
    exp(-sum_l theta_l (a_l - b_l)^2). Summed one input at a time: the (n, m, dim) array of
    squared differences was 120 MB for an adaptive design's 4096 candidates and 760 sites."""
    e = np.zeros((len(a), len(b)))
    for axis, th in enumerate(np.asarray(theta, float)):
        diff = a[:, axis, None] - b[None, :, axis]
        e += th * diff * diff
    return np.exp(-e, out=e)


def add_nugget(r: np.ndarray, nugget: float) -> np.ndarray:
    """R (m, m) with its diagonal raised by the nugget and 10 m eps (round-off of a correlation
    matrix of m sites), in place: every factorisation of a fitted model's R uses this one."""
    r[np.diag_indices_from(r)] += nugget + 10 * np.finfo(float).eps * len(r)
    return r


def _monomials_grad(x: np.ndarray, exps: np.ndarray, axis: int) -> np.ndarray:
    """Derivative (n, p) of each monomial along input ``axis``."""
    e = exps.copy()
    coef = e[:, axis].astype(float)
    e[:, axis] = np.maximum(e[:, axis] - 1, 0)
    return coef[None, :] * monomials(x, e)


# ------------------------------------------------------------------------- Kriging
class Kriging:
    """Universal Kriging: polynomial trend + Gaussian correlation, MLE length scales.

    Model ``y(x) = f(x)^T beta + Z(x)``, ``corr(Z(a), Z(b)) = exp(-sum_l theta_l (a_l - b_l)^2)``.
    ``theta`` maximises the concentrated likelihood, i.e. minimises
    ``sigma^2(theta) det(R)^(1/m)`` (DACE), in log space with L-BFGS-B from several starts.
    """

    kind = "kriging"

    def __init__(self, options: KrigingOptions | None = None, dim: int = 2):
        self.options = options or KrigingOptions()
        _validate(self.options)
        self.exps = monomial_exponents(self.options.trend_degree, dim)

    # -- fitting
    def _decomposed(self, log_theta: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """What :meth:`_factor` takes from theta and the sites alone, for any outputs: the
        Cholesky factor c of R, the whitened trend ft = c^-1 F with its QR factors q, g, and R
        itself; None where R is not positive definite."""
        theta = np.exp(log_theta)
        d2 = self._d2  # (m, m, dim)
        r = add_nugget(np.exp(-np.tensordot(d2, theta, axes=([2], [0]))), self.options.nugget)
        try:
            c = linalg.cholesky(r, lower=True)
        except linalg.LinAlgError:
            return None
        ft = linalg.solve_triangular(c, self._f, lower=True)
        q, g = linalg.qr(ft, mode="economic")
        return c, ft, q, g, r

    def _factor(self, log_theta: np.ndarray, y: np.ndarray | None = None,
                parts: tuple[np.ndarray, ...] | None = None):
        """Cholesky factor c of R, the trend's beta, the whitened residual rho = c^-1 (y - F beta)
        and sigma^2 (one output) at log theta, for the outputs ``y`` (m,) or (m, K) (default: the
        fitted one); None where R is not positive definite. Also R itself, for the gradient.
        ``parts``: :meth:`_decomposed` at this theta, of a model at the same sites (the fields
        fitted with one theta share it)."""
        y = self._y if y is None else y
        parts = self._decomposed(log_theta) if parts is None else parts
        if parts is None:
            return None
        c, ft, q, g, r = parts
        yt = linalg.solve_triangular(c, y, lower=True)
        beta = linalg.solve_triangular(g, q.T @ yt)
        rho = yt - ft @ beta
        sigma2 = float(rho @ rho) / len(r) if rho.ndim == 1 else math.nan  # one output: its variance
        return c, beta, rho, sigma2, r

    def _likelihood(self, log_theta: np.ndarray, ymat: np.ndarray, gradient: bool = True,
                    parts: tuple[np.ndarray, ...] | None = None):
        """The objective J = sum_k log sigma_k^2 + K log det(R) / m of K outputs ``ymat`` (m, K)
        sharing theta (the sum of their concentrated likelihoods, negated: DACE's
        sigma^2 det(R)^(1/m) in logs), and with ``gradient`` also dJ/d log theta (dim,).

        The gradient is analytic (Mardia & Marshall 1984; the envelope theorem takes beta out, as
        it minimises the quadratic form): with gamma_k = R^-1 (y_k - F beta_k) and D_l the
        squared distances along input l, dR/d log theta_l = -theta_l D_l o R and
        dJ/d log theta_l = theta_l / m * sum_ij (sum_k gamma_k gamma_k^T / sigma_k^2 - K R^-1)_ij
        (D_l o R)_ij. One factorisation and one inverse, where central differences took 2 dim
        factorisations and forward ones dim + 1, with errors L-BFGS-B stopped on.
        """
        fac = self._factor(log_theta, ymat, parts)
        if fac is None:
            return (1e300, np.zeros(len(log_theta))) if gradient else 1e300
        c, _, rho, _, r = fac
        m, k = rho.shape
        sigma2 = np.maximum(np.sum(rho * rho, axis=0) / m, 1e-300)
        j = float(np.sum(np.log(sigma2)) + k * 2.0 * np.sum(np.log(np.diag(c))) / m)
        if not gradient:
            return j
        gamma = linalg.solve_triangular(c, rho, lower=True, trans="T")  # (m, K)
        rinv, info = linalg.lapack.dpotri(c, lower=1)
        if info != 0:
            return 1e300, np.zeros(len(log_theta))
        rinv = np.tril(rinv) + np.tril(rinv, -1).T
        w = (gamma / sigma2) @ gamma.T - k * rinv
        w *= r
        grad = np.exp(log_theta) / m * np.tensordot(w, self._d2, axes=([0, 1], [0, 1]))
        return j, grad

    def _objective(self, log_theta: np.ndarray, parts: tuple[np.ndarray, ...] | None = None) -> float:
        """This output's own objective, log of sigma^2 det(R)^(1/m)."""
        return self._likelihood(log_theta, self._y[:, None], gradient=False, parts=parts)

    def _prepare(self, x: np.ndarray, y: np.ndarray, like: Kriging | None = None) -> None:
        """Standardise y and keep x, F and the squared distances d2 (m, m, dim) (``like``'s,
        another model's at the same x, if given)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if x.ndim != 2 or y.shape != (len(x),) or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise SurrogateError("kriging fit needs finite x (m, dim) and y (m,)")
        if len(x) <= len(self.exps):
            raise SurrogateError(f"kriging with a degree-{self.options.trend_degree} trend needs more than "
                                 f"{len(self.exps)} points, got {len(x)}")
        self.mean, self.std = float(y.mean()), float(y.std()) or 1.0
        self._y = (y - self.mean) / self.std
        self.x = x
        if like is None:
            self._d2, self._f = (x[:, None, :] - x[None, :, :]) ** 2, monomials(x, self.exps)
        else:
            self._d2, self._f = like._d2, like._f

    def _finish(self, log_theta: np.ndarray, objective: float, parts: tuple[np.ndarray, ...] | None = None) -> None:
        fac = self._factor(log_theta, parts=parts)
        if fac is None:
            raise SurrogateError("kriging correlation matrix is not positive definite at the optimum")
        c, beta, rho, sigma2, _ = fac
        self.theta = np.exp(log_theta)
        self.beta = beta
        self.gamma = linalg.solve_triangular(c.T, rho)  # R^-1 (y - F beta)
        self.sigma2 = sigma2
        self.likelihood_objective = float(objective)
        del self._d2

    def _maximise_likelihood(self, ymat: np.ndarray, starts: int | None = None) -> optimize.OptimizeResult:
        """log theta minimising :meth:`_likelihood` of the outputs ``ymat`` (m, K): L-BFGS-B on the
        analytic gradient from ``starts`` points (the options' by default: theta0, then seeded
        random ones)."""
        dim = self._d2.shape[2]
        lo, hi = np.log(self.options.theta_bounds)
        rng = np.random.default_rng(12345)
        count = self.options.starts if starts is None else starts
        starts_at = [np.full(dim, math.log(self.options.theta0))]
        starts_at += [rng.uniform(lo, hi, dim) for _ in range(count - 1)]
        best = None
        for s in starts_at:
            res = optimize.minimize(self._likelihood, s, args=(ymat,), jac=True, method="L-BFGS-B",
                                    bounds=[(lo, hi)] * dim)
            if best is None or res.fun < best.fun:
                best = res
        return best

    def fit_fixed(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> Kriging:
        """Fit with the length scales theta (dim,) as given, not by maximum likelihood (the
        adaptive design between its refits)."""
        self._prepare(x, y)
        self._finish(np.log(np.asarray(theta, float)), math.nan)
        return self

    def fit(self, x: np.ndarray, y: np.ndarray) -> Kriging:
        self._prepare(x, y)
        best = self._maximise_likelihood(self._y[:, None])
        self._finish(best.x, best.fun)
        return self

    @classmethod
    def fit_shared(cls, x: np.ndarray, ys: list[np.ndarray], options: KrigingOptions | None = None,
                   first_own_start: bool = False, theta: np.ndarray | None = None) -> list[Kriging]:
        """Fit several outputs at the same points with one theta, maximising the sum of
        their concentrated log-likelihoods (each keeps its own trend and variance): one
        correlation matrix and factorisation for all of them. With ``first_own_start`` also from
        the first output's own optimum (below). With ``theta`` (dim,) the length scales as given
        (:meth:`fit_fixed` of each output, the same bits, R factorised once for all)."""
        dim = np.shape(x)[1]
        models = [cls(options, dim) for _ in ys]
        models[0]._prepare(x, ys[0])
        for m, y in zip(models[1:], ys[1:], strict=True):
            m._prepare(x, y, models[0])  # the squared distances (m, m, dim) and the trend's F once
        if theta is not None:
            log_theta = np.log(np.asarray(theta, float))
            parts = models[0]._decomposed(log_theta)
            for m in models:
                m._finish(log_theta, math.nan, parts)
            return models
        ymat = np.stack([m._y for m in models], axis=1)
        best = models[0]._maximise_likelihood(ymat)
        if first_own_start and len(models) > 1:
            # Fields that differ by a smooth offset (the planar log-quadratic law's approaches at
            # its reference loads) share a likelihood with a second basin at short length scales,
            # where theta0 and the random starts can all end (test_law). The six-DOF fields, which
            # showed none (the same optimum from this start), go without: it costs them 30-45 %.
            own = models[0]._maximise_likelihood(ymat[:, :1], starts=1)
            res = optimize.minimize(models[0]._likelihood, own.x, args=(ymat,), jac=True, method="L-BFGS-B",
                                    bounds=[tuple(np.log(models[0].options.theta_bounds))] * len(own.x))
            if res.fun < best.fun:
                best = res
        parts = models[0]._decomposed(best.x)  # R, its factor and the whitened trend: once for all outputs
        for m in models:
            m._finish(best.x, m._objective(best.x, parts), parts)
        return models

    # -- prediction
    def _corr(self, x: np.ndarray) -> np.ndarray:
        return correlation(x, self.x, self.theta)

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        yn = monomials(x, self.exps) @ self.beta + self._corr(x) @ self.gamma
        return self.mean + self.std * yn

    def predict_variance(self, x: np.ndarray, sites: np.ndarray | None = None) -> np.ndarray:
        """Kriging predictive variance (n,) at x, in the output's units squared (DACE's MSE).

        The variance depends on where the data are, not on their values: ``sites`` (k, dim)
        gives other sites than the fitted ones (e.g. with points still being computed), at
        this model's theta and process variance.
        """
        sites = self.x if sites is None else np.asarray(sites, float)
        return self.sigma2 * self.std**2 * kriging_variance(sites, np.atleast_2d(np.asarray(x, float)), self.theta,
                                                             self.exps, self.options.nugget)

    def predict_gradient(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        r = self._corr(x)  # (n, m)
        out = np.empty_like(x)
        for a in range(x.shape[1]):
            dr = -2.0 * self.theta[a] * (x[:, [a]] - self.x[None, :, a]) * r
            out[:, a] = _monomials_grad(x, self.exps, a) @ self.beta + dr @ self.gamma
        return self.std * out

    def leave_one_out(self) -> np.ndarray:
        """Leave-one-out residuals (m,) at fixed theta (each point refitted without it)."""
        keep_opts = self.options
        res = np.empty(len(self.x))
        y = self.mean + self.std * self._y
        for i in range(len(self.x)):
            m = np.ones(len(self.x), bool)
            m[i] = False
            k = Kriging.__new__(Kriging)
            k.options, k.exps = keep_opts, self.exps
            k.mean, k.std = self.mean, self.std
            k._y = self._y[m]
            k.x = self.x[m]
            k._d2 = (k.x[:, None, :] - k.x[None, :, :]) ** 2
            k._f = monomials(k.x, k.exps)
            fac = k._factor(np.log(self.theta))
            if fac is None:
                res[i] = np.nan
                continue
            c, beta, rho, _, _ = fac
            k.theta, k.beta = self.theta, beta
            k.gamma = linalg.solve_triangular(c.T, rho)
            res[i] = float(k.predict(self.x[i:i + 1])[0] - y[i])
        return res

    # -- storage
    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}x": self.x, f"{prefix}theta": self.theta, f"{prefix}beta": self.beta,
                f"{prefix}gamma": self.gamma, f"{prefix}exps": self.exps,
                f"{prefix}scale": np.array([self.mean, self.std, self.sigma2])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, options: KrigingOptions) -> Kriging:
        x = arrays[prefix + "x"]
        k = cls(options, x.shape[1] if x.ndim == 2 else 2)
        k.x, k.theta, k.beta, k.gamma = (arrays[prefix + n] for n in ("x", "theta", "beta", "gamma"))
        exps = arrays[prefix + "exps"]
        if exps.shape != k.exps.shape or not np.array_equal(exps, k.exps):
            raise SurrogateError(f"kriging field '{prefix}' trend does not match trend_degree "
                                 f"{options.trend_degree}")
        m, dim = k.x.shape
        _check_shape(k.theta, (dim,), prefix + "theta")
        _check_shape(k.beta, (len(k.exps),), prefix + "beta")
        _check_shape(k.gamma, (m,), prefix + "gamma")
        k.mean, k.std, k.sigma2 = (float(v) for v in arrays[prefix + "scale"])
        return k


def kriging_variance(sites: np.ndarray, x: np.ndarray, theta: np.ndarray, exps: np.ndarray,
                     nugget: float) -> np.ndarray:
    """Universal Kriging's predictive variance over the process variance (n,) at x, given
    data at ``sites`` (m, dim): ``1 + u^T (F^T R^-1 F)^-1 u - r^T R^-1 r`` with
    ``u = F^T R^-1 r - f`` (Lophaven et al. 2002, eq. 3.14). Zero at a site, rising away."""
    r = add_nugget(correlation(sites, sites, theta), nugget)
    c = linalg.cholesky(r, lower=True)
    f = monomials(sites, exps)
    ft = linalg.solve_triangular(c, f, lower=True)
    _, g = linalg.qr(ft, mode="economic")
    r0 = correlation(x, sites, theta)  # (n, m)
    rt = linalg.solve_triangular(c, r0.T, lower=True)  # (m, n)
    u = ft.T @ rt - monomials(x, exps).T  # (p, n)
    v = linalg.solve_triangular(g, u, trans="T")
    return np.maximum(1.0 + np.sum(v**2, axis=0) - np.sum(rt**2, axis=0), 0.0)


# --------------------------------------------------------------------- poly-Fourier
class PolyFourier:
    """Least-squares model: polynomial of total degree ``poly_degree`` in the inputs
    plus ``harmonics`` Fourier harmonics in each input and their products::

        y = sum_{i+j<=P} a_ij u^i v^j
            + sum_{h=1..H} [b_h cos(h w u) + c_h sin(h w u) + d_h cos(h w v) + e_h sin(h w v)
                            + cos/sin(h w u) x cos/sin(h w v)]

    with a base frequency ``w`` per input (``w_u``, ``w_v``). With the defaults (cubic,
    one harmonic) that is 10 + 4 + 4 = 18 terms: the cubic carries the broad trend, the
    harmonic a smooth rise-and-fall over each input that a cubic cannot bend into (here,
    the change of femoral radius at the J-curve's transition), and the products let that
    shape differ along the other input.

    With ``fit_frequency`` the two frequencies are chosen per field by minimising the
    exact leave-one-out error (PRESS) of the linear least-squares fit (a grid search over
    w in [0.5, 10] per input, refined by Nelder-Mead): the coefficients stay linear, the
    frequencies are the only nonlinear parameters. Without it, ``w = 2 pi / period``.

    **Blended form** (``transition: auto``). A J-curve of several radii makes a field's
    curvature jump along a line in (u, v) where contact passes from one arc to the next (a
    line, not a fixed flexion, because the insert's dish tilts the contact normal with x_t).
    No smooth global basis follows such a kink to a micrometre, so each field is also fitted
    as two polynomial pieces of degree ``piece_degree`` joined by a smooth step::

        y = (1 - w) P_1(u, v) + w P_2(u, v),   w = (1 + tanh((v - c u - s_0) / delta)) / 2

    C-infinity everywhere, the two pieces themselves away from the line. The line (slope
    ``c``, offset ``s_0``) and width ``delta`` come from the data: a grid search of the
    exact leave-one-out error of the (linear) fit over them, refined by Nelder-Mead. The
    field keeps the blended form only if its leave-one-out error is below the global
    form's, so a smooth field (a single-radius implant) stays global.

    **Any number of inputs** (``dim``; the six-DOF condyle's five): the polynomials are of total
    degree in all of them, and the harmonics and the step's line are over two of them,
    ``step_axes`` (u, v): the planar (x_t, flexion), a condyle's (C_x, flexion), where its contact
    passes from one femoral arc to the next.
    """

    kind = "polyfourier"

    def __init__(self, options: PolyFourierOptions | None = None, dim: int = 2, step_axes: tuple[int, int] = (0, 1)):
        self.options = options or PolyFourierOptions()
        _validate(self.options)
        a, b = step_axes
        if not (dim >= 2 and 0 <= a < dim and 0 <= b < dim and a != b):
            raise SurrogateError(f"polyfourier step axes {list(step_axes)} of {dim} inputs: expected two distinct "
                                 f"inputs in [0, {dim})")
        self.dim, self.step_axes = dim, (int(a), int(b))
        self.exps = monomial_exponents(self.options.poly_degree, dim)

        w = 2 * math.pi / self.options.period
        self.omega = np.array([w, w])
        self.piece_exps = monomial_exponents(self.options.piece_degree, dim)
        self.form = "global"
        self.blend = np.zeros(5)  # (c, s_0, delta, degree of piece 1, of piece 2) of the blended form
        self.loo_rms = {"global": math.nan, "blended": math.nan}

    def basis(self, x: np.ndarray, omega: np.ndarray | None = None) -> np.ndarray:
        """Basis matrix (n, p) at scaled inputs x (n, dim), of this field's form."""
        if self.form == "blended":
            return self.blended_basis(x, self.blend)
        return self.global_basis(x, omega)

    def blended_basis(self, x: np.ndarray, blend: np.ndarray, mono: np.ndarray | None = None) -> np.ndarray:
        """[(1 - w) B, w B] (n, 2 p) with B the piece monomials and w the smooth step."""
        b = monomials(x, self.piece_exps) if mono is None else mono
        t1, t2 = _terms(blend[3], self.dim), _terms(blend[4], self.dim)
        w = _step(x, blend, self.step_axes)[0][:, None]
        return np.concatenate([(1.0 - w) * b[:, :t1], w * b[:, :t2]], axis=1)

    def global_basis(self, x: np.ndarray, omega: np.ndarray | None = None,
                     mono: np.ndarray | None = None) -> np.ndarray:
        """Polynomial-plus-harmonics basis (n, p) of the global form."""
        cols = [monomials(x, self.exps) if mono is None else mono]
        wu, wv = self.omega if omega is None else omega
        iu, iv = self.step_axes
        for h in range(1, self.options.harmonics + 1):
            cu, su = np.cos(h * wu * x[:, iu]), np.sin(h * wu * x[:, iu])
            cv, sv = np.cos(h * wv * x[:, iv]), np.sin(h * wv * x[:, iv])
            cols.append(np.stack([cu, su, cv, sv, cu * cv, cu * sv, su * cv, su * sv], axis=1))
        return np.concatenate(cols, axis=1)

    def basis_gradient(self, x: np.ndarray, axis: int) -> np.ndarray:
        if self.form == "blended":
            b = monomials(x, self.piece_exps)
            db = _monomials_grad(x, self.piece_exps, axis)
            t1, t2 = _terms(self.blend[3], self.dim), _terms(self.blend[4], self.dim)
            w, dw = _step(x, self.blend, self.step_axes)
            w, dw = w[:, None], dw[self.step_axes.index(axis)][:, None] if axis in self.step_axes else 0.0
            return np.concatenate([(1.0 - w) * db[:, :t1] - dw * b[:, :t1], w * db[:, :t2] + dw * b[:, :t2]], axis=1)
        cols = [_monomials_grad(x, self.exps, axis)]
        wu, wv = self.omega
        iu, iv = self.step_axes
        for h in range(1, self.options.harmonics + 1):
            hu, hv = h * wu, h * wv
            cu, su = np.cos(hu * x[:, iu]), np.sin(hu * x[:, iu])
            cv, sv = np.cos(hv * x[:, iv]), np.sin(hv * x[:, iv])
            z = np.zeros_like(cu)
            if axis == iu:
                dcu, dsu, dcv, dsv = -hu * su, hu * cu, z, z
            elif axis == iv:
                dcu, dsu, dcv, dsv = z, z, -hv * sv, hv * cv
            else:
                dcu = dsu = dcv = dsv = z
            cols.append(np.stack([dcu, dsu, dcv, dsv, dcu * cv + cu * dcv, dcu * sv + cu * dsv,
                                  dsu * cv + su * dcv, dsu * sv + su * dsv], axis=1))
        return np.concatenate(cols, axis=1)

    def fit(self, x: np.ndarray, y: np.ndarray) -> PolyFourier:
        return PolyFourier.fit_many(x, [y], self.options, [self])[0]

    @classmethod
    def fit_many(cls, x: np.ndarray, ys: list[np.ndarray], options: PolyFourierOptions | None = None,
                 models: list[PolyFourier] | None = None, step_axes: tuple[int, int] = (0, 1)) -> list[PolyFourier]:
        """Fit several outputs at the same points x (m, dim), each with its own form and
        parameters (new models over ``step_axes`` unless ``models`` are given). The blended
        form's grid search is shared: at one line and width all outputs have the same basis
        and hat matrix, so one factorisation scores them all."""
        x = np.asarray(x, float)
        if x.ndim != 2:
            raise SurrogateError(f"polyfourier fit needs inputs x of shape (m, dim), got {x.shape}")
        models = models or [cls(options, x.shape[1], step_axes) for _ in ys]
        with single_threaded_blas():
            yns = [m._fit_global(x, np.asarray(y, float)) for m, y in zip(models, ys, strict=True)]
            if models[0].options.transition == "auto":
                mono = monomials(x, models[0].piece_exps)
                grid = models[0]._blend_grid(x, np.stack(yns, axis=1), mono)
                for j, (m, yn) in enumerate(zip(models, yns, strict=True)):
                    m._fit_blend(x, yn, mono, [(score[j], line) for score, line in grid])
        return models

    def _fit_global(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fit the global form; returns the standardised outputs."""
        if x.shape[1:] != (self.dim,) or y.shape != (len(x),) or not (np.all(np.isfinite(x))
                                                                      and np.all(np.isfinite(y))):
            raise SurrogateError(f"polyfourier fit needs finite x (m, {self.dim}) and y (m,), got {x.shape}, {y.shape}")
        self.form = "global"
        n_terms = self.basis(x[:1]).shape[1]
        if len(x) <= n_terms:
            raise SurrogateError(f"polyfourier with {n_terms} terms needs more points, got {len(x)}")
        self.mean, self.std = float(y.mean()), float(y.std()) or 1.0
        yn = (y - self.mean) / self.std
        if self.options.fit_frequency and self.options.harmonics > 0:
            self.omega = self._best_frequency(x, yn)
        self.coef, self._hat_diag, r = self._solve(self.global_basis(x), yn)
        self._resid = r * self.std
        self.loo_rms = {"global": self._loo_rms(), "blended": math.nan}
        return yn

    def _fit_blend(self, x: np.ndarray, yn: np.ndarray, mono: np.ndarray,
                   grid: list[tuple[float, np.ndarray]]) -> None:
        """Refine the best grid lines, and keep the blended form if its leave-one-out error
        is below the global form's."""
        blend = self._best_blend(x, yn, mono, grid)
        if blend is None:
            return
        coef, hat, r = self._solve(self.blended_basis(x, blend, mono), yn)
        loo = r / (1.0 - hat) * self.std
        self.loo_rms["blended"] = float(np.sqrt(np.mean(loo**2)))
        if self.loo_rms["blended"] < self.loo_rms["global"]:
            self.form, self.blend = "blended", blend
            self.coef, self._hat_diag, self._resid = coef, hat, r * self.std

    def _loo_rms(self) -> float:
        return float(np.sqrt(np.mean(self.leave_one_out() ** 2)))

    def _blend_at(self, x: np.ndarray, line: np.ndarray) -> np.ndarray | None:
        """The blended form's parameters for a line (c, s_0, delta): each piece's degree is
        the highest, up to piece_degree, with at least ``piece_points_per_term`` points per term
        on its side of the line (2: at most half as many terms as points). A piece with fewer
        points is free in the corners of the domain where it has none, which the leave-one-out
        error cannot see."""
        c, s0, delta = line
        if not (abs(c) <= 2.0 and abs(s0) <= 0.95 and 0.02 <= delta <= 0.5):
            return None
        iu, iv = self.step_axes
        above = int(np.count_nonzero(x[:, iv] - c * x[:, iu] > s0))
        degrees = [_piece_degree(n, self.options.piece_degree, self.dim, self.options.piece_points_per_term)
                   for n in (len(x) - above, above)]
        if min(degrees) < 1:
            return None
        return np.array([c, s0, delta, *degrees], float)

    def _blend_press(self, x: np.ndarray, yn: np.ndarray, line: np.ndarray, mono: np.ndarray) -> np.ndarray:
        """Mean squared leave-one-out error, per column of yn (scalar for one column)."""
        blend = self._blend_at(x, line)
        bad = np.full(yn.shape[1:], math.inf)
        if blend is None:
            return bad
        try:
            _, hat, r = self._solve(self.blended_basis(x, blend, mono), yn)
        except (linalg.LinAlgError, ValueError):
            return bad
        loo = r / np.maximum(1.0 - hat, 1e-9).reshape((-1,) + (1,) * (yn.ndim - 1))
        return np.mean(loo**2, axis=0)

    # The grid of the line (slope c, offset s_0) and the step's width delta. The error has several
    # local minima in the width; the grid's best line over all widths is refined, not each width's
    # best: those refinements found lower leave-one-out errors that did worse on hold-out poses
    # (a single-arc J-curve: 1.11 % hold-out F_y against 0.63 %) and were 40 % of a six-DOF fit.
    _WIDTHS = (0.03, 0.08, 0.2)

    def _blend_grid(self, x: np.ndarray, yn: np.ndarray, mono: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(leave-one-out error per column of yn, line) over the grid."""
        return [(self._blend_press(x, yn, line, mono), line)
                for d in self._WIDTHS for c in np.linspace(-1.0, 1.0, 21) for s0 in np.linspace(-0.9, 0.9, 19)
                for line in [np.array([c, s0, d])]]

    def _best_blend(self, x: np.ndarray, yn: np.ndarray, mono: np.ndarray,
                    grid: list[tuple[float, np.ndarray]]) -> np.ndarray | None:
        """Blend parameters of least leave-one-out error: Nelder-Mead from the best grid line
        (over all widths). None if no line leaves both pieces enough points."""
        cand = [(float(score), line) for score, line in grid if math.isfinite(score)]
        if not cand:
            return None

        def obj(p: np.ndarray) -> float:  # log: a relative tolerance on the error
            e = float(self._blend_press(x, yn, np.array([p[0], p[1], math.exp(p[2])]), mono))
            return math.log(e) if 0 < e < math.inf else (math.inf if e > 0 else -1e300)

        best_score, best = min(cand, key=lambda t: t[0])
        best_score = math.log(best_score) if best_score > 0 else -1e300
        res = optimize.minimize(obj, np.array([best[0], best[1], math.log(best[2])]), method="Nelder-Mead",
                                options={"xatol": 1e-3, "fatol": 1e-4, "maxiter": 200})
        if res.fun < best_score:
            best = np.array([res.x[0], res.x[1], math.exp(res.x[2])])
        return self._blend_at(x, best)

    def _solve(self, a: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ridge-regularised least squares: coefficients, hat-matrix diagonal, residuals."""
        ata = a.T @ a
        lam = self.options.ridge * np.trace(ata) / a.shape[1]
        ata[np.diag_indices_from(ata)] += lam
        # Cholesky once; the hat diagonal is the column norms of L^-1 A^T (a search calls
        # this thousands of times, so one triangular solve instead of a second full one).
        low = linalg.cholesky(ata, lower=True, check_finite=False)
        lat = linalg.solve_triangular(low, a.T, lower=True, check_finite=False)
        coef = linalg.solve_triangular(low, lat @ yn, lower=True, trans="T", check_finite=False)
        hat = np.einsum("ij,ij->j", lat, lat)
        return coef, hat, a @ coef - yn

    def _press(self, x: np.ndarray, yn: np.ndarray, omega: np.ndarray, mono: np.ndarray | None = None) -> float:
        if np.any(omega < 0.5) or np.any(omega > 10.0):
            return math.inf
        try:
            _, hat, r = self._solve(self.global_basis(x, omega, mono), yn)
        except (linalg.LinAlgError, ValueError):
            return math.inf
        return float(np.mean((r / np.maximum(1.0 - hat, 1e-9)) ** 2))

    def _best_frequency(self, x: np.ndarray, yn: np.ndarray) -> np.ndarray:
        grid = np.linspace(0.5, 10.0, 20)
        mono = monomials(x, self.exps)  # the same at every frequency
        scores = [(self._press(x, yn, np.array([wu, wv]), mono), wu, wv) for wu in grid for wv in grid]
        _, wu, wv = min(scores)
        res = optimize.minimize(lambda w: self._press(x, yn, w, mono), np.array([wu, wv]), method="Nelder-Mead",
                                options={"xatol": 1e-4, "fatol": 1e-12, "maxiter": 400})
        return np.asarray(res.x if res.fun <= self._press(x, yn, np.array([wu, wv]), mono) else [wu, wv], float)

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        return self.mean + self.std * (self.basis(x) @ self.coef)

    def predict_gradient(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        return self.std * np.stack([self.basis_gradient(x, a) @ self.coef for a in range(x.shape[1])], axis=1)

    def leave_one_out(self) -> np.ndarray:
        """Leave-one-out residuals (m,), exact for least squares: r_i / (1 - H_ii)."""
        return self._resid / (1.0 - self._hat_diag)

    def describe(self) -> dict[str, object]:
        """The form this field took and the leave-one-out RMS of each form tried."""
        out: dict[str, object] = {"form": self.form, "loo_rms": dict(self.loo_rms)}
        if self.form == "blended":
            c, s0, delta, d1, d2 = (float(v) for v in self.blend)
            out["transition"] = {"slope": c, "offset": s0, "width": delta, "piece_degrees": [int(d1), int(d2)]}
        return out

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        out = {f"{prefix}coef": self.coef, f"{prefix}scale": np.array([self.mean, self.std]),
               f"{prefix}omega": self.omega}
        if self.form == "blended":  # its presence marks the blended form
            out[f"{prefix}blend"] = self.blend
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, options: PolyFourierOptions, dim: int = 2,
                    step_axes: tuple[int, int] = (0, 1)) -> PolyFourier:
        p = cls(options, dim, step_axes)
        p.coef = arrays[prefix + "coef"]
        p.omega = arrays[prefix + "omega"]
        _check_shape(p.omega, (2,), prefix + "omega")
        if prefix + "blend" in arrays:
            p.form, p.blend = "blended", arrays[prefix + "blend"]
            _check_shape(p.blend, (5,), prefix + "blend")
            degrees_ok = all(d == int(d) and 1 <= d <= options.piece_degree for d in p.blend[3:])
            if not (p.blend[2] > 0 and degrees_ok):
                raise SurrogateError(f"model array '{prefix}blend' = {p.blend.tolist()}: expected a width > 0 "
                                     f"and piece degrees in 1..{options.piece_degree}")
        n_terms = p.basis(np.zeros((1, dim))).shape[1]
        _check_shape(p.coef, (n_terms,), prefix + "coef")
        p.mean, p.std = (float(v) for v in arrays[prefix + "scale"])
        return p


def _terms(degree: float, dim: int = 2) -> int:
    """Monomials of total degree <= degree in ``dim`` inputs (the first columns of a graded basis)."""
    return math.comb(int(degree) + dim, dim)


def _piece_degree(points: int, max_degree: int, dim: int = 2, per_term: float = 2.0) -> int:
    """Highest degree <= max_degree with at least ``per_term`` points per term; 0 if none."""
    return max((d for d in range(1, max_degree + 1) if per_term * _terms(d, dim) <= points), default=0)


def _step(x: np.ndarray, blend: np.ndarray, axes: tuple[int, int] = (0, 1)
          ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Smooth step w = (1 + tanh((v - c u - s_0) / delta)) / 2 (n,) and (dw/du, dw/dv), with u, v
    the inputs ``axes`` of x."""
    c, s0, delta = blend[:3]
    t = np.tanh((x[:, axes[1]] - c * x[:, axes[0]] - s0) / delta)
    dv = 0.5 * (1.0 - t * t) / delta
    return 0.5 * (1.0 + t), (-c * dv, dv)


def _check_shape(a: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if a.shape != shape:
        raise SurrogateError(f"model array '{name}' has shape {a.shape}, expected {shape}")


def _validate(options: KrigingOptions | PolyFourierOptions) -> None:
    try:
        options.validate()
    except ConfigError as e:
        raise SurrogateError(str(e)) from None
