"""Contact backends -- the one protocol every contact model answers -- and building a backend and
the gait of a run from the configuration.

Every backend answers ``wrench(q, jacobian=False, detail=True)`` at a six-coordinate pose q
(:data:`knee_contact.pose.POSE6`) with one :class:`~knee_contact.wrench.Wrench`, ``wrenches(q)``
at many poses (n, 6) with a :class:`~knee_contact.wrench.WrenchBatch`, and ``static_y(q, load)``
(the y_t carrying an axial load at q's other coordinates, a start for equilibria). The
backends: the EF model (:class:`EFBackend`), a fitted surrogate, planar or six-DOF
(:class:`SurrogateBackend`), and the contact service's client (dynamics_node's
``ServiceBackend``). ``dof`` says which poses a backend answers: 6 any pose, 3 the plane only
(z_t, adduction and rotation 0), refusing any other with one line. The dynamics
(:mod:`knee_contact.dynamics`) take any of them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .config import Config
from .errors import KneeContactError
from .pose import refuse_pose
from .wrench import RegionWrench, Wrench, WrenchBatch

if TYPE_CHECKING:
    from .gait import Gait

# How a backend knows edge contact (the run info's edge_contact_basis).
EDGE_BASIS_EF = "ef: a region's boundary ring carries more than contact.edge_share of its force at the output pose"
EDGE_BASIS_SURROGATE = "surrogate: the answer is above what its design carried without edge contact near the pose"
EDGE_BASIS_NONE = ("not known: the surrogate model was built before edge contact was recorded, or the backend "
                   "reports none")


class ContactBackend(Protocol):
    """What the dynamics, the service and the model bundle need of a contact model."""

    name: str  # "ef", "kriging", "polyfourier", ...
    dof: int  # 6: any pose; 3: the plane only (z_t, adduction, rotation 0)
    model_hash: str  # a surrogate's file hash; "" for the EF
    model_binding: str  # the configuration hash a surrogate was built for; "" for the EF
    region_names: tuple[str, ...]  # the regions of its answers' ``regions`` (empty: none)
    edge_basis: str  # how its answers know edge contact (EDGE_BASIS_*)

    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        """The answer at pose q (6 floats, SI): the total always, the Jacobian with ``jacobian``
        (the total the same bits either way), regions and in_domain with ``detail``."""
        ...

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        """Totals, per-region wrenches, in_domain and edge contact at poses q (n, 6)."""
        ...

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        """The y_t (m) at which F_y equals ``load`` (N) at q's other coordinates."""
        ...


def _batch_of(answers: list[Wrench], names: tuple[str, ...]) -> WrenchBatch:
    n = len(answers)
    total = np.array([w.total for w in answers]).reshape(n, 6)
    regions = {nm: np.array([w.regions[nm].total for w in answers]).reshape(n, 6) for nm in names}
    edge = {nm: np.array([w.regions[nm].edge_contact for w in answers], bool) for nm in names}
    return WrenchBatch(total, regions, np.array([bool(w.in_domain) for w in answers], bool), edge)


class EFBackend:
    """The EF model (:class:`~knee_contact.ef.EFModel`) as a backend: any pose, analytic Jacobian."""

    name = "ef"
    dof = 6
    model_hash = ""
    model_binding = ""
    edge_basis = EDGE_BASIS_EF

    def __init__(self, model):
        self.model = model
        self.region_names = tuple(model.grid.names)

    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        return self.model.wrench(q, jacobian, detail)

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        return _batch_of([self.model.wrench(tuple(map(float, p)), False, True) for p in np.atleast_2d(q)],
                         self.region_names)

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        from .static import static_analysis

        return static_analysis(self.model.at(q[2], q[4], q[5]), q[0], q[3], [load])[0].y


class SurrogateBackend:
    """A fitted surrogate as a backend: planar (:class:`~knee_contact.surrogate.SurrogateContact`,
    ``dof`` 3: a Hertz law per condyle in the plane; F_z, M_x, M_y NaN) or six-DOF
    (:class:`~knee_contact.surrogate.six.Surrogate6`, per condyle); each answers the protocol's
    ``wrench``, ``wrenches`` and ``static_y`` itself. With ``pose_limits`` (contact.pose_limits.si())
    a pose outside them is refused, as the EF model refuses it."""

    def __init__(self, surrogate, pose_limits=None):
        self.s = surrogate
        self.name = surrogate.family
        self.dof = int(getattr(surrogate, "dof", 3))
        self.model_hash = surrogate.model_hash
        self.model_binding = surrogate.binding_hash
        self.edge_basis = EDGE_BASIS_SURROGATE if surrogate.domain.edge is not None else EDGE_BASIS_NONE
        self.region_names = tuple(surrogate.names) if self.dof == 6 else ()
        self._answer = surrogate.wrench
        self._limits = pose_limits
        inf = math.inf
        box = [tuple(lim[1]) for lim in pose_limits] if pose_limits is not None else [(-inf, inf)] * 6
        self._box = box
        # The plane's bounds on x_t, y_t and flexion, unrolled for the hot path; a pose limit that
        # leaves out 0 in z_t, adduction or rotation sends every planar pose to the full check.
        (self._x0, self._x1), (self._y0, self._y1), (self._z0, self._z1) = box[0], box[1], box[3]
        if not all(lo <= 0.0 <= hi for lo, hi in (box[2], box[4], box[5])):
            self._x0 = inf
        # The cycle's right-hand side fused with the surrogate's kernel (planar or six-DOF, as the
        # model), and the pose box it refuses poses outside of (GaitSimulation's Python path then
        # says why): for the plane x_t, y_t and flexion.
        self.compiled_rhs = surrogate.compiled_rhs
        if self.dof == 3:
            self.wrench = self._wrench_plane  # type: ignore[method-assign]
            self.box = np.array([[self._x0, self._x1], [self._y0, self._y1], [self._z0, self._z1]], float)
        else:
            # The six-DOF surrogate refuses out-of-limit poses itself (its kernel tests the box).
            self.wrench = (surrogate.refusing(pose_limits) if pose_limits is not None  # type: ignore[method-assign]
                           else surrogate.wrench)
            self.box = np.array(box, float)

    def _check(self, q) -> None:
        # Twelve float comparisons (well under a microsecond against the surrogate's ~10 us): NaN fails them too.
        for v, (lo, hi) in zip(q, self._box, strict=True):
            if not lo <= v <= hi:
                refuse_pose(q, self._limits)

    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        self._check(q)
        return self._answer(q, jacobian, detail)

    def _wrench_plane(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        # The dynamics' hot path: the plane's bounds as float comparisons, not a loop (NaN fails
        # them too); an off-plane pose is the model's to refuse, naming it.
        if not (self._x0 <= q[0] <= self._x1 and self._y0 <= q[1] <= self._y1 and self._z0 <= q[3] <= self._z1):
            self._check(q)
        return self._answer(q, jacobian, detail)

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        return self.s.wrenches(q)

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        return self.s.static_y(q, load)


class ScaledBackend:
    """A backend with its insert's elastic modulus times ``scale``, at the same Poisson ratio.

    Both EF laws give a pressure proportional to the aggregate modulus (p = K d / h and
    p = -K ln(1 - d / h), K proportional to E at a fixed Poisson ratio), so every load, each
    region's, their Jacobians and the peak pressure are ``scale`` times the backend's, exactly;
    areas, centres of pressure and penetrations do not change, and ``static_y`` carries
    ``load / scale`` on the backend. What a surrogate knows of its domain concerns the geometry,
    so its ``in_domain`` is judged at the unscaled load. A study's modulus input (section 6c).
    """

    def __init__(self, backend: ContactBackend, scale: float):
        if not (math.isfinite(scale) and scale > 0):
            raise KneeContactError(f"modulus scale {scale}: expected a positive factor")
        self.b, self.scale = backend, float(scale)
        for key in ("name", "dof", "model_hash", "model_binding", "region_names", "edge_basis"):
            setattr(self, key, getattr(backend, key))

    def wrench(self, q: tuple[float, ...], jacobian: bool = False, detail: bool = True) -> Wrench:
        w, s = self.b.wrench(q, jacobian, detail), self.scale
        regions = {nm: RegionWrench(r.force * s, r.moment * s, r.center_of_pressure, r.contact_area,
                                    r.peak_pressure * s, None if r.jacobian is None else r.jacobian * s,
                                    r.edge_share, r.edge_contact) for nm, r in w.regions.items()}
        return Wrench(w.total * s, None if w.jacobian is None else w.jacobian * s, regions, w.in_domain,
                      w.contact_area, w.peak_pressure * s, w.max_penetration, w.elements_in_contact)

    def wrenches(self, q: np.ndarray) -> WrenchBatch:
        b, s = self.b.wrenches(q), self.scale
        return WrenchBatch(b.total * s, {nm: r * s for nm, r in b.regions.items()}, b.in_domain, b.edge,
                           None if b.jacobian is None else b.jacobian * s,
                           None if b.region_jacobians is None else {nm: j * s for nm, j in b.region_jacobians.items()})

    def static_y(self, q: tuple[float, ...], load: float) -> float:
        return self.b.static_y(q, load / self.scale)


BACKENDS = ("ef", "kriging", "polyfourier")


def load_contact(cfg: Config, name: str, model_dir: str | Path | None = None):
    """The contact model a backend name selects -- the one place that choice is made (the CLI,
    :func:`make_backend`, the service and so contact_node, and the model bundle all come here):
    the EF model of ``cfg`` (:class:`~knee_contact.ef.EFModel`), or a surrogate family from
    ``model_dir``, planar (:class:`~knee_contact.surrogate.SurrogateContact`) or six-DOF
    (:class:`~knee_contact.surrogate.six.Surrogate6`) as the directory says, which must have
    been built for ``cfg``'s implant and contact law (else
    :class:`~knee_contact.errors.ModelMismatchError`)."""
    if name == "ef":
        from .ef import ef_model_from_config

        return ef_model_from_config(cfg)
    if name in ("kriging", "polyfourier"):
        if not model_dir:
            raise KneeContactError(f"backend '{name}' needs a surrogate model directory (build-surrogate --out DIR)")
        from .surrogate import load_surrogate

        return load_surrogate(model_dir, name, cfg)  # planar or six-DOF, as the model says
    raise KneeContactError(f"unknown backend '{name}': expected one of {', '.join(BACKENDS)}")


def make_backend(cfg: Config, name: str, model_dir: str | Path | None = None) -> ContactBackend:
    """The backend of :func:`load_contact`'s model, refusing poses outside ``cfg``'s pose limits."""
    model = load_contact(cfg, name, model_dir)
    if name == "ef":
        return EFBackend(model)
    return SurrogateBackend(model, cfg.contact.pose_limits.si())


def run_gait(cfg: Config, gait_file: str | Path | None = None, loads_file: str | Path | None = None) -> Gait:
    """The gait of a run: ``gait_file`` (with ``loads_file``), else ``dynamics.gait_file`` (with
    ``dynamics.gait_loads_file``), else the built-in cycle.

    Columns are mapped by ``dynamics.gait_columns``; a file is closed as ``dynamics.gait_close``
    says (``none`` or ``blend``), and the returned gait's ``note`` then says how large the
    closed jump was. With ``dynamics.control: displacement`` the file's ``ap`` and ``ie`` are the
    prescribed AP translation and IE rotation, and the built-in cycle is the ISO 14243-3-like one.
    A gait file given here pairs with ``loads_file`` only, not with the configuration's loads file.
    """
    # here, not at the top: the gait's splines (scipy.interpolate, ~0.3 s) are for runs, not for a
    # contact node or a service that loads a backend
    from .gait import default_displacement_gait, default_gait, load_gait

    d = cfg.dynamics
    if gait_file is None and loads_file is not None:
        raise KneeContactError(f"gait loads file '{loads_file}' needs a gait file beside it (--gait FILE)")
    if gait_file is None and d.gait_file:
        gait_file = cfg.resolve_path(d.gait_file)
        loads_file = cfg.resolve_path(d.gait_loads_file) if d.gait_loads_file else None
    if gait_file is not None:
        return load_gait(gait_file, d.cycle_s, close=d.gait_close, fraction=d.gait_close_fraction,
                         columns=d.gait_columns, loads=loads_file, control=d.control)
    if d.control == "displacement":
        return default_displacement_gait(d.cycle_s, d.ap_neutral_mm * 1e-3)
    return default_gait(d.cycle_s)


def insert_width(cfg: Config) -> float:
    """The tibial insert's medio-lateral width (m): ``dynamics.insert_width_mm``, else the
    parametric insert's ``insert_ml_mm``, else the z extent of the user's tibial mesh."""
    if cfg.dynamics.insert_width_mm is not None:
        return cfg.dynamics.insert_width_mm * 1e-3
    if cfg.geometry.femoral_mesh is None:
        return cfg.geometry.implant.insert_ml_mm * 1e-3
    from .geometry import load_mesh

    mesh = load_mesh(cfg.resolve_path(cfg.geometry.tibial_mesh), cfg.geometry.mesh_scale, "tibial",
                     cfg.geometry.tibial_frame)
    return float(mesh.bounds[1, 2] - mesh.bounds[0, 2])
