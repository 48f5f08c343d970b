"""Placing a mesh pair that comes in a CAD frame (geometry.*_frame, knee-contact import-implant).

References:
* a known rigid motion: the default implant's exported pair (closed solids) and the elliptical
  femur (open shells, 2 mm facets) are turned into a CAD frame by a known rotation and offset;
  the frames that import-implant finds must undo it (rotation within 0.5 deg, flexion axis and
  origins within 0.5 mm), and configured frames must give the unturned pair's loads;
* the regions it writes cover the dishes to the insert's outline (the EF model builds on them,
  its elements on the insert only), contain the dish bottoms and where the default gait's
  contact goes, on their own side of the ridge;
* design ranges from a run: the run's motion inside them, with the stated margins.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.transform import Rotation
from synthetic_implant import elliptical_femur_mesh

from knee_contact.bag import read_run, write_trajectory
from knee_contact.config import MeshFrameConfig, load_config
from knee_contact.dynamics import Trajectory
from knee_contact.ef import EFModel
from knee_contact.errors import ConfigError
from knee_contact.geometry import export_meshes, load_implant
from knee_contact.placement import RANGE_MARGINS, place_implant, ranges_from_run, with_ranges
from knee_contact.static import static_analysis

MM = 1e-3
# The CAD frame of the tests: mesh = R @ project + T (m), R has no axis along a mesh axis.
TURN = Rotation.from_euler("xyz", [90.0, 20.0, -35.0], degrees=True).as_matrix()
SHIFT = np.array([0.012, -0.021, 0.034])
CELLS = (60, 40)  # coarse regions: the tests compare two EF models on the same grid


def _turned(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    m = mesh.copy()
    m.vertices = m.vertices @ TURN.T + SHIFT
    return m


def _rotation_error_deg(frame: MeshFrameConfig) -> float:
    """Angle between the frame's placement and the known one: R_frame @ TURN is the identity."""
    return math.degrees(Rotation.from_matrix(frame.rotation() @ TURN).magnitude())


@pytest.fixture(scope="module")
def exported_pair(default_config):
    return load_implant(default_config.geometry).meshes()


@pytest.fixture(scope="module")
def turned_files(tmp_path_factory, exported_pair):
    """The exported pair turned into the CAD frame, written as STL in mm."""
    out = tmp_path_factory.mktemp("cad")
    paths = []
    for mesh, name in zip(exported_pair, ("femur_cad.stl", "insert_cad.stl"), strict=True):
        m = _turned(mesh)
        m.apply_scale(1000.0)
        m.export(str(out / name))
        paths.append(out / name)
    return paths


def test_import_recovers_a_known_cad_frame(exported_pair):
    fem, ins = exported_pair
    pl = place_implant(_turned(fem), _turned(ins))
    assert pl.shared_frame
    for frame in (pl.femoral_frame, pl.tibial_frame):
        assert _rotation_error_deg(frame) < 0.5
    # Both origins are the project's origin, mapped by the turn: the femoral one on the flexion axis.
    assert np.linalg.norm(np.asarray(pl.femoral_frame.origin_mm) * MM - SHIFT) < 0.5 * MM
    assert np.linalg.norm(np.asarray(pl.tibial_frame.origin_mm) * MM - SHIFT) < 0.5 * MM
    for arc in pl.arcs:
        assert math.hypot(*arc.centre) < 0.5 * MM  # the axis passes through the femoral origin
        assert abs(arc.radius - 20 * MM) < 0.1 * MM  # the posterior arc, not the 42 mm distal one
    # The dish bottoms of the default insert are at (0, 0, -+21 mm).
    for name, zc in (("medial", -21 * MM), ("lateral", 21 * MM)):
        assert np.allclose(pl.dish_bottoms[name], (0.0, 0.0, zc), atol=0.3 * MM)
    s = pl.summary()
    assert json.loads(json.dumps(s)) == s


def test_imported_regions_cover_the_dishes_to_the_rim(exported_pair, default_config):
    fem, ins = exported_pair
    pl = place_implant(_turned(fem), _turned(ins), cells=CELLS)
    # Where the default gait's contact goes on this insert (the regions of the next test).
    used = {"medial": ((-15.0, 15.0), (-32.0, -10.0)), "lateral": ((-15.0, 15.0), (10.0, 32.0))}
    for name, reg in pl.regions.items():
        (x0, x1), (z0, z1) = reg["x_mm"], reg["z_mm"]
        _, _, zc = pl.dish_bottoms[name]
        assert x0 < 0 < x1 and z0 < zc / MM < z1
        assert (z1 < 0) if name == "medial" else (z0 > 0)  # own side of the central ridge
        (ux0, ux1), (uz0, uz1) = used[name]
        assert x0 <= ux0 and ux1 <= x1 and z0 <= uz0 and uz1 <= z1
    contact = load_config(overrides={"contact": {"regions": pl.regions}}).contact
    implant = load_implant(default_config.geometry)
    model = EFModel(implant.femur, implant.insert, contact)
    # The dishes run out to the insert's anterior and posterior edges (the outline is the 54 mm
    # rectangle x +-27 mm, inside which every cell has an element), and every element lies on the
    # articular surface.
    half_ap = default_config.geometry.implant.insert_ap_mm / 2
    for r, reg in enumerate(pl.regions.values()):
        assert reg["x_mm"][0] <= -half_ap + 0.5 and reg["x_mm"][1] >= half_ap - 0.5
        assert model.grid.present(r).all()
    y, _ = implant.insert.project(model.grid.centroids[:, 0], model.grid.centroids[:, 2])
    np.testing.assert_allclose(y, model.grid.centroids[:, 1], rtol=0, atol=1e-12)


def test_configured_frames_give_the_unturned_pairs_loads(turned_files, exported_pair, tmp_path, default_config):
    """geometry.*_frame placing the CAD files: the same loads as the pair in the project's frame."""
    axes = {"anterior": (TURN @ [1.0, 0, 0]).tolist(), "superior": (TURN @ [0, 1.0, 0]).tolist(),
            "origin_mm": (SHIFT / MM).tolist()}
    regions = {"medial": {"x_mm": [-15.0, 15.0], "z_mm": [-32.0, -10.0], "cells": list(CELLS)},
               "lateral": {"x_mm": [-15.0, 15.0], "z_mm": [10.0, 32.0], "cells": list(CELLS)}}
    cad = load_config(overrides={"geometry": {"femoral_mesh": str(turned_files[0]),
                                              "tibial_mesh": str(turned_files[1]),
                                              "femoral_frame": axes, "tibial_frame": axes},
                                 "contact": {"regions": regions}})
    plain_files = export_meshes(load_implant(default_config.geometry), tmp_path)
    plain = load_config(overrides={"geometry": {"femoral_mesh": str(plain_files[0]),
                                                "tibial_mesh": str(plain_files[1])},
                                   "contact": {"regions": regions}})
    models = []
    for cfg in (cad, plain):
        imp = load_implant(cfg.geometry)
        models.append(EFModel(imp.femur, imp.insert, cfg.contact))
    (res,) = static_analysis(models[1], 0.0, 0.2, [1500.0])
    for q in [(0.0, res.y, 0.0, 0.2, 0.0, 0.0), (-0.001, res.y - 2e-5, 0.0005, 0.2, 0.01, 0.05)]:
        x, y = models[0].wrench(q), models[1].wrench(q)
        assert y.force[1] > 500.0, q  # in contact
        # The STL files keep float32 vertices (about 1e-9 m here): the loads agree to 1e-4.
        assert np.allclose(x.force, y.force, rtol=0, atol=1e-4 * np.linalg.norm(y.force)), (q, x.force, y.force)
    assert cad.model_hash() != plain.model_hash()  # another placement is another implant


def test_open_shell_coarse_femur_in_a_cad_frame():
    """The elliptical femur (open shells, 2 mm facets) on the default insert's articular surface
    alone (an open, dished sheet with no base): the frames are found, and the femoral origin lies
    midway between the condyles (its posterior arc is the ellipse's best circle, off the axis)."""
    fem = elliptical_femur_mesh()
    fem.apply_scale(MM)
    top = _dish_sheet(load_implant(load_config().geometry).insert)
    pl = place_implant(_turned(fem), _turned(top))
    assert _rotation_error_deg(pl.femoral_frame) < 0.5 and _rotation_error_deg(pl.tibial_frame) < 0.5
    origin = TURN.T @ (np.asarray(pl.femoral_frame.origin_mm) * MM - SHIFT)  # in the project's frame
    assert abs(origin[2]) < 0.5 * MM
    assert any("no base plane" in n for n in pl.notes)


def _dish_sheet(insert, step: float = 1.0 * MM) -> trimesh.Trimesh:
    """The default insert's articular surface as an open height-field sheet (m)."""
    xs = np.arange(-26.5, 26.6, step / MM) * MM
    zs = np.arange(-39.5, 39.6, step / MM) * MM
    xx, zz = np.meshgrid(xs, zs, indexing="ij")
    y, _ = insert.project(xx.ravel(), zz.ravel())
    v = np.stack([xx.ravel(), y, zz.ravel()], axis=1)
    a, b = xx.shape
    i, j = np.meshgrid(np.arange(a - 1), np.arange(b - 1), indexing="ij")
    v00 = (i * b + j).ravel()
    faces = np.concatenate([np.stack([v00, v00 + b, v00 + b + 1], 1), np.stack([v00, v00 + b + 1, v00 + 1], 1)])
    return trimesh.Trimesh(v, faces, process=True)


def test_import_implant_command_writes_a_configuration_that_loads(cli, turned_files, tmp_path):
    out = tmp_path / "imp" / "implant.yaml"
    r = cli("import-implant", str(turned_files[0]), str(turned_files[1]), "--out", str(out), "--no-pilot", "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert d["units"] == "mm" and d["shared_frame"] and Path(d["figure"]).is_file()
    cfg = load_config(out)
    assert cfg.geometry.femoral_frame is not None and set(cfg.contact.regions) == {"medial", "lateral"}
    assert cfg.resolve_path(cfg.geometry.femoral_mesh).resolve() == turned_files[0].resolve()
    assert cfg.surrogate.law == "log_quadratic"  # a mesh pair's planar law (docs/design.md, section 5b)
    text = out.read_text()
    assert text.startswith("# knee_contact implant configuration")
    assert yaml.safe_load(text)["geometry"]["mesh_units"] == "mm"
    # The EF model builds on it (its regions inside the insert) and carries the femur at 30 deg.
    contact = dataclasses.replace(cfg.contact, regions={k: dataclasses.replace(v, cells=CELLS)
                                                         for k, v in cfg.contact.regions.items()})
    imp = load_implant(cfg.geometry, out.parent)
    assert EFModel(imp.femur, imp.insert, contact).loads(0.0, 0.0199, math.radians(30)).fy > 100.0


def test_import_implant_refuses_bad_input_in_one_line(cli, turned_files, tmp_path):
    for args, words in [((str(tmp_path / "none.stl"), str(turned_files[1]), "--out", str(tmp_path / "a.yaml")),
                         "does not exist"),
                        ((str(turned_files[0]), str(turned_files[1]), "--out", str(tmp_path / "a.txt")),
                         "expected a .yaml"),
                        ((str(turned_files[1]), str(turned_files[0]), "--out", str(tmp_path / "b.yaml"), "--no-pilot"),
                         "are the meshes swapped")]:
        r = cli("import-implant", *args)
        assert r.code != 0
        lines = r.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("knee-contact: error: ") and words in lines[0], r.err


def test_frames_are_validated():
    geo = {"femoral_mesh": "f.stl", "tibial_mesh": "t.stl"}
    with pytest.raises(ConfigError, match=r"femoral_frame.superior.*perpendicular"):
        load_config(overrides={"geometry": {**geo, "femoral_frame": {"anterior": [1, 0, 0], "superior": [1, 1, 0]}}})
    with pytest.raises(ConfigError, match=r"tibial_frame.anterior.*non-zero"):
        load_config(overrides={"geometry": {**geo, "tibial_frame": {"anterior": [0, 0, 0]}}})
    with pytest.raises(ConfigError, match=r"femoral_frame.*built-in implant"):
        load_config(overrides={"geometry": {"femoral_frame": {"anterior": [0, 1, 0], "superior": [0, 0, 1]}}})
    r = MeshFrameConfig(anterior=(0, 2, 0), superior=(0, 0, 3)).rotation()
    assert np.allclose(r, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])  # lateral = anterior x superior


def _run(x_mm, fl_deg, z_mm=None, ad_deg=None, ro_deg=None) -> Trajectory:
    n = len(x_mm)
    zero = np.zeros(n)
    six = {} if z_mm is None else {"z_t": np.asarray(z_mm) * MM, "adduction": np.radians(ad_deg),
                                   "rotation": np.radians(ro_deg)}
    return Trajectory(t=np.linspace(0, 1, n), x=np.asarray(x_mm) * MM, y=zero, z_r=np.radians(fl_deg), vx=zero,
                      vy=zero, vz=zero, fx=zero, fy=zero, mz=zero, applied_fx=zero, applied_fy=zero, **six)


def test_design_ranges_cover_the_run_with_their_margins():
    run = _run([-3.7, 0.0, 0.9], [0.0, 30.0, 57.4], [-0.55, 0.0, 0.05], [-0.14, 0.0, 0.29], [-4.8, 0.0, 1.0])
    r = ranges_from_run(run)
    # Margins max(2 mm, 25 % of 4.6 mm) on x_t, max(1 mm, 25 %) on z_t, rounded outwards to 0.1.
    assert r["surrogate"]["x_range_mm"] == [-5.7, 2.9]
    assert r["surrogate6"]["rotation_range_deg"] == [-6.8, 3.0]
    assert r["surrogate6"]["z_range_mm"] == [-1.6, 1.1]
    moved = {"x_range_mm": run.x / MM, "flexion_range_deg": np.degrees(run.z_r), "z_range_mm": run.z_t / MM,
             "adduction_range_deg": np.degrees(run.adduction), "rotation_range_deg": np.degrees(run.rotation)}
    for sec in r.values():
        for key, (lo, hi) in sec.items():
            least, _ = RANGE_MARGINS[key]
            assert lo <= moved[key].min() - least + 1e-9 and hi >= moved[key].max() + least - 1e-9
    cfg = with_ranges(load_config(), r)
    assert cfg.surrogate6.z_range_mm == (-1.6, 1.1)
    assert "surrogate6" not in ranges_from_run(_run([-1.0, 1.0], [0.0, 20.0]))


def test_range_from_a_run_bag(cli, tmp_path):
    """build-surrogate --range-from reads a run's bag: a planar run cannot give six-DOF ranges."""
    run = _run([-3.7, 0.0, 0.9], [0.0, 30.0, 57.4])
    write_trajectory(tmp_path / "run", run, {"backend": "ef"})
    assert ranges_from_run(read_run(tmp_path / "run")) == ranges_from_run(run)
    r = cli("build-surrogate", "--dof", "6", "--range-from", str(tmp_path / "run"), "--out", str(tmp_path / "m"))
    assert r.code != 0 and "needs a six-DOF run" in r.err, r.err
    assert len(r.err.strip().splitlines()) == 1


