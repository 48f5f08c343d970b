"""The six-DOF EF model against independent references.

* the planar model's own loads (test/data/planar_reference.json, computed before the
  6-DOF model existed) at the planar restriction;
* closed forms for a rigid sphere on a flat layer at any orientation, and the moment
  r x F of an offset sphere;
* the mirror symmetry of the built-in implant (z -> -z swaps the condyles);
* the work: generalized forces against minus the gradient of the stored elastic energy;
* central finite differences of the loads against the analytic 6 x 6 Jacobian;
* the parametric implant against its exported STL pair;
* an independent ray-cast EF integral of user STL meshes, written here with trimesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import JACOBIAN_TOL_EF
from synthetic_implant import write_elliptical_implant
from test_ef_closed_form import R, sphere_linear, sphere_nonlinear

from knee_contact.config import ContactConfig, RegionConfig, load_config
from knee_contact.ef import EFModel, build_grid
from knee_contact.errors import ConfigError, ContactError, GeometryError
from knee_contact.geometry import (
    FlatInsert,
    MeshFemur,
    ParametricFemur,
    ParametricInsert,
    SphereFemur,
    export_meshes,
    load_implant,
)
from knee_contact.pose import POSE6, joint_axes, rotation_matrix
from knee_contact.static import static_analysis

REFERENCE = Path(__file__).parent / "data" / "planar_reference.json"
DEG = math.pi / 180
# Wrench rows (fx fy fz mx my mz) and pose columns (x y z flexion adduction rotation) under the
# mirror z -> -z: a force is a vector (fz flips), a moment a pseudo-vector (mx, my flip); the
# pose maps to (x, y, -z, flexion, -adduction, -rotation) (S R_x(b) S = R_x(-b), S R_y(g) S =
# R_y(-g), S R_z(a) S = R_z(a), S = diag(1, 1, -1)).
MIRROR_WRENCH = np.array([1.0, 1.0, -1.0, -1.0, -1.0, 1.0])
MIRROR_POSE = np.array([1.0, 1.0, -1.0, 1.0, -1.0, -1.0])
# A lever (m) to compare per-radian with per-metre entries and moments with forces: the
# posterior radius, the contact's distance from the flexion axis.
LEVER = 0.02
# Cells of the mesh models: 0.52 mm square over the default regions (52 x 26 mm).
MESH_CELLS = (100, 50)
# Cells of the independent ray-cast integral: its centroid rule errs by up to 1.0 % of the
# force at 0.52 mm cells, 0.03 % at 0.26 mm (against 0.13 mm cells, measured).
RAY_CAST_CELLS = (200, 100)


def _vec6(w) -> np.ndarray:
    return np.concatenate([w.force, w.moment])


def _jac_scale(jacs) -> np.ndarray:
    """(6, 6) scale of Jacobian entries: per row, the largest entry of any of ``jacs`` in
    consistent units (rotation columns per LEVER metres of travel), turned back per column.

    Taken over the regions' own Jacobians, so that a total whose medial and lateral parts
    cancel is measured against the parts, not the small difference."""
    col = np.array([1.0, 1.0, 1.0, LEVER, LEVER, LEVER])
    row = np.max([np.abs(j / col[None, :]).max(axis=1) for j in jacs], axis=0)
    return row[:, None] * col[None, :]


def _pose(model: EFModel, x: float, zr: float, z: float, ad_deg: float, ro_deg: float, load: float):
    """The 6-DOF pose whose y_t carries ``load`` (N) with the other five held."""
    (res,) = static_analysis(model.at(z, ad_deg * DEG, ro_deg * DEG), x, zr, [load])
    return (x, res.y, z, zr, ad_deg * DEG, ro_deg * DEG)


def _with_cells(contact: ContactConfig, cells: tuple[int, int]) -> ContactConfig:
    regions = {k: dataclasses.replace(v, cells=cells) for k, v in contact.regions.items()}
    return dataclasses.replace(contact, regions=regions)


def _flat_model(femur, half_mm: float, law: str = "linear", cells=(60, 60)) -> EFModel:
    cc = ContactConfig(law=law, regions={"all": RegionConfig(
        x_mm=(-half_mm, half_mm), z_mm=(-half_mm, half_mm), cells=cells)})
    return EFModel(femur, FlatInsert(), cc)


# Poses of the default implant, (x_t m, flexion rad, z_t m, adduction deg, rotation deg, load N):
# adduction chosen so that both condyles carry load (the split moves from 90/10 to 10/90
# within 0.2 deg: a condyle lifts off beyond that).
DEFAULT_POSES = [(0.001, 0.3, 0.5e-3, -0.134, 8.0, 2000.0),
                 (-0.001, 0.3, 1e-3, 0.118, -10.0, 2500.0),
                 (0.002, 0.6, 0.0, 0.265, -8.0, 2000.0)]


@pytest.fixture(scope="module")
def default_poses(default_model):
    poses = [_pose(default_model, *p) for p in DEFAULT_POSES]
    for q in poses:
        w = default_model.wrench(q)
        shares = [r.force[1] / w.force[1] for r in w.regions.values()]
        assert min(shares) > 0.2, (q, shares)  # both condyles in contact: the test needs that
    return poses


# ----------------------------------------------------------------- 1. planar restriction
def test_planar_restriction_reproduces_the_planar_model(default_model):
    data = json.loads(REFERENCE.read_text())
    assert len(data["poses"]) == 42
    rel = 1e-9
    worst = 0.0
    for pose in data["poses"]:
        x, y, zr, ref = pose["x"], pose["y"], pose["z_r"], pose["loads"]
        fy, kyy = abs(ref["fy"]), abs(ref["dfy_dy"])
        assert fy > 100.0 and kyy > 0.0
        # Scale-aware: quantities that vanish to round-off (F_x at a symmetric pose) are
        # measured against the pose's load, moments against load x 5 cm.
        scale = {"fx": fy, "fy": fy, "mz": 0.05 * fy, "dfx_dx": kyy, "dfx_dy": kyy, "dfy_dx": kyy, "dfy_dy": kyy}
        out = default_model.loads(x, y, zr, jacobian=True)
        w = default_model.wrench((x, y, 0.0, zr, 0.0, 0.0), jacobian=True)
        from_wrench = {"fx": w.force[0], "fy": w.force[1], "mz": w.moment[2],
                       "dfx_dx": w.jacobian[0, 0], "dfx_dy": w.jacobian[0, 1],
                       "dfy_dx": w.jacobian[1, 0], "dfy_dy": w.jacobian[1, 1],
                       "contact_area": w.contact_area, "peak_pressure": w.peak_pressure,
                       "max_penetration": w.max_penetration, "elements_in_contact": w.elements_in_contact}
        for key, want in ref.items():
            if key == "regions":
                continue
            for src, got in (("loads", getattr(out, key)), ("wrench", from_wrench[key])):
                err = abs(got - want) / max(abs(want), scale.get(key, 0.0))
                worst = max(worst, err)
                assert err <= rel, (src, key, x, y, zr, got, want)
        assert set(out.regions) == set(w.regions) == set(ref["regions"])
        for name, rref in ref["regions"].items():
            lr, wr = out.regions[name], w.regions[name]
            for key, want in rref.items():
                wval = {"fx": wr.force[0], "fy": wr.force[1], "contact_area": wr.contact_area,
                        "peak_pressure": wr.peak_pressure}[key]
                for src, got in (("loads", getattr(lr, key)), ("wrench", wval)):
                    err = abs(got - want) / max(abs(want), scale.get(key, 0.0))
                    worst = max(worst, err)
                    assert err <= rel, (src, name, key, x, y, zr, got, want)
    assert worst < rel  # measured 1e-13


# ----------------------------------------------------------------- 2. closed forms
def test_offset_sphere_profile_is_the_sphere():
    c = np.array([4e-3, -3e-3, 2.5e-3])
    fem = SphereFemur(R, tuple(c))
    assert fem.z_extent() == pytest.approx((c[2] - R, c[2] + R))
    phi = np.linspace(-math.pi, math.pi, 73)
    z = np.linspace(c[2] - 0.9 * R, c[2] + 0.9 * R, 11)
    rho, rho_z = fem.radial_profile(phi, z)
    assert np.all(rho > 0)  # the axis passes inside every slice here
    pts = np.stack([rho * np.cos(phi)[None, :], rho * np.sin(phi)[None, :],
                    np.broadcast_to(z[:, None], rho.shape)], axis=-1)
    assert np.abs(np.linalg.norm(pts - c, axis=-1) - R).max() < 1e-15
    dz = 1e-7
    (rp, _), (rm, _) = fem.radial_profile(phi, z + dz), fem.radial_profile(phi, z - dz)
    assert np.abs(rho_z - (rp - rm) / (2 * dz)).max() < 1e-6
    # The default centre keeps the original profile.
    r0, rz0 = SphereFemur(R).radial_profile(phi, z)
    zz = np.broadcast_to(z[:, None], r0.shape)
    inside = np.abs(zz) < R
    assert np.array_equal(r0, np.where(inside, np.sqrt(np.where(inside, R**2 - zz**2, 1.0)), 0.0))
    assert np.all(rz0[inside] == -zz[inside] / r0[inside])


# Orientations (flexion, adduction, rotation) in rad, off every axis and within pose_limits.
ORIENTATIONS = [(0.6, 7 * DEG, -20 * DEG), (1.2, -9 * DEG, 25 * DEG), (-0.3, 4 * DEG, 12 * DEG)]


@pytest.mark.parametrize(("law", "delta"), [("linear", 1e-4), ("nonlinear", 5e-4)])
def test_sphere_on_a_flat_layer_at_any_orientation(law, delta):
    half = 1.3 * math.sqrt(2 * R * delta) * 1e3  # the patch radius a = sqrt(2 R delta), plus 30 %
    m = _flat_model(SphereFemur(R), half, law)
    k, h = m.contact.aggregate_modulus, m.contact.layer_thickness
    exact = sphere_linear(k, h, delta) if law == "linear" else sphere_nonlinear(k, h, delta)
    if law == "nonlinear":
        assert exact > 1.02 * sphere_linear(k, h, delta)  # the test would notice the wrong law
    for (fl, ad, ro), (x, z) in zip(ORIENTATIONS, ((3e-4, -4e-4), (-2e-4, 2.5e-4), (1e-4, 6e-4)), strict=True):
        w = m.wrench((x, R - delta, z, fl, ad, ro))
        # Measured 0.031-0.056 %: the grid's quadrature, and the tangent-plane distance
        # d^2 tan^2(a) / (2 R) where the radial direction leans on the layer normal.
        assert w.force[1] == pytest.approx(exact, rel=1e-3), (law, fl, ad, ro)
        assert abs(w.force[0]) < 1e-3 * exact and abs(w.force[2]) < 1e-3 * exact
        # Centred on the femoral origin: the load passes through it.
        assert np.abs(w.moment).max() < 1e-3 * exact * R


def test_offset_sphere_moment_is_r_cross_f():
    c = np.array([4e-3, -3e-3, 2.5e-3])
    delta = 1e-4
    m = _flat_model(SphereFemur(R, tuple(c)), 2.6)
    exact = sphere_linear(m.contact.aggregate_modulus, m.contact.layer_thickness, delta)
    f_exact = np.array([0.0, exact, 0.0])
    for fl, ad, ro in [*ORIENTATIONS, (0.0, 0.0, 0.0)]:
        centre = np.array([2e-4, R - delta, -1e-4])  # the sphere's centre in the insert frame
        t = centre - rotation_matrix(fl, ad, ro) @ c
        w = m.wrench((*t, fl, ad, ro))
        r = centre - t
        assert np.linalg.norm(r) == pytest.approx(np.linalg.norm(c))
        assert w.force[1] == pytest.approx(exact, rel=1e-3)
        # Measured 2.3e-4 of |r| |F| (the force's own error: against r x F of the model's F, 6e-6).
        assert np.abs(w.moment - np.cross(r, f_exact)).max() < 1e-3 * np.linalg.norm(r) * exact, (fl, ad, ro)


# ----------------------------------------------------------------- 3. mirror symmetry
def test_mirror_swaps_condyles(default_model, default_poses):
    t, s = MIRROR_WRENCH, MIRROR_POSE
    for q in default_poses:
        qm = tuple(np.asarray(q) * s)
        w, wm = default_model.wrench(q, jacobian=True), default_model.wrench(qm, jacobian=True)
        f = np.linalg.norm(w.force)
        scale = np.r_[np.full(3, f), np.full(3, f * LEVER)]
        assert np.all(np.abs(_vec6(wm) - t * _vec6(w)) <= 1e-9 * scale), q
        jscale = _jac_scale([r.jacobian for r in w.regions.values()])
        assert np.all(np.abs(wm.jacobian - t[:, None] * w.jacobian * s[None, :]) <= 1e-9 * jscale), q
        for a, b in (("medial", "lateral"), ("lateral", "medial")):
            ra, rb = w.regions[a], wm.regions[b]
            assert np.all(np.abs(_vec6(rb) - t * _vec6(ra)) <= 1e-9 * scale), (q, a)
            assert np.all(np.abs(rb.jacobian - t[:, None] * ra.jacobian * s[None, :]) <= 1e-9 * jscale), (q, a)
            assert rb.contact_area == pytest.approx(ra.contact_area, rel=1e-9)
            assert rb.peak_pressure == pytest.approx(ra.peak_pressure, rel=1e-9)
            assert rb.center_of_pressure == pytest.approx(ra.center_of_pressure * [1, 1, -1], rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------- 4. the work
def _energy_gradient(model: EFModel, q, steps=(1e-7, 1e-6)) -> np.ndarray:
    """Minus the central-difference gradient of the elastic energy on the six coordinates."""
    g = np.zeros(6)
    for j in range(6):
        s = steps[0] if j < 3 else steps[1]
        qp, qn = list(q), list(q)
        qp[j] += s
        qn[j] -= s
        g[j] = -(model.elastic_energy(qp) - model.elastic_energy(qn)) / (2 * s)
    return g


def _work_error(model: EFModel, q, lever: float) -> float:
    """Largest difference of the generalized forces to -dE/dq, per |F| (per |F| lever for moments)."""
    w = model.wrench(q)
    gen = np.concatenate([w.force, joint_axes(*q[3:]) @ w.moment])
    f = np.linalg.norm(w.force)
    scale = np.r_[np.full(3, f), np.full(3, f * lever)]
    return float(np.max(np.abs(gen - _energy_gradient(model, q)) / scale))


def test_generalized_forces_are_minus_the_energy_gradient(default_model, default_poses):
    # The loads act along the insert normals n; the energy's gradient follows the tangent-
    # plane distance d = delta / (-m . n), whose direction (-m / (-m . n): the femoral normal
    # over its cosine to n) and factor change with the pose. Both are second order in the
    # angle between the two surfaces' normals over the patch (up to ~0.1 rad at the edge of
    # a 5 mm patch, theta^2 / 2 = 0.5 % there, less on the pressure-weighted mean).
    # Measured 0.18-0.20 % at these poses (0.23 % at a one-condyle pose). A wrong lever arm,
    # axis or sign is an error of order 100 %; the bar is 0.3 %.
    errs = [_work_error(default_model, q, LEVER) for q in default_poses]
    assert max(errs) < 3e-3, errs


def test_generalized_forces_of_an_offset_sphere_are_minus_the_energy_gradient():
    # On a flat layer under a sphere the two normals' angle enters only through the
    # radial-versus-normal reading of the penetration, which cancels to higher order across
    # the symmetric patch: measured 0.003-0.017 %; the bar is 0.05 %, six times tighter.
    c = np.array([4e-3, -3e-3, 2.5e-3])
    m = _flat_model(SphereFemur(R, tuple(c)), 2.6)
    for fl, ad, ro in ORIENTATIONS[:2]:
        t = np.array([2e-4, R - 1e-4, -1e-4]) - rotation_matrix(fl, ad, ro) @ c
        assert _work_error(m, (*t, fl, ad, ro), R) < 5e-4, (fl, ad, ro)


# ----------------------------------------------------------------- 5. the Jacobian
def _fd_jacobians(model: EFModel, q, steps=(1e-7, 1e-6)) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    total = np.zeros((6, 6))
    regions = {n: np.zeros((6, 6)) for n in model.grid.names}
    for j in range(6):
        s = steps[0] if j < 3 else steps[1]
        qp, qn = list(q), list(q)
        qp[j] += s
        qn[j] -= s
        a, b = model.wrench(qp), model.wrench(qn)
        total[:, j] = (_vec6(a) - _vec6(b)) / (2 * s)
        for n in regions:
            regions[n][:, j] = (_vec6(a.regions[n]) - _vec6(b.regions[n])) / (2 * s)
    return total, regions


def test_jacobian_matches_central_differences(default_model, default_poses):
    # The analytic Jacobian differentiates delta through the pressure law over the
    # tangent-plane factor and neglects that factor's own change with the pose: relative
    # size ~ delta theta / R_f (0.1 mm x 0.1 rad / 22 mm = 0.05 %) up to a few times that
    # where the patch is wide. Measured at most 0.11 % per region and 0.16 % in total (of
    # each row's scale over the regions) at these poses; the bar is JACOBIAN_TOL_EF. A dropped term
    # (the -e_k x F of the moving reference point, a rotation axis) is of order 10-100 %.
    for q in default_poses:
        w = default_model.wrench(q, jacobian=True)
        fd_total, fd_regions = _fd_jacobians(default_model, q)
        scale = _jac_scale([r.jacobian for r in w.regions.values()])
        for name, fd in fd_regions.items():
            own = _jac_scale([w.regions[name].jacobian])
            err = float(np.max(np.abs(w.regions[name].jacobian - fd) / own))
            assert err < JACOBIAN_TOL_EF, (q, name, err)
        err = float(np.max(np.abs(w.jacobian - fd_total) / scale))
        assert err < JACOBIAN_TOL_EF, (q, "total", err)
        assert np.allclose(w.jacobian, sum(r.jacobian for r in w.regions.values()), rtol=1e-12, atol=1e-9 * scale.max())


# ----------------------------------------------------------------- meshes
@pytest.fixture(scope="module")
def mesh_contact(default_config) -> ContactConfig:
    return _with_cells(default_config.contact, MESH_CELLS)


def _stl_implant(default_config, femoral: Path, tibial: Path):
    geo = dataclasses.replace(default_config.geometry, femoral_mesh=str(femoral), tibial_mesh=str(tibial))
    return load_implant(geo)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, default_config, mesh_contact):
    """The default implant's exported STL pair, read back, and its EF model."""
    files = export_meshes(load_implant(default_config.geometry), tmp_path_factory.mktemp("exported"))
    implant = _stl_implant(default_config, *files)
    return implant, EFModel(implant.femur, implant.insert, mesh_contact)


@pytest.fixture(scope="module")
def elliptical(tmp_path_factory, default_config, mesh_contact):
    """The elliptical STL femur of synthetic_implant.py on the default insert, and its EF model."""
    implant = _stl_implant(default_config, *write_elliptical_implant(tmp_path_factory.mktemp("elliptical")))
    return implant, EFModel(implant.femur, implant.insert, mesh_contact)


# (x_t m, flexion rad, z_t m, adduction deg, rotation deg, load N), both condyles in contact.
STL_POSES = DEFAULT_POSES[:2]
ELLIPTICAL_POSES = [(0.0, 0.1, 0.0, 0.5, 5.0, 1500.0), (0.0, 0.2, 0.0, 0.3, 2.0, 1000.0)]


# ------------------------------------------------- 6. parametric implant against its STL pair
def test_exported_pair_gives_the_parametric_loads_in_six_dof(default_config, mesh_contact, exported):
    imp = default_config.geometry.implant
    parametric = EFModel(ParametricFemur(imp), ParametricInsert(imp), mesh_contact)
    _, mesh_model = exported
    for p in STL_POSES:
        qp, qm = _pose(parametric, *p), _pose(mesh_model, *p)
        # As in test_geometry: 0.5 mm facets lie up to 1.6 um inside the smooth surface.
        assert abs(qm[1] - qp[1]) < 1.6e-6, (p, qm[1] - qp[1])
        wp, wm = parametric.wrench(qp), mesh_model.wrench(qm)
        f = np.linalg.norm(wp.force)
        for name in wp.regions:
            rp, rm = wp.regions[name], wm.regions[name]
            assert rp.force[1] > 0.2 * f, (p, name)
            # Measured 0.16-0.25 % of the load (moments: of load x LEVER); test_geometry's
            # planar F_x bar is 0.5 %.
            assert np.abs(rm.force - rp.force).max() < 0.005 * f, (p, name, rm.force, rp.force)
            assert np.abs(rm.moment - rp.moment).max() < 0.005 * f * LEVER, (p, name, rm.moment, rp.moment)


# ------------------------------------------------- 7. an independent ray-cast EF integral
def _ray_cast_loads(femur_mesh: trimesh.Trimesh, insert, contact: ContactConfig, q,
                    lift: float = 5e-3) -> dict[str, np.ndarray]:
    """Per-region force (3,) of the EF layer by ray casting the posed femoral mesh.

    For each insert element (centroid P, normal n, area A), a ray from P + lift n along -n
    meets the posed femur; the articular hit is the farthest one on a facet facing the
    insert (outward normal . n < 0), the penetration d its distance past P, the pressure
    the linear law K d / h, the element's load p A n (centroid rule). Nothing here uses
    the model's radial-profile table, tangent planes or quadrature.
    """
    grid = build_grid(insert, contact)
    posed = femur_mesh.copy()
    tf = np.eye(4)
    tf[:3, :3] = rotation_matrix(*q[3:])
    tf[:3, 3] = q[:3]
    posed.apply_transform(tf)
    p0, n, area = grid.centroids, grid.normals, grid.areas
    origins = p0 + lift * n
    loc, iray, itri = posed.ray.intersects_location(origins, -n, multiple_hits=True)
    facing = np.einsum("ij,ij->i", posed.face_normals[itri], n[iray]) < 0
    along = np.einsum("ij,ij->i", loc - origins[iray], -n[iray])
    depth = np.full(len(p0), -np.inf)
    np.maximum.at(depth, iray[facing], along[facing] - lift)
    pressure = np.where(depth > 0, contact.aggregate_modulus * depth / contact.layer_thickness, 0.0)
    assert depth.max() < lift  # the rays start clear of the femur's articular surface
    return {name: (pressure * area)[grid.region == i] @ n[grid.region == i] for i, name in enumerate(grid.names)}


@pytest.mark.parametrize("which", ["exported", "elliptical"])
def test_stl_loads_match_an_independent_ray_cast(which, request, mesh_contact):
    implant, model = request.getfixturevalue(which)
    assert mesh_contact.law == "linear"
    for p in STL_POSES if which == "exported" else ELLIPTICAL_POSES:
        q = _pose(model, *p)
        w = model.wrench(q)
        ref = _ray_cast_loads(implant.femur.mesh, implant.insert, _with_cells(mesh_contact, RAY_CAST_CELLS), q)
        total = sum(ref.values())
        f = np.linalg.norm(total)
        shares = {name: r[1] / total[1] for name, r in ref.items()}
        assert min(shares.values()) > 0.15, (p, shares)  # both condyles touch
        # Measured 0.16-0.74 % in total, at most 0.49 % per condyle: the model's 0.52 mm cells
        # (with 0.26 mm model cells the difference drops to 0.04 %).
        assert np.linalg.norm(w.force - total) < 0.015 * f, (p, w.force, total)
        for name, r in ref.items():
            assert np.linalg.norm(w.regions[name].force - r) < 0.03 * f, (p, name, w.regions[name].force, r)


# ----------------------------------------------------------------- 8. bad input
def test_bad_six_dof_poses_are_refused_naming_the_coordinate(default_model):
    base = (0.0, 0.021, 1e-3, 0.3, 2 * DEG, 5 * DEG)
    for k, name in enumerate(POSE6):
        q = list(base)
        q[k] = math.nan
        with pytest.raises(ContactError, match=rf"pose {name} = nan is not a finite number"):
            default_model.wrench(q)
    for k, value in ((2, 0.011), (2, -0.011), (4, 11 * DEG), (4, -11 * DEG), (5, 31 * DEG), (5, -31 * DEG)):
        q = list(base)
        q[k] = value
        with pytest.raises(ContactError, match=rf"pose {POSE6[k]} = {value:.6g} .* outside contact.pose_limits"):
            default_model.wrench(q, jacobian=True)
        with pytest.raises(ContactError, match=rf"pose {POSE6[k]} = "):
            default_model.elastic_energy(q)
    # The planar interface with the three held: refused when it is made.
    with pytest.raises(ContactError, match="pose adduction = nan"):
        default_model.at(0.0, math.nan, 0.0)
    with pytest.raises(ContactError, match=r"pose rotation = 0\.6 rad is outside"):
        default_model.at(0.0, 0.0, 0.6)


@pytest.mark.parametrize(("key", "value"), [("adduction_deg", [-46.0, 10.0]), ("rotation_deg", [-30.0, 50.0])])
def test_config_limits_beyond_45_degrees_are_refused(tmp_path, key, value):
    with pytest.raises(ConfigError, match=rf"contact\.pose_limits\.{key}' = .*within \[-45, 45\] deg"):
        load_config(overrides={"contact": {"pose_limits": {key: value}}})
    f = tmp_path / "c.yaml"
    f.write_text(f"contact:\n  pose_limits:\n    {key}: [{value[0]}, {value[1]}]\n")
    with pytest.raises(ConfigError, match=rf"contact\.pose_limits\.{key}"):
        load_config(f)
    ok = load_config(overrides={"contact": {"pose_limits": {key: [-45.0, 45.0]}}})
    assert getattr(ok.contact.pose_limits, key) == (-45.0, 45.0)


def test_femur_not_star_shaped_about_its_axis_is_refused(default_config, exported, elliptical):
    phi = np.linspace(-math.pi, math.pi, 721)
    z = np.linspace(-0.034, 0.034, 69)
    # The two user meshes of the tests above pass (their models were built), and their
    # profiles are what the meshes are: the exported condyle apex at the posterior radius.
    implant, _ = exported
    rho, _ = implant.femur.radial_profile(np.array([-math.pi / 2 - 60 * DEG]), np.array([0.021]))
    assert rho[0, 0] == pytest.approx(default_config.geometry.implant.posterior_radius_mm * 1e-3, abs=2e-6)
    elliptical[0].femur.radial_profile(phi, z)
    # Moved off its flexion axis (10 mm anterior: the axis lies inside the solid) or below
    # the condyles, rays from the axis cross the solid up to four times.
    for shift in ((0.01, 0.0, 0.0), (0.0, 0.03, 0.0)):
        mesh = implant.femur.mesh.copy()
        mesh.apply_translation(shift)
        with pytest.raises(GeometryError, match=r"not star-shaped about its flexion axis.*more than twice"):
            MeshFemur(mesh).radial_profile(phi, z)
        with pytest.raises(GeometryError, match="not star-shaped"):
            EFModel(MeshFemur(mesh), implant.insert, _with_cells(default_config.contact, (20, 20)))


def test_coarse_mesh_profile_has_no_gaps():
    # The elliptical femur's 2 mm facets put its vertices up to 5 deg apart around the
    # axis: every direction between them is surface (rays once went only near vertex angles,
    # and 3 deg gaps read as no surface, whole columns of elements out of contact).
    from synthetic_implant import elliptical_femur_mesh

    mesh = elliptical_femur_mesh()
    mesh.apply_scale(1e-3)
    a, b = 0.032, 0.020
    t = np.radians(np.linspace(-40.0, 150.0, 2001))[20:-20]  # the J-curve's span, 1.9 deg in from its ends
    phi_curve = np.unwrap(np.arctan2(-b * np.cos(t), -a * np.sin(t)))  # from -37 deg down past -180 deg
    phi = np.linspace(-math.pi, math.pi, 7201)
    inside = np.mod(phi - phi_curve.min(), 2 * math.pi) < np.ptp(phi_curve)
    assert 0.5 < inside.mean() < 0.55  # the J-curve covers about 190 deg around the axis
    rho, _ = MeshFemur(mesh).radial_profile(phi, np.array([-0.021, 0.021]))
    assert np.all(rho[:, inside] > 0.9 * b), np.degrees(phi[inside][np.any(rho[:, inside] <= 0.9 * b, axis=0)])[:5]
