"""A synthetic user implant no one tuned to: an elliptical femur written as STL.

The femoral condyles sweep a frontal circle (radius ``rf``) along an elliptical sagittal
profile centred on the flexion axis, semi-axes ``a`` (AP) and ``b`` (SI). With a = 32 mm
and b = 20 mm the lowest point of the femur lies b = 20 mm below the axis at 0 deg flexion
and sqrt(a^2 sin^2 + b^2 cos^2) = 29.5 mm below it at 60 deg: contact onset moves by
almost 10 mm over the design's flexion range, where the default J-curve's moves by
under 1 mm. The facets are 2 mm, as in a coarse user export (the default implant's are
0.5 mm): the radial profile is then piecewise, with kinks where the contact's argmax jumps
from one facet to the next. The insert is the default one, as STL. Both files are in mm.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh


def elliptical_femur_mesh(a_mm: float = 32.0, b_mm: float = 20.0, rf_mm: float = 22.0,
                          width_mm: float = 26.0, spacing_mm: float = 42.0,
                          t_range_deg: tuple[float, float] = (-40.0, 150.0),
                          step_mm: float = 2.0) -> trimesh.Trimesh:
    """Both condyles' articular surfaces (open shells), in mm, faces oriented outward."""
    t0, t1 = map(math.radians, t_range_deg)
    perimeter = (t1 - t0) * max(a_mm, b_mm)
    t = np.linspace(t0, t1, math.ceil(perimeter / step_mm) + 1)
    beta_max = math.asin(0.5 * width_mm / rf_mm)
    beta = np.linspace(-beta_max, beta_max, math.ceil(width_mm / step_mm) + 1)
    # Sagittal curve c(t) = (-a sin t, -b cos t): t = 0 distal, t = 90 deg posterior.
    cx, cy = -a_mm * np.sin(t), -b_mm * np.cos(t)
    nx, ny = -b_mm * np.sin(t), -a_mm * np.cos(t)  # outward normal (unnormalised)
    nn = np.hypot(nx, ny)
    nx, ny = nx / nn, ny / nn
    parts = []
    for zc in (-0.5 * spacing_mm, 0.5 * spacing_mm):
        inset = rf_mm * (1.0 - np.cos(beta))  # frontal circle: the slice's inward offset
        x = cx[:, None] - inset[None, :] * nx[:, None]
        y = cy[:, None] - inset[None, :] * ny[:, None]
        z = np.broadcast_to(zc + rf_mm * np.sin(beta)[None, :], x.shape)
        verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        na, nb = x.shape
        i, j = np.meshgrid(np.arange(na - 1), np.arange(nb - 1), indexing="ij")
        v00 = (i * nb + j).ravel()
        v01, v10, v11 = v00 + 1, v00 + nb, v00 + nb + 1
        faces = np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)])
        parts.append(trimesh.Trimesh(verts, faces, process=False))
    mesh = trimesh.util.concatenate(parts)
    c = mesh.triangles_center
    radial = np.concatenate([c[:, :2], np.zeros((len(c), 1))], axis=1)
    faces = mesh.faces.copy()
    flip = np.einsum("ij,ij->i", mesh.face_normals, radial) < 0
    faces[flip] = faces[flip][:, ::-1]
    return trimesh.Trimesh(mesh.vertices, faces, process=False)


def write_elliptical_implant(out: Path) -> tuple[Path, Path]:
    """femoral.stl (elliptical femur) and tibial.stl (the default insert) in ``out``, mm."""
    from knee_contact.config import load_config
    from knee_contact.geometry import ParametricInsert

    out.mkdir(parents=True, exist_ok=True)
    fem, tib = out / "femoral.stl", out / "tibial.stl"
    elliptical_femur_mesh().export(str(fem), file_type="stl")
    insert = ParametricInsert(load_config().geometry.implant).to_mesh()
    insert.apply_scale(1000.0)
    insert.export(str(tib), file_type="stl")
    return fem, tib
