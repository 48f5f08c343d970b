"""Loading a surrogate model directory: one loader for either DOF, which model.json records.

The format (model.json with its content hash, ``<family>.npz`` and samples.npz of plain
arrays) is written by :func:`~knee_contact.surrogate.model.save_model` for both DOF; a six-DOF
model says ``"dof": 6`` in its metadata (a planar one, built before that key, says nothing).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..config import Config, Kriging6Config, KrigingConfig, PolyFourierConfig, check_model_binding
from ..errors import KneeContactError
from .fields import Kriging, PolyFourier, SurrogateError
from .law import PlanarLaw
from .model import (
    FAMILIES,
    JOINT,
    VERSION,
    Domain,
    SurrogateContact,
    checked_file,
    read_arrays,
    read_edge_limits,
    read_metadata,
)
from .six import CONDYLE_FIELDS, CONDYLE_INPUTS, CONDYLE_STEP_AXES, Condyle, PoseBoxDomain, Surrogate6


def model_dof(model_dir: str | Path) -> int:
    """3 or 6: which surrogate a model directory holds (read from its checked model.json)."""
    return 6 if read_metadata(Path(model_dir)).get("dof") == 6 else 3


def load_surrogate(model_dir: str | Path, family: str = "kriging",
                   cfg: Config | None = None) -> SurrogateContact | Surrogate6:
    """Load and validate one family's surrogate from a model directory: planar
    (:class:`~knee_contact.surrogate.model.SurrogateContact`) or six-DOF
    (:class:`~knee_contact.surrogate.six.Surrogate6`), as its model.json says.

    Every check is here: model.json's format, version and content hash, the SHA-256 of every
    file it lists, the arrays' types, shapes and finiteness, and -- given ``cfg``, the
    configuration in use -- that the model was built for its implant and contact law
    (:func:`~knee_contact.config.check_model_binding`: geometry with the mesh files' bytes, and
    contact; the design is the model's own, :func:`~knee_contact.surrogate.model.design_record`).
    With ``cfg`` the surrogate also refuses poses outside its pose limits.
    """
    model_dir = Path(model_dir)
    if family not in FAMILIES:
        raise SurrogateError(f"surrogate family '{family}': expected one of {', '.join(FAMILIES)}")
    meta = read_metadata(model_dir)
    dof = 6 if meta.get("dof") == 6 else 3
    if family not in meta["files"]:
        raise SurrogateError(f"surrogate family '{family}': the model in '{model_dir}' has none (built before the "
                             f"{'six-DOF ' if dof == 6 else ''}{family} family); rebuild it with build-surrogate"
                             f"{' --dof 6' if dof == 6 else ''}, which reuses its journalled analyses")
    if cfg is not None:
        check_model_binding(meta["binding"], cfg, f"surrogate model '{model_dir}'")
    for name in meta["files"]:
        if name != family:
            checked_file(model_dir, meta, name)
    arrays = read_arrays(model_dir, meta, family)
    try:
        if dof == 6:
            domain6, condyles = _six_dof(model_dir, meta, arrays, family)
        else:
            domain, fields = _planar(model_dir, meta, arrays, family)
            law = PlanarLaw.from_meta(meta)
        binding_hash = str(meta["binding"]["hash"])
    except SurrogateError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, KneeContactError) as e:
        raise SurrogateError(f"model in '{model_dir}' is malformed: {type(e).__name__}: {e}") from None
    hashes = {"model_hash": meta["files"][family]["sha256"], "content_hash": meta["content_hash"],
              "binding_hash": binding_hash}
    if dof == 6:
        return Surrogate6(domain6, condyles, **hashes,
                          pose_limits=cfg.contact.pose_limits.si() if cfg is not None else None)
    return SurrogateContact(family, domain, fields, **hashes,
                            pose_limits=cfg.contact.pose_limits.si() if cfg is not None else None, law=law)


def _planar(model_dir: Path, meta: dict, arrays: dict[str, np.ndarray],
            family: str) -> tuple[Domain, dict[str, dict[str, Kriging | PolyFourier]]]:
    """The planar model's domain and, per region, the family's fields (a version-2 model: one
    region, ``joint``, with its arrays unprefixed)."""
    dom = meta["domain"]
    joint = meta.get("version", VERSION) < 3  # version 2: one law for the whole joint
    regions = [JOINT] if joint else [str(r) for r in meta["regions"]]
    prefix = {nm: "" if joint else f"{nm}." for nm in regions}
    fy_max = {JOINT: float(dom["fy_max"])} if joint else {nm: float(dom["fy_max"][nm]) for nm in regions}
    edge = None
    if "edge_contact" in meta:
        edge = {nm: read_edge_limits(model_dir, meta, 2, f"{prefix[nm]}edge.") for nm in regions}
    domain = Domain(x=tuple(map(float, dom["x"])), z_r=tuple(map(float, dom["z_r"])),  # type: ignore[arg-type]
                    fy_max=fy_max, edge=edge)
    if not (domain.x[0] < domain.x[1] and domain.z_r[0] < domain.z_r[1]):
        raise ValueError("empty domain")
    for nm, v in fy_max.items():
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"domain fy_max of region '{nm}' {v!r}: expected a finite force > 0 N")
    sur = meta["config"]["surrogate"]
    if family == "kriging":
        k = sur["kriging"]
        kopts = KrigingConfig(trend_degree=int(k["trend_degree"]), theta0=float(k["theta0"]),
                              theta_bounds=tuple(k["theta_bounds"]), nugget=float(k["nugget"]),
                              starts=int(k["starts"]),
                              shared_length_scales=tuple(tuple(g) for g in k["shared_length_scales"]))
    else:
        p = sur["polyfourier"]
        popts = PolyFourierConfig(poly_degree=int(p["poly_degree"]), harmonics=int(p["harmonics"]),
                                  period=float(p["period"]), ridge=float(p["ridge"]),
                                  fit_frequency=bool(p["fit_frequency"]),
                                  # absent in models built before the blended form
                                  transition=str(p.get("transition", "none")),  # type: ignore[arg-type]
                                  piece_degree=int(p.get("piece_degree", 5)),
                                  piece_points_per_term=float(p.get("piece_points_per_term", 2.0)))
    fields: dict[str, dict[str, Kriging | PolyFourier]] = {}
    for nm in regions:
        fields[nm] = {}
        for name in PlanarLaw.from_meta(meta).fields:
            pre = f"{prefix[nm]}{name}."
            if family == "kriging":
                arrays[pre + "exps"] = arrays[pre + "exps"].astype(np.int64)
                fields[nm][name] = Kriging.from_arrays(arrays, pre, kopts)
            else:
                fields[nm][name] = PolyFourier.from_arrays(arrays, pre, popts)
    return domain, fields


def _six_dof(model_dir: Path, meta: dict, arrays: dict[str, np.ndarray],
             family: str) -> tuple[PoseBoxDomain, dict[str, Condyle]]:
    """The six-DOF model's pose box and, per condyle, z_c and its fields of ``family``."""
    k = meta["config"]["surrogate6"]["kriging"]
    opts = Kriging6Config(trend_degree=int(k["trend_degree"]), theta0=float(k["theta0"]),
                          theta_bounds=tuple(k["theta_bounds"]), nugget=float(k["nugget"]),
                          starts=int(k["starts"])).options()
    popts = None
    if family == "polyfourier":
        p = meta["config"]["surrogate6"]["polyfourier"]
        popts = PolyFourierConfig(poly_degree=int(p["poly_degree"]), harmonics=int(p["harmonics"]),
                                  period=float(p["period"]), ridge=float(p["ridge"]),
                                  fit_frequency=bool(p["fit_frequency"]),
                                  transition=str(p["transition"]),  # type: ignore[arg-type]
                                  piece_degree=int(p["piece_degree"]),
                                  piece_points_per_term=float(p.get("piece_points_per_term", 2.0)))
    dom = meta["domain"]
    edge = None
    if "edge_contact" in meta:
        edge = {nm: read_edge_limits(model_dir, meta, len(CONDYLE_INPUTS), f"{nm}.edge.") for nm in meta["regions"]}
    domain = PoseBoxDomain(tuple(map(float, dom["lo"])), tuple(map(float, dom["hi"])),
                           {str(n): float(v) for n, v in dom["fy_max"].items()}, edge)
    condyles = {}
    for nm in meta["regions"]:
        c = meta["condyles"][nm]
        models: list = []
        for name in CONDYLE_FIELDS:
            pre = f"{nm}.{name}."
            if popts is not None:
                models.append(PolyFourier.from_arrays(arrays, pre, popts, len(CONDYLE_INPUTS), CONDYLE_STEP_AXES))
                continue
            arrays[pre + "exps"] = arrays[pre + "exps"].astype(np.int64)
            models.append(Kriging.from_arrays(arrays, pre, opts))
        condyles[nm] = Condyle(float(c["z_c"]), tuple(models), np.array(c["centre"], float),
                               np.array(c["half"], float))
    return domain, condyles


__all__ = ["load_surrogate", "model_dof"]
