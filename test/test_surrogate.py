"""Surrogates: Hertz point fits, Kriging, poly-Fourier, the backend and its model files."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest
from conftest import plane_answer
from scipy.stats import qmc

from knee_contact.config import KrigingConfig, PolyFourierConfig, load_config
from knee_contact.surrogate import FIELDS, Kriging, PolyFourier, SurrogateError, design_record, load_surrogate
from knee_contact.surrogate.build import build_surrogate
from knee_contact.surrogate.fit import fit_fields
from knee_contact.surrogate.hertz import fit_hertz
from knee_contact.surrogate.model import D_REF

SMALL = {
    "contact": {"regions": {
        "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [50, 40]},
        "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [50, 40]}}},
    "surrogate": {"points": 40, "loads_n": [10.0, 1010.0, 2010.0, 3010.0], "holdout_poses": 30,
                  "workers": 2, "kriging": {"starts": 2}},
}


REGIONS = ("medial", "lateral")


def _onset(s, x, zr, pick=np.max):
    """A planar surrogate's contact onset at (x_t, z_r): the first condyle's (np.max) or the
    last's (np.min) y_max."""
    return pick([f["y_max"] for f in s.field_values(x, zr).values()], axis=0)


def _lhs(n: int, seed: int = 3) -> np.ndarray:
    return qmc.LatinHypercube(d=2, rng=np.random.default_rng(seed)).random(n) * 2 - 1


# ----------------------------------------------------------------------- Hertz fit
@pytest.mark.parametrize("k,n,y_max", [(6.5e10, 2.0, 0.0200), (3.0e8, 1.5, 0.0213), (1e12, 2.3, 0.0199)])
def test_hertz_fit_recovers_exact_parameters(k, n, y_max):
    loads = np.array([10.0, 510.0, 1010.0, 1510.0, 2010.0, 2510.0, 3010.0])
    y = y_max - (loads / k) ** (1.0 / n)
    fit = fit_hertz(y, loads)
    assert fit.ok, fit.message
    assert fit.n == pytest.approx(n, rel=1e-6)
    assert fit.k == pytest.approx(k, rel=1e-5)
    assert fit.y_max == pytest.approx(y_max, abs=1e-10)
    assert fit.rel_rms_residual < 1e-8


def test_a_kept_hertz_fit_is_the_fit_of_its_pairs():
    """The fits kept per pairs answer as a fresh fit does, for equal pairs in new arrays, and a
    pair that differs in its last bit is fitted anew."""
    from knee_contact.surrogate.hertz import _fit_hertz

    loads = np.array([10.0, 1010.0, 2010.0, 3010.0])
    y = 0.0201 - (loads / 4e10) ** 0.5
    first = fit_hertz(y, loads)
    assert fit_hertz(y.copy(), loads.copy()) is first
    assert first == _fit_hertz(y, loads, 0.05)
    y2 = y.copy()
    y2[0] = np.nextafter(y2[0], 1.0)
    again = fit_hertz(y2, loads)
    assert again is not first and again == _fit_hertz(y2, loads, 0.05)


def test_hertz_fit_reports_bad_data():
    assert not fit_hertz(np.array([0.02, 0.019]), np.array([10.0, 20.0])).ok
    bad = fit_hertz(np.array([0.02, 0.0199, 0.0198]), np.array([10.0, -5.0, 30.0]))
    assert not bad.ok and "positive" in bad.message
    # Force that rises linearly then saturates is no Hertzian curve.
    y = np.linspace(0.0200, 0.0194, 7)
    f = np.array([10.0, 1500, 2900, 3000, 3005, 3008, 3010])
    res = fit_hertz(y, f, max_rel_rms=0.01)
    assert not res.ok and res.message != "ok"
    # Steeper than the exponent's bound allows (n 5 through three loads): the bound is named.
    loads = np.array([10.0, 1010.0, 2020.0])
    steep = fit_hertz(0.02 - (loads / 1e18) ** (1 / 5.0), loads)
    assert not steep.ok and steep.n == pytest.approx(3.5)
    assert steep.message == "a parameter is at its bound: the exponent n at its upper bound 3.5"


# ----------------------------------------------------------------------- Kriging
def test_kriging_interpolates_its_training_points():
    x = _lhs(60)
    rough = np.sin(6 * x[:, 0]) * np.cos(5 * x[:, 1])
    exact = Kriging(KrigingConfig(nugget=0.0)).fit(x, rough)
    assert np.max(np.abs(exact.predict(x) - rough)) < 1e-8 * np.ptp(rough)
    # With a nugget lambda (plus 10 eps m for conditioning), (R + lambda I) gamma = y - F beta:
    # the prediction at a training point misses it by exactly lambda * gamma_i
    # (standardised units), which is what "interpolates" means in floating point.
    y = np.sin(2 * x[:, 0]) + np.cos(3 * x[:, 1]) * x[:, 0]
    k = Kriging(KrigingConfig(nugget=1e-6)).fit(x, y)
    lam = 1e-6 + 10 * np.finfo(float).eps * len(x)
    assert k.predict(x) - y == pytest.approx(-lam * k.gamma * k.std, rel=1e-6, abs=1e-13)


def test_kriging_recovers_a_smooth_function():
    def f(p):
        return np.exp(-p[:, 0] ** 2) * np.sin(2.5 * p[:, 1]) + 0.3 * p[:, 0] * p[:, 1]

    x = _lhs(120)
    k = Kriging(KrigingConfig()).fit(x, f(x))
    test = np.random.default_rng(9).uniform(-0.95, 0.95, (400, 2))
    err = k.predict(test) - f(test)
    assert np.sqrt(np.mean(err**2)) < 2e-3 * np.ptp(f(test))
    assert np.all(k.theta > 0)


def test_kriging_quartic_trend_absorbs_a_quartic():
    x = _lhs(40)
    y = 1 + x[:, 0] - 2 * x[:, 1] ** 2 + x[:, 0] ** 3 * x[:, 1] + 0.5 * x[:, 1] ** 4
    k = Kriging(KrigingConfig(trend_degree=4)).fit(x, y)
    test = np.random.default_rng(2).uniform(-1, 1, (100, 2))
    yt = 1 + test[:, 0] - 2 * test[:, 1] ** 2 + test[:, 0] ** 3 * test[:, 1] + 0.5 * test[:, 1] ** 4
    assert np.max(np.abs(k.predict(test) - yt)) < 1e-6


def test_kriging_needs_more_points_than_trend_terms():
    with pytest.raises(SurrogateError, match="needs more than 15 points"):
        Kriging(KrigingConfig()).fit(_lhs(10), np.zeros(10))


# ----------------------------------------------------------------------- poly-Fourier
def test_polyfourier_is_exact_on_its_basis():
    x = _lhs(50)
    opts = PolyFourierConfig(fit_frequency=False, period=2.0)
    pf = PolyFourier(opts)
    coef = np.random.default_rng(4).normal(size=pf.basis(x[:1]).shape[1])
    y = pf.basis(x) @ coef
    pf.fit(x, y)
    test = np.random.default_rng(5).uniform(-1, 1, (100, 2))
    assert np.max(np.abs(pf.predict(test) - PolyFourier(opts).basis(test) @ coef)) < 1e-8 * np.ptp(y)
    assert np.max(np.abs(pf.leave_one_out())) < 1e-8 * np.ptp(y)


def test_polyfourier_fitted_frequency_finds_the_harmonic():
    x = _lhs(80)
    y = 0.2 * x[:, 0] + np.sin(3.0 * x[:, 1])  # in the basis for w_v = 3
    pf = PolyFourier(PolyFourierConfig(fit_frequency=True)).fit(x, y)
    assert pf.omega[1] == pytest.approx(3.0, rel=1e-3)
    assert np.sqrt(np.mean(pf.leave_one_out() ** 2)) < 1e-6


@pytest.mark.parametrize("model", ["kriging", "polyfourier"])
def test_field_gradients_match_finite_differences(model):
    x = _lhs(60)
    y = np.sin(2 * x[:, 0]) * np.cos(x[:, 1])
    m = Kriging(KrigingConfig()).fit(x, y) if model == "kriging" else PolyFourier().fit(x, y)
    p = np.random.default_rng(1).uniform(-0.9, 0.9, (20, 2))
    g = m.predict_gradient(p)
    for a in range(2):
        e = np.zeros(2)
        e[a] = 1e-4  # central differences: O(h^2) truncation, well above round-off
        fd = (m.predict(p + e) - m.predict(p - e)) / 2e-4
        assert np.allclose(g[:, a], fd, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------- build + backend
@pytest.fixture(scope="module")
def small_model(surrogate_small_model):
    """SMALL built in process (the Dask engine: test_dask_engine.py), once for the session (conftest)."""
    return surrogate_small_model


def test_build_reports_analyses_fits_and_holdout(small_model):
    _, out, rep = small_model
    assert rep["static_analyses"] == 40 * 4 * 2  # each condyle alone
    assert rep["failed_fits"] == []
    assert rep["fitted_points"] == 40 * 2 and all(rep["regions"][nm]["fitted_points"] == 40 for nm in REGIONS)
    for fam in ("kriging", "polyfourier"):
        h = rep["holdout"][fam]
        assert 0 <= h["fy_rel_rms"] < 1 and 0 <= h["fx_rel_rms"]
        assert set(rep["loo"][fam]) == set(REGIONS) and all(set(rep["loo"][fam][nm]) == set(FIELDS) for nm in REGIONS)
    samples = np.load(out / "samples.npz", allow_pickle=False)
    for nm in REGIONS:  # each condyle carried every load on its own
        assert samples[f"{nm}.fy"] == pytest.approx(samples[f"{nm}.load"], rel=1e-6)
    meta = json.loads((out / "model.json").read_text())
    assert meta["version"] == 3 and meta["regions"] == list(REGIONS)
    assert meta["binding"]["hash"] == load_config(overrides=SMALL).model_hash()
    assert set(meta["binding"]["sections"]) == {"geometry", "contact", "surrogate"}
    assert meta["versions"]["numpy"] == np.__version__
    assert meta["domain"]["fy_max"] == pytest.approx({nm: 3010.0 for nm in REGIONS}, rel=1e-6)  # the heaviest


def test_build_reuses_a_matching_directory_and_rebuilds_on_change(small_model, tmp_path):
    cfg, out, rep = small_model
    again = build_surrogate(cfg, out, progress=False)
    assert again["reused"] and again["static_analyses"] == rep["static_analyses"]
    changed = load_config(overrides={**SMALL, "surrogate": {**SMALL["surrogate"], "points": 30}})
    new = build_surrogate(changed, tmp_path / "m2", progress=False, in_process=True)
    assert not new["reused"] and new["static_analyses"] == 30 * 4 * 2


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_backend_jacobian_matches_finite_differences(small_model, family):
    _, out, _ = small_model
    s = load_surrogate(out, family)
    rng = np.random.default_rng(11)
    x = rng.uniform(-5e-3, 2e-3, 30)
    zr = np.radians(rng.uniform(0, 60, 30))
    y = _onset(s, x, zr, np.min) - rng.uniform(2e-5, 2e-4, 30)  # both condyles in contact: no kink
    b = s.evaluate(x, y, zr)
    h = 1e-8
    px, mx = s.evaluate(x + h, y, zr), s.evaluate(x - h, y, zr)
    py, my = s.evaluate(x, y + h, zr), s.evaluate(x, y - h, zr)
    for ana, num in ((b.dfy_dx, (px.fy - mx.fy) / (2 * h)), (b.dfx_dx, (px.fx - mx.fx) / (2 * h)),
                     (b.dfy_dy, (py.fy - my.fy) / (2 * h)), (b.dfx_dy, (py.fx - my.fx) / (2 * h))):
        assert np.allclose(ana, num, rtol=1e-4, atol=1e-3 * np.abs(b.dfy_dy).max() * 1e-3)
    # The scalar hot path gives the batch's numbers.
    one = np.array([plane_answer(s, a, c, d) for a, c, d in zip(x, y, zr, strict=True)])
    ref = np.stack([b.fx, b.fy, b.mz, b.dfx_dx, b.dfx_dy, b.dfy_dx, b.dfy_dy], axis=1)
    assert np.allclose(one, ref, rtol=1e-9, atol=1e-9)


def test_backend_zero_out_of_contact_and_domain_flag(small_model):
    _, out, _ = small_model
    s = load_surrogate(out, "kriging")
    x, zr = np.array([0.0, 0.0, 0.05]), np.radians([30.0, 30.0, 30.0])
    ymax = _onset(s, x, zr)
    b = s.evaluate(x, ymax + np.array([1e-4, -1e-4, -1e-4]), zr)
    assert b.fy[0] == 0 and b.fx[0] == 0 and b.dfy_dy[0] == 0
    assert b.fy[1] > 0 and b.dfy_dy[1] < 0
    assert b.in_domain.tolist() == [True, True, False]


def test_surrogate_agrees_with_ef_at_a_static_pose(small_model):
    from knee_contact.ef import ef_model_from_config
    from knee_contact.static import static_analysis

    cfg, out, _ = small_model
    (res,) = static_analysis(ef_model_from_config(cfg), -0.001, math.radians(35), [1500.0])
    fy = load_surrogate(out, "kriging").loads(res.x, res.y, res.z_r).fy
    assert fy == pytest.approx(1500.0, rel=0.05)


# ----------------------------------------------------------------------- model files
@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_batched_and_single_pose_paths_equal_the_fields_predict(small_model, family):
    """The backend's fields against the field classes' own predict and predict_gradient, and its
    loads, one pose (the hot path) and a batch, against the Hertz law on them, at poses in and
    out of the domain."""
    _, out, _ = small_model
    s = load_surrogate(out, family)
    rng = np.random.default_rng(5)
    x = rng.uniform(-7e-3, 4e-3, 40)
    zr = np.radians(rng.uniform(-5.0, 65.0, 40))
    u = s.domain.scale(x, zr)
    batch = s.field_values(x, zr)
    _, dvals = s._fields.fields(x, zr)  # the fields' d/dx_t (their values are field_values')
    dudx = s.domain.dudx
    pred = {nm: {f: s.fields[nm][f].predict(u) for f in FIELDS} for nm in REGIONS}
    for r, nm in enumerate(REGIONS):
        for i, f in enumerate(FIELDS):
            grad = s.fields[nm][f].predict_gradient(u)[:, 0]
            tol = 1e-12 * max(1.0, float(np.max(np.abs(pred[nm][f]))))
            assert np.max(np.abs(batch[nm][f] - pred[nm][f])) < tol, (nm, f)
            assert np.max(np.abs(dvals[:, r, i] / dudx - grad)) < 1e-12 * max(1.0, float(np.max(np.abs(grad)))), f
    # And the loads built on them: per condyle F_y = exp(log_f) (d / d_ref)^n (0 out of contact),
    # F_x = ratio F_y, M_z = arm F_y; the joint's the sums. Ten poses between the condyles' onsets
    # (one condyle in contact), the rest with both.
    y = _onset(s, x, zr) - rng.uniform(1e-5, 4e-4, len(x))
    y[:10] = 0.5 * (_onset(s, x, zr) + _onset(s, x, zr, np.min))[:10]
    law = {nm: np.where(p["y_max"] > y, np.exp(p["log_f"]) * (np.maximum(p["y_max"] - y, 0) / D_REF) ** p["n"], 0.0)
           for nm, p in pred.items()}
    # (the onsets differ by less than a micrometre on this symmetric implant: "out of contact" is < 1 mN)
    assert np.all(np.min([law[nm][:10] for nm in REGIONS], axis=0) < 1e-3) and np.all(law["medial"][10:] > 0)
    fy = sum(law.values())
    b = s.evaluate(x, y, zr)
    one = np.array([plane_answer(s, a, c, e) for a, c, e in zip(x, y, zr, strict=True)])
    # exp and log in another order: round-off of ~1e-12 relative; at the onset (d ~ 1e-17 m, the
    # fields' round-off) a force of 1e-24 N or none
    for got in (b.fy, one[:, 1]):
        assert np.allclose(got, fy, rtol=1e-10, atol=1e-9)
    for nm in REGIONS:
        assert np.allclose(b.regions[nm][:, 1], law[nm], rtol=1e-10, atol=1e-9)
    fx = sum(pred[nm]["ratio"] * law[nm] for nm in REGIONS)
    mz = sum(pred[nm]["arm"] * law[nm] for nm in REGIONS)
    assert np.allclose(one[:, 0], fx, rtol=1e-10, atol=1e-12) and np.allclose(b.mz, mz, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_loaded_model_equals_a_fresh_fit_of_its_samples(small_model, family):
    """What is read back from the model files is what fitting the stored point values gives."""
    cfg, out, _ = small_model
    s = load_surrogate(out, family)
    smp = np.load(out / "samples.npz", allow_pickle=False)
    p = np.random.default_rng(8).uniform(-1.0, 1.0, (25, 2))
    for nm in REGIONS:
        u0 = s.domain.scale(smp[f"{nm}.field.x"], smp[f"{nm}.field.z_r"])
        values = {f: smp[f"{nm}.field.{f}"] for f in FIELDS}
        fresh = fit_fields(u0, values, cfg)[family]
        for f in FIELDS:
            got = s.fields[nm][f]
            assert np.max(np.abs(got.predict(p) - fresh[f].predict(p))) <= 1e-12 * np.max(np.abs(values[f])), f
            if family == "kriging":  # nugget 1e-10: Kriging reproduces its training values
                assert np.max(np.abs(got.predict(u0) - values[f])) < 1e-7 * np.ptp(values[f]), f


def _concentrated_objective(x: np.ndarray, y: np.ndarray, log_theta: np.ndarray, nugget: float, deg: int) -> float:
    """log(sigma^2) + log(det R) / m of universal Kriging, written out independently."""
    m = len(x)
    r = np.exp(-(((x[:, None, :] - x[None, :, :]) ** 2) @ np.exp(log_theta)))
    r += (nugget + 10 * np.finfo(float).eps * m) * np.eye(m)
    f = np.stack([x[:, 0] ** i * x[:, 1] ** j for i in range(deg + 1) for j in range(deg + 1 - i)], axis=1)
    yn = (y - y.mean()) / y.std()
    ri_f, ri_y = np.linalg.solve(r, f), np.linalg.solve(r, yn)
    beta = np.linalg.solve(f.T @ ri_f, f.T @ ri_y)
    res = yn - f @ beta
    sigma2 = float(res @ np.linalg.solve(r, res)) / m
    return math.log(sigma2) + np.linalg.slogdet(r)[1] / m


def test_kriging_mle_is_at_a_likelihood_optimum():
    x = _lhs(50, seed=4)
    ys = [np.sin(2.5 * x[:, 0]) + 0.3 * np.cos(3 * x[:, 1]), np.exp(0.5 * x[:, 0]) * x[:, 1] ** 2]
    opts = KrigingConfig(trend_degree=2, starts=3)
    single = Kriging(opts).fit(x, ys[0])
    shared = Kriging.fit_shared(x, ys, opts)
    for models, outputs in (([single], ys[:1]), (shared, ys)):
        lt = np.log(models[0].theta)
        lo, hi = np.log(opts.theta_bounds)
        assert np.all((lt > lo + 0.1) & (lt < hi - 0.1))  # an interior optimum: the test below applies

        def obj(t, outputs=outputs):
            return sum(_concentrated_objective(x, y, t, opts.nugget, opts.trend_degree) for y in outputs)

        best = obj(lt)
        # The fit's own value (Cholesky and QR) and this one (plain solves) agree to conditioning.
        assert best == pytest.approx(sum(m.likelihood_objective for m in models), rel=1e-6)
        # No better likelihood nearby in any direction of log theta (steps of 2 % and 0.2 %).
        for h in (0.02, 0.002):
            for step in ([h, 0], [-h, 0], [0, h], [0, -h], [h, h], [-h, -h], [h, -h], [-h, h]):
                assert obj(lt + np.array(step)) >= best - 1e-9, (h, step)


def test_kriging_likelihood_gradient_matches_central_differences_of_the_written_out_objective():
    # The analytic gradient L-BFGS-B runs on, against differences of the objective above (plain
    # solves, not the fit's Cholesky and QR), for one output and two sharing theta, at points of
    # log theta inside and near the bounds. R's condition number reaches 3e12 here: steps below
    # 1e-4 give differences of round-off (the reason the fit no longer uses them); at 1e-3 their
    # truncation error is ~1e-6 of the gradient.
    x = _lhs(40, seed=9)
    ys = [np.sin(2.5 * x[:, 0]) + 0.3 * np.cos(3 * x[:, 1]), np.exp(0.5 * x[:, 0]) * x[:, 1] ** 2]
    opts = KrigingConfig(trend_degree=2)
    models = [Kriging(opts) for _ in ys]
    for m, y in zip(models, ys, strict=True):
        m._prepare(x, y)
    rng = np.random.default_rng(3)
    for outputs in (ys[:1], ys):
        ymat = np.stack([m._y for m in models[:len(outputs)]], axis=1)
        for lt in (np.zeros(2), rng.uniform(-2.0, 3.0, 2), np.array([-6.0, 4.0])):
            j, grad = models[0]._likelihood(lt, ymat)
            assert j == pytest.approx(sum(_concentrated_objective(x, y, lt, opts.nugget, 2) for y in outputs),
                                      rel=1e-7)
            h = 1e-3
            fd = [sum(_concentrated_objective(x, y, lt + h * e, opts.nugget, 2)
                      - _concentrated_objective(x, y, lt - h * e, opts.nugget, 2) for y in outputs) / (2 * h)
                  for e in np.eye(2)]
            assert grad == pytest.approx(fd, rel=1e-4, abs=1e-5 * max(1.0, np.max(np.abs(fd))))


def _copy(out, tmp_path):
    import shutil

    dst = tmp_path / "m"
    shutil.copytree(out, dst)
    return dst


def test_tampered_array_is_refused(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    arrays = dict(np.load(m / "kriging.npz"))
    arrays["medial.y_max.beta"] = arrays["medial.y_max.beta"] * 1.01
    np.savez(m / "kriging.npz", **arrays)
    with pytest.raises(SurrogateError, match="SHA-256"):
        load_surrogate(m, "kriging")


def _rehash(m, family: str | None = None, meta: dict | None = None) -> None:
    """Record the SHA-256 of an edited array file, and the content hash of an edited
    model.json, as a careful attacker would."""
    import hashlib

    from knee_contact.surrogate.model import content_hash

    meta = meta if meta is not None else json.loads((m / "model.json").read_text())
    if family:
        meta["files"][family]["sha256"] = hashlib.sha256((m / f"{family}.npz").read_bytes()).hexdigest()
    meta["content_hash"] = content_hash(meta)
    (m / "model.json").write_text(json.dumps(meta))


def test_truncated_file_is_refused(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    data = (m / "polyfourier.npz").read_bytes()
    (m / "polyfourier.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(SurrogateError, match="SHA-256"):
        load_surrogate(m, "polyfourier")


def test_pickle_inside_npz_is_refused_even_with_a_matching_hash(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    arrays = dict(np.load(m / "kriging.npz"))
    arrays["evil"] = np.array([{"a": 1}], dtype=object)
    np.savez(m / "kriging.npz", **arrays)
    _rehash(m, "kriging")
    with pytest.raises(SurrogateError, match="cannot be read as plain arrays"):
        load_surrogate(m, "kriging")


@pytest.mark.parametrize("edit,match,reseal", [
    (lambda d: d.update(version=99), "format version 99", False),
    (lambda d: d.update(version=1), "format version 1, this knee_contact reads versions 2, 3: rebuild it with "
                                    "build-surrogate", False),
    (lambda d: d.update(format="other"), "is not a knee_contact.surrogate file", False),
    (lambda d: d.pop("domain"), "does not match its content hash", False),
    (lambda d: d["domain"].update(x=[0.01, -0.01]), "does not match its content hash", False),
    # With the content hash re-recorded (a careful attacker), the layout checks still hold.
    (lambda d: d.pop("domain"), "lacks 'domain'", True),
    (lambda d: d["domain"].update(x=[0.01, -0.01]), "malformed", True),
    (lambda d: d["domain"].update(fy_max={"medial": -1.0, "lateral": 3010.0}), "malformed", True),
    (lambda d: d["domain"].update(fy_max=3010.0), "malformed", True),
])
def test_bad_metadata_is_refused(small_model, tmp_path, edit, match, reseal):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    meta = json.loads((m / "model.json").read_text())
    edit(meta)
    if reseal:
        _rehash(m, meta=meta)
    else:
        (m / "model.json").write_text(json.dumps(meta))
    with pytest.raises(SurrogateError, match=match):
        load_surrogate(m, "kriging")


def test_an_edited_domain_is_refused_on_load(small_model, tmp_path):
    """The domain scales the inputs: widened, it would give wrong forces silently."""
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    meta = json.loads((m / "model.json").read_text())
    meta["domain"]["x"] = [2 * v for v in meta["domain"]["x"]]
    (m / "model.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
    with pytest.raises(SurrogateError, match=r"model\.json does not match its content hash"):
        load_surrogate(m, "kriging")


def test_arrays_of_another_model_are_refused(small_model, small_scene_model, tmp_path):
    """Arrays replaced by another model's (whose SHA-256 is then recorded in 'files'): the
    content hash over model.json catches what the per-file hash alone would not. (The other
    model: test_scene.py's, another design on another grid, built once for the session.)"""
    import hashlib

    cfg, out, _ = small_model
    _, other = small_scene_model
    m = _copy(out, tmp_path)
    (m / "kriging.npz").write_bytes((other / "kriging.npz").read_bytes())
    with pytest.raises(SurrogateError, match="does not match the SHA-256"):
        load_surrogate(m, "kriging")
    meta = json.loads((m / "model.json").read_text())
    meta["files"]["kriging"]["sha256"] = hashlib.sha256((m / "kriging.npz").read_bytes()).hexdigest()
    (m / "model.json").write_text(json.dumps(meta))
    with pytest.raises(SurrogateError, match="does not match its content hash"):
        load_surrogate(m, "kriging", cfg)
    # samples.npz is covered too, though a backend never reads it.
    m2 = _copy(out, tmp_path / "b")
    (m2 / "samples.npz").write_bytes((other / "samples.npz").read_bytes())
    with pytest.raises(SurrogateError, match=r"samples\.npz does not match the SHA-256"):
        load_surrogate(m2, "polyfourier")


def test_a_model_refuses_a_configuration_it_was_not_built_for(small_model):
    from knee_contact.errors import ModelMismatchError

    cfg, out, _ = small_model
    built = cfg.model_hash()
    assert load_surrogate(out, "kriging", cfg).binding_hash == built
    # Neither the workers, the hold-out nor the pose limits change what a model computes, and how
    # its design was chosen is the model's own record (shown, not checked).
    same = load_config(overrides={**SMALL, "surrogate": {**SMALL["surrogate"], "workers": 1, "holdout_poses": 3,
                                                         "seed": 1, "points": 99, "design": "adaptive"},
                                  "contact": {**SMALL["contact"], "pose_limits": {"y_mm": [-10.0, 60.0]}}})
    assert load_surrogate(out, "polyfourier", same).binding_hash == built
    assert design_record(out)["seed"] == SMALL["surrogate"].get("seed", 2005)
    for over, section, key in [
        ({"contact": {**SMALL["contact"], "elastic_modulus_pa": 500e6}}, "contact", "contact.elastic_modulus_pa"),
        ({"geometry": {"implant": {"posterior_radius_mm": 21.0}}}, "geometry", "geometry.implant.posterior_radius_mm"),
    ]:
        other = load_config(overrides={**SMALL, **over})
        for family in ("kriging", "polyfourier"):
            with pytest.raises(ModelMismatchError) as e:
                load_surrogate(out, family, other)
            msg = str(e.value)
            assert "\n" not in msg and built[:12] in msg and other.model_hash()[:12] in msg
            assert f"; {section} differs (first at {key});" in msg, msg


def test_wrong_shape_with_a_matching_hash_is_refused(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    arrays = dict(np.load(m / "kriging.npz"))
    arrays["lateral.n.gamma"] = arrays["lateral.n.gamma"][:-1]
    np.savez(m / "kriging.npz", **arrays)
    _rehash(m, "kriging")
    with pytest.raises(SurrogateError, match="shape"):
        load_surrogate(m, "kriging")


def test_missing_directory_and_files(small_model, tmp_path):
    _, out, _ = small_model
    with pytest.raises(SurrogateError, match=r"no model\.json"):
        load_surrogate(tmp_path, "kriging")
    m = _copy(out, tmp_path)
    (m / "kriging.npz").unlink()
    with pytest.raises(SurrogateError, match="missing"):
        load_surrogate(m, "kriging")
    (m / "model.json").write_text("{not json")
    with pytest.raises(SurrogateError, match="not valid JSON"):
        load_surrogate(m, "kriging")
    assert zipfile.is_zipfile(out / "kriging.npz")


@pytest.mark.slow
def test_cli_build_and_surrogate_loads(cli, tmp_path, small_model):
    cfg = tmp_path / "small.yaml"
    import shutil

    import yaml

    # The small design, its analyses journalled by the API build (the command computing them has
    # its tests: test_dask_engine.py): the command fits what the API fitted, to the bit.
    _, api, api_rep = small_model
    cfg.write_text(yaml.safe_dump({**SMALL, "surrogate": {**SMALL["surrogate"], "workers": 1}}))
    (tmp_path / "m").mkdir()
    shutil.copy(api / "analyses.jsonl", tmp_path / "m")
    r = cli("build-surrogate", "--config", str(cfg), "--out", str(tmp_path / "m"), "--json")
    assert r.code == 0, r.err
    rep = r.json()
    assert rep["static_analyses"] == 0 and rep["resumed_analyses"] == 40 * 4 * 2 and rep["wall_s"] > 0
    assert rep["holdout"] == api_rep["holdout"]
    for fam in ("kriging", "polyfourier"):
        a, b = np.load(api / f"{fam}.npz"), np.load(tmp_path / "m" / f"{fam}.npz")
        # (The YAML file holds the regions in sorted order, lateral first: the same arrays.)
        assert set(a.files) == set(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files), fam
    m = str(tmp_path / "m")
    r = cli("loads", "--backend", "kriging", "--model", m, "--config", str(cfg), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30", "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert {"fx", "fy", "mz", "dfy_dy", "in_domain"} <= set(d) and d["fy"] > 0 and d["in_domain"]
    # The query: a model built for one implant, asked with another configuration
    # (here none: the defaults' finer grid), is refused in one line naming both hashes.
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({**SMALL, "geometry": {"implant": {"distal_radius_mm": 45.0}}}))
    for extra in ([], ["--config", str(other)]):
        r = cli("loads", "--backend", "kriging", "--model", m, *extra, "--x-mm", "0", "--y-mm", "19.9",
                "--flexion-deg", "30", "--json")
        assert r.code == 2 and r.out == "" and r.err.count("\n") == 1, (r.code, r.err)
        assert r.err.startswith("knee-contact: error: surrogate model")
        assert "was built for another configuration" in r.err
        built = json.loads((tmp_path / "m" / "model.json").read_text())["binding"]["hash"]
        assert built[:12] in r.err
    assert "geometry differs (first at geometry.implant.distal_radius_mm)" in r.err
    # 19 mm below the onset the Hertzian form answers tens of MN: a number, but not in domain. (The
    # regions in the YAML file are in its sorted order, lateral first.)
    assert set(d["regions"]) == set(REGIONS) and d["fy"] == pytest.approx(sum(
        d["regions"][nm]["fy"] for nm in REGIONS), rel=1e-12)
    y_deep = min(d["regions"][nm]["fields"]["y_max"] for nm in REGIONS) - 0.019
    r = cli("loads", "--backend", "kriging", "--model", m, "--config", str(cfg), "--x-mm", "0",
            "--y-mm", str(y_deep * 1e3), "--flexion-deg", "30", "--json")
    assert r.code == 0, r.err
    deep = r.json()
    assert deep["fy"] > 1e6 and deep["in_domain"] is False
    assert deep["regions"]["medial"]["fy"] > deep["domain"]["fy_limit"]["medial"]
    r = cli("loads", "--backend", "kriging", "--model", m, "--config", str(cfg), "--x-mm", "0",
            "--y-mm", str(y_deep * 1e3), "--flexion-deg", "30")
    assert r.code == 0 and "OUTSIDE the sampled domain: lateral F_y is above its sampled load range" in r.out, r.out
    # Outside contact.pose_limits: refused for a surrogate as for the EF.
    r = cli("loads", "--backend", "polyfourier", "--model", m, "--config", str(cfg), "--x-mm", "0",
            "--y-mm", "120", "--flexion-deg", "30")
    assert r.code == 2 and "outside contact.pose_limits" in r.err and r.err.count("\n") == 1
    # An edited domain in model.json: one line, exit 2.
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    meta["domain"]["z_r"] = [0.0, 2.0]
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    r = cli("loads", "--backend", "kriging", "--model", m, "--config", str(cfg), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30")
    assert r.code == 2 and "does not match its content hash" in r.err and r.err.count("\n") == 1
    r = cli("loads", "--backend", "polyfourier", "--x-mm", "0", "--y-mm", "19.9", "--flexion-deg", "30")
    assert r.code == 2 and "needs --model" in r.err
    r = cli("loads", "--backend", "kriging", "--model", str(tmp_path), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30")
    assert r.code == 2 and "no model.json" in r.err and "Traceback" not in r.err


# ----------------------------------------------------------------------- consumers
def test_service_refuses_a_mismatched_model_and_flags_extrapolation(small_model):
    from knee_contact.service import LoadService

    cfg, out, _ = small_model
    other = load_config(overrides={**SMALL, "contact": {**SMALL["contact"], "layer_thickness_mm": 7.0}})
    bad = LoadService(other, "kriging", out)
    assert not bad.ok and "was built for another configuration" in bad.error and "contact differs" in bad.error
    ans = bad.compute_loads([0.0], [0.0199], [0.5])
    assert not ans.success and ans.message == bad.error
    svc = LoadService(cfg, "kriging", out)
    assert svc.ok, svc.error
    s = load_surrogate(out, "kriging", cfg)
    x, zr = np.array([0.0, 0.0, 0.0]), np.radians([30.0, 30.0, 70.0])
    ymax = _onset(s, x, zr)
    y = ymax - np.array([1e-4, 0.019, 1e-4])  # in domain; 19 mm deep; flexion above the box
    batch = svc.compute_loads(x, y, zr)
    assert batch.success and batch.in_domain.tolist() == [True, False, False]
    assert batch.arrays["fy"][1] > 1e6 > 3310.0 * 1.1  # tens of MN, beyond the sampled 3010 N + 10 %
    singles = [svc.compute_loads(x[i:i + 1], y[i:i + 1], zr[i:i + 1]) for i in range(3)]
    assert [bool(a.in_domain[0]) for a in singles] == [True, False, False]  # the one-pose path agrees
    r = svc.compute_loads([0.0], [0.2], [0.5])
    assert not r.success and "outside contact.pose_limits" in r.message


def test_dynamics_reports_the_fraction_out_of_the_load_range(small_model, tmp_path):
    from knee_contact.backends import make_backend, run_gait
    from knee_contact.dynamics import simulate
    from knee_contact.errors import KneeContactError, ModelMismatchError
    from knee_contact.gait import load_gait

    cfg, out, _ = small_model
    backend = make_backend(cfg, "kriging", out)
    normal = simulate(backend, run_gait(cfg), cfg.dynamics)
    assert normal.info["in_domain"] is True and normal.info["in_domain_fraction"] == 1.0
    assert normal.info["model_binding"] == cfg.model_hash()
    # A stance peak of 7.6 kN: the pose stays in the box, a condyle's force leaves its sampled range.
    g = tmp_path / "heavy.csv"
    g.write_text("percent,flexion_deg,axial_n,ap_n\n" + "".join(
        f"{p},{20 + 10 * math.sin(p / 100 * 2 * math.pi):.6f},{800 + 6800 * math.sin(p / 100 * math.pi) ** 2:.6f},0\n"
        for p in range(0, 101, 5)))
    heavy = simulate(backend, load_gait(g, 1.0), cfg.dynamics)
    ans = backend.wrenches(heavy.pose())  # each condyle's share along the run
    over = np.any([ans.regions[nm][:, 1] > 1.1 * 3010.0 for nm in REGIONS], axis=0)
    assert 0 < over.mean() < 1
    assert heavy.info["in_domain"] is False
    assert heavy.info["in_domain_fraction"] == pytest.approx(1.0 - over.mean())
    with pytest.raises(ModelMismatchError):
        make_backend(load_config(), "polyfourier", out)
    # Poses outside contact.pose_limits are refused in process for a surrogate, as for the EF.
    tight = load_config(overrides={**SMALL, "contact": {**SMALL["contact"], "pose_limits": {"y_mm": [-10.0, 19.0]}}})
    with pytest.raises(KneeContactError, match=r"outside contact\.pose_limits"):
        simulate(make_backend(tight, "kriging", out), run_gait(tight), tight.dynamics)


# ----------------------------------------------------------------------- a user implant
def test_doe_on_a_user_implant_no_one_tuned_to(tmp_path):
    """An elliptical femur as a coarse STL (onset moves ~10 mm over flexion): every static
    analysis of the design converges, and each is the inverse of the EF force."""
    from synthetic_implant import write_elliptical_implant

    from knee_contact.ef import ef_model_from_config
    from knee_contact.static import contact_onset

    fem, tib = write_elliptical_implant(tmp_path / "implant")
    over = {**SMALL, "geometry": {"femoral_mesh": str(fem), "tibial_mesh": str(tib)},
            "surrogate": {**SMALL["surrogate"], "holdout_poses": 0}}
    cfg = load_config(overrides=over)
    rep = build_surrogate(cfg, tmp_path / "m", progress=False, in_process=True)
    assert rep["failed_fits"] == [] and rep["static_analyses"] == 320
    # The ellipse's posterior contact reaches the regions' posterior edge (x = -26 mm) at x_t near
    # -5 mm: those points' cut analyses are not fitted, and a point left with too few is dropped.
    edge = rep["edge_contact"]
    assert edge["dropped_points"] > 0 and rep["fitted_points"] == 80 - edge["dropped_points"]
    assert all(p["x_t"] < -4e-3 for p in edge["where"])
    s = np.load(tmp_path / "m" / "samples.npz", allow_pickle=False)
    model = ef_model_from_config(cfg)
    for nm in REGIONS:
        assert np.ptp(s[f"{nm}.field.y_max"]) > 5e-3  # the premise: onset far from constant over flexion
        # Each analysis carries its load; where the faceted femur's force jumps (it does by 0.4 % at
        # one light-load pose of this coarse STL), the load lies within the jump at the y found.
        for i in np.flatnonzero(np.abs(s[f"{nm}.fy"] / s[f"{nm}.load"] - 1.0) > 1e-6):
            q = (float(s[f"{nm}.x"][i]), float(s[f"{nm}.y"][i]), 0.0, float(s[f"{nm}.z_r"][i]), 0.0, 0.0)
            lo, hi = (model.wrench((q[0], q[1] + dy, *q[2:])).regions[nm].force[1] for dy in (1e-9, -1e-9))
            assert lo < s[f"{nm}.load"][i] < hi, (nm, i, lo, hi)
    for x, zr in s["design"]:
        ys = s["medial.y"][(s["medial.x"] == x) & (s["medial.z_r"] == zr)]
        assert np.all(np.diff(ys) < 0)  # deeper for every heavier load
        yc, _ = contact_onset(model, float(x), float(zr))
        assert model.loads(float(x), yc, float(zr)).fy == 0.0
        assert 0.0 < model.loads(float(x), yc - 1e-6, float(zr)).fy < s["medial.load"][0]
        assert ys[0] < yc


def test_condyles_that_engage_at_different_heights_each_keep_their_own_law():
    """Two condyles whose onsets are 70 um apart (as on the real pairs of docs/design.md,
    section 5): the joint's F_y(y) is a sum of two power laws, which one Hertz law does not fit,
    while each condyle's analyses give back its own (k, n, y_max). The surrogate built of the
    condyles' fields answers their sum, each condyle's share, and inverts the sum (static_y)
    on either side of the second onset."""
    from knee_contact.config import KrigingConfig
    from knee_contact.surrogate import Kriging, SurrogateContact
    from knee_contact.surrogate.model import Domain

    laws = {"medial": (5.0e10, 1.9, 0.0200), "lateral": (4.0e10, 1.7, 0.01993)}  # k, n, y_max (m)
    loads = np.array([10.0, 510.0, 1010.0, 1510.0, 2010.0, 2510.0, 3010.0])

    def fy(nm, y):
        k, n, ym = laws[nm]
        return np.where(y < ym, k * np.maximum(ym - y, 0.0) ** n, 0.0)

    # The joint's equilibria at these loads, and a Hertz law fitted to them.
    from scipy.optimize import brentq
    yj = np.array([brentq(lambda y, f=f: fy("medial", y) + fy("lateral", y) - f, 0.0195, 0.0200) for f in loads])
    joint = fit_hertz(yj, loads)
    assert not joint.ok or joint.rel_rms_residual > 0.01, joint
    for k, n, ym in laws.values():  # each condyle alone: its own law, to the fit's tolerance
        yc = ym - (loads / k) ** (1.0 / n)
        f = fit_hertz(yc, loads)
        assert f.ok and f.n == pytest.approx(n, rel=1e-6) and f.y_max == pytest.approx(ym, abs=1e-9)
    # Constant fields over the pose (quadratic trend reproduces them exactly), per condyle.
    u = _lhs(20)
    opts = KrigingConfig(trend_degree=2, starts=1)
    fields = {}
    for nm, (k, n, ym) in laws.items():
        vals = {"log_f": math.log(k) + n * math.log(D_REF), "n": n, "y_max": ym, "ratio": 0.01, "arm": 0.002}
        fields[nm] = {f: Kriging(opts).fit_fixed(u, np.full(len(u), v) + 1e-12 * u[:, 0], np.array([1.0, 1.0]))
                      for f, v in vals.items()}
    sur = SurrogateContact("kriging", Domain(x=(-6e-3, 3e-3), z_r=(0.0, 1.0), fy_max=dict.fromkeys(laws, 3010.0)),
                           fields)
    y = np.array([0.01996, 0.01990, 0.01985])  # medial alone; both; both, deeper
    b = sur.evaluate(np.full(3, -1e-3), y, np.full(3, 0.5))
    for nm in laws:
        assert np.allclose(b.regions[nm][:, 1], fy(nm, y), rtol=1e-8), nm
        assert np.allclose(b.regions[nm][:, 0], 0.01 * fy(nm, y), rtol=1e-8)
    assert b.regions["lateral"][0, 1] == 0.0 and np.allclose(b.fy, fy("medial", y) + fy("lateral", y), rtol=1e-8)
    for load in (100.0, 2500.0):  # below and above the lateral onset's load
        q = (-1e-3, 0.0, 0.0, 0.5, 0.0, 0.0)
        ys = sur.static_y(q, load)
        assert float(sur.evaluate(np.array([q[0]]), np.array([ys]), np.array([q[3]])).fy[0]) == pytest.approx(
            load, rel=1e-12)
        assert float(fy("medial", ys) + fy("lateral", ys)) == pytest.approx(load, rel=1e-7)  # the fields' round-off
