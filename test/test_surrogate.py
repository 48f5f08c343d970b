"""Surrogates: Hertz point fits, Kriging, poly-Fourier, the backend and its model files."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest
from scipy.stats import qmc

from knee_contact.config import KrigingConfig, PolyFourierConfig, load_config
from knee_contact.surrogate import FIELDS, Kriging, PolyFourier, SurrogateError, load_surrogate
from knee_contact.surrogate.build import build_surrogate, fit_fields
from knee_contact.surrogate.hertz import fit_hertz
from knee_contact.surrogate.model import D_REF

SMALL = {
    "contact": {"regions": {
        "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [50, 40]},
        "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [50, 40]}}},
    "surrogate": {"points": 40, "loads_n": [10.0, 1010.0, 2010.0, 3010.0], "holdout_poses": 30,
                  "workers": 2, "kriging": {"starts": 2}},
}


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


def test_hertz_fit_reports_bad_data():
    assert not fit_hertz(np.array([0.02, 0.019]), np.array([10.0, 20.0])).ok
    bad = fit_hertz(np.array([0.02, 0.0199, 0.0198]), np.array([10.0, -5.0, 30.0]))
    assert not bad.ok and "positive" in bad.message
    # Force that rises linearly then saturates is no Hertzian curve.
    y = np.linspace(0.0200, 0.0194, 7)
    f = np.array([10.0, 1500, 2900, 3000, 3005, 3008, 3010])
    res = fit_hertz(y, f, max_rel_rms=0.01)
    assert not res.ok and res.message != "ok"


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
def small_model(tmp_path_factory):
    cfg = load_config(overrides=SMALL)
    out = tmp_path_factory.mktemp("model")
    rep = build_surrogate(cfg, out, progress=False)
    return cfg, out, rep


def test_build_reports_analyses_fits_and_holdout(small_model):
    _, out, rep = small_model
    assert rep["static_analyses"] == 40 * 4
    assert rep["failed_fits"] == []
    assert rep["fitted_points"] == 40
    for fam in ("kriging", "polyfourier"):
        h = rep["holdout"][fam]
        assert 0 <= h["fy_rel_rms"] < 1 and 0 <= h["fx_rel_rms"]
        assert set(rep["loo"][fam]) == set(FIELDS)
    samples = np.load(out / "samples.npz", allow_pickle=False)
    assert samples["fy"] == pytest.approx(samples["load"], rel=1e-6)
    meta = json.loads((out / "model.json").read_text())
    assert meta["config_hash"] and meta["versions"]["numpy"] == np.__version__


def test_build_reuses_a_matching_directory_and_rebuilds_on_change(small_model, tmp_path):
    cfg, out, rep = small_model
    again = build_surrogate(cfg, out, progress=False)
    assert again["reused"] and again["static_analyses"] == rep["static_analyses"]
    changed = load_config(overrides={**SMALL, "surrogate": {**SMALL["surrogate"], "points": 30}})
    new = build_surrogate(changed, tmp_path / "m2", progress=False)
    assert not new["reused"] and new["static_analyses"] == 30 * 4


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_backend_jacobian_matches_finite_differences(small_model, family):
    _, out, _ = small_model
    s = load_surrogate(out, family)
    rng = np.random.default_rng(11)
    x = rng.uniform(-5e-3, 2e-3, 30)
    zr = np.radians(rng.uniform(0, 60, 30))
    y = s.field_values(x, zr)["y_max"] - rng.uniform(2e-5, 2e-4, 30)
    b = s.evaluate(x, y, zr)
    h = 1e-8
    px, mx = s.evaluate(x + h, y, zr), s.evaluate(x - h, y, zr)
    py, my = s.evaluate(x, y + h, zr), s.evaluate(x, y - h, zr)
    for ana, num in ((b.dfy_dx, (px.fy - mx.fy) / (2 * h)), (b.dfx_dx, (px.fx - mx.fx) / (2 * h)),
                     (b.dfy_dy, (py.fy - my.fy) / (2 * h)), (b.dfx_dy, (py.fx - my.fx) / (2 * h))):
        assert np.allclose(ana, num, rtol=1e-4, atol=1e-3 * np.abs(b.dfy_dy).max() * 1e-3)
    # The scalar hot path gives the batch's numbers.
    one = np.array([s.force(a, c, d) for a, c, d in zip(x, y, zr, strict=True)])
    ref = np.stack([b.fx, b.fy, b.mz, b.dfx_dx, b.dfx_dy, b.dfy_dx, b.dfy_dy], axis=1)
    assert np.allclose(one, ref, rtol=1e-9, atol=1e-9)


def test_backend_zero_out_of_contact_and_domain_flag(small_model):
    _, out, _ = small_model
    s = load_surrogate(out, "kriging")
    x, zr = np.array([0.0, 0.0, 0.05]), np.radians([30.0, 30.0, 30.0])
    ymax = s.field_values(x, zr)["y_max"]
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
    """The backend's two evaluation paths (vectorised stack, scalar hot path) against the
    field classes' own predict and predict_gradient, at poses in and out of the domain."""
    _, out, _ = small_model
    s = load_surrogate(out, family)
    rng = np.random.default_rng(5)
    x = rng.uniform(-7e-3, 4e-3, 40)
    zr = np.radians(rng.uniform(-5.0, 65.0, 40))
    u = s.domain.scale(x, zr)
    pred = {f: s.fields[f].predict(u) for f in FIELDS}
    grad = {f: s.fields[f].predict_gradient(u)[:, 0] for f in FIELDS}
    batch = s.field_values(x, zr)
    _, dvals = s._stack(u)  # the batched stack's d/du (its values are field_values')
    for i, f in enumerate(FIELDS):
        tol = 1e-12 * max(1.0, float(np.max(np.abs(pred[f]))))
        assert np.max(np.abs(batch[f] - pred[f])) < tol, f
        assert np.max(np.abs(dvals[:, i] - grad[f])) < 1e-12 * max(1.0, float(np.max(np.abs(grad[f])))), f
    for j in range(len(x)):
        one, done = s._stack.single(float(u[j, 0]), float(u[j, 1]))  # the scalar path of force()
        for i, f in enumerate(FIELDS):
            assert abs(one[i] - pred[f][j]) < 1e-12 * max(1.0, abs(pred[f][j])), (f, j)
            assert abs(done[i] - grad[f][j]) < 1e-12 * max(1.0, abs(grad[f][j])), (f, j)
    # And the loads built on them: F_y = exp(log_f) (d / d_ref)^n, F_x = ratio F_y, M_z = arm F_y.
    y = pred["y_max"] - rng.uniform(1e-5, 2e-4, len(x))
    fy = np.exp(pred["log_f"]) * ((pred["y_max"] - y) / D_REF) ** pred["n"]
    b = s.evaluate(x, y, zr)
    one = np.array([s.force(a, c, e) for a, c, e in zip(x, y, zr, strict=True)])
    for got in (b.fy, one[:, 1]):  # exp and log in another order: round-off of ~1e-12 relative
        assert np.allclose(got, fy, rtol=1e-10, atol=0)
    assert np.allclose(one[:, 0], pred["ratio"] * fy, rtol=1e-10) and np.allclose(b.mz, pred["arm"] * fy, rtol=1e-10)


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_loaded_model_equals_a_fresh_fit_of_its_samples(small_model, family):
    """What is read back from the model files is what fitting the stored point values gives."""
    cfg, out, _ = small_model
    s = load_surrogate(out, family)
    smp = np.load(out / "samples.npz", allow_pickle=False)
    u0 = s.domain.scale(smp["field.x"], smp["field.z_r"])
    values = {f: smp[f"field.{f}"] for f in FIELDS}
    fresh = fit_fields(u0, values, cfg)[family]
    p = np.random.default_rng(8).uniform(-1.0, 1.0, (25, 2))
    for f in FIELDS:
        assert np.max(np.abs(s.fields[f].predict(p) - fresh[f].predict(p))) <= 1e-12 * np.max(np.abs(values[f])), f
        if family == "kriging":  # nugget 1e-10: Kriging reproduces its training values
            assert np.max(np.abs(s.fields[f].predict(u0) - values[f])) < 1e-7 * np.ptp(values[f]), f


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


def _copy(out, tmp_path):
    import shutil

    dst = tmp_path / "m"
    shutil.copytree(out, dst)
    return dst


def test_tampered_array_is_refused(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    arrays = dict(np.load(m / "kriging.npz"))
    arrays["y_max.beta"] = arrays["y_max.beta"] * 1.01
    np.savez(m / "kriging.npz", **arrays)
    with pytest.raises(SurrogateError, match="SHA-256"):
        load_surrogate(m, "kriging")


def _rehash(m, family: str) -> None:
    """Record the SHA-256 of an edited array file in model.json, as a careful attacker would."""
    import hashlib

    meta = json.loads((m / "model.json").read_text())
    meta["files"][family]["sha256"] = hashlib.sha256((m / f"{family}.npz").read_bytes()).hexdigest()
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


@pytest.mark.parametrize("edit,match", [
    (lambda d: d.update(version=99), "format version 99"),
    (lambda d: d.update(format="other"), "is not a knee_contact.surrogate file"),
    (lambda d: d.pop("domain"), "lacks 'domain'"),
    (lambda d: d["domain"].update(x=[0.01, -0.01]), "malformed"),
])
def test_bad_metadata_is_refused(small_model, tmp_path, edit, match):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    meta = json.loads((m / "model.json").read_text())
    edit(meta)
    (m / "model.json").write_text(json.dumps(meta))
    with pytest.raises(SurrogateError, match=match):
        load_surrogate(m, "kriging")


def test_wrong_shape_with_a_matching_hash_is_refused(small_model, tmp_path):
    _, out, _ = small_model
    m = _copy(out, tmp_path)
    arrays = dict(np.load(m / "kriging.npz"))
    arrays["n.gamma"] = arrays["n.gamma"][:-1]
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


def test_cli_build_and_surrogate_loads(cli, tmp_path):
    cfg = tmp_path / "small.yaml"
    import yaml

    cfg.write_text(yaml.safe_dump(SMALL))
    r = cli("build-surrogate", "--config", str(cfg), "--out", str(tmp_path / "m"), "--json")
    assert r.code == 0, r.err
    rep = r.json()
    assert rep["static_analyses"] == 160 and "kriging" in rep["holdout"] and rep["wall_s"] > 0
    r = cli("loads", "--backend", "kriging", "--model", str(tmp_path / "m"), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30", "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert {"fx", "fy", "mz", "dfy_dy", "in_domain"} <= set(d) and d["fy"] > 0 and d["in_domain"]
    r = cli("loads", "--backend", "polyfourier", "--x-mm", "0", "--y-mm", "19.9", "--flexion-deg", "30")
    assert r.code == 2 and "needs --model" in r.err
    r = cli("loads", "--backend", "kriging", "--model", str(tmp_path), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30")
    assert r.code == 2 and "no model.json" in r.err and "Traceback" not in r.err
