"""Scalar field models over a 2-D input: universal Kriging and poly-Fourier.

Both follow one small interface, after SMT: construct with validated options,
``fit(x, y)`` on training inputs ``x`` (m, 2) and outputs ``y`` (m,), then
``predict(x)`` (n,) and ``predict_gradient(x)`` (n, 2). Inputs are used as given; the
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

from ..config import KrigingConfig as KrigingOptions
from ..config import PolyFourierConfig as PolyFourierOptions
from ..errors import ConfigError, KneeContactError


class SurrogateError(KneeContactError):
    """A surrogate cannot be fitted, or a model file is invalid."""


def monomial_exponents(degree: int, dim: int = 2) -> np.ndarray:
    """Exponents (p, dim) of all monomials of total degree <= ``degree``, graded order."""
    exps = [e for d in range(degree + 1) for e in itertools.product(range(d + 1), repeat=dim) if sum(e) == d]
    return np.array(exps, dtype=np.int64)


def _monomials(x: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Monomial basis (n, p) at points x (n, dim)."""
    return np.prod(x[:, None, :] ** exps[None, :, :], axis=2)


def _monomials_grad(x: np.ndarray, exps: np.ndarray, axis: int) -> np.ndarray:
    """Derivative (n, p) of each monomial along input ``axis``."""
    e = exps.copy()
    coef = e[:, axis].astype(float)
    e[:, axis] = np.maximum(e[:, axis] - 1, 0)
    return coef[None, :] * _monomials(x, e)


# ------------------------------------------------------------------------- Kriging
class Kriging:
    """Universal Kriging: polynomial trend + Gaussian correlation, MLE length scales.

    Model ``y(x) = f(x)^T beta + Z(x)``, ``corr(Z(a), Z(b)) = exp(-sum_l theta_l (a_l - b_l)^2)``.
    ``theta`` maximises the concentrated likelihood, i.e. minimises
    ``sigma^2(theta) det(R)^(1/m)`` (DACE), in log space with L-BFGS-B from several starts.
    """

    kind = "kriging"

    def __init__(self, options: KrigingOptions | None = None):
        self.options = options or KrigingOptions()
        _validate(self.options)
        self.exps = monomial_exponents(self.options.trend_degree)

    # -- fitting
    def _factor(self, log_theta: np.ndarray):
        theta = np.exp(log_theta)
        d2 = self._d2  # (m, m, dim)
        r = np.exp(-np.tensordot(d2, theta, axes=([2], [0])))
        r[np.diag_indices_from(r)] += self.options.nugget + 10 * np.finfo(float).eps * len(r)
        try:
            c = linalg.cholesky(r, lower=True)
        except linalg.LinAlgError:
            return None
        ft = linalg.solve_triangular(c, self._f, lower=True)
        yt = linalg.solve_triangular(c, self._y, lower=True)
        q, g = linalg.qr(ft, mode="economic")
        beta = linalg.solve_triangular(g, q.T @ yt)
        rho = yt - ft @ beta
        sigma2 = float(rho @ rho) / len(r)
        return c, beta, rho, sigma2

    def _objective(self, log_theta: np.ndarray) -> float:
        fac = self._factor(log_theta)
        if fac is None:
            return 1e300
        c, _, _, sigma2 = fac
        logdet = 2.0 * np.sum(np.log(np.diag(c))) / len(c)
        return math.log(max(sigma2, 1e-300)) + logdet  # log of sigma^2 det(R)^(1/m)

    def _prepare(self, x: np.ndarray, y: np.ndarray) -> None:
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
        self._d2 = (x[:, None, :] - x[None, :, :]) ** 2
        self._f = _monomials(x, self.exps)

    def _finish(self, log_theta: np.ndarray, objective: float) -> None:
        fac = self._factor(log_theta)
        if fac is None:
            raise SurrogateError("kriging correlation matrix is not positive definite at the optimum")
        c, beta, rho, sigma2 = fac
        self.theta = np.exp(log_theta)
        self.beta = beta
        self.gamma = linalg.solve_triangular(c.T, rho)  # R^-1 (y - F beta)
        self.sigma2 = sigma2
        self.likelihood_objective = float(objective)
        del self._d2

    def _maximise_likelihood(self, objective, dim: int) -> optimize.OptimizeResult:
        lo, hi = np.log(self.options.theta_bounds)
        rng = np.random.default_rng(12345)
        starts = [np.full(dim, math.log(self.options.theta0))]
        starts += [rng.uniform(lo, hi, dim) for _ in range(self.options.starts - 1)]
        best = None
        for s in starts:
            res = optimize.minimize(objective, s, method="L-BFGS-B", bounds=[(lo, hi)] * dim)
            if best is None or res.fun < best.fun:
                best = res
        return best

    def fit(self, x: np.ndarray, y: np.ndarray) -> Kriging:
        self._prepare(x, y)
        best = self._maximise_likelihood(self._objective, self.x.shape[1])
        self._finish(best.x, best.fun)
        return self

    @classmethod
    def fit_shared(cls, x: np.ndarray, ys: list[np.ndarray], options: KrigingOptions | None = None) -> list[Kriging]:
        """Fit several outputs at the same points with one theta, maximising the sum of
        their concentrated log-likelihoods (each keeps its own trend and variance)."""
        models = [cls(options) for _ in ys]
        for m, y in zip(models, ys, strict=True):
            m._prepare(x, y)
        best = models[0]._maximise_likelihood(lambda lt: sum(m._objective(lt) for m in models), x.shape[1])
        for m in models:
            m._finish(best.x, m._objective(best.x))
        return models

    # -- prediction
    def _corr(self, x: np.ndarray) -> np.ndarray:
        d2 = (x[:, None, :] - self.x[None, :, :]) ** 2
        return np.exp(-d2 @ self.theta)

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        yn = _monomials(x, self.exps) @ self.beta + self._corr(x) @ self.gamma
        return self.mean + self.std * yn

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
            k._f = _monomials(k.x, k.exps)
            fac = k._factor(np.log(self.theta))
            if fac is None:
                res[i] = np.nan
                continue
            c, beta, rho, _ = fac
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
        k = cls(options)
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
    """

    kind = "polyfourier"

    def __init__(self, options: PolyFourierOptions | None = None):
        self.options = options or PolyFourierOptions()
        _validate(self.options)
        self.exps = monomial_exponents(self.options.poly_degree)

        w = 2 * math.pi / self.options.period
        self.omega = np.array([w, w])

    def basis(self, x: np.ndarray, omega: np.ndarray | None = None) -> np.ndarray:
        """Basis matrix (n, p) at scaled inputs x (n, 2)."""
        cols = [_monomials(x, self.exps)]
        wu, wv = self.omega if omega is None else omega
        for h in range(1, self.options.harmonics + 1):
            cu, su = np.cos(h * wu * x[:, 0]), np.sin(h * wu * x[:, 0])
            cv, sv = np.cos(h * wv * x[:, 1]), np.sin(h * wv * x[:, 1])
            cols.append(np.stack([cu, su, cv, sv, cu * cv, cu * sv, su * cv, su * sv], axis=1))
        return np.concatenate(cols, axis=1)

    def basis_gradient(self, x: np.ndarray, axis: int) -> np.ndarray:
        cols = [_monomials_grad(x, self.exps, axis)]
        wu, wv = self.omega
        for h in range(1, self.options.harmonics + 1):
            hu, hv = h * wu, h * wv
            cu, su = np.cos(hu * x[:, 0]), np.sin(hu * x[:, 0])
            cv, sv = np.cos(hv * x[:, 1]), np.sin(hv * x[:, 1])
            z = np.zeros_like(cu)
            if axis == 0:
                dcu, dsu, dcv, dsv = -hu * su, hu * cu, z, z
            else:
                dcu, dsu, dcv, dsv = z, z, -hv * sv, hv * cv
            cols.append(np.stack([dcu, dsu, dcv, dsv, dcu * cv + cu * dcv, dcu * sv + cu * dsv,
                                  dsu * cv + su * dcv, dsu * sv + su * dsv], axis=1))
        return np.concatenate(cols, axis=1)

    def fit(self, x: np.ndarray, y: np.ndarray) -> PolyFourier:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if x.ndim != 2 or y.shape != (len(x),) or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise SurrogateError("polyfourier fit needs finite x (m, 2) and y (m,)")
        n_terms = self.basis(x[:1]).shape[1]
        if len(x) <= n_terms:
            raise SurrogateError(f"polyfourier with {n_terms} terms needs more points, got {len(x)}")
        self.mean, self.std = float(y.mean()), float(y.std()) or 1.0
        yn = (y - self.mean) / self.std
        if self.options.fit_frequency and self.options.harmonics > 0:
            self.omega = self._best_frequency(x, yn)
        self.coef, self._hat_diag, r = self._solve(self.basis(x), yn)
        self._resid = r * self.std
        return self

    def _solve(self, a: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ridge-regularised least squares: coefficients, hat-matrix diagonal, residuals."""
        ata = a.T @ a
        lam = self.options.ridge * np.trace(ata) / a.shape[1]
        m = ata + lam * np.eye(a.shape[1])
        coef = linalg.solve(m, a.T @ yn, assume_a="pos")
        hat = np.einsum("ij,ji->i", a, linalg.solve(m, a.T, assume_a="pos"))
        return coef, hat, a @ coef - yn

    def _press(self, x: np.ndarray, yn: np.ndarray, omega: np.ndarray) -> float:
        if np.any(omega < 0.5) or np.any(omega > 10.0):
            return math.inf
        try:
            _, hat, r = self._solve(self.basis(x, omega), yn)
        except (linalg.LinAlgError, ValueError):
            return math.inf
        return float(np.mean((r / np.maximum(1.0 - hat, 1e-9)) ** 2))

    def _best_frequency(self, x: np.ndarray, yn: np.ndarray) -> np.ndarray:
        grid = np.linspace(0.5, 10.0, 20)
        scores = [(self._press(x, yn, np.array([wu, wv])), wu, wv) for wu in grid for wv in grid]
        _, wu, wv = min(scores)
        res = optimize.minimize(lambda w: self._press(x, yn, w), np.array([wu, wv]), method="Nelder-Mead",
                                options={"xatol": 1e-4, "fatol": 1e-12, "maxiter": 400})
        return np.asarray(res.x if res.fun <= self._press(x, yn, np.array([wu, wv])) else [wu, wv], float)

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        return self.mean + self.std * (self.basis(x) @ self.coef)

    def predict_gradient(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, float))
        return self.std * np.stack([self.basis_gradient(x, a) @ self.coef for a in range(x.shape[1])], axis=1)

    def leave_one_out(self) -> np.ndarray:
        """Leave-one-out residuals (m,), exact for least squares: r_i / (1 - H_ii)."""
        return self._resid / (1.0 - self._hat_diag)

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}coef": self.coef, f"{prefix}scale": np.array([self.mean, self.std]),
                f"{prefix}omega": self.omega}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, options: PolyFourierOptions) -> PolyFourier:
        p = cls(options)
        p.coef = arrays[prefix + "coef"]
        p.omega = arrays[prefix + "omega"]
        _check_shape(p.omega, (2,), prefix + "omega")
        n_terms = p.basis(np.zeros((1, 2))).shape[1]
        _check_shape(p.coef, (n_terms,), prefix + "coef")
        p.mean, p.std = (float(v) for v in arrays[prefix + "scale"])
        return p


def _check_shape(a: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if a.shape != shape:
        raise SurrogateError(f"model array '{name}' has shape {a.shape}, expected {shape}")


def _validate(options: KrigingOptions | PolyFourierOptions) -> None:
    try:
        options.validate()
    except ConfigError as e:
        raise SurrogateError(str(e)) from None
