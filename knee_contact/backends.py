"""Building a contact backend and the gait of a run from the configuration."""

from __future__ import annotations

from pathlib import Path

from .config import Config
from .dynamics import EFBackend, ForceBackend, SurrogateBackend, SurrogateBackend6
from .errors import KneeContactError
from .gait import Gait, default_displacement_gait, default_gait, load_gait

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


def make_backend(cfg: Config, name: str, model_dir: str | Path | None = None) -> ForceBackend:
    """The dynamics backend of :func:`load_contact`'s model, refusing poses outside ``cfg``'s
    pose limits."""
    from .surrogate.six import Surrogate6

    model = load_contact(cfg, name, model_dir)
    if name == "ef":
        return EFBackend(model)
    if isinstance(model, Surrogate6):
        return SurrogateBackend6(model, cfg.contact.pose_limits.si6())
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
