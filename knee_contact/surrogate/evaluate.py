"""The one fast evaluator of the Kriging fields: :class:`KrigingStack`.

Every Kriging surrogate evaluates its fields here, one pose or many: the planar model's five
fields over (x_t, flexion) and each six-DOF condyle's eight over its inputs. A *block* is a
set of fields that share their design sites and length scales (the planar model's
``shared_length_scales`` group; one condyle); a stack holds blocks with one trend (the same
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
negligible, and it keeps exp off its slow path).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from .fields import Kriging, SurrogateError


@njit(cache=True, nogil=True)
def _kriging_kernel(s, centre, inv, sites, nsites, theta, wsite, wtrend, exps, deg, axes, want_grad,
                    val, grad):  # pragma: no cover - compiled; tested through KrigingStack
    """Fields val (n, B, F) and, when ``want_grad``, d/ds grad (n, B, F, A) at inputs s (n, B, dim).

    Per block b: centre, inv = 1 / half (B, dim); sites (B, M, dim) (the first nsites[b] used);
    theta (B, dim); wsite (B, M, (1 + A) F): per site [gamma, gamma U_a for a in axes], and
    wtrend (B, P, (1 + A) F): per monomial [beta, d/ds_a coefficients], all scaled by std (the
    trend's derivatives by std / half_a, the mean on the constant monomial); exps (P, dim) of the
    monomials, deg their highest degree; axes (A,) the derivative inputs. The products run over
    contiguous rows (the fields and derivatives of one site at a time), which the compiler
    vectorises; a point's sums are in one fixed order.
    """
    n, nb, dim = s.shape
    p = exps.shape[0]
    nf = val.shape[2]
    na = axes.shape[0]
    cols = nf * (1 + na) if want_grad else nf
    u = np.empty(dim)
    pw = np.empty((dim, deg + 1))
    r = np.empty(sites.shape[1])
    acc = np.empty(wsite.shape[2])
    tacc = np.empty(wtrend.shape[2])
    for i in range(n):
        for b in range(nb):
            for d in range(dim):
                ud = (s[i, b, d] - centre[b, d]) * inv[b, d]
                u[d] = ud
                pw[d, 0] = 1.0
                for e in range(1, deg + 1):
                    pw[d, e] = pw[d, e - 1] * ud
            m = nsites[b]
            for j in range(m):
                arg = 0.0
                for d in range(dim):
                    dx = u[d] - sites[b, j, d]
                    arg -= theta[b, d] * dx * dx
                r[j] = np.exp(max(arg, -60.0))
            acc[:cols] = 0.0
            for j in range(m):
                rj = r[j]
                for c in range(cols):
                    acc[c] += rj * wsite[b, j, c]
            tacc[:cols] = 0.0
            for k in range(p):
                t = 1.0
                for d in range(dim):
                    t *= pw[d, exps[k, d]]
                for c in range(cols):
                    tacc[c] += t * wtrend[b, k, c]
            for f in range(nf):
                val[i, b, f] = tacc[f] + acc[f]
            if want_grad:
                for a in range(na):
                    ax = axes[a]
                    c2 = 2.0 * theta[b, ax] * inv[b, ax]
                    ua = u[ax]
                    for f in range(nf):
                        grad[i, b, f, a] = tacc[(1 + a) * nf + f] + c2 * (acc[(1 + a) * nf + f] - ua * acc[f])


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
        self.centre = np.ascontiguousarray(np.broadcast_to(np.asarray(centre, float), (len(blocks), dim)))
        self.half = np.ascontiguousarray(np.broadcast_to(np.asarray(half, float), (len(blocks), dim)))
        self.axes = np.array(axes, dtype=np.int64)
        if self.axes.size and (self.axes.min() < 0 or self.axes.max() >= dim):
            raise SurrogateError(f"derivative inputs {list(axes)}: expected indices in [0, {dim})")
        self.exps = np.ascontiguousarray(k0.exps, dtype=np.int64)
        self.deg = int(self.exps.sum(axis=1).max()) if len(self.exps) else 0
        nb, mmax, nf = len(blocks), max(len(b[0].x) for b in blocks), max(len(b) for b in blocks)
        p, na = len(self.exps), len(self.axes)
        self.counts = tuple(len(b) for b in blocks)
        self.nsites = np.array([len(b[0].x) for b in blocks], dtype=np.int64)
        self.sites = np.zeros((nb, mmax, dim))
        self.theta = np.zeros((nb, dim))
        self.wsite = np.zeros((nb, mmax, (1 + na) * nf))
        self.wtrend = np.zeros((nb, p, (1 + na) * nf))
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
            self.sites[b, :m] = first.x
            self.theta[b] = first.theta
            std = np.array([k.std for k in models])
            beta = np.stack([k.beta for k in models], axis=1) * std  # (p, f)
            gamma = np.stack([k.gamma for k in models], axis=1) * std  # (m, f)
            self.wsite[b, :m, :f] = gamma
            for a, ax in enumerate(self.axes):
                cols = slice((1 + a) * nf, (1 + a) * nf + f)
                self.wsite[b, :m, cols] = gamma * first.x[:, ax:ax + 1]
                dcoef = _derivative_coefficients(beta, self.exps, int(ax))
                self.wtrend[b, :, cols] = dcoef / self.half[b, ax]
            beta[const] += np.array([k.mean for k in models])
            self.wtrend[b, :, :f] = beta
        self.inv = 1.0 / self.half
        self.nfields = nf

    @property
    def blocks(self) -> int:
        return len(self.counts)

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
        _kriging_kernel(s, self.centre, self.inv, self.sites, self.nsites, self.theta, self.wsite, self.wtrend,
                        self.exps, self.deg, self.axes, gradient, val, grad)
        return val, grad if gradient else None

    def point(self, s: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Fields (B, F) and derivatives (B, F, A) at one point s (B, dim), a C-contiguous float
        array (not checked: the dynamics' hot path); the same kernel as a batch."""
        nb, nf = self.blocks, self.nfields
        val = np.empty((1, nb, nf))
        grad = np.empty((1, nb, nf, len(self.axes)) if gradient else (1, 1, 1, 1))
        _kriging_kernel(s[None], self.centre, self.inv, self.sites, self.nsites, self.theta, self.wsite,
                        self.wtrend, self.exps, self.deg, self.axes, gradient, val, grad)
        return val[0], grad[0] if gradient else None


__all__ = ["KrigingStack"]
