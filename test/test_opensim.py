"""`knee-contact export-sto`: the files load in OpenSim (its own readers) with the bag's values and units."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from knee_contact.bag import read_run
from knee_contact.gait import load_gait


def _opensim():
    """The opensim module; skip only where OpenSim publishes no wheel (it cannot install)."""
    saved = dict(os.environ)
    try:
        import opensim
    except ImportError as e:
        # opensim 4.6 on PyPI: CPython 3.11-3.13, manylinux x86_64 only (pip download --no-deps opensim).
        wheel = platform.system() == "Linux" and platform.machine() == "x86_64" and (3, 11) <= sys.version_info[:2] <= (
            3, 13)
        if wheel:
            pytest.fail(f"opensim does not import ({e}), but OpenSim 4.6 has a wheel for this Python: "
                        f"pip install '.[opensim]' (make test does)")
        pytest.skip(f"no OpenSim 4.6 wheel for Python {platform.python_version()} on {platform.system()} "
                    f"{platform.machine()}: the OpenSim round trip cannot run here")
    finally:
        # opensim's __init__ sets LD_LIBRARY_PATH = PATH on Linux: the ROS nodes that later tests
        # start would then miss the venv's ROS libraries. Its own libraries are loaded by now.
        os.environ.clear()
        os.environ.update(saved)
    opensim.Logger.removeFileSink()  # no opensim.log in the working directory
    return opensim


def _external_loads(osim, xml: Path):
    """(model, its ExternalLoads of ``xml``): two bodies (tibia_r, femur_r) welded to ground,
    initialised as OpenSim reads loads for a simulation. Keep the model while using the loads."""
    model = osim.Model()
    for name in ("tibia_r", "femur_r"):
        body = osim.Body(name, 1.0, osim.Vec3(0), osim.Inertia(1))
        model.addBody(body)
        model.addJoint(osim.WeldJoint(f"weld_{name}", model.getGround(), body))
    loads = osim.ExternalLoads(str(xml), True)
    model.addModelComponent(loads)
    model.initSystem()
    return model, loads


@pytest.fixture(scope="module")
def exported(tmp_path_factory, default_ef_runs):
    """The default EF gait run (conftest's, by the installed CLI) and its OpenSim export (module-scoped: once)."""
    d = tmp_path_factory.mktemp("osim")
    (d / "ef").symlink_to(default_ef_runs / "ef", target_is_directory=True)
    exe = str(Path(sys.executable).parent / "knee-contact")
    r = subprocess.run([exe, "export-sto", str(d / "ef"), "--out", str(d / "osim"), "--json"], check=True,
                       capture_output=True, text=True)
    return d, r


def test_coordinates_in_opensim_degrees_and_metres(exported):
    osim = _opensim()
    d, _ = exported
    run = read_run(d / "ef")
    table = osim.TimeSeriesTable(str(d / "osim" / "coordinates.sto"))
    assert table.getTableMetaDataAsString("inDegrees") == "yes"
    assert list(table.getColumnLabels())[:3] == ["knee_flexion", "knee_tx", "knee_ty"]
    t = np.array(table.getIndependentColumn())
    np.testing.assert_array_equal(t, run.t)
    flex = table.getDependentColumn("knee_flexion").to_numpy()
    assert np.max(np.abs(flex - np.degrees(run.z_r))) <= 1e-9
    assert flex.max() > 30  # degrees, not radians: the default gait flexes to about 58 deg
    np.testing.assert_array_equal(table.getDependentColumn("knee_tx").to_numpy(), run.x)
    np.testing.assert_array_equal(table.getDependentColumn("knee_ty").to_numpy(), run.y)

    # OpenSim's meaning of the coordinates: a PlanarJoint (rotation about z, translation in x-y of
    # the parent) tibia -> femur with the file's coordinate names. OpenSim converts the file to
    # radians by coordinate type, and the femur's points land where the planar pose puts them.
    model = osim.Model()
    tibia = osim.Body("tibia_r", 1.0, osim.Vec3(0), osim.Inertia(1))
    femur = osim.Body("femur_r", 1.0, osim.Vec3(0), osim.Inertia(1))
    model.addBody(tibia)
    model.addBody(femur)
    model.addJoint(osim.WeldJoint("ground_tibia", model.getGround(), tibia))
    knee = osim.PlanarJoint("knee", tibia, femur)
    for i, name in enumerate(("knee_flexion", "knee_tx", "knee_ty")):
        knee.upd_coordinates(i).setName(name)
    model.addJoint(knee)
    state = model.initSystem()
    sto = osim.Storage(str(d / "osim" / "coordinates.sto"))
    model.getSimbodyEngine().convertDegreesToRadians(sto)
    labels = sto.getColumnLabels()
    labels = [labels.get(j) for j in range(labels.getSize())]
    assert labels[0] == "time"
    p_fem = np.array([0.012, -0.02, 0.015])
    for k in (0, len(run.t) // 3, len(run.t) - 1):
        row = sto.getStateVector(k).getData()
        vals = {lab: row.get(j) for j, lab in enumerate(labels[1:])}
        assert vals["knee_flexion"] == pytest.approx(run.z_r[k], abs=1e-12)
        for name in ("knee_flexion", "knee_tx", "knee_ty"):
            model.getCoordinateSet().get(name).setValue(state, vals[name])
        model.realizePosition(state)
        got = femur.findStationLocationInAnotherFrame(state, osim.Vec3(*p_fem), tibia)
        c, s = math.cos(run.z_r[k]), math.sin(run.z_r[k])
        want = np.array([c * p_fem[0] - s * p_fem[1] + run.x[k], s * p_fem[0] + c * p_fem[1] + run.y[k], p_fem[2]])
        np.testing.assert_allclose([got.get(i) for i in range(3)], want, atol=1e-12)


def test_external_loads_in_opensim(exported):
    osim = _opensim()
    d, r = exported
    run = read_run(d / "ef")
    assert json.loads(r.stdout)["rows"] == len(run.t)
    table = osim.TimeSeriesTable(str(d / "osim" / "contact_loads.mot"))
    assert table.getTableMetaDataAsString("inDegrees") == "no"
    np.testing.assert_array_equal(table.getDependentColumn("insert_on_femur_force_vy").to_numpy(), run.fy)
    np.testing.assert_array_equal(table.getDependentColumn("femur_on_insert_force_vx").to_numpy(), -run.fx)

    _model, loads = _external_loads(osim, d / "osim" / "contact_loads.xml")
    assert loads.getSize() == 2
    on_femur, on_insert = loads.get("insert_on_femur"), loads.get("femur_on_insert")
    assert on_femur.get_applied_to_body() == "femur_r" and on_insert.get_applied_to_body() == "tibia_r"
    assert on_femur.get_force_expressed_in_body() == "tibia_r" == on_femur.get_point_expressed_in_body()
    i = int(np.argmax(run.fy))  # peak axial load
    for k in (0, i, len(run.t) - 1):
        t = float(run.t[k])
        v = lambda vec: np.array([vec.get(j) for j in range(3)])  # noqa: E731
        np.testing.assert_allclose(v(on_femur.getForceAtTime(t)), [run.fx[k], run.fy[k], 0], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(v(on_femur.getPointAtTime(t)), [run.x[k], run.y[k], 0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(v(on_femur.getTorqueAtTime(t)), [0, 0, run.mz[k]], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(v(on_insert.getForceAtTime(t)), [-run.fx[k], -run.fy[k], 0], rtol=1e-12,
                                   atol=1e-9)
    assert run.fy[i] > 1000  # a real gait load, in newtons


def test_coordinates_read_back_as_a_gait(exported):
    """export-sto's coordinates.sto read as a gait gives the run's flexion (to 1e-9 rad), with
    --gait-loads contact_loads.mot giving the axial force (the insert's load on the femur, +y).
    The run ends where its dynamics took it, not where it started: the trial is closed by blending."""
    d, _ = exported
    run = read_run(d / "ef")
    g = load_gait(d / "osim" / "coordinates.sto", close="blend", loads=d / "osim" / "contact_loads.mot",
                  columns={"flexion": "knee_flexion", "axial": "insert_on_femur_force_vy", "ap": 0})
    assert g.period == run.t[-1] and "axial" in g.note
    assert np.max(np.abs(g.z_r(run.t) - run.z_r)) <= 1e-9
    kept = run.t < 0.9 * run.t[-1]  # before the blend window, the rows as they are
    assert np.max(np.abs(g.axial(run.t[kept]) - run.fy[kept])) <= 1e-9 * run.fy.max()


def test_gait_files_written_by_opensim_are_read(tmp_path):
    """Files from OpenSim's own writer (STOFileAdapter: no nRows, its own header keys): an
    inverse-kinematics .mot in degrees and a JointReaction .sto, read as one gait with the values
    OpenSim's own reader gives, in SI units."""
    osim = _opensim()
    t = np.linspace(0.0, 0.5, 26)
    s = t / 0.5
    flex, axial, ap = 5 + 40 * np.sin(np.pi * s) ** 2, 300 + 2000 * np.sin(np.pi * s) ** 2, -100 * np.sin(2 * np.pi * s)
    jr = "knee_r_on_tibia_r_in_tibia_r_"

    def write(path, columns, data, in_degrees):
        table = osim.TimeSeriesTable()
        labels = osim.StdVectorString()
        for c in columns:
            labels.append(c)
        table.setColumnLabels(labels)
        for tk, row in zip(t.tolist(), data.tolist(), strict=True):
            table.appendRow(tk, osim.RowVector(row))
        table.addTableMetaDataString("inDegrees", in_degrees)
        osim.STOFileAdapter.write(table, str(path))
        return path

    ik = write(tmp_path / "ik.mot", ["pelvis_tilt", "knee_angle_r"], np.column_stack([0 * t, flex]), "yes")
    sto = write(tmp_path / "jr.sto", [jr + "fx", jr + "fy"], np.column_stack([ap, -axial]), "no")
    assert "endheader" in ik.read_text() and "nRows" not in ik.read_text()
    g = load_gait(ik, loads=sto, columns={"flexion": "knee_angle_r", "axial": f"-{jr}fy", "ap": f"{jr}fx"})
    knee = osim.TimeSeriesTable(str(ik)).getDependentColumn("knee_angle_r").to_numpy()
    fy = osim.TimeSeriesTable(str(sto)).getDependentColumn(jr + "fy").to_numpy()
    np.testing.assert_allclose(g.z_r(t[:-1]), np.radians(knee[:-1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.axial(t[:-1]), -fy[:-1], rtol=1e-12)


def test_export_refuses_to_overwrite_and_bad_body(cli, exported):
    d, _ = exported
    r = cli("export-sto", str(d / "ef"), "--out", str(d / "osim"))
    assert r.code == 2 and r.err.startswith("knee-contact: error:") and "already exist" in r.err
    assert len(r.err.strip().splitlines()) == 1
    r = cli("export-sto", str(d / "ef"), "--out", str(d / "osim2"), "--femur-body", "my femur")
    assert r.code == 2 and "--femur-body" in r.err
    r = cli("export-sto", str(d / "nobag"), "--out", str(d / "osim3"))
    assert r.code == 2 and "nobag" in r.err


def test_six_dof_run_exports_six_coordinates_and_the_full_wrench(tmp_path, default_ef_runs):
    """A six-DOF bag (conftest's default EF run by the installed CLI): the six coordinates (degrees
    for the angles) and every wrench component, read back by OpenSim's own table reader and its
    ExternalForce."""
    osim = _opensim()
    exe = str(Path(sys.executable).parent / "knee-contact")
    subprocess.run([exe, "export-sto", str(default_ef_runs / "ef6"), "--out", str(tmp_path / "osim")], check=True,
                   capture_output=True)
    run = read_run(default_ef_runs / "ef6")
    coords = osim.TimeSeriesTable(str(tmp_path / "osim" / "coordinates.sto"))
    assert coords.getTableMetaDataAsString("inDegrees") == "yes"
    deg = np.array([math.degrees(v) for v in run.rotation])
    np.testing.assert_array_equal(coords.getDependentColumn("knee_rotation").to_numpy(), deg)
    np.testing.assert_array_equal(coords.getDependentColumn("knee_tz").to_numpy(), run.z_t)
    assert np.ptp(deg) > 1.0  # the IE torque turns the knee by degrees
    _model, loads = _external_loads(osim, tmp_path / "osim" / "contact_loads.xml")
    on_femur = loads.get("insert_on_femur")
    k = int(np.argmax(run.fy))
    t = float(run.t[k])
    v = lambda vec: np.array([vec.get(j) for j in range(3)])  # noqa: E731
    np.testing.assert_allclose(v(on_femur.getForceAtTime(t)), [run.fx[k], run.fy[k], run.fz[k]], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(v(on_femur.getPointAtTime(t)), [run.x[k], run.y[k], run.z_t[k]], rtol=1e-12,
                               atol=1e-15)
    np.testing.assert_allclose(v(on_femur.getTorqueAtTime(t)), [run.mx[k], run.my[k], run.mz[k]], rtol=1e-12,
                               atol=1e-12)
