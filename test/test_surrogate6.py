"""The six-DOF surrogate: per-condyle Hertz fields over the condyle's own pose (a small model)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from knee_contact.backends import insert_width, make_backend, run_gait
from knee_contact.config import load_config
from knee_contact.dynamics import GaitSimulation
from knee_contact.errors import KneeContactError, ModelMismatchError
from knee_contact.pose import rotation_matrix
from knee_contact.surrogate import load_surrogate
from knee_contact.surrogate.adaptive import choose_batch, loo_residuals
from knee_contact.surrogate.build import build_surrogate
from knee_contact.surrogate.design import region_centres
from knee_contact.surrogate.engine import Task
from knee_contact.surrogate.fields import Kriging, PolyFourier, SurrogateError
from knee_contact.surrogate.model import content_hash
from knee_contact.surrogate.six import CONDYLE_FIELDS, CONDYLE_STEP_AXES, Condyle, Surrogate6, condyle_inputs

# A small design (quadratic trend, 60 poses, ~17 % hold-out error): cheap, and enough for the
# properties below and a stable 3D cycle.
SMALL6 = {"surrogate6": {"design": "lhs", "points": 60, "kriging": {"trend_degree": 2, "starts": 1},
                         "holdout_poses": 20},
          "surrogate": {"workers": 1}}


@pytest.fixture(scope="module")
def small6(tmp_path_factory):
    out = tmp_path_factory.mktemp("six") / "model"
    cfg = load_config(overrides=SMALL6)
    rep = build_surrogate(cfg, out, dof=6, progress=False, in_process=True)
    return cfg, out, rep, load_surrogate(out, "kriging", cfg)


@pytest.fixture(scope="module", params=["kriging", "polyfourier"])
def sur6(request, small6):
    """The small model's surrogate of each family (one build holds both)."""
    cfg, out, _, _ = small6
    return load_surrogate(out, request.param, cfg)


def _poses(n: int, seed: int, sur) -> np.ndarray:
    """Random poses of the design box, y_t where the condyles carry 300-2500 N together."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(sur.domain.lo), np.array(sur.domain.hi)
    q = np.zeros((n, 6))
    q[:, [0, 2, 3, 4, 5]] = rng.uniform(lo, hi, (n, 5))
    for p in q:
        p[1] = sur.static_y(tuple(p), float(rng.uniform(300.0, 2500.0)))
    return q


def test_condyle_reference_point_is_the_rotated_flexion_axis_point():
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform([-5e-3, 0.01, -2e-3, -0.5, -0.2, -0.5], [5e-3, 0.03, 2e-3, 1.5, 0.2, 0.5])
        for zc in (-0.021, 0.019):
            c = rotation_matrix(q[3], q[4], q[5]) @ np.array([0.0, 0.0, zc]) + q[:3]
            s, cy = condyle_inputs(q, zc)
            assert s[0, 0] == pytest.approx(c[0], abs=1e-15) and cy[0] == pytest.approx(c[1], abs=1e-15)
            assert s[0, 1] + zc == pytest.approx(c[2], abs=1e-15)
            assert tuple(s[0, 2:]) == (q[3], q[4], q[5])


def test_build_report_counts_and_holdout(small6):
    _, out, rep, sur = small6
    assert rep["dof"] == 6 and rep["design"] == "lhs"
    assert rep["static_analyses"] == 60 * 2 * 4 and rep["resumed_analyses"] == 0
    assert rep["holdout_analyses"] == 40 and set(rep["holdout"]) >= {"medial", "lateral", "fy_rel_rms_max"}
    meta = json.loads((out / "model.json").read_text())
    assert meta["dof"] == 6 and meta["fields"][0] == "log_f" and set(meta["condyles"]) == {"medial", "lateral"}
    assert sur.names == ("medial", "lateral")


def test_hot_path_equals_the_batch_and_its_jacobian_the_derivative(sur6):
    sur = sur6
    q = _poses(12, 5, sur)
    b = sur.evaluate(q)
    for i in range(len(q)):
        a = sur.wrench(tuple(q[i]), jacobian=True, detail=False)
        w, j = a.total, a.jacobian
        assert np.allclose(w, b.total[i], rtol=1e-12, atol=1e-9)
        assert np.allclose(j, b.jacobian[i], rtol=1e-10, atol=1e-6 * np.abs(j).max())
        steps = (1e-7, 1e-7, 1e-7, 1e-5, 1e-5, 1e-5)
        num = np.zeros((6, 6))
        for k, h in enumerate(steps):
            qp, qm = q[i].copy(), q[i].copy()
            qp[k] += h
            qm[k] -= h
            num[:, k] = (sur.wrench(tuple(qp)).total - sur.wrench(tuple(qm)).total) / (2 * h)
        if b.total[i, 1] > 50:
            assert np.abs(num - j).max() <= 1e-5 * np.abs(j).max()


def test_regions_sum_to_the_total_and_fy_is_the_hertz_form(small6, sur6):
    sur = sur6
    q = _poses(20, 6, sur)
    b = sur.evaluate(q)
    assert np.allclose(sum(b.regions.values()), b.total, rtol=1e-13, atol=1e-9)
    # Along y_t the axial force of a condyle grows as a power of the approach: log F vs log d linear.
    zc = region_centres(small6[0])["medial"]
    k = sur.names.index("medial")
    val = sur._kernel(q[:1], False).val.copy()
    onset = val[0, k, 2] + zc * math.sin(q[0, 4])
    ys = onset - np.array([2e-5, 5e-5, 1e-4])
    qq = np.repeat(q[:1], 3, axis=0)
    qq[:, 1] = ys
    f = sur.evaluate(qq).regions["medial"][:, 1]
    assert np.log(f[2] / f[0]) / np.log(5.0) == pytest.approx(val[0, k, 1], rel=1e-10)


def test_design_points_are_reproduced(small6):
    """At its own static analyses (adduction included) a condyle's F_y is the EF's, up to the
    Hertz fit's residual: the Kriging fields interpolate the fitted values."""
    _, out, _, sur = small6
    recs = [json.loads(ln) for ln in (out / "analyses.jsonl").read_text().splitlines()[1:]]
    design = [r for r in recs if len(r["loads"]) == 4]
    assert len(design) == 120
    for r in design[::7]:
        t = Task.from_record(r)
        q = np.array([[t.x, row[1], t.z, t.z_r, t.adduction, t.rotation] for row in r["rows"]])
        f = sur.evaluate(q).regions[t.region][:, 1]
        ref = np.array([row[3] for row in r["rows"]])
        assert np.abs(f[1:] / ref[1:] - 1).max() < 0.02


def test_static_y_inverts_the_axial_force(sur6):
    sur = sur6
    for i, q in enumerate(_poses(6, 7, sur)):
        load = 300.0 + 500.0 * i
        y = sur.static_y(tuple(q), load)
        qq = q.copy()
        qq[1] = y
        assert sur.wrench(tuple(qq)).total[1] == pytest.approx(load, rel=1e-9)
        qq[1] = y + 1e-6
        assert sur.wrench(tuple(qq)).total[1] < load  # higher up, less load


def test_out_of_box_and_overload_are_flagged(sur6):
    sur = sur6
    q = _poses(3, 8, sur)
    assert sur.evaluate(q).in_domain.all()
    far = q.copy()
    far[0, 4] = sur.domain.hi[3] + 0.01  # adduction beyond the box
    far[1, 1] -= 3e-4  # a penetration far beyond the sampled loads
    inside = sur.evaluate(far).in_domain
    assert list(inside) == [False, False, True]


def test_model_files_are_checked(small6, tmp_path):
    cfg, out, _, sur = small6
    # One loader for either DOF and family: the model's metadata says which DOF.
    assert isinstance(sur, Surrogate6) and sur.dof == 6 and sur.family == "kriging"
    assert load_surrogate(out, "polyfourier", cfg).family == "polyfourier"
    other = load_config(overrides={**SMALL6, "surrogate6": {**SMALL6["surrogate6"], "seed": 1}})
    assert load_surrogate(out, "kriging", other).binding_hash == sur.binding_hash  # the design is the model's own
    other = load_config(overrides={**SMALL6, "contact": {**SMALL6.get("contact", {}), "poisson_ratio": 0.4}})
    with pytest.raises(ModelMismatchError, match=r"contact differs \(first at contact.poisson_ratio\)"):
        load_surrogate(out, "kriging", other)
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    data = bytearray((bad / "kriging.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "kriging.npz").write_bytes(bytes(data))
    with pytest.raises(SurrogateError, match="SHA-256"):
        load_surrogate(bad, "kriging", cfg)
    again = load_surrogate(out, "kriging", cfg)
    q = _poses(5, 9, sur)
    assert np.array_equal(again.evaluate(q).total, sur.evaluate(q).total)
    # A model built before the six-DOF poly-Fourier: refused by name, and rebuilt from its journal.
    old = tmp_path / "old"
    shutil.copytree(out, old)
    meta = json.loads((old / "model.json").read_text())
    del meta["files"]["polyfourier"]
    (old / "polyfourier.npz").unlink()
    meta["content_hash"] = content_hash(meta)
    (old / "model.json").write_text(json.dumps(meta))
    assert load_surrogate(old, "kriging", cfg).family == "kriging"
    with pytest.raises(SurrogateError, match=r"has none \(built before the six-DOF polyfourier family\); rebuild"):
        load_surrogate(old, "polyfourier", cfg)
    rep = build_surrogate(cfg, old, dof=6, progress=False, in_process=True)
    assert not rep["reused"] and rep["static_analyses"] == 0
    assert np.array_equal(load_surrogate(old, "polyfourier", cfg).evaluate(q).total,
                          load_surrogate(out, "polyfourier", cfg).evaluate(q).total)


def test_a_rerun_reuses_and_a_rebuild_resumes_from_the_journal(small6, tmp_path):
    cfg, out, rep, _ = small6
    assert build_surrogate(cfg, out, dof=6, progress=False, in_process=True)["reused"] is True
    import shutil

    copy = tmp_path / "m"
    shutil.copytree(out, copy)
    (copy / "model.json").unlink()  # as if killed after every analysis, before the fit
    again = build_surrogate(cfg, copy, dof=6, progress=False, in_process=True)
    assert again["static_analyses"] == 0 and again["resumed_analyses"] == rep["static_analyses"]
    assert again["holdout"]["medial"]["fy_rel_rms"] == pytest.approx(rep["holdout"]["medial"]["fy_rel_rms"],
                                                                     rel=1e-12)


def test_fast_leave_one_out_equals_refits():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (50, 5))
    ys = [np.sin(2 * x[:, 0]) + x[:, 1] ** 2 * x[:, 2], np.cos(x[:, 3] + x[:, 4])]
    opts = dataclasses.replace(load_config().surrogate6.kriging.options(), trend_degree=1, starts=1)
    models = Kriging.fit_shared(x, ys, opts)
    for m, r in zip(models, loo_residuals(models), strict=True):
        assert np.allclose(r, m.leave_one_out(), rtol=1e-6, atol=1e-9)


def test_batch_choice_spreads_and_starts_at_the_largest_score():
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (30, 5))
    opts = dataclasses.replace(load_config().surrogate6.kriging.options(), trend_degree=1, starts=1)
    (model,) = Kriging.fit_shared(x, [np.sin(x @ np.arange(1, 6))], opts)
    cand = rng.uniform(-1, 1, (500, 5))
    loo = np.ones(len(x))
    pick = choose_batch(model, loo, cand, 10)
    assert len(set(pick)) == 10
    var = np.array([model.predict_variance(c[None])[0] for c in cand])
    assert pick[0] == int(np.argmax(var))
    d = np.sqrt(((cand[pick][:, None] - cand[pick][None]) ** 2).sum(-1))
    assert d[np.triu_indices(10, 1)].min() > 0.2


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_the_3d_cycle_runs_on_the_surrogate_and_its_planar_restriction(small6, family):
    cfg, out, _, _ = small6
    cfg6 = cfg.with_dof(6)
    backend = make_backend(cfg6, family, out)
    traj = GaitSimulation(backend, run_gait(cfg6), cfg6.dynamics, insert_width(cfg6)).run()
    assert traj.dof == 6 and set(traj.regions) == {"medial", "lateral"}
    assert np.allclose(traj.regions["medial"] + traj.regions["lateral"],
                       np.stack([traj.fx, traj.fy, traj.fz, traj.mx, traj.my, traj.mz], axis=1), atol=1e-9)
    stance = traj.t <= 0.6 * traj.t[-1]
    share = traj.regions["medial"][stance, 1].sum() / traj.fy[stance].sum()
    assert 0.55 < share < 0.72  # the 0.07 w medial load line (the EF cycle: 63 %)
    w = backend.wrench((1e-3, 0.0199, 0.0, 0.4, 0.0, 0.0), jacobian=True)
    assert np.array_equal(w.total, backend.s.wrench((1e-3, 0.0199, 0.0, 0.4, 0.0, 0.0), detail=False).total)
    assert w.in_domain in (True, False) and set(w.regions) == {"medial", "lateral"}
    assert np.array_equal(w.regions["medial"].total + w.regions["lateral"].total, w.total)
    with pytest.raises(KneeContactError, match="rotation"):
        backend.wrench((0.0, 0.02, 0.0, 0.3, 0.0, math.radians(40)))
    # the hot path: the compiled kernel tests the pose box, the message names the coordinate
    for detail in (False, True):
        with pytest.raises(KneeContactError, match="rotation"):
            backend.wrench((0.0, 0.02, 0.0, 0.3, 0.0, math.radians(40)), jacobian=not detail, detail=detail)
        with pytest.raises(KneeContactError, match="adduction"):
            backend.wrench((0.0, 0.02, 0.0, 0.3, math.nan, 0.0), detail=detail)
    assert np.array_equal(backend.wrench((1e-3, 0.0199, 0.0, 0.4, 0.0, 0.0), detail=False).total, w.total)
    # without limits (the surrogate's own answers and batches) a NaN pose is evaluated, to no contact,
    # and the batch's other poses are its poses one by one
    good, bad = (1e-3, 0.0199, 0.0, 0.4, 0.0, 0.0), (1e-3, 0.0199, 0.0, 0.4, math.nan, 0.0)
    two = backend.s.evaluate(np.array([good, bad]), jacobian=False)
    assert np.array_equal(two.total[0], w.total) and np.array_equal(two.total[1], np.zeros(6))
    assert np.array_equal(backend.s.wrench(bad, detail=False).total, np.zeros(6))


def test_cli_builds_and_answers_in_six_dof(cli, small6, tmp_path):
    _, out, _, sur = small6
    f = tmp_path / "c.yaml"
    f.write_text(json.dumps(SMALL6))
    r = cli("loads", "--backend", "kriging", "--model", str(out), "--config", str(f), "--x-mm", "-1", "--y-mm",
            "20.05", "--flexion-deg", "20", "--z-mm", "0.3", "--adduction-deg", "0.1", "--rotation-deg", "-2",
            "--json")
    assert r.code == 0, r.err
    d = r.json()
    q = (-1e-3, 0.02005, 0.3e-3, math.radians(20), math.radians(0.1), math.radians(-2))
    assert d["force"] == pytest.approx(sur.evaluate(np.array([q])).total[0, :3].tolist(), rel=1e-12)
    assert d["in_domain"] is True and set(d["regions"]) == {"medial", "lateral"}
    r = cli("loads", "--backend", "polyfourier", "--model", str(out), "--config", str(f), "--x-mm", "-1", "--y-mm",
            "20.05", "--flexion-deg", "20", "--z-mm", "0.3", "--adduction-deg", "0.1", "--rotation-deg", "-2",
            "--json")
    assert r.code == 0, r.err
    assert r.json()["force"] == pytest.approx(
        load_surrogate(out, "polyfourier", small6[0]).evaluate(np.array([q])).total[0, :3].tolist(), rel=1e-12)
    r = cli("build-surrogate", "--dof", "6", "--out", str(out), "--config", str(f), "--json")
    assert r.code == 0, r.err
    assert r.json()["reused"] is True


@pytest.mark.slow
def test_adaptive_design_spends_its_budget_once_and_resumes(tmp_path):
    budget = 2 * 3 * (30 + 2 * 8)  # both condyles, 3 loads: the initial 30 poses and two batches of 8
    cfg = load_config(overrides={"surrogate6": {
        "design": "adaptive", "kriging": {"trend_degree": 1, "starts": 1}, "holdout_poses": 15,
        "adaptive": {"initial_points": 30, "batch_points": 8, "max_analyses": budget, "tolerance_fy_rel": 1e-6,
                     "candidates": 300, "compare_lhs": False}}, "surrogate": {"workers": 1}})
    out = tmp_path / "m"
    rep = build_surrogate(cfg, out, dof=6, progress=False, in_process=True)
    assert rep["design"] == "adaptive" and rep["adaptive"]["stopped_by"] == {"medial": "budget", "lateral": "budget"}
    assert rep["design_analyses"] == budget == rep["static_analyses"]
    assert rep["adaptive"]["points"] == {"medial": 46, "lateral": 46}
    curve = json.loads((out / "learning_curve.json").read_text())["adaptive"]
    assert [n for n, _ in curve] == [180, 228, 276] and (out / "learning_curve.png").stat().st_size > 5000
    # Each analysis once in the journal; a rebuild from it computes none and chooses the same batches.
    recs = [json.loads(ln) for ln in (out / "analyses.jsonl").read_text().splitlines()[1:]]
    keys = [Task.from_record(r).key for r in recs]
    assert len(keys) == len(set(keys)) == budget // 3 + 2 * 15
    (out / "model.json").unlink()
    again = build_surrogate(cfg, out, dof=6, progress=False, in_process=True)
    assert again["static_analyses"] == 0 and again["resumed_analyses"] == budget
    assert again["holdout"]["fy_rel_rms_max"] == pytest.approx(rep["holdout"]["fy_rel_rms_max"], rel=1e-12)


def test_without_the_jacobian_the_wrench_is_the_same_to_the_bit(small6, default_model):
    """The right-hand side of the 3D cycle asks for no Jacobian; the integrator then sees the
    same wrench it would have seen with one (both backends)."""
    sur = small6[3]
    q = _poses(10, 11, sur)
    b, bj = sur.evaluate(q, jacobian=False), sur.evaluate(q)
    assert b.jacobian is None and np.array_equal(b.total, bj.total)
    for p in q:
        a = sur.wrench(tuple(p), jacobian=False, detail=False)
        assert a.jacobian is None and np.array_equal(a.total, sur.wrench(tuple(p), jacobian=True).total)
        a, c = default_model.wrench(tuple(p), jacobian=False), default_model.wrench(tuple(p), jacobian=True)
        assert np.array_equal(a.force, c.force) and np.array_equal(a.moment, c.moment)


def test_polyfourier_kernel_equals_the_fields_own_evaluation(small6):
    """The compiled six-DOF poly-Fourier kernel (its tables of A + w B and their derivatives)
    against each field's numpy model (:meth:`PolyFourier.predict`, ``predict_gradient``), in both
    forms: the stored fields (blended) and global-form fields fitted to the same samples."""
    cfg, out, _, _ = small6
    blended = load_surrogate(out, "polyfourier", cfg)
    samples = np.load(out / "samples.npz")
    glob = {}
    for nm, cd in blended.condyles.items():
        u = (samples[f"{nm}.inputs"] - cd.centre) / cd.half
        models = PolyFourier.fit_many(u, [samples[f"{nm}.field.{f}"] for f in CONDYLE_FIELDS],
                                      dataclasses.replace(cfg.surrogate6.polyfourier, transition="none"),
                                      step_axes=CONDYLE_STEP_AXES)
        glob[nm] = Condyle(cd.z_c, tuple(models), cd.centre, cd.half)
    rng = np.random.default_rng(12)
    q = np.zeros((8, 6))
    q[:, [0, 2, 3, 4, 5]] = rng.uniform(blended.domain.lo, blended.domain.hi, (8, 5))
    q[:, 1] = 0.02
    for sur, form in ((blended, "blended"), (Surrogate6(blended.domain, glob), "global")):
        assert sur.family == "polyfourier"
        assert form in {m.form for cd in sur.condyles.values() for m in cd.models}
        out = sur._kernel(q, True)
        val, grad = out.val, out.grad
        for k, cd in enumerate(sur.condyles.values()):
            u = (condyle_inputs(q, cd.z_c)[0] - cd.centre) / cd.half
            for f, m in enumerate(cd.models):
                ref, gref = m.predict(u), m.predict_gradient(u) / cd.half
                assert np.allclose(val[:, k, f], ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())
                assert np.allclose(grad[:, k, f], gref, rtol=1e-9, atol=1e-9 * np.abs(gref).max())
