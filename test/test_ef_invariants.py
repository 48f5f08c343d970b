"""Invariants of the EF model and the static analysis on the built-in implant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import JACOBIAN_TOL_EF

from knee_contact.config import ContactConfig, RegionConfig
from knee_contact.ef import EFModel, LayerExhaustedError
from knee_contact.errors import ContactError, StaticAnalysisError
from knee_contact.geometry import ParametricFemur, ParametricInsert, SphereFemur
from knee_contact.static import contact_onset, static_analysis


def test_no_contact_gives_zero_load(default_model):
    out = default_model.loads(0.0, 0.03, 0.3, jacobian=True)
    assert (out.fx, out.fy, out.mz, out.contact_area, out.elements_in_contact) == (0, 0, 0, 0, 0)
    assert out.dfy_dy == 0.0
    assert set(out.regions) == {"medial", "lateral"}


@pytest.mark.parametrize("flexion_deg", [0.0, 12.0, 35.0, 60.0])
def test_force_is_monotonic_in_penetration(default_model, flexion_deg):
    zr = math.radians(flexion_deg)
    yc, _ = contact_onset(default_model, 0.001, zr)
    ys = yc - np.linspace(0.0, 4e-4, 41)
    fy = np.array([default_model.loads(0.001, y, zr).fy for y in ys])
    assert fy[0] < 1e-6  # onset converged to 1e-10 m
    assert np.all(np.diff(fy) > 0)
    area = np.array([default_model.loads(0.001, y, zr).contact_area for y in ys])
    assert np.all(np.diff(area) >= 0)


def test_nonlinear_law_is_stiffer_and_refuses_the_full_layer(default_config):
    implant = default_config.geometry.implant
    cc = dataclasses.replace(default_config.contact, law="nonlinear")
    nl = EFModel(ParametricFemur(implant), ParametricInsert(implant), cc)
    lin = EFModel(ParametricFemur(implant), ParametricInsert(implant), default_config.contact)
    yc, _ = contact_onset(lin, 0.0, 0.5)
    for dy in (1e-4, 1e-3):
        assert nl.loads(0.0, yc - dy, 0.5).fy > lin.loads(0.0, yc - dy, 0.5).fy
    with pytest.raises(LayerExhaustedError, match="layer thickness"):
        nl.loads(0.0, yc - 6.5e-3, 0.5)


@pytest.mark.parametrize("flexion_deg", [5.0, 30.0, 55.0])
def test_symmetric_implant_loads_medial_and_lateral_equally(default_model, flexion_deg):
    zr = math.radians(flexion_deg)
    (res,) = static_analysis(default_model, 0.002, zr, [2000.0])
    out = default_model.loads(0.002, res.y, zr)
    med, lat = out.regions["medial"], out.regions["lateral"]
    assert med.fy == pytest.approx(lat.fy, rel=1e-9)
    assert med.fx == pytest.approx(lat.fx, rel=1e-9, abs=1e-9)
    assert med.contact_area == pytest.approx(lat.contact_area, rel=1e-9)
    assert med.fy + lat.fy == pytest.approx(out.fy, rel=1e-12)


def test_sagittal_mirror_symmetry_on_the_posterior_arc(default_model):
    """On the posterior arc (a circle about the origin) over a dish symmetric in x,
    mirroring x_t mirrors F_x and M_z and keeps F_y."""
    zr = math.radians(40.0)
    yc, _ = contact_onset(default_model, 0.0, zr)
    y = yc - 1.2e-4
    a = default_model.loads(0.003, y, zr)
    b = default_model.loads(-0.003, y, zr)
    assert a.fy == pytest.approx(b.fy, rel=2e-3)
    assert a.fx == pytest.approx(-b.fx, rel=2e-3)
    assert a.fx < 0 < b.fx  # the dish pushes the femur back towards its bottom
    assert a.mz == pytest.approx(-b.mz, rel=2e-2, abs=1e-4)


def test_stiffness_varies_with_flexion(default_model):
    """Distal arc (R 42 mm) is more conforming than the posterior arc (R 20 mm)."""
    (distal,) = static_analysis(default_model, -0.0057, math.radians(0.0), [2000.0])
    (posterior,) = static_analysis(default_model, 0.0, math.radians(40.0), [2000.0])
    k_d = default_model.loads(distal.x, distal.y, distal.z_r, jacobian=True).dfy_dy
    k_p = default_model.loads(posterior.x, posterior.y, posterior.z_r, jacobian=True).dfy_dy
    assert -k_d > 1.15 * -k_p
    assert 1e7 < -k_p < 1e8


@pytest.mark.parametrize("pose", [(0.0, 8.0), (0.003, 20.0), (-0.002, 45.0)])
def test_jacobian_matches_finite_differences(default_model, pose):
    x, flex = pose
    zr = math.radians(flex)
    (res,) = static_analysis(default_model, x, zr, [1500.0])
    y = res.y
    out = default_model.loads(x, y, zr, jacobian=True)
    eps = 2e-7

    def fd(dx: float, dy: float) -> tuple[float, float]:
        p = default_model.loads(x + dx, y + dy, zr)
        m = default_model.loads(x - dx, y - dy, zr)
        return (p.fx - m.fx) / (2 * eps), (p.fy - m.fy) / (2 * eps)

    fx_x, fy_x = fd(eps, 0.0)
    fx_y, fy_y = fd(0.0, eps)
    # Per entry, relative to its row's largest (the plane's block of the 6 x 6 Jacobian).
    fx_scale, fy_scale = max(abs(fx_x), abs(fx_y)), max(abs(fy_x), abs(fy_y))
    for ana, num, scale in ((out.dfy_dy, fy_y, fy_scale), (out.dfy_dx, fy_x, fy_scale), (out.dfx_dx, fx_x, fx_scale),
                            (out.dfx_dy, fx_y, fx_scale)):
        assert abs(ana - num) < JACOBIAN_TOL_EF * scale, (ana, num)


@pytest.mark.parametrize("flexion_deg", [0.0, 17.0, 50.0])
def test_static_analysis_is_consistent_with_the_forward_model(default_model, flexion_deg):
    zr = math.radians(flexion_deg)
    loads = [10.0 + 500.0 * i for i in range(7)]
    res = static_analysis(default_model, 0.001, zr, loads)
    ys = [r.y for r in res]
    assert np.all(np.diff(ys) < 0)  # more load, deeper
    for r, load in zip(res, loads, strict=True):
        fwd = default_model.loads(r.x, r.y, zr)
        assert fwd.fy == pytest.approx(load, rel=1e-7)
        assert r.fy == pytest.approx(load, rel=1e-7)
        assert r.fx == pytest.approx(fwd.fx, rel=1e-12, abs=1e-12)
        assert r.evaluations > 0


def test_static_analysis_on_a_sphere_inverts_the_closed_form():
    cc = ContactConfig(regions={"all": RegionConfig(x_mm=(-4, 4), z_mm=(-4, 4), cells=(100, 100))})
    m = EFModel(SphereFemur(0.02), __import__("knee_contact.geometry").geometry.FlatInsert(), cc)
    (res,) = static_analysis(m, 0.0, 0.0, [500.0])
    delta = 0.02 - res.y
    k, h = cc.aggregate_modulus, cc.layer_thickness
    f = math.pi * k / h * (0.02 * delta**2 - delta**3 / 3)
    assert f == pytest.approx(500.0, rel=0.01)


def test_static_analysis_refuses_a_load_beyond_the_layer(default_model):
    with pytest.raises(StaticAnalysisError, match="layer thickness"):
        static_analysis(default_model, 0.0, 0.5, [5e7])
    with pytest.raises(StaticAnalysisError, match="load"):
        static_analysis(default_model, 0.0, 0.5, [-10.0])


@pytest.mark.parametrize("pose,match", [
    ((math.nan, 0.02, 0.0), "x_t = nan"),
    ((0.0, math.inf, 0.0), "y_t = inf"),
    ((0.2, 0.02, 0.0), "x_t = 0.2 m is outside"),
    ((0.0, 0.02, 3.0), "z_r = 3 rad is outside"),
])
def test_bad_poses_are_refused(default_model, pose, match):
    with pytest.raises(ContactError, match=match):
        default_model.loads(*pose)
