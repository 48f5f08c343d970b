"""The planar surrogate's law of one region's F_y over its penetration d = y_max - y_t.

``hertz`` (the paper's): F_y = k d^n, fields ``log_f`` (log F_y at d_ref), ``n``, ``y_max``.
``log_quadratic``: log F_y quadratic in log d through three reference loads F_1 < F_2 < F_3,
fields ``y_max`` and the approach y_t at each reference load (``y_lo``, ``y_mid``, ``y_hi``),
and beyond F_1 and F_3 power laws of the parabola's end slopes (at least
:data:`~knee_contact.surrogate.evaluate.TAIL_EXPONENT_FLOOR`). Why: on a real implant a condyle's
force rises over its first tens of micrometres unlike a power law (faceted meshes, a contact
that spreads onto a second curvature), and one exponent per design point leaves a few per cent
of residual that the fields carry into the hold-out (docs/design.md, section 5b); positions are
what the static analyses pin down, and they interpolate smoothly. Both laws end in ``ratio``
(F_x / F_y) and ``arm`` (M_z / F_y); each has its own compiled kernels over the families' shared
field evaluators (:mod:`~knee_contact.surrogate.evaluate`; :meth:`PlanarLaw.kernels`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import PLANAR_LAW_FIELDS, SurrogateConfig
from .evaluate import (
    log_quadratic_forces,
    planar_kernel,
    planar_kernel_log_quadratic,
    polyfourier_kernel,
    polyfourier_kernel_log_quadratic,
    rhs2_kriging,
    rhs2_kriging_log_quadratic,
    rhs2_polyfourier,
    rhs2_polyfourier_log_quadratic,
)
from .fields import SurrogateError

D_REF = 1e-4  # m, reference penetration of the log_f field (and of the log-quadratic law's logs)
LAWS = tuple(PLANAR_LAW_FIELDS)
_FIELDS = PLANAR_LAW_FIELDS
# Per (family, law): the loads kernel and the planar cycle's right-hand side. A kernel per law,
# not one with both: a model compiles only its own (both cost a planar first call 2-3 s more).
_KERNELS = {("kriging", "hertz"): (planar_kernel, rhs2_kriging),
            ("kriging", "log_quadratic"): (planar_kernel_log_quadratic, rhs2_kriging_log_quadratic),
            ("polyfourier", "hertz"): (polyfourier_kernel, rhs2_polyfourier),
            ("polyfourier", "log_quadratic"): (polyfourier_kernel_log_quadratic, rhs2_polyfourier_log_quadratic)}


def law_fields(name: str) -> tuple[str, ...]:
    """The fields of the law ``name``, in the kernels' order."""
    if name not in _FIELDS:
        raise SurrogateError(f"surrogate law '{name}': expected one of {', '.join(LAWS)}")
    return _FIELDS[name]


@dataclass(frozen=True)
class PlanarLaw:
    """A planar law (``name`` in :data:`LAWS`) and, for ``log_quadratic``, its reference loads
    ``loads_n`` (3,) N, increasing."""

    name: str = "hertz"
    loads_n: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        law_fields(self.name)
        if self.name == "log_quadratic":
            ok = (len(self.loads_n) == 3 and all(math.isfinite(v) and v > 0 for v in self.loads_n)
                  and list(self.loads_n) == sorted(set(self.loads_n)))
            if not ok:
                raise SurrogateError(f"log_quadratic law loads {list(self.loads_n)}: expected 3 increasing loads > 0 N")
        elif self.loads_n:
            raise SurrogateError(f"hertz law: takes no reference loads, got {list(self.loads_n)}")

    @classmethod
    def from_config(cls, s: SurrogateConfig) -> PlanarLaw:
        """The law of a configuration's ``surrogate`` section."""
        return cls(s.law, tuple(s.law_loads_n) if s.law == "log_quadratic" else ())

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> PlanarLaw:
        """model.json's ``law`` (absent in models built before it: ``hertz``)."""
        law = meta.get("law", {"name": "hertz"})
        return cls(str(law["name"]), tuple(float(v) for v in law.get("loads_n", ())))

    def to_meta(self) -> dict[str, Any]:
        return {"name": self.name, **({"loads_n": list(self.loads_n)} if self.loads_n else {})}

    @property
    def fields(self) -> tuple[str, ...]:
        return _FIELDS[self.name]

    def kernels(self, family: str) -> tuple[Any, Any]:
        """(loads kernel, cycle right-hand side) of this law for the planar ``family``."""
        return _KERNELS[(family, self.name)]

    @property
    def log_loads(self) -> np.ndarray:
        """log of the reference loads (3,) (zeros for ``hertz``: the kernels' pack needs an array)."""
        return np.log(np.asarray(self.loads_n, float)) if self.loads_n else np.zeros(3)

    def point_values(self, fit: Any) -> dict[str, float]:
        """A design point's law fields from its fit (a HertzFit or a LogQuadraticFit)."""
        if self.name == "hertz":
            return {"log_f": math.log(fit.k) + fit.n * math.log(D_REF), "n": fit.n, "y_max": fit.y_max}
        return {"y_max": fit.y_max, "y_lo": fit.y_ref[0], "y_mid": fit.y_ref[1], "y_hi": fit.y_ref[2]}

    def forces(self, values: dict[str, np.ndarray], y: np.ndarray) -> np.ndarray:
        """F_y (n,) N at y_t (n,) m of laws with the fields ``values`` (each (n,); ratio and arm unused)."""
        y = np.asarray(y, float)
        if self.name == "hertz":
            d = values["y_max"] - y
            with np.errstate(over="ignore", invalid="ignore"):
                return np.where(d > 0, np.exp(values["log_f"] + values["n"] * np.log(np.maximum(d, 1e-300) / D_REF)),
                                0.0)
        out = np.empty(len(y))
        a = [np.ascontiguousarray(values[k], dtype=float) for k in ("y_max", "y_lo", "y_mid", "y_hi")]
        log_quadratic_forces(*a, self.log_loads, np.ascontiguousarray(y), D_REF, out)
        return out


HERTZ = PlanarLaw()  # the paper's law, every model's before the law was a choice
