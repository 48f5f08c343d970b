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


# ------------------------------------------------------------------ a real-like open-shell pair
# A real femoral component's contact surface is an open shell: the condyles' articular
# surface only, its medio-lateral edges rounded over until they face sideways, written from
# CAD with coarse facets, in the CAD's own frame and not always consistently wound. These
# build such a pair from the parametric implant's J-curve and dishes, in metres.
CAD_ORIGIN_MM = np.array([12.0, -30.0, 41.0])  # the femoral origin in the CAD frame


def open_shell_femur_mesh(implant, step_mm: float = 2.0, edge_radius_mm: float = 2.0,
                          edge_facets_deg: tuple[float, ...] = (55.0, 72.0, 84.0, 95.0), taper_mm: float = 2.0,
                          flip_fraction: float = 0.3, seed: int = 19) -> trimesh.Trimesh:
    """The parametric femur's condyles as one open shell per condyle, in m, femoral frame.

    Each condyle's frontal section is the frontal arc (radius ``implant.frontal_radius_mm``)
    continued at both edges by a fillet of ``edge_radius_mm`` whose facets end at the angles
    ``edge_facets_deg`` from the bottom (the last one past 90 deg: the edge overhangs a
    little, and that facet faces almost along z), swept along the J-curve with ``step_mm``
    facets. The condyle is ``condyle_width_mm`` wide at
    the anterior end and narrows by ``taper_mm`` towards the posterior end, as real condyles
    do, so that its rounded edges cross the slices at every z near them. A seeded
    ``flip_fraction`` of the faces is wound the other way. No bone side, no end caps.
    """
    mm = 1e-3
    rf = implant.frontal_radius_mm
    rp, rd = implant.posterior_radius_mm, implant.distal_radius_mm
    psi_t = math.radians(implant.transition_flexion_deg)
    psi_a, psi_p = math.radians(implant.anterior_limit_deg), math.radians(implant.posterior_limit_deg)
    psi_d = np.linspace(psi_a, psi_t, max(2, math.ceil((psi_t - psi_a) * rd / step_mm)) + 1)
    psi_q = np.linspace(psi_t, psi_p, max(2, math.ceil((psi_p - psi_t) * rp / step_mm)) + 1)
    n_main = max(2, math.ceil(implant.condyle_width_mm / step_mm))
    cd = -(rd - rp) * np.array([-math.sin(psi_t), -math.cos(psi_t)])  # distal arc's centre, mm

    def section(psi: float) -> np.ndarray:
        """(z about the condyle's centre, offset below the J-curve), medial to lateral, mm."""
        half = implant.condyle_width_mm / 2 - 0.5 * taper_mm * (psi - psi_a) / (psi_p - psi_a)
        b_m = math.asin(half / rf)
        beta = np.linspace(-b_m, b_m, n_main + 1)
        main = np.stack([rf * np.sin(beta), rf * (1 - np.cos(beta))], axis=1)
        turn = np.radians(edge_facets_deg)
        centre = main[-1] - edge_radius_mm * np.array([math.sin(b_m), -math.cos(b_m)])
        lat = centre + edge_radius_mm * np.stack([np.sin(turn), -np.cos(turn)], axis=1)
        return np.concatenate([lat[::-1] * np.array([-1.0, 1.0]), main, lat])

    parts = []
    for zc in (-implant.condyle_spacing_mm / 2, implant.condyle_spacing_mm / 2):
        rows = []
        for psis, centre, radius in ((psi_d[:-1], cd, rd), (psi_q, np.zeros(2), rp)):
            for psi in psis:
                sec = section(float(psi))
                u = np.array([-math.sin(psi), -math.cos(psi)])
                xy = centre[None, :] + (radius - sec[:, 1])[:, None] * u[None, :]
                rows.append(np.concatenate([xy, zc + sec[:, :1]], axis=1))
        grid = np.stack(rows)
        a, b, _ = grid.shape
        i, j = np.meshgrid(np.arange(a - 1), np.arange(b - 1), indexing="ij")
        v00 = (i * b + j).ravel()
        faces = np.concatenate([np.stack([v00, v00 + b, v00 + b + 1], -1), np.stack([v00, v00 + b + 1, v00 + 1], -1)])
        parts.append(trimesh.Trimesh(grid.reshape(-1, 3) * mm, faces, process=False))
    return flip_some(trimesh.util.concatenate(parts), flip_fraction, seed)


def flip_some(mesh: trimesh.Trimesh, fraction: float, seed: int) -> trimesh.Trimesh:
    """The mesh with a seeded ``fraction`` of its faces wound the other way."""
    faces = mesh.faces.copy()
    flip = np.random.default_rng(seed).random(len(faces)) < fraction
    faces[flip] = faces[flip][:, ::-1]
    return trimesh.Trimesh(mesh.vertices, faces, process=False)


def rim_insert_mesh(implant, step_mm: float = 1.0, rim_start_mm: float = 20.0, rim_height_mm: float = 3.0,
                    rim_angle_deg: float = 40.0, flip_fraction: float = 0.3, seed: int = 5) -> trimesh.Trimesh:
    """The parametric insert's dished top as an open surface, in m, with a raised anterior rim.

    From x = ``rim_start_mm`` the surface rises at ``rim_angle_deg`` (a crease, sharper than
    the default feature angle) by ``rim_height_mm`` and runs parallel to the dish beyond. A
    seeded ``flip_fraction`` of the faces is wound the other way.
    """
    from knee_contact.geometry import ParametricInsert

    ax, az = implant.insert_ap_mm / 2, implant.insert_ml_mm / 2
    run = rim_height_mm / math.tan(math.radians(rim_angle_deg))
    # Nodes on the rim's two creases, so that its faces are flat between them.
    xs = np.unique(np.concatenate([np.linspace(-ax, ax, math.ceil(2 * ax / step_mm) + 1),
                                   [rim_start_mm, rim_start_mm + run]]))
    zs = np.linspace(-az, az, math.ceil(2 * az / step_mm) + 1)
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    y, _, _ = ParametricInsert(implant)._height(xx * 1e-3, zz * 1e-3)
    rise = np.clip((xx - rim_start_mm) / run, 0.0, 1.0) * rim_height_mm * 1e-3
    top = np.stack([xx * 1e-3, y + rise, zz * 1e-3], axis=-1)
    a, b, _ = top.shape
    i, j = np.meshgrid(np.arange(a - 1), np.arange(b - 1), indexing="ij")
    v00 = (i * b + j).ravel()
    faces = np.concatenate([np.stack([v00, v00 + 1, v00 + b + 1], -1), np.stack([v00, v00 + b + 1, v00 + b], -1)])
    return flip_some(trimesh.Trimesh(top.reshape(-1, 3), faces, process=False), flip_fraction, seed)


def to_cad_frame(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh in a CAD frame, in mm: CAD (x, y, z) = project (z, x, y) + CAD_ORIGIN_MM."""
    v = mesh.vertices[:, [2, 0, 1]] * 1e3 + CAD_ORIGIN_MM
    return trimesh.Trimesh(v, mesh.faces, process=False)


def from_cad_frame(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The inverse of :func:`to_cad_frame`, for a mesh read in metres."""
    v = mesh.vertices - CAD_ORIGIN_MM * 1e-3
    return trimesh.Trimesh(v[:, [1, 2, 0]], mesh.faces, process=True)
