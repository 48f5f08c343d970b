"""The surrogate contact backend and its model files.

Per contact region (condyle) r, fields over the pose (x_t, z_r), each fitted by one family
(Kriging or poly-Fourier) from static EF analyses of that region alone:

==========  ==========================================  ===================
field       meaning                                     transform fitted
==========  ==========================================  ===================
``log_f``   F_y,r at the reference penetration d_ref    log(k d_ref^n) (see below)
``n``       exponent n                                  n
``y_max``   contact onset y_max (m)                     y_max
``ratio``   F_x / F_y (eq. [2])                         ratio
``arm``     M_z / F_y (m): moment arm about the origin  arm
==========  ==========================================  ===================

These are the fields of the paper's Hertz law; with ``surrogate.law: log_quadratic`` the first
three are y_max and the approaches y_lo, y_mid, y_hi at three reference loads
(:mod:`~knee_contact.surrogate.law`). ``arm`` goes beyond the paper (which has no M_z), in the
same spirit as ``ratio``. Why per
condyle: on a real implant the two condyles engage at different heights, and the joint's F_y(y)
is then a sum of two power laws with different onsets, which one Hertz law per design point
cannot fit; each condyle's can (docs/design.md, section 5). The planar model is the six-DOF
one's restriction to the plane: there a condyle's inputs are (x_t, flexion) and its approach is
y_t (:mod:`~knee_contact.surrogate.six`).

Why ``log_f`` rather than log k: across design points the fitted k and n are strongly
correlated (a slightly larger n with a smaller k describes the same seven points), so
fitting log k and n as independent fields adds their scatter. ``log_f = log k + n log d_ref``
with d_ref = 100 um (mid-range penetration) is the force the point fit pins down best, and
k = exp(log_f) / d_ref^n is recovered exactly: the Hertzian form is unchanged.

Loads at poses (x, y, z_r), vectorised: per region ``F_y = k d^n`` with ``d = y_max - y`` (0
when d <= 0), ``F_x = ratio F_y``, ``M_z = arm F_y``, with the analytic partial derivatives
with respect to x_t and y_t, summed over the regions; and a flag per pose, ``in_domain``:
(x_t, z_r) inside the sampled box, each region's F_y within its sampled load range (plus
LOAD_MARGIN) and at most what its nearest design point carried without edge contact
(:class:`EdgeLimits`); elsewhere the answer is an extrapolation.

Model directory: ``model.json`` (metadata: format, version, the binding to the configuration
it was built for, domain, fit diagnostics, library versions, SHA-256 of each array file, and
one content hash over all of it) and ``<family>.npz`` files of plain float arrays, read with
``allow_pickle=False``. The loader (:func:`~knee_contact.surrogate.files.load_surrogate`, either
DOF) checks the content hash, every file's SHA-256 and, given the configuration in use, the
binding.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import MODEL_SECTIONS
from ..ef import ContactLoads
from ..errors import ContactError
from ..packed import Pack
from ..pose import PLANAR_INDEX, PLANAR_NAMES, check_pose, planar, refuse_off_plane
from ..wrench import RegionWrench, Wrench, WrenchBatch, plane_wrench
from .evaluate import KrigingStack, planar_polyfourier_work_size
from .fields import Kriging, PolyFourier, SurrogateError, monomial_exponents
from .law import D_REF, PlanarLaw, law_fields

FORMAT = "knee_contact.surrogate"
VERSION = 3  # 3: a planar model per region; 2: binding, content hash, sampled load range
READABLE = (2, 3)  # a version-2 planar model is read as one region for the whole joint, "joint"
JOINT = "joint"
FIELDS = law_fields("hertz")  # the paper's law's fields (a model's own: SurrogateContact.law.fields)
FAMILIES = ("kriging", "polyfourier")
# A Hertz fit (k, n, y_max) needs this many loads of a design point.
MIN_FIT_LOADS = 3
# An answer is in the sampled domain when F_y is at most this much above the heaviest load
# of the design (the static analyses' largest F_y); beyond it the Hertzian form extrapolates.
LOAD_MARGIN = 0.10


@dataclass(frozen=True)
class EdgeLimits:
    """Where a design saw edge contact (a static analysis whose patch a region's boundary cut;
    docs/design.md, section 5): the design's analysed sites ``sites`` (m, d) in the surrogate's
    scaled inputs and, per site, ``fy_clean`` (m,): the largest F_y (N) it carried below its
    lightest load with edge contact; inf where no load of the site had edge contact, -inf where
    too few loads were left without it to fit (the site was dropped: no answer near it holds).

    An answer at scaled inputs u with force F_y is beyond them when F_y is above fy_clean of
    the nearest site. The limit steps where a patch reaches a boundary, which no smooth field
    follows (a fit would ring across the domain); the nearest site's own record neither
    overshoots nor reaches beyond its neighbours, at the design's spacing. A dropped site
    flags every answer near it: the fields have no data there and may answer any force, even
    none where the EF's patch is cut.
    """

    sites: np.ndarray
    fy_clean: np.ndarray
    _tree: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.sites.ndim != 2 or self.fy_clean.shape != (len(self.sites),):
            raise SurrogateError(f"edge limits need sites (m, d) and fy_clean (m,), got shapes "
                                 f"{self.sites.shape} and {self.fy_clean.shape}")
        if self.limited:
            from scipy.spatial import cKDTree

            object.__setattr__(self, "_tree", cKDTree(self.sites))

    @classmethod
    def none(cls, dim: int) -> EdgeLimits:
        """No site with edge contact: no answer is beyond them."""
        return cls(np.zeros((0, dim)), np.zeros(0))

    @property
    def limited(self) -> int:
        """How many sites had edge contact at some load."""
        return int(np.sum(self.fy_clean < math.inf))

    def exceeded(self, u: np.ndarray, fy: np.ndarray) -> np.ndarray:
        """(n,) bool: F_y (n,) at scaled inputs u (n, d) above the nearest site's fy_clean.

        Exact, and cheaper than a nearest-site query per answer: only an answer whose F_y is above
        some limited site's fy_clean (a *relevant* site) can exceed, and only if no site is nearer
        than its nearest relevant one. Any site's distance bounds the nearest site's from above;
        the sites nearest to every eighth answer are found first, and an answer whose nearest
        relevant site is farther than the one of its neighbour in the batch (a cycle's poses come
        in time order) is not beyond the limits. The rest get the full query."""
        fy = np.asarray(fy, float)
        out = np.zeros(fy.shape, bool)
        if self._tree is None:
            return out
        cand = np.flatnonzero(fy > np.min(self.fy_clean))  # only these can exceed any site's limit
        if not cand.size:
            return out
        uc, fc = np.atleast_2d(u)[cand], fy[cand]
        lim = np.flatnonzero(self.fy_clean < math.inf)
        s_lim, f_lim = self.sites[lim], self.fy_clean[lim]
        # Squared distances to the nearest relevant site, as |u|^2 + |s|^2 - 2 u.s (one product; its
        # rounding, ~1e-15 of |u|^2 + |s|^2, is far inside the margins the pruning below leaves).
        d2 = (np.sum(uc**2, axis=1)[:, None] + np.sum(s_lim**2, axis=1)[None, :]) - 2.0 * (uc @ s_lim.T)
        d2_rel = np.min(np.where(fc[:, None] > f_lim[None, :], d2, math.inf), axis=1)
        step = 8
        anchor = np.arange(0, len(cand), step)
        _, ja = self._tree.query(uc[anchor])
        near = self.sites[ja[np.minimum((np.arange(len(cand)) + step // 2) // step, len(anchor) - 1)]]
        bound = ((uc - near) ** 2).sum(axis=1)  # a site this near exists: the nearest is no farther
        left = np.flatnonzero(d2_rel <= bound * (1.0 + 1e-9) + 1e-9)  # margins: relative for answers far away
        if left.size:
            _, j = self._tree.query(uc[left])
            out[cand[left]] = fc[left] > self.fy_clean[j]
        return out

    def dropped_near(self, u: np.ndarray) -> np.ndarray:
        """(n,) bool: the nearest site of scaled inputs u (n, d) was dropped (an adaptive design
        adds no point there: it would have edge contact and be dropped too)."""
        u = np.atleast_2d(u)
        if self._tree is None or not np.any(self.fy_clean == -math.inf):
            return np.zeros(len(u), bool)
        _, j = self._tree.query(u)
        return self.fy_clean[j] == -math.inf

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Plain finite arrays: ``sites``, ``limited`` and ``dropped`` (0/1), and ``fy_clean``
        (0 where not finite)."""
        fy = self.fy_clean
        return {f"{prefix}sites": self.sites, f"{prefix}limited": (fy < math.inf).astype(float),
                f"{prefix}dropped": (fy == -math.inf).astype(float),
                f"{prefix}fy_clean": np.where(np.isfinite(fy), fy, 0.0)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str = "") -> EdgeLimits:
        try:
            sites, lim, drop, fy = (arrays[f"{prefix}{k}"] for k in ("sites", "limited", "dropped", "fy_clean"))
        except KeyError as e:
            raise SurrogateError(f"edge-contact arrays lack {e}") from None
        if sites.ndim != 2 or not lim.shape == drop.shape == fy.shape == (len(sites),):
            raise SurrogateError(f"edge-contact arrays '{prefix}' have inconsistent shapes {sites.shape}, "
                                 f"{lim.shape}, {drop.shape}, {fy.shape}")
        return cls(sites, np.where(drop > 0.5, -math.inf, np.where(lim > 0.5, fy, math.inf)))


def clean_rows(rows: np.ndarray, edge_share: float, fy_col: int) -> tuple[np.ndarray, float]:
    """One design point's analyses (rows (k, c), load in column 0, F_y in ``fy_col``, the edge
    share last) without edge contact (share above ``edge_share``), sorted by load; and its
    :class:`EdgeLimits` value: the largest F_y carried below its lightest load with edge contact
    (0: the lightest had it already), inf without edge contact, -inf when fewer than
    :data:`MIN_FIT_LOADS` rows are left (the point is dropped)."""
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    edge = rows[:, -1] > edge_share
    if not edge.any():
        return rows, math.inf
    if np.sum(~edge) < MIN_FIT_LOADS:
        return rows[~edge], -math.inf
    first = int(np.argmax(edge))
    return rows[~edge], float(rows[:first, fy_col].max()) if first else 0.0


@dataclass(frozen=True)
class Domain:
    """Sampled domain of the design: the box x_t (m) x z_r (rad); per contact region (condyle),
    in the model's order, the largest F_y (N) its static analyses carried (``fy_max``; 0 < F_y <=
    fy_max was sampled) and where its design saw edge contact (``edge``; None for a model built
    before that was recorded). A model of one Hertz law for the whole joint (format version 2)
    has one region, ``joint``."""

    x: tuple[float, float]
    z_r: tuple[float, float]
    fy_max: dict[str, float]
    edge: dict[str, EdgeLimits] | None = field(default=None, compare=False)

    @property
    def regions(self) -> tuple[str, ...]:
        return tuple(self.fy_max)

    def fy_limit(self, region: str) -> float:
        """The largest F_y (N) of ``region`` an answer may have to be in the domain: its fy_max
        plus LOAD_MARGIN."""
        return (1.0 + LOAD_MARGIN) * self.fy_max[region]

    def in_domain(self, x: np.ndarray, zr: np.ndarray, fy: np.ndarray, cut: np.ndarray | None = None) -> np.ndarray:
        """(n,) bool at x_t, z_r (n,) with each region's F_y in fy (n, R): inside the design box,
        every region within its sampled load range (with its margin), and none beyond its
        design's edge-contact limits (``cut`` (n, R) if the caller has them, else
        :meth:`edge_exceeded`)."""
        fy = np.atleast_2d(np.asarray(fy, float))
        cut = self.edge_exceeded(x, zr, fy) if cut is None else cut
        inside = self.contains(x, zr) & ~np.any(cut, axis=1)
        for r, nm in enumerate(self.regions):
            inside &= fy[:, r] <= self.fy_limit(nm)
        return inside

    def edge_exceeded(self, x: np.ndarray, zr: np.ndarray, fy: np.ndarray) -> np.ndarray:
        """(n, R) bool: region r's F_y (fy (n, R)) above what its design point nearest to (x_t,
        z_r) carried without edge contact (:class:`EdgeLimits`); all False without an edge record."""
        fy = np.atleast_2d(np.asarray(fy, float))
        out = np.zeros(fy.shape, bool)
        if self.edge is None:
            return out
        u = self.scale(np.atleast_1d(x), np.atleast_1d(zr))
        for r, nm in enumerate(self.regions):
            out[:, r] = self.edge[nm].exceeded(u, fy[:, r])
        return out

    def scale(self, x: np.ndarray, zr: np.ndarray) -> np.ndarray:
        """Inputs mapped to [-1, 1]^2, shape (n, 2)."""
        cx, hx = 0.5 * (self.x[0] + self.x[1]), 0.5 * (self.x[1] - self.x[0])
        cz, hz = 0.5 * (self.z_r[0] + self.z_r[1]), 0.5 * (self.z_r[1] - self.z_r[0])
        return np.stack([(np.asarray(x, float) - cx) / hx, (np.asarray(zr, float) - cz) / hz], axis=-1)

    @property
    def dudx(self) -> float:
        return 2.0 / (self.x[1] - self.x[0])

    def contains(self, x: np.ndarray, zr: np.ndarray) -> np.ndarray:
        eps = 1e-12
        return ((x >= self.x[0] - eps) & (x <= self.x[1] + eps)
                & (zr >= self.z_r[0] - eps) & (zr <= self.z_r[1] + eps))


LOADS = ("fx", "fy", "mz", "dfx_dx", "dfx_dy", "dfy_dx", "dfy_dy")


@dataclass(frozen=True)
class BatchLoads:
    """Loads at n poses, arrays (n,) in N, N*m and N/m (the sums over the regions); ``in_domain``
    bool (n,); ``regions``: per region its own (n, 7) in :data:`LOADS` order; ``edge`` (n, R)
    bool: each region beyond its design's edge-contact limits (all False without a record)."""

    fx: np.ndarray
    fy: np.ndarray
    mz: np.ndarray
    dfx_dx: np.ndarray
    dfx_dy: np.ndarray
    dfy_dx: np.ndarray
    dfy_dy: np.ndarray
    in_domain: np.ndarray
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    edge: np.ndarray | None = None


class _PlanarKriging:
    """The planar model's Kriging fields and loads by the one evaluator
    (:class:`~knee_contact.surrogate.evaluate.KrigingStack`; a block per group of fields fitted
    at the same sites with shared length scales, its inputs (x_t, z_r) scaled as the fit's
    [-1, 1]^2): per region its fields with d/dx_t, and the loads of one pose or a batch, by the
    same compiled kernel (the same bits)."""

    def __init__(self, models: list[list[Kriging]], domain: Domain, law: PlanarLaw):
        flat = [m for region in models for m in region]
        groups: list[list[int]] = []
        for f, k in enumerate(flat):
            for g in groups:
                if np.array_equal(flat[g[0]].theta, k.theta) and np.array_equal(flat[g[0]].x, k.x):
                    g.append(f)
                    break
            else:
                groups.append([f])
        centre = (0.5 * (domain.x[0] + domain.x[1]), 0.5 * (domain.z_r[0] + domain.z_r[1]))
        half = (0.5 * (domain.x[1] - domain.x[0]), 0.5 * (domain.z_r[1] - domain.z_r[0]))
        self.stack = KrigingStack([[flat[f] for f in g] for g in groups], np.array(centre), np.array(half), (0,))
        nr, nfd = len(models), len(models[0])
        block = np.array([next(b for b, g in enumerate(groups) if f in g) for f in range(len(flat))])
        col = np.array([groups[block[f]].index(f) for f in range(len(flat))])
        self.block, self.col = block.reshape(nr, nfd), col.reshape(nr, nfd)
        # The kernel's model arrays as one pack (knee_contact/packed.py, evaluate.py's order), and
        # one pose's work pack with its whole call (the hot path).
        self._model = Pack([*self.stack.arrays(), self.block * self.stack.nfields + self.col, D_REF, law.log_loads])
        self._kernel, self._rhs = law.kernels("kriging")
        self._one = self._work(np.zeros(1), np.zeros(1), np.zeros(1))
        self._xyz = self._one.views[:3]
        self.reg, self._out = self._one.views[6], self._one.views[7]
        self._call = (*self._model.args, *self._one.args)
        # Compile (or load from numba's cache) the kernels now, not in the first cycle's timing.
        self.one(centre[0], 0.0, centre[1])
        self.fields(np.array([centre[0]]), np.array([centre[1]]))

    def fields(self, x: np.ndarray, zr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fields (n, R, f) and d/dx_t (n, R, f) at x_t (n,) m, z_r (n,) rad."""
        s = np.repeat(np.stack([x, zr], axis=-1)[:, None, :], self.stack.blocks, axis=1)
        val, grad = self.stack(s)
        return val[:, self.block, self.col], grad[:, self.block, self.col, 0]

    def loads(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per region (n, R, 7) and summed (n, 7): (F_x, F_y, M_z, dF_x/dx, dF_x/dy, dF_y/dx,
        dF_y/dy) at poses (n,) each."""
        work = self._work(x, y, zr)
        self._kernel(*self._model.args, *work.args)
        return work.views[6], work.views[7]

    def _work(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> Pack:
        """The kernel's work pack at poses (n,) each: x, y, zr, then :meth:`_outputs`."""
        return Pack([np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(zr, dtype=float),
                     *self._outputs(len(x))])

    def _outputs(self, n: int) -> list[np.ndarray]:
        """The kernel's output arrays for n poses: s, val, grad, reg (n, R, 7), out (n, 7), and its
        scratch."""
        st = self.stack
        return [np.empty((n, st.blocks, 2)), np.empty((n, st.blocks, st.nfields)),
                np.empty((n, st.blocks, st.nfields, 1)), np.empty((n, self.block.shape[0], 7)), np.empty((n, 7)),
                np.empty(st.work_size)]

    def compiled_rhs(self) -> tuple:
        """(function, model pack's arguments, work entries) of the planar cycle's compiled
        right-hand side (:func:`~knee_contact.surrogate.evaluate.rhs2_kriging`)."""
        return self._rhs, self._model.args, [np.zeros(1), np.zeros(1), np.zeros(1), *self._outputs(1)]

    def one(self, x: float, y: float, zr: float) -> tuple[float, ...]:
        """:meth:`loads`' sum at one pose (the dynamics' hot path): the same kernel, the same bits.
        The regions' loads stay in :attr:`reg` (1, R, 7) until the next call."""
        vx, vy, vz = self._xyz
        vx[0], vy[0], vz[0] = x, y, zr
        self._kernel(*self._call)
        return tuple(self._out[0].tolist())


def _du_coefficients(beta: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Coefficients (p, f) of d/du of the polynomial sum_k beta_k u^i v^j, on the same
    monomials: the u^a v^b term gets (a + 1) beta_{(a+1, b)} (the basis is closed
    under d/du for total-degree sets)."""
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(exps)}
    out = np.zeros_like(beta)
    for k, (a, b) in enumerate(exps):
        src = index.get((int(a) + 1, int(b)))
        if src is not None:
            out[k] = (a + 1) * beta[src]
    return out


class _PlanarPolyFourier:
    """The planar model's poly-Fourier fields and loads, by one compiled kernel for one pose and
    for a batch (:func:`~knee_contact.surrogate.evaluate.polyfourier_kernel`; each field has its
    own frequencies).

    Every field is written on one monomial set (the larger of the global and the piece
    degree) as ``A + w B`` plus its harmonics: a global field has B = 0 (and w unused), a
    blended one ``A = P_1``, ``B = P_2 - P_1`` and no harmonics, which is
    ``(1 - w) P_1 + w P_2`` rearranged.
    """

    def __init__(self, per_region: list[list[PolyFourier]], domain: Domain, law: PlanarLaw):
        models = [m for region in per_region for m in region]  # region after region, the law's field order
        self.nregions = len(per_region)
        p0 = models[0]
        nf = len(models)
        harmonics = p0.options.harmonics
        self.deg = max(p0.options.poly_degree, p0.options.piece_degree)
        e = monomial_exponents(self.deg)
        exps_list = [(int(i), int(j)) for i, j in e]
        index = {t: k for k, t in enumerate(exps_list)}
        p = len(e)
        a_coef = np.zeros((p, nf))
        b_coef = np.zeros((p, nf))
        harm = np.zeros((harmonics, 8, nf))
        self.blend = np.tile([0.0, 0.0, 1.0], (nf, 1))  # (c, s_0, delta) per field
        self.blended = np.array([m.form == "blended" for m in models], dtype=np.bool_)
        for f, m in enumerate(models):
            if m.form == "blended":
                r1, r2 = ([index[(int(i), int(j))] for i, j in monomial_exponents(int(d))] for d in m.blend[3:])
                a_coef[r1, f] = m.coef[: len(r1)]
                b_coef[r2, f] = m.coef[len(r1):]
                b_coef[r1, f] -= m.coef[: len(r1)]
                self.blend[f] = m.blend[:3]
            else:
                rows = [index[(int(i), int(j))] for i, j in m.exps]
                a_coef[rows, f] = m.coef[: len(rows)]
                if harmonics:
                    harm[:, :, f] = m.coef[len(rows):].reshape(harmonics, 8)
        self.omega = np.stack([m.omega for m in models])  # (f, 2)
        self.mean = np.array([m.mean for m in models])
        self.std = np.array([m.std for m in models])
        # Weights for [A, dA/du, B, dB/du] in physical units (the mean on A's constant term), and
        # the harmonics' coefficients (std-scaled, as the kernel takes them) in them too.
        std = self.std
        tab = np.concatenate([a_coef * std, _du_coefficients(a_coef, e) * std,
                              b_coef * std, _du_coefficients(b_coef, e) * std], axis=1)
        tab[exps_list.index((0, 0)), :nf] += self.mean
        self.tab = np.ascontiguousarray(tab)
        self.harm = np.ascontiguousarray(harm * std)
        self.exps = np.ascontiguousarray(e, dtype=np.int64)
        self.centre = np.array([0.5 * (domain.x[0] + domain.x[1]), 0.5 * (domain.z_r[0] + domain.z_r[1])])
        self.inv = 1.0 / np.array([0.5 * (domain.x[1] - domain.x[0]), 0.5 * (domain.z_r[1] - domain.z_r[0])])
        idx = np.arange(len(self.mean)).reshape(self.nregions, -1)  # each region's fields, the law's order
        # The kernel's model arrays as one pack (knee_contact/packed.py, evaluate.py's order), and
        # one pose's work pack with its whole call (the hot path).
        self._model = Pack([self.centre, self.inv, self.tab, self.exps, self.deg, self.blend, self.blended,
                            self.harm, self.omega, D_REF, law.log_loads, idx])
        self._kernel, self._rhs = law.kernels("polyfourier")
        self._one = self._work(np.zeros(1), np.zeros(1), np.zeros(1), True)
        self._xyz = self._one.views[:3]
        self.reg, self._out = self._one.views[5], self._one.views[6]
        self._call = (True, *self._model.args, *self._one.args)
        self.one(float(self.centre[0]), 0.0, float(self.centre[1]))  # compile or load the kernel now

    def _outputs(self, n: int, loads: bool) -> list[np.ndarray]:
        """The kernel's output arrays for n poses: val, grad (n, f), reg (n, R, 7), out (n, 7)
        (one pose's unless ``loads``), and its scratch."""
        nf, m = len(self.mean), n if loads else 1
        return [np.empty((n, nf)), np.empty((n, nf)), np.empty((m, self.nregions, 7)), np.empty((m, 7)),
                np.empty(planar_polyfourier_work_size(self.deg, nf))]

    def _work(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray, loads: bool) -> Pack:
        """The kernel's work pack at poses (n,) each: x, y, zr, then :meth:`_outputs`."""
        return Pack([np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(zr, dtype=float),
                     *self._outputs(len(x), loads)])

    def compiled_rhs(self) -> tuple:
        """(function, model pack's arguments, work entries) of the planar cycle's compiled
        right-hand side (:func:`~knee_contact.surrogate.evaluate.rhs2_polyfourier`)."""
        return self._rhs, self._model.args, [np.zeros(1), np.zeros(1), np.zeros(1),
                                                           *self._outputs(1, True)]

    def _run(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray, loads: bool) -> tuple[np.ndarray, ...]:
        work = self._work(x, y, zr, loads)
        self._kernel(loads, *self._model.args, *work.args)
        return work.views[3:7]

    def fields(self, x: np.ndarray, zr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fields (n, R, f) and d/dx_t (n, R, f) at x_t (n,) m, z_r (n,) rad."""
        n = len(x)
        val, grad, _, _ = self._run(x, x, zr, False)
        return val.reshape(n, self.nregions, -1), grad.reshape(n, self.nregions, -1)

    def loads(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per region (n, R, 7) and summed (n, 7): (F_x, F_y, M_z, dF_x/dx, dF_x/dy, dF_y/dx,
        dF_y/dy) at poses (n,) each."""
        _, _, reg, out = self._run(x, y, zr, True)
        return reg, out

    def one(self, x: float, y: float, zr: float) -> tuple[float, ...]:
        """:meth:`loads`' sum at one pose (the dynamics' hot path): the same kernel, the same bits.
        The regions' loads stay in :attr:`reg` (1, R, 7) until the next call."""
        vx, vy, vz = self._xyz
        vx[0], vy[0], vz[0] = x, y, zr
        self._kernel(*self._call)
        return tuple(self._out[0].tolist())


def solve_static_y(load: float, onset: float, fy: Callable[[float], tuple[float, float]], where: str) -> float:
    """y_t (m) at which a surrogate carries ``load`` (N): Newton on log F_y(y_t) = log load from
    just below ``onset`` (m, the first contact), ``fy(y)`` giving (F_y, dF_y/dy_t). log F_y of a
    Hertz law is concave in the penetration, so the steps approach the root from one side; a sum
    of laws with other onsets is too, away from the onsets, where a step that finds no force
    backs off by 1 um."""
    if not (math.isfinite(load) and load > 0):
        raise ContactError(f"applied load {load!r} N: expected a finite load > 0 N")
    y = onset - 1e-6
    for _ in range(200):
        f, dfdy = fy(y)
        if f <= 0.0 or dfdy >= 0.0:
            y -= 1e-6
            continue
        step = (math.log(f) - math.log(load)) * f / dfdy
        y -= step
        if abs(step) < 1e-13:
            return y
    raise ContactError(f"no y_t carries {load:g} N at pose {where} with the surrogate")


class SurrogateContact:
    """Contact loads from fitted fields (one family): per contact region (condyle) its own law
    over (x_t, z_r), by default the paper's Hertzian form F_y,r = k_r (y_max,r - y_t)^n_r (or
    a log-quadratic one, :mod:`~knee_contact.surrogate.law`), F_x,r = ratio_r F_y,r and
    M_z,r = arm_r F_y,r; the joint's loads are their sum. A model of format version 2 has
    one law for the whole joint: one region, ``joint``.

    ``fields``: per region (the model's order), per name of the law's fields (``law``,
    :mod:`~knee_contact.surrogate.law`; the paper's Hertz law by default), its fitted model.
    """

    def __init__(self, family: str, domain: Domain, fields: dict[str, dict[str, Kriging | PolyFourier]],
                 model_hash: str = "", content_hash: str = "", binding_hash: str = "",
                 pose_limits: tuple | None = None, law: PlanarLaw | None = None):
        if family not in FAMILIES:
            raise SurrogateError(f"surrogate family '{family}': expected one of {', '.join(FAMILIES)}")
        if tuple(fields) != domain.regions:
            raise SurrogateError(f"surrogate regions {list(fields)} do not match its domain's {list(domain.regions)}")
        self.family = family
        self.domain = domain
        self.fields = fields
        self.regions = domain.regions
        self.model_hash = model_hash  # SHA-256 of this family's array file
        self.content_hash = content_hash  # of model.json, which holds every file's SHA-256
        self.binding_hash = binding_hash  # Config.model_hash of the configuration it was built for
        self.pose_limits = pose_limits  # contact.pose_limits.si() (six coordinates) of the configuration in use
        self.law = law or PlanarLaw()
        for r in self.regions:
            if tuple(fields[r]) != self.law.fields:
                raise SurrogateError(f"surrogate region '{r}' has fields {list(fields[r])}: the {self.law.name} law "
                                     f"takes {list(self.law.fields)}")
        models = [[fields[r][f] for f in self.law.fields] for r in self.regions]
        self._fields = (_PlanarKriging(models, domain, self.law) if family == "kriging"  # type: ignore[arg-type]
                        else _PlanarPolyFourier(models, domain, self.law))  # type: ignore[arg-type]
        self._last_x = self._last_y = self._last_z = math.nan
        self._last: tuple[float, ...] = ()
        self._last_reg = np.empty((len(self.regions), 7))

    def compiled_rhs(self) -> tuple:
        """(function, model pack's arguments, work entries) of the planar cycle's right-hand side
        fused with this surrogate's kernel (see GaitSimulation._take_compiled); the loads it
        computes are :meth:`wrench`'s, to the bit (GaitSimulation compiles it when it takes it,
        before a cycle's timing)."""
        return self._fields.compiled_rhs()

    def field_values(self, x: np.ndarray, zr: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """Per region, its fields at (x_t, z_r) (n,), with a Hertz law's k (not log k) added."""
        vals, _ = self._fields.fields(np.atleast_1d(np.asarray(x, float)), np.atleast_1d(np.asarray(zr, float)))
        out: dict[str, dict[str, np.ndarray]] = {}
        for r, nm in enumerate(self.regions):
            f = {name: vals[:, r, i] for i, name in enumerate(self.law.fields)}
            if self.law.name == "hertz":
                with np.errstate(over="ignore"):  # far outside the domain the extrapolation may overflow
                    f["k"] = np.exp(f["log_f"] - f["n"] * math.log(D_REF))
            out[nm] = f
        return out

    def evaluate(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> BatchLoads:
        """Loads at poses x_t (n,) m, y_t (n,) m, z_r (n,) rad: the regions' sums, and each region's."""
        x = np.atleast_1d(np.asarray(x, float))
        y = np.atleast_1d(np.asarray(y, float))
        zr = np.atleast_1d(np.asarray(zr, float))
        if not (x.shape == y.shape == zr.shape and x.ndim == 1):
            raise SurrogateError(f"poses need equal 1-D arrays, got shapes {x.shape}, {y.shape}, {zr.shape}")
        reg, out = self._fields.loads(x, y, zr)
        fx, fy, mz, dfx_dx, dfx_dy, dfy_dx, dfy_dy = out.T
        cut = self.domain.edge_exceeded(x, zr, reg[:, :, 1])
        return BatchLoads(fx=fx, fy=fy, mz=mz, dfx_dx=dfx_dx, dfx_dy=dfx_dy, dfy_dx=dfy_dx, dfy_dy=dfy_dy,
                          in_domain=self.domain.in_domain(x, zr, reg[:, :, 1], cut),
                          regions={nm: reg[:, r] for r, nm in enumerate(self.regions)}, edge=cut)

    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        """The answer at a planar pose q (six coordinates, z_t = adduction = rotation = 0; another
        is refused in one line): total [F_x, F_y, NaN, NaN, NaN, M_z] -- planar laws know no F_z,
        M_x, M_y -- and, with ``jacobian``, the 6 x 6 Jacobian whose plane block (F_x, F_y by x_t,
        y_t) alone is known (NaN elsewhere); with ``detail`` each region's share (the same
        components known) with its edge contact, and in_domain. The dynamics' hot path: the
        compiled kernel at one pose (:meth:`evaluate`'s, the same bits). The last evaluation is
        kept (with its Jacobian, which comes with it): the integrator's Jacobian at the pose of its
        last right-hand side costs no second one."""
        x, y, z, zr, a, r = q
        if not (z == 0.0 and a == 0.0 and r == 0.0):
            refuse_off_plane(self.family, q)
        if x == self._last_x and y == self._last_y and zr == self._last_z:
            c = self._last
        else:
            c = self._last = self._fields.one(x, y, zr)
            self._last_reg[:] = self._fields.reg[0]
            self._last_x, self._last_y, self._last_z = x, y, zr
        if not detail:
            return plane_wrench(*c, jacobian=jacobian)
        fy = self._last_reg[None, :, 1]
        xa, za = np.array([x]), np.array([zr])
        cut = self.domain.edge_exceeded(xa, za, fy)
        inside = bool(self.domain.in_domain(xa, za, fy, cut)[0])
        edge = cut[0]
        w = plane_wrench(*c, jacobian=jacobian, in_domain=inside)
        w.regions = {nm: _plane_region(self._last_reg[k], bool(edge[k])) for k, nm in enumerate(self.regions)}
        return w

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        """Answers at planar poses q (n, 6) (an off-plane one is refused in one line): totals and
        per-region wrenches [F_x, F_y, NaN, NaN, NaN, M_z] by :meth:`evaluate`, in_domain, and edge
        contact per region ((n,) bool each; None for a model built before edge contact was recorded)."""
        q = np.atleast_2d(np.asarray(q, float))
        off = np.flatnonzero(np.any(q[:, [2, 4, 5]] != 0.0, axis=1))
        if off.size:
            refuse_off_plane(self.family, q[off[0]])
        x, y, zr = q[:, 0], q[:, 1], q[:, 3]
        b = self.evaluate(x, y, zr)
        total = _plane_totals(np.stack([b.fx, b.fy, b.mz], axis=1))
        regions = {nm: _plane_totals(v[:, :3]) for nm, v in b.regions.items()}
        edge = None
        if self.domain.edge is not None:
            edge = {nm: b.edge[:, k] for k, nm in enumerate(self.regions)}
        return WrenchBatch(total, regions, b.in_domain, edge)

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        """y_t (m) at which the regions together carry ``load`` (N) at q's x_t and flexion
        (:func:`solve_static_y`, from the first region's onset)."""
        x, zr = float(q[0]), float(q[3])
        onset = max(float(f["y_max"][0]) for f in self.field_values(np.array([x]), np.array([zr])).values())

        def fy(y: float) -> tuple[float, float]:
            c = self._fields.one(x, y, zr)
            return c[1], c[6]

        return solve_static_y(load, onset, fy, f"x_t = {x:g} m, z_r = {zr:g} rad")

    def check_pose(self, x: float, y: float, zr: float) -> None:
        """Refuse NaN, infinite and (given the configuration's limits) out-of-limit planar poses."""
        check_pose(planar(x, y, zr), self.pose_limits, PLANAR_NAMES, PLANAR_INDEX)

    def loads(self, x: float, y: float, zr: float, jacobian: bool = False, detail: bool = True) -> ContactLoads:
        """Single-pose loads with the same interface as the EF model's."""
        self.check_pose(x, y, zr)
        b = self.evaluate(np.array([x]), np.array([y]), np.array([zr]))
        jac = dict(dfx_dx=float(b.dfx_dx[0]), dfx_dy=float(b.dfx_dy[0]),
                   dfy_dx=float(b.dfy_dx[0]), dfy_dy=float(b.dfy_dy[0])) if jacobian else {}
        nan = math.nan
        return ContactLoads(fx=float(b.fx[0]), fy=float(b.fy[0]), mz=float(b.mz[0]), contact_area=nan,
                            peak_pressure=nan, max_penetration=nan, elements_in_contact=0, **jac)


def _plane_totals(fxyz: np.ndarray) -> np.ndarray:
    """(n, 6) wrenches [F_x, F_y, NaN, NaN, NaN, M_z] of (F_x, F_y, M_z) (n, 3)."""
    out = np.full((len(fxyz), 6), math.nan)
    out[:, 0], out[:, 1], out[:, 5] = fxyz[:, 0], fxyz[:, 1], fxyz[:, 2]
    return out


def _plane_region(c: np.ndarray, edge: bool) -> RegionWrench:
    """One region's planar share (its loads c (7,)): F_x, F_y and M_z known, the rest NaN; no
    pressure field (centre of pressure, area, peak NaN)."""
    nan = math.nan
    return RegionWrench(np.array((c[0], c[1], nan)), np.array((nan, nan, c[2])), np.full(3, nan), nan, nan,
                        None, nan, edge)


# ----------------------------------------------------------------------------- files
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def content_hash(meta: dict[str, Any]) -> str:
    """SHA-256 of model.json's canonical JSON without its own ``content_hash``. model.json
    lists every array file's SHA-256, so this one hash covers the whole model."""
    body = {k: v for k, v in meta.items() if k != "content_hash"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def save_model(out: Path, meta: dict[str, Any], families: dict[str, dict[str, Kriging | PolyFourier]],
               samples: dict[str, np.ndarray]) -> None:
    """Write the model directory: arrays first, then model.json with their hashes."""
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, dict[str, str]] = {}
    for fam, fields in families.items():
        arrays: dict[str, np.ndarray] = {}
        for name, m in fields.items():
            arrays.update(m.to_arrays(f"{name}."))
        path = out / f"{fam}.npz"
        np.savez(path, **{k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()})
        files[fam] = {"file": path.name, "sha256": _sha256(path)}
    path = out / "samples.npz"
    np.savez(path, **{k: np.asarray(v, dtype=np.float64) for k, v in samples.items()})
    files["samples"] = {"file": path.name, "sha256": _sha256(path)}
    meta = {**meta, "format": FORMAT, "version": VERSION, "files": files}
    meta["content_hash"] = content_hash(meta)
    tmp = out / "model.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    tmp.replace(out / "model.json")


def read_metadata(model_dir: Path) -> dict[str, Any]:
    """model.json of a model directory, checked: format, version, content hash, layout."""
    path = Path(model_dir) / "model.json"
    if not path.is_file():
        raise SurrogateError(f"'{model_dir}' is not a surrogate model directory (no model.json)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SurrogateError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SurrogateError(f"{path} is not a {FORMAT} file")
    if meta.get("version") not in READABLE:
        raise SurrogateError(f"{path} has format version {meta.get('version')!r}, this knee_contact reads "
                             f"versions {', '.join(map(str, READABLE))}: rebuild it with build-surrogate")
    if meta.get("content_hash") != content_hash(meta):
        raise SurrogateError(f"{path} does not match its content hash (edited or corrupted): rebuild it "
                             f"with build-surrogate")
    for key in ("domain", "files", "binding", "config"):
        if key not in meta:
            raise SurrogateError(f"{path} lacks '{key}'")
    # The shapes every reader relies on; anything else is a damaged or edited file.
    expect = {"domain": dict, "files": dict, "binding": dict, "config": dict}
    for key, tp in expect.items():
        if not isinstance(meta[key], tp):
            raise SurrogateError(f"{path}: '{key}' is a {type(meta[key]).__name__}, expected a {tp.__name__}")
    section = MODEL_SECTIONS[6 if meta.get("dof") == 6 else 3][-1]
    if not isinstance(meta["config"].get(section), dict):
        raise SurrogateError(f"{path}: 'config.{section}' is missing or not a mapping")
    return meta


def design_record(model_dir: str | Path) -> dict[str, Any]:
    """How a model's design was chosen, as it records it: its surrogate (planar) or surrogate6
    section's binding (LHS or adaptive, seeds, batch sizes, ranges). Shown, not checked
    (:data:`~knee_contact.config.VALIDITY_SECTIONS`)."""
    meta = read_metadata(Path(model_dir))
    section = MODEL_SECTIONS[6 if meta.get("dof") == 6 else 3][-1]
    det = meta["binding"].get("determined_by") or {}
    return {"section": section, **(det.get(section) or {})}


def read_arrays(model_dir: Path, meta: dict[str, Any], name: str) -> dict[str, np.ndarray]:
    path = checked_file(model_dir, meta, name)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile, ValueError for object arrays, ...
        raise SurrogateError(f"model file {path} cannot be read as plain arrays: {e}") from None
    for k, v in arrays.items():
        if v.dtype != np.float64 or not np.all(np.isfinite(v)):
            raise SurrogateError(f"model array '{k}' in {path} is not finite float64")
    return arrays


def checked_file(model_dir: Path, meta: dict[str, Any], name: str) -> Path:
    entry = meta["files"].get(name)
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
        raise SurrogateError(f"model.json in '{model_dir}' lists no '{name}' file")
    path = Path(model_dir) / Path(entry["file"]).name
    if not path.is_file():
        raise SurrogateError(f"model file {path} is missing")
    if _sha256(path) != entry.get("sha256"):
        raise SurrogateError(f"model file {path} does not match the SHA-256 in model.json (changed or corrupted)")
    return path


def read_edge_limits(model_dir: Path, meta: dict[str, Any], dim: int, prefix: str = "edge.") -> EdgeLimits | None:
    """The design's edge-contact limits of a model directory (``<prefix>*`` arrays of samples.npz,
    written when the design saw edge contact): None for a model built before they were recorded
    (no ``edge_contact`` in model.json: in_domain as it was), else those arrays or none at all."""
    if "edge_contact" not in meta:
        return None
    arrays = read_arrays(model_dir, meta, "samples")
    if not any(k.startswith(prefix) for k in arrays):
        return EdgeLimits.none(dim)
    lim = EdgeLimits.from_arrays(arrays, prefix)
    if lim.sites.shape[1] != dim:
        raise SurrogateError(f"edge-contact sites in '{model_dir}' have {lim.sites.shape[1]} inputs, expected {dim}")
    return lim
