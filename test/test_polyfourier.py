"""Poly-Fourier fields: the blended (two-piece) form, its fast evaluation paths, and
whole builds on a multi-radius and a single-radius J-curve."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import qmc

from knee_contact.config import PolyFourierConfig, load_config
from knee_contact.surrogate import FIELDS, PolyFourier, SurrogateContact, load_surrogate
from knee_contact.surrogate.build import build_surrogate, validate_holdout
from knee_contact.surrogate.fields import SurrogateError
from knee_contact.surrogate.model import Domain


def _lhs(n: int, seed: int = 3) -> np.ndarray:
    return qmc.LatinHypercube(d=2, rng=np.random.default_rng(seed)).random(n) * 2 - 1


def _kinked(x: np.ndarray, c: float = 0.2, s0: float = -0.3) -> np.ndarray:
    """Smooth trend plus a curvature jump along v - c u = s0 (C1, as at a change of radius)."""
    s = x[:, 1] - c * x[:, 0] - s0
    return 0.3 * x[:, 0] ** 2 - 0.2 * x[:, 1] + 2.0 * np.maximum(s, 0.0) ** 2


# ----------------------------------------------------------------------- the field
def test_blended_form_finds_a_curvature_jump_and_a_smooth_field_stays_global():
    x = _lhs(120)
    pf = PolyFourier(PolyFourierConfig()).fit(x, _kinked(x))
    assert pf.form == "blended"
    c, s0 = pf.blend[:2]
    assert c == pytest.approx(0.2, abs=0.05) and s0 == pytest.approx(-0.3, abs=0.05)
    test = np.random.default_rng(5).uniform(-1, 1, (400, 2))
    err = pf.predict(test) - _kinked(test)
    glob = PolyFourier(PolyFourierConfig(transition="none")).fit(x, _kinked(x))
    err_g = glob.predict(test) - _kinked(test)
    assert np.sqrt(np.mean(err**2)) < 0.2 * np.sqrt(np.mean(err_g**2))
    assert pf.loo_rms["blended"] < pf.loo_rms["global"]
    # A field in the global basis: the pieces cannot do better, the field stays global.
    y = 0.5 * x[:, 0] * x[:, 1] + np.sin(2.5 * x[:, 1])
    smooth = PolyFourier(PolyFourierConfig()).fit(x, y)
    assert smooth.form == "global" and smooth.describe()["form"] == "global"


def test_blended_gradient_matches_finite_differences():
    x = _lhs(120)
    pf = PolyFourier(PolyFourierConfig()).fit(x, _kinked(x))
    assert pf.form == "blended"
    p = np.random.default_rng(1).uniform(-0.9, 0.9, (30, 2))
    g = pf.predict_gradient(p)
    for a in range(2):
        e = np.zeros(2)
        e[a] = 1e-5
        fd = (pf.predict(p + e) - pf.predict(p - e)) / 2e-5
        assert np.allclose(g[:, a], fd, rtol=1e-5, atol=1e-6)


def test_blended_field_round_trips_through_arrays():
    x = _lhs(120)
    opts = PolyFourierConfig()
    pf = PolyFourier(opts).fit(x, _kinked(x))
    back = PolyFourier.from_arrays(pf.to_arrays("f."), "f.", opts)
    assert back.form == "blended"
    test = np.random.default_rng(2).uniform(-1, 1, (50, 2))
    assert np.array_equal(back.predict(test), pf.predict(test))


# ------------------------------------------------------------ five inputs (a six-DOF condyle)
def _kinked5(x: np.ndarray, c: float = 0.25, s0: float = -0.4) -> np.ndarray:
    """A 5-D field with a curvature jump across v - c u = s0 in (u, v) = (x_0, x_2), smooth in the
    other three inputs (a condyle's C_x, flexion and C_z, adduction, rotation)."""
    s = x[:, 2] - c * x[:, 0] - s0
    return (0.3 * x[:, 0] ** 2 - 0.2 * x[:, 2] + 0.1 * x[:, 1] * x[:, 3] - 0.05 * x[:, 4]
            + 2.0 * np.maximum(s, 0.0) ** 2)


def test_five_input_blend_finds_the_line_across_its_step_axes():
    """The planar blended form carried to 5-D: the step runs across (x_0, x_2) and the line is
    found by leave-one-out as in the plane; a piece of degree 2 holds the rest exactly, so the
    blended field is far closer than the global one."""
    x = qmc.LatinHypercube(d=5, rng=np.random.default_rng(4)).random(300) * 2 - 1
    opts = PolyFourierConfig(poly_degree=2, piece_degree=2)
    pf, = PolyFourier.fit_many(x, [_kinked5(x)], opts, step_axes=(0, 2))
    glob, = PolyFourier.fit_many(x, [_kinked5(x)], PolyFourierConfig(poly_degree=2, piece_degree=2,
                                                                      transition="none"), step_axes=(0, 2))
    assert pf.form == "blended" and pf.dim == 5 and pf.step_axes == (0, 2)
    c, s0 = pf.blend[:2]
    assert c == pytest.approx(0.25, abs=0.08) and s0 == pytest.approx(-0.4, abs=0.08)
    test = np.random.default_rng(6).uniform(-1, 1, (500, 5))
    rms = np.sqrt(np.mean((pf.predict(test) - _kinked5(test)) ** 2))
    rms_g = np.sqrt(np.mean((glob.predict(test) - _kinked5(test)) ** 2))
    assert rms < 0.25 * rms_g
    g = pf.predict_gradient(test[:20])
    for a in range(5):  # the step's derivative enters along its two axes only
        e = np.zeros(5)
        e[a] = 1e-5
        fd = (pf.predict(test[:20] + e) - pf.predict(test[:20] - e)) / 2e-5
        assert np.allclose(g[:, a], fd, rtol=1e-5, atol=1e-6)
    back = PolyFourier.from_arrays(pf.to_arrays("f."), "f.", opts, 5, (0, 2))
    assert np.array_equal(back.predict(test), pf.predict(test))
    with pytest.raises(SurrogateError, match="step axes"):
        PolyFourier(opts, 5, (2, 2))


def test_fast_paths_equal_the_fields_predict():
    """The compiled poly-Fourier evaluator (batch and single pose) against each field's own
    predict and predict_gradient, with blended and global fields in one model."""
    x = _lhs(120)
    targets = {"log_f": 7.0 + 0.1 * _kinked(x), "n": 2.0 + 0.01 * np.sin(2 * x[:, 0]) * x[:, 1],
               "y_max": 0.02 + 1e-4 * _kinked(x, 0.1, -0.5), "ratio": 0.05 * x[:, 0] + 0.01 * np.cos(3 * x[:, 1]),
               "arm": 1e-3 * x[:, 1] + 2e-4 * x[:, 0] * x[:, 1]}
    fields = {n: PolyFourier(PolyFourierConfig()).fit(x, targets[n]) for n in FIELDS}
    forms = {fields[n].form for n in FIELDS}
    assert forms == {"global", "blended"}
    sur = SurrogateContact("polyfourier", Domain(x=(-6e-3, 3e-3), z_r=(-0.03, 1.08), fy_max={"joint": 3010.0}),
                           {"joint": fields})
    test = np.random.default_rng(8).uniform(-1.2, 1.2, (60, 2))  # also a little outside
    dom = sur.domain
    hx, hz = 0.5 * (dom.x[1] - dom.x[0]), 0.5 * (dom.z_r[1] - dom.z_r[0])
    x, zr = 0.5 * (dom.x[0] + dom.x[1]) + hx * test[:, 0], 0.5 * (dom.z_r[0] + dom.z_r[1]) + hz * test[:, 1]
    vals, dvals = sur._fields.fields(x, zr)  # d/dx_t
    for i, n in enumerate(FIELDS):
        ref = fields[n].predict(test)
        dref = fields[n].predict_gradient(test)[:, 0]
        scale = np.max(np.abs(ref))
        assert np.max(np.abs(vals[:, 0, i] - ref)) <= 1e-12 * scale, n
        assert np.max(np.abs(dvals[:, 0, i] * hx - dref)) <= 1e-12 * max(np.max(np.abs(dref)), scale), n
    for k in range(len(test)):  # one pose is the batch's row, to the bit
        one, done = sur._fields.fields(x[k:k + 1], zr[k:k + 1])
        assert np.array_equal(one[0], vals[k]) and np.array_equal(done[0], dvals[k])


# ----------------------------------------------------------------------- whole builds
def _implant_cfg(implant: dict, edge_share: float = 0.01, **surrogate):
    cells = [36, 24]
    return load_config(overrides={
        "geometry": {"implant": implant},
        "contact": {"edge_share": edge_share, "regions": {
            "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": cells},
            "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": cells}}},
        "surrogate": {"points": 90, "loads_n": [10.0, 1010.0, 2010.0, 3010.0], "holdout_poses": 40,
                      "workers": 1, "kriging": {"starts": 1}, **surrogate},
    })


def _holdout_both_forms(cfg, out, rep):
    """Hold-out F_y error of the model as built and of the same samples fitted with the
    global form only (transition: none), at the same EF hold-out poses."""
    auto = load_surrogate(out, "polyfourier")
    z = np.load(out / "samples.npz", allow_pickle=False)
    opts = PolyFourierConfig(transition="none")
    fields = {}
    for nm in auto.regions:
        u = auto.domain.scale(z[f"{nm}.field.x"], z[f"{nm}.field.z_r"])
        fields[nm] = {n: PolyFourier(opts).fit(u, z[f"{nm}.field.{n}"]) for n in FIELDS}
    glob = SurrogateContact("polyfourier", auto.domain, fields)
    h = validate_holdout(cfg, {"auto": auto, "global": glob}, 1, False)
    assert h["auto"]["fy_rel_rms"] == pytest.approx(rep["holdout"]["polyfourier"]["fy_rel_rms"], rel=1e-9)
    return h["auto"]["fy_rel_rms"], h["global"]["fy_rel_rms"]


@pytest.mark.slow
def test_multi_radius_j_curve_gets_blended_fields_at_its_transition(tmp_path):
    """A J-curve of 36 mm then 22 mm radius from 25 deg: the fields' curvature jumps where
    the contact crosses that point, at flexion 25 deg + asin(x_t / (R_dish - R_posterior))
    (the dish tilts the contact normal with x_t). The fit must find that line itself."""
    imp = {"distal_radius_mm": 36.0, "posterior_radius_mm": 22.0, "transition_flexion_deg": 25.0}
    cfg = _implant_cfg(imp)
    rep = build_surrogate(cfg, tmp_path / "m", progress=False)
    forms = rep["polyfourier_forms"]
    for nm in ("medial", "lateral"):
        assert forms[nm]["y_max"]["form"] == "blended"
        assert forms[nm]["y_max"]["loo_rms"]["blended"] < 0.3 * forms[nm]["y_max"]["loo_rms"]["global"]
    r_gap = cfg.geometry.implant.insert_sagittal_radius_mm - imp["posterior_radius_mm"]
    blended = [f["transition"] for per in forms.values() for f in per.values() if f["form"] == "blended"]
    for tr in blended:
        expect = imp["transition_flexion_deg"] + math.degrees(math.asin(tr["at_x_mm"] / r_gap))
        assert tr["flexion_deg"] == pytest.approx(expect, abs=1.5)
    slope = float(np.median([tr["slope_deg_per_mm"] for tr in blended]))
    assert slope == pytest.approx(math.degrees(1.0 / r_gap), rel=0.25)
    auto, glob = _holdout_both_forms(cfg, tmp_path / "m", rep)
    assert auto < 0.02 and auto < 0.5 * glob


@pytest.fixture(scope="module")
def single_radius(tmp_path_factory):
    """The distal arc alone over the sampled flexion (transition beyond it): every field is
    smooth. (Its distal arc rests on the regions' anterior end, x = 26 mm, at every design pose:
    edge contact at every analysis, so the check is off here; the fields are what these tests
    are about.) Hold-out F_y of the model as built and of the global form alone."""
    cfg = _implant_cfg({"transition_flexion_deg": 110.0}, edge_share=1.0)
    out = tmp_path_factory.mktemp("single")
    rep = build_surrogate(cfg, out / "m", progress=False)
    return _holdout_both_forms(cfg, out / "m", rep)


@pytest.mark.slow
def test_single_radius_j_curve_keeps_its_accuracy(single_radius):
    auto, _ = single_radius
    assert auto < 0.02


@pytest.mark.slow
def test_single_radius_j_curve_blends_only_where_it_pays(single_radius):
    """The model as built is as accurate as the global form alone (it was not while the line search
    refined each width's best grid line: 1.11 % against 0.75 %)."""
    auto, glob = single_radius
    assert auto <= 1.1 * glob


@pytest.mark.parametrize("transition", ["auto", "none"])
def test_model_files_load_blended_and_pre_blend_fields(tmp_path, transition):
    """Fields written with save_model load back with identical predictions; with
    transition none, model.json's polyfourier section lacks the keys added with the
    blended form, as in a model built before it, and still loads."""
    from knee_contact.surrogate.model import save_model

    x = _lhs(120)
    opts = PolyFourierConfig(transition=transition)
    fields = {f"medial.{n}": PolyFourier(opts).fit(x, _kinked(x, 0.1 * i, -0.4 + 0.1 * i) + i)
              for i, n in enumerate(FIELDS)}
    assert {f.form for f in fields.values()} == ({"blended"} if transition == "auto" else {"global"})
    section = {"poly_degree": 3, "harmonics": 1, "period": 2.0, "ridge": 1e-12, "fit_frequency": True}
    if transition == "auto":
        section.update(transition="auto", piece_degree=opts.piece_degree)
    domain = Domain(x=(-6e-3, 3e-3), z_r=(-0.03, 1.08), fy_max={"medial": 3010.0})
    meta = {"binding": load_config().model_binding(), "config": {"surrogate": {"polyfourier": section}},
            "domain": {"x": list(domain.x), "z_r": list(domain.z_r), "fy_max": domain.fy_max},
            "regions": ["medial"]}
    save_model(tmp_path, meta, {"polyfourier": fields}, {"x": np.zeros(1)})
    back = load_surrogate(tmp_path, "polyfourier")
    test = np.random.default_rng(4).uniform(-1, 1, (40, 2))
    for n in FIELDS:
        assert back.fields["medial"][n].form == fields[f"medial.{n}"].form
        assert np.array_equal(back.fields["medial"][n].predict(test), fields[f"medial.{n}"].predict(test))
