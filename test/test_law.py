"""The planar laws: the log-quadratic law in closed form, its fit, its kernels, its models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize

from knee_contact.config import ConfigError, load_config
from knee_contact.surrogate.evaluate import TAIL_EXPONENT_FLOOR, log_quadratic, log_quadratic_plane
from knee_contact.surrogate.fields import SurrogateError
from knee_contact.surrogate.hertz import fit_hertz, fit_log_quadratic
from knee_contact.surrogate.law import D_REF, PlanarLaw

LOADS = (300.0, 1500.0, 3000.0)
LF = np.log(np.array(LOADS))
DESIGN_LOADS = np.array([10.0, 510.0, 1010.0, 1510.0, 2010.0, 2510.0, 3010.0])


def _g(l1, l2, l3, lg):
    return np.array(log_quadratic(LF, l1, l2, l3, lg))


@pytest.mark.parametrize("seed", range(4))
def test_log_quadratic_partials_are_its_central_differences(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        l1 = rng.uniform(-2.0, 0.0)
        l2 = l1 + rng.uniform(0.3, 1.5)
        l3 = l2 + rng.uniform(0.2, 1.0)
        lg = rng.uniform(l1 - 1.5, l3 + 1.0)
        if min(abs(lg - l1), abs(lg - l3)) < 1e-4:
            continue  # the law's pieces meet there: a one-sided slope
        g, h = _g(l1, l2, l3, lg), 1e-6
        for k, e in enumerate(np.eye(4) * h):  # lg, l1, l2, l3
            fd = (_g(l1 + e[1], l2 + e[2], l3 + e[3], lg + e[0])[0]
                  - _g(l1 - e[1], l2 - e[2], l3 - e[3], lg - e[0])[0]) / (2 * h)
            assert g[1 + k] == pytest.approx(fd, rel=1e-6, abs=1e-7)


def test_log_quadratic_passes_its_reference_loads_and_joins_its_tails():
    """Through (l_k, log F_k); a power law beyond each end with the parabola's end slope (value and
    slope continuous), an end slope below the floor taken as the floor."""
    l1, l2, l3 = -1.0, 0.0, 0.4  # end slopes 1.52 and 1.77: above the floor
    for lk, fk in zip((l1, l2, l3), LOADS, strict=True):
        assert math.exp(_g(l1, l2, l3, lk)[0]) == pytest.approx(fk, rel=1e-13)
    for at in (l1, l3):
        lo, hi = _g(l1, l2, l3, at - 1e-9), _g(l1, l2, l3, at + 1e-9)
        assert lo[0] == pytest.approx(hi[0], abs=1e-8) and lo[1] == pytest.approx(hi[1], rel=1e-6)
    # An upper end slope below the floor: the heaviest reference load barely above the middle one.
    lf = np.log(np.array([300.0, 1500.0, 1501.0]))
    end = log_quadratic(lf, l1, l2, l3, l3 + 0.5)
    assert end[1] == TAIL_EXPONENT_FLOOR and end[0] == pytest.approx(lf[2] + 0.5 * TAIL_EXPONENT_FLOOR, rel=1e-14)
    lgs = np.linspace(l1 - 3.0, l3 + 3.0, 400)
    assert min(log_quadratic(LF, l1, l2, l3, v)[1] for v in lgs) > 0


def test_a_power_law_is_a_log_quadratic_law_with_no_curvature():
    """F = k d^n written through its approaches at the reference loads is the same law everywhere,
    tails included (exponent n > the floor)."""
    k, n = 3e8, 1.7
    l_ref = [math.log((f / k) ** (1 / n) / D_REF) for f in LOADS]
    for lg in np.linspace(l_ref[0] - 2.0, l_ref[2] + 1.0, 25):
        assert math.exp(_g(*l_ref, lg)[0]) == pytest.approx(k * (D_REF * math.exp(lg)) ** n, rel=1e-12)


def _plane(fields, dfields, y):
    out = np.empty(7)
    log_quadratic_plane(*fields, *dfields, y, D_REF, LF, out)
    return out


def test_log_quadratic_plane_derivatives_are_its_central_differences():
    """(dF_x/dx, dF_x/dy, dF_y/dx, dF_y/dy) of fields linear in x_t: y_max, y_lo, y_mid, y_hi, ratio, arm."""
    base = np.array([1e-3, 1e-3 - 20e-6, 1e-3 - 60e-6, 1e-3 - 100e-6, 0.1, 0.01])
    slope = np.array([2e-3, 1e-3, 1.5e-3, 0.5e-3, 0.3, 0.0])

    def at(x, y):
        return _plane(base + slope * x, slope[:5], y)

    for y in (1e-3 - 5e-6, 1e-3 - 40e-6, 1e-3 - 80e-6, 1e-3 - 150e-6):
        o, h = at(0.0, y), 1e-8
        dx, dy = (at(h, y) - at(-h, y)) / (2 * h), (at(0.0, y + h) - at(0.0, y - h)) / (2 * h)
        assert o[5] == pytest.approx(dx[1], rel=1e-6) and o[6] == pytest.approx(dy[1], rel=1e-6)
        assert o[3] == pytest.approx(dx[0], rel=1e-6) and o[4] == pytest.approx(dy[0], rel=1e-6)
        assert o[2] == pytest.approx(0.01 * o[1], rel=1e-14)
    assert np.all(at(0.0, 1e-3 + 1e-9) == 0.0)  # no contact above the onset


def test_fields_out_of_order_give_a_finite_force_rising_in_its_tails():
    """Approaches interpolated out of order (y_mid above y_lo) are spaced to the largest secant
    exponent: a finite force, zero at the onset, rising beyond the reference loads (between them the
    parabola through such points may overshoot: docs/design.md, section 5b)."""
    from knee_contact.surrogate.evaluate import SECANT_EXPONENT_MAX

    fields = (1e-3, 1e-3 - 50e-6, 1e-3 - 40e-6, 1e-3 - 100e-6, 0.0, 0.0)
    d = np.linspace(1e-7, 300e-6, 300)
    f = np.array([_plane(fields, (0.0,) * 5, 1e-3 - v)[1] for v in d])
    assert np.all(np.isfinite(f)) and np.all(f >= 0) and f[-1] > 3000.0
    assert np.all(np.diff(f[d > 100e-6]) > 0) and np.all(np.diff(f[d < 50e-6]) >= 0)
    # The middle load sits at the spacing of the largest secant exponent above the lightest.
    l_mid = math.log(50e-6 / D_REF) + (LF[1] - LF[0]) / SECANT_EXPONENT_MAX
    assert _plane(fields, (0.0,) * 5, 1e-3 - D_REF * math.exp(l_mid))[1] == pytest.approx(1500.0, rel=1e-12)


@pytest.mark.parametrize("l_ref", [(-1.2, -0.1, 0.45), (-0.5, 0.2, 0.9)])
def test_log_quadratic_fit_recovers_an_exact_law(l_ref):
    """Pairs from a log-quadratic law at the design's loads: the fit finds its onset and approaches."""
    law = PlanarLaw("log_quadratic", LOADS)
    y_max = 0.0201
    ys_ref = [y_max - D_REF * math.exp(v) for v in l_ref]
    vals = {"y_max": np.array([y_max]), "y_lo": np.array([ys_ref[0]]), "y_mid": np.array([ys_ref[1]]),
            "y_hi": np.array([ys_ref[2]])}
    y = np.array([optimize.brentq(lambda v, f=f: law.forces(vals, np.array([v]))[0] - f, y_max - 1e-3, y_max,
                                  xtol=1e-16, rtol=1e-15) for f in DESIGN_LOADS])
    fit = fit_log_quadratic(y, DESIGN_LOADS, LOADS, fit_hertz(y, DESIGN_LOADS))
    assert fit.ok, fit.message
    assert fit.rel_rms_residual < 1e-7
    assert fit.y_max == pytest.approx(y_max, abs=1e-10)
    assert np.allclose(fit.y_ref, ys_ref, rtol=0, atol=1e-10)


def test_log_quadratic_fit_of_a_power_law_matches_the_hertz_fit():
    k, n, y_max = 6.5e10, 2.0, 0.0200
    y = y_max - (DESIGN_LOADS / k) ** (1.0 / n)
    hz = fit_hertz(y, DESIGN_LOADS)
    fit = fit_log_quadratic(y, DESIGN_LOADS, LOADS, hz)
    assert fit.ok and fit.rel_rms_residual < 1e-8
    assert np.allclose(fit.y_ref, [y_max - (f / k) ** (1 / n) for f in LOADS], rtol=0, atol=1e-10)


def test_pairs_without_a_hertz_start_fail_the_log_quadratic_fit():
    bad = fit_hertz(np.array([0.02, 0.0199, 0.0198]), np.array([10.0, -5.0, 30.0]))
    fit = fit_log_quadratic(np.array([0.02, 0.0199, 0.0198]), np.array([10.0, -5.0, 30.0]), LOADS, bad)
    assert not fit.ok and "no Hertz start" in fit.message and "positive" in fit.message


def test_law_configuration_is_checked():
    with pytest.raises(ConfigError, match=r"surrogate\.law_loads_n.*within loads_n"):
        load_config(overrides={"surrogate": {"law": "log_quadratic", "law_loads_n": [5.0, 1500.0, 3000.0]}})
    with pytest.raises(ConfigError, match=r"shared_length_scales.*'log_f'.*log_quadratic"):
        load_config(overrides={"surrogate": {"law": "log_quadratic"}})
    with pytest.raises(ConfigError, match=r"surrogate\.law"):
        load_config(overrides={"surrogate": {"law": "cubic"}})
    # The Hertz law ignores the reference loads (a design of other loads keeps working).
    load_config(overrides={"surrogate": {"loads_n": [10.0, 500.0, 1000.0]}})
    with pytest.raises(SurrogateError, match="3 increasing loads"):
        PlanarLaw("log_quadratic", (1500.0, 300.0, 3000.0))


def test_the_default_binding_is_unchanged_by_the_law_keys():
    """A model built before the law keys existed keeps its binding: left out at their defaults."""
    cfg = load_config()
    det = cfg.determining()["surrogate"]
    assert "law" not in det and "law_loads_n" not in det
    other = load_config(overrides={"surrogate": {"law": "log_quadratic", "kriging": {
        "shared_length_scales": [["y_max", "y_lo", "y_mid", "y_hi", "ratio", "arm"]]}}})
    assert other.determining()["surrogate"]["law"] == "log_quadratic"
    assert other.model_hash() != cfg.model_hash()


# --------------------------------------------------------------- a log-quadratic planar model
LQ = {"law": "log_quadratic", "law_loads_n": list(LOADS),
      "kriging": {"starts": 2, "shared_length_scales": [["y_max", "y_lo", "y_mid", "y_hi", "ratio", "arm"]]}}


@pytest.fixture(scope="module")
def lq_model(tmp_path_factory):
    """test_surrogate.py's SMALL design with the log-quadratic law and five loads a point, built
    (in process, once for all test processes): (config, model directory, report, samples)."""
    import pickle

    from conftest import built_once
    from test_surrogate import SMALL

    from knee_contact.surrogate.build import build_surrogate

    over = {**SMALL, "surrogate": {**SMALL["surrogate"], **LQ, "loads_n": [10.0, 760.0, 1510.0, 2260.0, 3010.0]}}

    def build(d):
        rep = build_surrogate(load_config(overrides=over), d / "model", progress=False, in_process=True)
        (d / "report.pickle").write_bytes(pickle.dumps(rep))

    d = built_once(tmp_path_factory, "surrogate-log-quadratic", build)
    out = d / "model"
    return (load_config(overrides=over), out, pickle.loads((d / "report.pickle").read_bytes()),
            np.load(out / "samples.npz", allow_pickle=False))


@pytest.mark.slow  # the first to take lq_model builds it (~40 s)
def test_a_log_quadratic_model_fits_every_point_and_says_its_law(lq_model):
    _, out, report, samples = lq_model
    import json

    meta = json.loads((out / "model.json").read_text())
    assert meta["law"] == {"name": "log_quadratic", "loads_n": list(LOADS)}
    assert meta["fields"] == ["y_max", "y_lo", "y_mid", "y_hi", "ratio", "arm"]
    assert report["failed_fits"] == [] and report["fitted_points"] == 80
    for fam in ("kriging", "polyfourier"):  # the EF at 30 hold-out poses
        assert report["holdout"][fam]["fy_rel_rms"] < 0.05
    for nm in ("medial", "lateral"):
        fit = report["regions"][nm]["log_quadratic_fit"]
        assert 0 <= fit["rel_rms_residual_median"] <= fit["rel_rms_residual_max"] < 0.01
    for nm in ("medial", "lateral"):
        ym, lo, mid, hi = (samples[f"{nm}.field.{k}"] for k in ("y_max", "y_lo", "y_mid", "y_hi"))
        assert np.all(ym > lo) and np.all(lo > mid) and np.all(mid > hi)  # approaches fall with the load
        # Each point's law through its own analyses: the per-point residual is small.
        law = PlanarLaw("log_quadratic", LOADS)
        y, f = samples[f"{nm}.y"], samples[f"{nm}.fy"]
        site = {(a, b): k for k, (a, b) in enumerate(zip(samples[f"{nm}.field.x"], samples[f"{nm}.field.z_r"],
                                                          strict=True))}
        idx = np.array([site[(a, b)] for a, b in zip(samples[f"{nm}.x"], samples[f"{nm}.z_r"], strict=True)])
        pred = law.forces({k: samples[f"{nm}.field.{k}"][idx] for k in ("y_max", "y_lo", "y_mid", "y_hi")}, y)
        assert np.sqrt(np.mean((pred - f) ** 2)) / np.sqrt(np.mean(f**2)) < 0.01


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_a_log_quadratic_model_file_answers_as_its_fit(lq_model, family):
    """Loaded from its files (checked against its configuration), the model answers as the fitted
    fields do through the law; its batch equals its poses one by one; its Jacobian is its central
    differences."""
    from knee_contact.surrogate import load_surrogate
    from knee_contact.surrogate.model import SurrogateContact

    cfg, out, _, _ = lq_model
    s = load_surrogate(out, family, cfg)
    assert isinstance(s, SurrogateContact) and s.law == PlanarLaw("log_quadratic", LOADS)
    rng = np.random.default_rng(5)
    x, zr = rng.uniform(-5e-3, 2e-3, 20), rng.uniform(0.0, 1.0, 20)
    vals = s.field_values(x, zr)
    y = np.max([v["y_max"] for v in vals.values()], axis=0) - rng.uniform(5e-6, 120e-6, 20)
    b = s.evaluate(x, y, zr)
    expect = sum(s.law.forces(v, y) for v in vals.values())
    assert b.fy == pytest.approx(expect, rel=1e-12)
    for i in range(len(x)):
        w = s.wrench((x[i], y[i], 0.0, zr[i], 0.0, 0.0), jacobian=True)
        assert w.total[1] == b.fy[i]  # the same kernel, the same bits
        h = 1e-8
        fx = [s.wrench((x[i] + e, y[i], 0.0, zr[i], 0.0, 0.0)).total[:2] for e in (h, -h)]
        fy = [s.wrench((x[i], y[i] + e, 0.0, zr[i], 0.0, 0.0)).total[:2] for e in (h, -h)]
        scale = abs(b.dfy_dy[i]) * 1e-6 + 1e-3
        assert w.jacobian[1, 0] == pytest.approx((fx[0][1] - fx[1][1]) / (2 * h), abs=scale * 1e3)
        assert w.jacobian[1, 1] == pytest.approx((fy[0][1] - fy[1][1]) / (2 * h), rel=1e-5, abs=scale)
        assert w.jacobian[0, 1] == pytest.approx((fy[0][0] - fy[1][0]) / (2 * h), rel=1e-5, abs=scale)
    # The law is the model's, whatever the configuration's design section says (as every fit option).
    from test_surrogate import SMALL

    assert load_surrogate(out, family, load_config(overrides=SMALL)).law == s.law


def test_the_log_quadratic_fields_share_their_length_scales_where_each_alone_has_them(lq_model):
    """The position fields' joint likelihood has a second basin at short length scales: the
    shared fit finds the first field's own (regression: theta0 and random starts all ended there,
    and the Kriging hold-out error was 55 % on SMALL's design with this law)."""
    from knee_contact.surrogate.fields import Kriging

    cfg, out, _, samples = lq_model
    import json

    theta = json.loads((out / "model.json").read_text())["kriging_theta"]["medial"]["y_max"]
    from knee_contact.surrogate.model import Domain

    meta = json.loads((out / "model.json").read_text())["domain"]
    dom = Domain(x=tuple(meta["x"]), z_r=tuple(meta["z_r"]), fy_max=meta["fy_max"])
    u = dom.scale(samples["medial.field.x"], samples["medial.field.z_r"])
    alone = Kriging(cfg.surrogate.kriging).fit(u, samples["medial.field.y_max"])
    assert np.allclose(np.log(theta), np.log(alone.theta), atol=0.2)


def test_the_log_quadratic_law_needs_five_loads_per_point():
    lq = {"law": "log_quadratic", "kriging": {"shared_length_scales": [list(LQ["kriging"]["shared_length_scales"][0])]}}
    with pytest.raises(ConfigError, match=r"surrogate\.loads_n.*at least 5 loads"):
        load_config(overrides={"surrogate": {**lq, "loads_n": [10.0, 1010.0, 2010.0, 3010.0]}})
    with pytest.raises(ConfigError, match=r"surrogate\.adaptive\.loads_n.*at least 5 loads"):
        load_config(overrides={"surrogate": {**lq, "design": "adaptive"}})  # its default: 3 loads a point
    assert load_config(overrides={"surrogate": lq}).surrogate.law == "log_quadratic"


def test_the_adaptive_designs_leave_one_out_error_is_the_law_through_refitted_fields(lq_model):
    """The adaptive design's weight, per point: F_y of the law with the point left out of every field
    of F_y, against its own analyses; one point refitted by hand without it (the same length scales)
    gives the same error."""
    from knee_contact.surrogate.adaptive import _joint_loo_fy_error
    from knee_contact.surrogate.engine import Result
    from knee_contact.surrogate.fields import Kriging
    from knee_contact.surrogate.fit import fit_planar

    cfg, _, _, smp = lq_model
    pts, nm = smp["design"], "medial"
    rows: dict = {}
    for i in range(len(smp[f"{nm}.x"])):
        key = (float(smp[f"{nm}.x"][i]), float(smp[f"{nm}.z_r"][i]))
        f = {k: float(smp[f"{nm}.{k}"][i]) for k in ("load", "y", "fx", "fy", "mz", "evaluations", "edge_share")}
        rows.setdefault(key, []).append((f["load"], f["y"], f["fx"], f["fy"], 0.0, 0.0, 0.0, f["mz"],
                                         f["evaluations"], f["edge_share"]))
    results = {nm: [Result(rows[(float(x), float(z))]) for x, z in pts]}
    pl = fit_planar(cfg, pts, results, ("kriging",))
    krig, fits = pl.fams["kriging"][nm], pl.points[nm].fits
    err = _joint_loo_fy_error(krig, fits, pl.law)
    assert np.all(np.isfinite(err)) and np.all(err >= 0)  # relative, per load: large at 10 N
    i = 7
    keep = np.arange(len(fits)) != i
    u, names = pl.u[nm], ("y_max", "y_lo", "y_mid", "y_hi")
    left = {k: Kriging(cfg.surrogate.kriging).fit_fixed(u[keep], pl.values[nm][k][keep], krig[k].theta)
            .predict(u[i:i + 1]).repeat(len(fits[i][6])) for k in names}
    arr = fits[i][6]
    pred = pl.law.forces(left, arr[:, 1])
    assert err[i] == pytest.approx(float(np.sqrt(np.mean((pred / arr[:, 3] - 1.0) ** 2))), rel=1e-6)
