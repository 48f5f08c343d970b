"""The surrogate contact backend and its model files.

Fields over the pose (x_t, z_r), each fitted by one family (Kriging or poly-Fourier):

==========  ==========================================  ===================
field       meaning                                     transform fitted
==========  ==========================================  ===================
``log_k``   stiffness k of F_y = k (y_max - y)^n        log k (k > 0, wide range)
``n``       exponent n                                  n
``y_max``   contact onset y_max (m)                     y_max
``ratio``   F_x / F_y (eq. [2])                         ratio
``arm``     M_z / F_y (m): moment arm about the origin  arm
==========  ==========================================  ===================

``arm`` goes beyond the paper (which has no M_z), in the same spirit as ``ratio``.

Loads at poses (x, y, z_r), vectorised: ``F_y = k d^n`` with ``d = y_max - y`` (0 when
d <= 0), ``F_x = ratio F_y``, ``M_z = arm F_y``, with the analytic partial derivatives
with respect to x_t and y_t, and a flag per pose for (x_t, z_r) outside the sampled box.

Model directory: ``model.json`` (metadata: format, version, config hash, domain, fit
diagnostics, library versions, SHA-256 of each array file) and ``<family>.npz`` files of
plain float arrays, read with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import KrigingConfig, PolyFourierConfig
from ..ef import ContactLoads
from .fields import Kriging, PolyFourier, SurrogateError

FORMAT = "knee_contact.surrogate"
VERSION = 1
FIELDS = ("log_k", "n", "y_max", "ratio", "arm")
FAMILIES = ("kriging", "polyfourier")


@dataclass(frozen=True)
class Domain:
    """Sampled box of the design: x_t (m) and z_r (rad)."""

    x: tuple[float, float]
    z_r: tuple[float, float]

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


@dataclass(frozen=True)
class BatchLoads:
    """Loads at n poses, arrays (n,) in N, N*m and N/m; ``in_domain`` bool (n,)."""

    fx: np.ndarray
    fy: np.ndarray
    mz: np.ndarray
    dfx_dx: np.ndarray
    dfx_dy: np.ndarray
    dfy_dx: np.ndarray
    dfy_dy: np.ndarray
    in_domain: np.ndarray


class _KrigingStack:
    """All fields' Kriging predictors evaluated together (they share the design)."""

    def __init__(self, models: list[Kriging]):
        self.xt = models[0].x  # (m, 2)
        for k in models[1:]:
            if k.x.shape != self.xt.shape or not np.array_equal(k.x, self.xt):
                raise SurrogateError("kriging fields must share their training points")
        self.theta = np.stack([k.theta for k in models])  # (f, 2)
        self.gamma = np.stack([k.gamma for k in models])  # (f, m)
        self.gamma_u = self.gamma * self.xt[None, :, 0]
        self.beta = np.stack([k.beta for k in models], axis=1)  # (p, f)
        self.exps = models[0].exps
        self.mean = np.array([k.mean for k in models])
        self.std = np.array([k.std for k in models])
        e = self.exps.copy()
        self.dcoef = e[:, 0].astype(float)
        e[:, 0] = np.maximum(e[:, 0] - 1, 0)
        self.dexps = e

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field values (n, f) and d/du (n, f) at scaled inputs u (n, 2)."""
        dx2 = (u[:, 0:1] - self.xt[None, :, 0]) ** 2  # (n, m)
        dz2 = (u[:, 1:2] - self.xt[None, :, 1]) ** 2
        r = np.exp(-(self.theta[:, 0, None, None] * dx2[None] + self.theta[:, 1, None, None] * dz2[None]))
        rg = np.einsum("fnm,fm->nf", r, self.gamma)
        rgu = np.einsum("fnm,fm->nf", r, self.gamma_u)
        mono = np.prod(u[:, None, :] ** self.exps[None], axis=2)
        dmono = self.dcoef * np.prod(u[:, None, :] ** self.dexps[None], axis=2)
        val = mono @ self.beta + rg
        dval = dmono @ self.beta - 2.0 * self.theta[:, 0] * (u[:, 0:1] * rg - rgu)
        return self.mean + self.std * val, self.std * dval


class _PolyFourierStack:
    def __init__(self, models: list[PolyFourier]):
        self.m0 = models[0]
        self.coef = np.stack([m.coef for m in models], axis=1)  # (p, f)
        self.mean = np.array([m.mean for m in models])
        self.std = np.array([m.std for m in models])

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        val = self.m0.basis(u) @ self.coef
        dval = self.m0.basis_gradient(u, 0) @ self.coef
        return self.mean + self.std * val, self.std * dval


class SurrogateContact:
    """Hertzian-form contact loads from fitted fields (one family)."""

    def __init__(self, family: str, domain: Domain, fields: dict[str, Kriging | PolyFourier],
                 model_hash: str = ""):
        if family not in FAMILIES:
            raise SurrogateError(f"surrogate family '{family}': expected one of {', '.join(FAMILIES)}")
        self.family = family
        self.domain = domain
        self.fields = fields
        self.model_hash = model_hash
        models = [fields[f] for f in FIELDS]
        self._stack = _KrigingStack(models) if family == "kriging" else _PolyFourierStack(models)  # type: ignore[arg-type]
        self._dudx = domain.dudx

    def field_values(self, x: np.ndarray, zr: np.ndarray) -> dict[str, np.ndarray]:
        """The fields at (x_t, z_r), with k (not log k) added."""
        vals, _ = self._stack(self.domain.scale(np.atleast_1d(x), np.atleast_1d(zr)))
        out = {f: vals[:, i] for i, f in enumerate(FIELDS)}
        out["k"] = np.exp(out["log_k"])
        return out

    def evaluate(self, x: np.ndarray, y: np.ndarray, zr: np.ndarray) -> BatchLoads:
        """Loads at poses x_t (n,) m, y_t (n,) m, z_r (n,) rad."""
        x = np.atleast_1d(np.asarray(x, float))
        y = np.atleast_1d(np.asarray(y, float))
        zr = np.atleast_1d(np.asarray(zr, float))
        if not (x.shape == y.shape == zr.shape and x.ndim == 1):
            raise SurrogateError(f"poses need equal 1-D arrays, got shapes {x.shape}, {y.shape}, {zr.shape}")
        vals, dvals = self._stack(self.domain.scale(x, zr))
        dvals = dvals * self._dudx
        logk, n, ymax, ratio, arm = vals.T
        dlogk, dn, dymax, dratio, darm = dvals.T
        d = ymax - y
        touch = d > 0
        dd = np.where(touch, d, 1.0)
        pw = np.exp(n * np.log(dd) + logk)  # k d^n
        fy = np.where(touch, pw, 0.0)
        dfy_dd = np.where(touch, n * pw / dd, 0.0)
        dfy_dy = -dfy_dd
        dfy_dx = np.where(touch, fy * (dlogk + np.log(dd) * dn), 0.0) + dfy_dd * dymax
        return BatchLoads(fx=ratio * fy, fy=fy, mz=arm * fy,
                          dfx_dx=dratio * fy + ratio * dfy_dx, dfx_dy=ratio * dfy_dy,
                          dfy_dx=dfy_dx, dfy_dy=dfy_dy,
                          in_domain=self.domain.contains(x, zr))

    def loads(self, x: float, y: float, zr: float, jacobian: bool = False, detail: bool = True) -> ContactLoads:
        """Single-pose loads with the same interface as the EF model's."""
        for name, v in (("x_t", x), ("y_t", y), ("z_r", zr)):
            if not math.isfinite(v):
                from ..errors import ContactError

                raise ContactError(f"pose {name} = {v} is not a finite number")
        b = self.evaluate(np.array([x]), np.array([y]), np.array([zr]))
        jac = dict(dfx_dx=float(b.dfx_dx[0]), dfx_dy=float(b.dfx_dy[0]),
                   dfy_dx=float(b.dfy_dx[0]), dfy_dy=float(b.dfy_dy[0])) if jacobian else {}
        nan = math.nan
        return ContactLoads(fx=float(b.fx[0]), fy=float(b.fy[0]), mz=float(b.mz[0]), contact_area=nan,
                            peak_pressure=nan, max_penetration=nan, elements_in_contact=0, **jac)


# ----------------------------------------------------------------------------- files
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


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
    tmp = out / "model.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    tmp.replace(out / "model.json")


def read_metadata(model_dir: Path) -> dict[str, Any]:
    path = Path(model_dir) / "model.json"
    if not path.is_file():
        raise SurrogateError(f"'{model_dir}' is not a surrogate model directory (no model.json)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SurrogateError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SurrogateError(f"{path} is not a {FORMAT} file")
    if meta.get("version") != VERSION:
        raise SurrogateError(f"{path} has format version {meta.get('version')!r}, this knee_contact reads {VERSION}")
    for key in ("domain", "files", "config_hash", "config"):
        if key not in meta:
            raise SurrogateError(f"{path} lacks '{key}'")
    return meta


def _read_npz(model_dir: Path, meta: dict[str, Any], name: str) -> dict[str, np.ndarray]:
    entry = meta["files"].get(name)
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
        raise SurrogateError(f"model.json in '{model_dir}' lists no '{name}' file")
    path = Path(model_dir) / Path(entry["file"]).name
    if not path.is_file():
        raise SurrogateError(f"model file {path} is missing")
    if _sha256(path) != entry.get("sha256"):
        raise SurrogateError(f"model file {path} does not match the SHA-256 in model.json (changed or corrupted)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile, ValueError for object arrays, ...
        raise SurrogateError(f"model file {path} cannot be read as plain arrays: {e}") from None
    for k, v in arrays.items():
        if v.dtype != np.float64 or not np.all(np.isfinite(v)):
            raise SurrogateError(f"model array '{k}' in {path} is not finite float64")
    return arrays


def load_surrogate(model_dir: str | Path, family: str) -> SurrogateContact:
    """Load and validate one family's surrogate from a model directory."""
    model_dir = Path(model_dir)
    if family not in FAMILIES:
        raise SurrogateError(f"surrogate family '{family}': expected one of {', '.join(FAMILIES)}")
    meta = read_metadata(model_dir)
    arrays = _read_npz(model_dir, meta, family)
    try:
        dom = meta["domain"]
        domain = Domain(x=tuple(map(float, dom["x"])), z_r=tuple(map(float, dom["z_r"])))  # type: ignore[arg-type]
        if not (domain.x[0] < domain.x[1] and domain.z_r[0] < domain.z_r[1]):
            raise ValueError("empty domain")
        sur = meta["config"]["surrogate"]
        fields: dict[str, Kriging | PolyFourier] = {}
        for name in FIELDS:
            if family == "kriging":
                k = sur["kriging"]
                opts = KrigingConfig(trend_degree=int(k["trend_degree"]), theta0=float(k["theta0"]),
                                     theta_bounds=tuple(k["theta_bounds"]), nugget=float(k["nugget"]),
                                     starts=int(k["starts"]))
                arrays[f"{name}.exps"] = arrays[f"{name}.exps"].astype(np.int64)
                fields[name] = Kriging.from_arrays(arrays, f"{name}.", opts)
            else:
                p = sur["polyfourier"]
                opts2 = PolyFourierConfig(poly_degree=int(p["poly_degree"]), harmonics=int(p["harmonics"]),
                                          period=float(p["period"]), ridge=float(p["ridge"]))
                fields[name] = PolyFourier.from_arrays(arrays, f"{name}.", opts2)
    except SurrogateError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise SurrogateError(f"model in '{model_dir}' is malformed: {type(e).__name__}: {e}") from None
    return SurrogateContact(family, domain, fields, model_hash=meta["files"][family]["sha256"])
