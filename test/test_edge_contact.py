"""Contact at a region's edge is never silent (docs/design.md, sections 4 and 5).

* EF: a rigid sphere on a flat layer with a small region whose boundary the patch crosses. The
  share of the region's force on its boundary ring equals an independent sum (the sphere's own
  penetration, the ring found from the cell centres), grows as the patch runs off, and is
  flagged above ``contact.edge_share`` only.
* The surrogate's design: points whose static analysis has edge contact are reported and not
  fitted; the surrogate's answers near them are out of its domain (against a brute-force
  nearest-neighbour rule written here), and the run info counts them.
* The CLI: ``loads --json`` and ``simulate --json`` carry the flags.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from knee_contact.config import ContactConfig, RegionConfig, load_config
from knee_contact.ef import EFModel, ef_model_from_config
from knee_contact.errors import ConfigError
from knee_contact.geometry import FlatInsert, SphereFemur
from knee_contact.surrogate.engine import Result
from knee_contact.surrogate.model import EdgeLimits

R = 0.02  # sphere radius, m
DEPTH = 1e-4  # sphere penetration, m: a patch of radius sqrt(2 R d) = 2 mm
HALF = 3.0  # half-width of the square region, mm
CELLS = 40  # 0.15 mm cells


def _sphere_model(edge_share: float = 0.01, ring: int = 1, quadrature: str = "centroid") -> EFModel:
    cc = ContactConfig(quadrature=quadrature, edge_share=edge_share, edge_ring_cells=ring,
                       regions={"pad": RegionConfig(x_mm=(-HALF, HALF), z_mm=(-HALF, HALF), cells=(CELLS, CELLS))})
    return EFModel(SphereFemur(R), FlatInsert(), cc)


def _independent_share(x_t: float, ring: int) -> tuple[float, float]:
    """(share of the normal force on the outermost ``ring`` cells, total force) of the sphere at
    x_t with the centroid rule, written out: the penetration of the sphere below the plane at
    each cell centre, K d / h, and the ring from the centres' distance to the boundary."""
    cc = ContactConfig()
    step = 2 * HALF * 1e-3 / CELLS
    c = -HALF * 1e-3 + step * (np.arange(CELLS) + 0.5)
    xx, zz = np.meshgrid(c, c, indexing="ij")
    r2 = (xx - x_t) ** 2 + zz**2
    d = np.sqrt(np.maximum(R**2 - r2, 0.0)) - (R - DEPTH)
    f = cc.aggregate_modulus / cc.layer_thickness * np.maximum(d, 0.0) * step * step
    edge_dist = np.minimum(HALF * 1e-3 - np.abs(xx), HALF * 1e-3 - np.abs(zz))
    in_ring = edge_dist < ring * step
    return float(f[in_ring].sum() / f.sum()), float(f.sum())


def test_a_patch_well_inside_is_not_flagged():
    m = _sphere_model()
    for w in (m.wrench((0.0, R - DEPTH, 0.0, 0.0, 0.0, 0.0)), m.wrench((0.5e-3, R - DEPTH, 0.0, 0.0, 0.0, 0.0))):
        r = w.regions["pad"]
        assert r.force[1] > 100 and r.edge_share == 0.0 and not r.edge_contact and not w.edge_contact
    assert m.loads(0.0, R - DEPTH, 0.0).to_dict()["regions"]["pad"]["edge_contact"] is False


@pytest.mark.parametrize("ring", [1, 3])
@pytest.mark.parametrize("x_mm", [1.5, 2.5, 4.0])
def test_edge_share_equals_an_independent_sum(ring, x_mm):
    m = _sphere_model(ring=ring)
    ref, f_ref = _independent_share(x_mm * 1e-3, ring)
    w = m.wrench((x_mm * 1e-3, R - DEPTH, 0.0, 0.0, 0.0, 0.0))
    planar = m.loads(x_mm * 1e-3, R - DEPTH, 0.0)
    assert w.regions["pad"].force[1] == pytest.approx(f_ref, rel=1e-4)  # the same integrand
    assert w.regions["pad"].edge_share == pytest.approx(ref, rel=1e-4)
    assert planar.regions["pad"].edge_share == w.regions["pad"].edge_share  # one sum, both interfaces
    assert w.regions["pad"].edge_contact == planar.regions["pad"].edge_contact == (ref > 0.01)


def test_share_grows_as_the_patch_runs_off_and_flags_above_the_threshold():
    m, loose = _sphere_model(quadrature="cell_x"), _sphere_model(edge_share=0.05, quadrature="cell_x")
    xs = np.linspace(0.0, 4.5, 19) * 1e-3
    shares, forces = [], []
    for x in xs:
        r = m.wrench((float(x), R - DEPTH, 0.0, 0.0, 0.0, 0.0)).regions["pad"]
        shares.append(r.edge_share)
        forces.append(r.force[1])
        assert r.edge_contact == (r.edge_share > 0.01)
        assert loose.wrench((float(x), R - DEPTH, 0.0, 0.0, 0.0, 0.0)).regions["pad"].edge_contact == \
            (r.edge_share > 0.05)
    shares, forces = np.array(shares), np.array(forces)
    assert shares[0] == 0.0 and shares[-1] > 0.3
    assert np.all(np.diff(shares) >= 0)
    assert np.all(np.diff(shares[shares > 0]) > 0)  # strictly, once the patch reaches the ring
    # The whole patch's force: the closed form (test_ef_closed_form.py) within the grid's error,
    # where the patch is inside; what a pose has less is cut off by the boundary.
    cc = m.contact
    whole = math.pi * cc.aggregate_modulus / cc.layer_thickness * (R * DEPTH**2 - DEPTH**3 / 3)
    inside = forces[shares == 0]
    assert np.all(np.abs(inside / whole - 1) < 2e-3) and np.ptp(inside) < 1e-5 * whole
    lost = 1.0 - forces / inside.mean()
    assert np.all(shares[lost > 2e-3] > 0.01)  # every pose that loses 0.2 % is flagged...
    assert np.any((shares > 0) & (lost < 1e-4))  # ...and the ring sees the patch before it loses any


def test_edge_keys_are_validated_and_stay_out_of_old_bindings():
    with pytest.raises(ConfigError, match=r"contact\.edge_share.*1\.5"):
        load_config(overrides={"contact": {"edge_share": 1.5}})
    with pytest.raises(ConfigError, match=r"contact\.edge_ring_cells.*region 'medial'"):
        load_config(overrides={"contact": {"edge_ring_cells": 50}})
    cfg = load_config()
    assert "edge_share" not in cfg.determining()["contact"]  # models built before the keys keep their hash
    other = load_config(overrides={"contact": {"edge_share": 0.02}})
    assert other.determining()["contact"]["edge_share"] == 0.02 and other.model_hash() != cfg.model_hash()


# --------------------------------------------------------------------- the parametric implant, cut
# The regions end at x = 13 mm: poses of the design box at low flexion and anterior x_t put the
# patch on that edge (the default regions, to 26 mm, see no edge contact over the design).
CUT = {"contact": {"regions": {
    "medial": {"x_mm": [-26.0, 13.0], "z_mm": [-34.0, -8.0], "cells": [50, 40]},
    "lateral": {"x_mm": [-26.0, 13.0], "z_mm": [8.0, 34.0], "cells": [50, 40]}}},
    "surrogate": {"points": 40, "loads_n": [10.0, 1010.0, 2010.0, 3010.0], "holdout_poses": 12, "workers": 1,
                  "kriging": {"starts": 1}},
    "dynamics": {"cycle_s": 0.5}}
CUT_POSE = (1.62, 1.3)  # x_t mm, flexion deg: the medial patch is cut at every load


@pytest.fixture(scope="module")
def cut_model(tmp_path_factory):
    from knee_contact.surrogate.build import build_surrogate

    d = tmp_path_factory.mktemp("edge")
    (d / "cut.yaml").write_text(yaml.safe_dump(CUT))
    cfg = load_config(d / "cut.yaml")
    rep = build_surrogate(cfg, d / "model", progress=False, in_process=True)
    return cfg, d, rep


def test_cli_loads_and_static_flag_the_cut_region(cli, cut_model):
    from knee_contact.static import static_analysis

    cfg, d, _ = cut_model
    x, fl = CUT_POSE
    (res,) = static_analysis(ef_model_from_config(cfg), x * 1e-3, math.radians(fl), [1000.0])
    assert res.edge_contact and res.edge_share > 0.01
    r = cli("loads", "--config", str(d / "cut.yaml"), "--x-mm", str(x), "--y-mm", repr(res.y * 1e3),
            "--flexion-deg", str(fl), "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["edge_contact"] is True and "warning: edge contact in region medial" in r.err
    for nm in ("medial", "lateral"):
        reg = out["regions"][nm]
        assert reg["edge_contact"] is True and reg["edge_share"] > 0.01
    assert max(reg["edge_share"] for reg in out["regions"].values()) == pytest.approx(res.edge_share, rel=1e-9)
    r = cli("static", "--config", str(d / "cut.yaml"), "--x-mm", str(x), "--flexion-deg", str(fl), "--load-n",
            "1000")
    assert r.code == 0 and "EDGE CONTACT in region medial" in r.out and "warning: edge contact" in r.err
    r = cli("static", "--config", str(d / "cut.yaml"), "--x-mm", "-3", "--flexion-deg", "40", "--load-n", "2000",
            "--json")
    inside = r.json()
    assert r.code == 0 and inside["edge_contact"] is False and inside["edge_share"] == 0.0 and "warning" not in r.err
    assert {reg["edge_contact"] for reg in inside["regions"].values()} == {False}


def test_the_design_reports_its_edge_contact_and_fits_without_it(cut_model):
    cfg, d, rep = cut_model
    e = rep["edge_contact"]
    assert e["points"] >= 2 and e["analyses"] >= e["points"]
    model = ef_model_from_config(cfg)
    smp = np.load(d / "model" / "samples.npz", allow_pickle=False)
    where = {(p["region"], p["x_t"], p["z_r"]): p for p in e["where"]}
    dropped = {k for k, p in where.items() if p["dropped"]}
    flagged_total = 0
    for nm in ("medial", "lateral"):
        x, y, zr, share = (smp[f"{nm}.{k}"] for k in ("x", "y", "z_r", "edge_share"))
        # Each sample's recorded share (the condyle analysed alone) is the EF's at its equilibrium,
        # read through the six-DOF wrench of both condyles: a condyle's pressure is its own.
        for i in range(0, len(x), 7):
            w = model.wrench((x[i], y[i], 0.0, zr[i], 0.0, 0.0))
            assert share[i] == pytest.approx(w.regions[nm].edge_share, rel=1e-12)
        flagged = share > cfg.contact.edge_share
        flagged_total += int(flagged.sum())
        for a, b in zip(x[flagged], zr[flagged], strict=True):
            assert (nm, float(a), float(b)) in where
        fitted = {(nm, a, b) for a, b in zip(smp[f"{nm}.field.x"].tolist(), smp[f"{nm}.field.z_r"].tolist(),
                                              strict=True)}
        assert not fitted & dropped
    assert flagged_total == e["analyses"]
    assert rep["fitted_points"] == 2 * 40 - len(dropped) - len(rep["failed_fits"])
    meta = json.loads((d / "model" / "model.json").read_text())
    assert meta["edge_contact"]["points"] == e["points"]
    assert any(f"{p['region']}.edge.sites" in smp.files for p in where.values())
    # The hold-out leaves out its poses with edge contact, and says how many.
    assert rep["holdout"]["kriging"] and rep["holdout"]["edge_contact"] + rep["holdout"]["poses"] \
        + rep["holdout"]["failed"] == 12


def test_point_fits_leave_out_the_loads_with_edge_contact():
    """Rows of an exact Hertz curve: a point fits its loads without edge contact (the heavier ones
    cut), and is dropped with fewer than three."""
    from knee_contact.surrogate.fit import point_fits

    k, n, y_max = 6.5e10, 2.0, 0.02
    loads = np.array([10.0, 510.0, 1010.0, 1510.0, 2010.0])
    y = y_max - (loads / k) ** (1.0 / n)

    def rows(shares):
        return [(f, yy, 0.1 * f, f, 0.02 * f, 12.0, s) for f, yy, s in zip(loads, y, shares, strict=True)]

    res = [Result(rows([0, 0, 0, 0, 0])), Result(rows([0, 0, 0, 0.2, 0.3])), Result(rows([0, 0.2, 0.3, 0.4, 0.5]))]
    pf = point_fits(np.array([[0.0, 0.1], [0.001, 0.2], [0.002, 0.3]]), res, 0.01)
    assert [p[0] for p in pf.fits] == [0, 1] and pf.failed == []
    fit1 = pf.fits[1]
    assert len(fit1[6]) == 3 and fit1[3].n == pytest.approx(n, rel=1e-6) and fit1[3].y_max == pytest.approx(y_max)
    assert [(e["point"], e["loads_n"], e["dropped"]) for e in pf.edge] == [(1, [1510.0, 2010.0], False),
                                                                          (2, [510.0, 1010.0, 1510.0, 2010.0], True)]
    assert pf.edge[0]["fy_clean"] == 1010.0 and pf.edge[1]["fy_clean"] is None
    assert [s[3] for s in pf.sites] == [math.inf, 1010.0, -math.inf]
    assert len(pf.rows) == 15  # every analysis is kept as a sample


def test_edge_limits_are_the_nearest_sites_against_brute_force():
    rng = np.random.default_rng(19)
    sites = rng.uniform(-1, 1, (60, 2))
    fy = np.where(rng.uniform(size=60) < 0.7, math.inf, rng.uniform(0, 3000, 60))
    fy[:3] = -math.inf  # dropped sites flag every answer near them
    lim = EdgeLimits(sites, fy)
    back = EdgeLimits.from_arrays(lim.to_arrays("c."), "c.")
    u = rng.uniform(-1.2, 1.2, (500, 2))
    f = rng.uniform(0, 3500, 500)
    f[:20] = 0.0
    nearest = np.argmin(((u[:, None, :] - sites[None, :, :]) ** 2).sum(axis=2), axis=1)
    expect = f > fy[nearest]
    assert 0 < expect.sum() < len(u)
    assert np.array_equal(lim.exceeded(u, f), expect) and np.array_equal(back.exceeded(u, f), expect)
    # An adaptive design adds no point whose nearest site was dropped.
    assert np.array_equal(lim.dropped_near(u), fy[nearest] == -math.inf) and lim.dropped_near(u).any()
    assert not EdgeLimits.none(2).exceeded(u, f).any()
    # In five inputs, on a path (answers in time order, as a cycle's: most of them settled by a
    # neighbour's nearest site) and at random: the same as the nearest site by brute force.
    sites = rng.uniform(-1, 1, (400, 5))
    fy = np.where(rng.uniform(size=400) < 0.9, math.inf, rng.uniform(0, 3000, 400))
    fy[:20] = -math.inf
    lim = EdgeLimits(sites, fy)
    tt = np.linspace(0, 2 * math.pi, 1001)[:, None]
    path = 0.9 * np.sin(tt * np.array([1.0, 2.0, 3.0, 1.0, 2.0]) + np.arange(5))
    for u in (path, rng.uniform(-1.1, 1.1, (700, 5))):
        f = rng.uniform(0, 3500, len(u))
        nearest = np.argmin(((u[:, None, :] - sites[None, :, :]) ** 2).sum(axis=2), axis=1)
        expect = f > fy[nearest]
        assert 0 < expect.sum() < len(u)
        assert np.array_equal(lim.exceeded(u, f), expect)


def test_surrogate_answers_near_edge_contact_are_out_of_domain(cli, cut_model):
    from knee_contact.surrogate import load_surrogate

    cfg, d, rep = cut_model
    where = rep["edge_contact"]["where"]
    dropped = [p for p in where if p["dropped"]]
    assert dropped
    for fam in ("kriging", "polyfourier"):
        s = load_surrogate(d / "model", fam, cfg)
        x = np.array([p["x_t"] for p in dropped])
        zr = np.array([p["z_r"] for p in dropped])
        y = np.array([s.field_values(x[i:i + 1], zr[i:i + 1])[p["region"]]["y_max"][0]
                      for i, p in enumerate(dropped)]) - 5e-5
        b = s.evaluate(x, y, zr)
        fy = np.stack([b.regions[nm][:, 1] for nm in s.regions], axis=1)
        assert not b.in_domain.any() and s.domain.edge_exceeded(x, zr, fy).any(axis=1).all()
        # Far from them, at a moderate load, answers stay in the domain.
        onset = max(f["y_max"][0] for f in s.field_values(np.array([-3e-3]), np.array([0.7])).values())
        far = s.evaluate(np.array([-3e-3]), np.array([onset - 5e-5]), np.array([0.7]))
        assert far.in_domain.all() and 0 < far.fy[0] < 3000
    p = dropped[0]
    y_mm = float(load_surrogate(d / "model", "kriging", cfg).field_values(
        np.array([p["x_t"]]), np.array([p["z_r"]]))[p["region"]]["y_max"][0] - 5e-5) * 1e3
    r = cli("loads", "--backend", "kriging", "--model", str(d / "model"), "--config", str(d / "cut.yaml"),
            "--x-mm", repr(p["x_t"] * 1e3), "--y-mm", repr(y_mm), "--flexion-deg", repr(math.degrees(p["z_r"])),
            "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["in_domain"] is False and out["edge_contact"] is True and out["domain"]["edge_recorded"] is True


def test_run_info_counts_the_cycle_with_edge_contact(cli, cut_model):
    """EF: the fraction of output samples with edge contact, against the EF's wrench at the
    recorded poses; a surrogate: the fraction of its answers beyond the design's edge limits,
    against the brute-force nearest site."""
    from knee_contact.backends import make_backend, run_gait
    from knee_contact.bag import read_run
    from knee_contact.dynamics import simulate
    from knee_contact.surrogate import load_surrogate

    cfg, d, _ = cut_model
    r = cli("simulate", "--backend", "ef", "--config", str(d / "cut.yaml"), "--out", str(d / "ef_run"),
            "--no-scene", "--json")
    assert r.code == 0, r.err
    out = r.json()
    run = read_run(d / "ef_run")
    for info in (out, run.info):
        assert 0 < info["edge_contact_fraction"] < 1 and info["edge_contact"] is True
        assert info["edge_contact_basis"].startswith("ef")
    assert "warning: edge contact in" in r.err
    model = ef_model_from_config(cfg)
    flags = {nm: [] for nm in cfg.contact.regions}
    for x, y, zr in zip(run.x, run.y, run.z_r, strict=True):
        for nm, reg in model.wrench((float(x), float(y), 0.0, float(zr), 0.0, 0.0)).regions.items():
            flags[nm].append(reg.edge_contact)
    any_ = np.any([flags[nm] for nm in flags], axis=0)
    assert run.info["edge_contact_fraction"] == pytest.approx(any_.mean(), abs=1e-12)
    for nm, f in flags.items():
        assert run.info["edge_contact_regions"][nm] == pytest.approx(np.mean(f), abs=1e-12)
    # The Kriging surrogate of the same design, over the same gait.
    tr = simulate(make_backend(cfg, "kriging", d / "model"), run_gait(cfg), cfg.dynamics)
    s = load_surrogate(d / "model", "kriging", cfg)
    u = s.domain.scale(tr.x, tr.z_r)
    ans = s.wrenches(tr.pose())  # each condyle's F_y at the recorded poses
    per = {}
    for nm in s.regions:  # brute force: the nearest design site's limit of each condyle
        lim = s.domain.edge[nm]
        nearest = np.argmin(((u[:, None, :] - lim.sites[None, :, :]) ** 2).sum(axis=2), axis=1)
        per[nm] = ans.regions[nm][:, 1] > lim.fy_clean[nearest]
    expect = np.any(list(per.values()), axis=0)
    assert expect.any()
    assert tr.info["edge_contact_fraction"] == pytest.approx(expect.mean(), abs=1e-12)
    assert tr.info["edge_contact_basis"].startswith("surrogate")
    assert tr.info["edge_contact_regions"] == pytest.approx({nm: f.mean() for nm, f in per.items()}, abs=1e-12)
    assert tr.info["in_domain_fraction"] <= 1.0 - expect.mean() + 1e-12


# --------------------------------------------------------------------- six DOF
CUT6 = {"contact": CUT["contact"],
        "surrogate6": {"design": "lhs", "points": 60, "kriging": {"trend_degree": 2, "starts": 1}, "holdout_poses": 0},
        "surrogate": {"workers": 1}, "dynamics": {"cycle_s": 0.5, "dof": 6}}


def test_six_dof_design_reports_edge_contact_per_condyle_and_flags_its_answers(tmp_path):
    import dataclasses

    from knee_contact.backends import insert_width, make_backend, run_gait
    from knee_contact.dynamics import simulate
    from knee_contact.static import static_analysis
    from knee_contact.surrogate import load_surrogate
    from knee_contact.surrogate.build import build_surrogate
    from knee_contact.surrogate.six import condyle_inputs

    cfg = load_config(overrides=CUT6)
    rep = build_surrogate(cfg, tmp_path / "m", dof=6, progress=False, in_process=True)
    assert rep["edge_contact"]["points"] == sum(c["edge_contact"]["points"] for c in rep["condyles"].values()) > 0
    sur = load_surrogate(tmp_path / "m", "kriging", cfg)
    checked = 0
    for nm, c in rep["condyles"].items():
        assert c["fitted_points"] == 60 - c["edge_contact"]["dropped_points"] - len(c["failed_fits"])
        one = ef_model_from_config(dataclasses.replace(cfg, contact=dataclasses.replace(
            cfg.contact, regions={nm: cfg.contact.regions[nm]})))
        for p in c["edge_contact"]["where"]:
            q = list(p["pose"])
            held = one.at(q[2], q[4], q[5])
            for load, res in zip(p["loads_n"], static_analysis(held, q[0], q[3], p["loads_n"]), strict=True):
                q[1] = res.y  # the six-DOF wrench at the equilibrium: its region's share is past the threshold
                assert one.wrench(tuple(q)).regions[nm].edge_share > cfg.contact.edge_share, (nm, load)
            if p["dropped"]:  # every answer near a dropped point is out of the domain
                q[1] = sur.static_y(tuple(q), 800.0)
                b = sur.evaluate(np.array([q]), jacobian=False)
                assert b.edge[nm][0] and not b.in_domain[0]
                checked += 1
    assert checked
    # The 3D cycle on it: the run info's fraction is that of the answers beyond the nearest site's limit.
    tr = simulate(make_backend(cfg, "kriging", tmp_path / "m"), run_gait(cfg), cfg.dynamics, insert_width(cfg))
    q = tr.pose()
    per = {}
    for nm, cd in sur.condyles.items():
        u = (condyle_inputs(q, cd.z_c)[0] - cd.centre) / cd.half
        lim = sur.domain.edge[nm]
        nearest = np.argmin(((u[:, None, :] - lim.sites[None, :, :]) ** 2).sum(axis=2), axis=1)
        per[nm] = tr.regions[nm][:, 1] > lim.fy_clean[nearest]
        assert tr.info["edge_contact_regions"][nm] == pytest.approx(per[nm].mean(), abs=1e-12)
    assert np.any(list(per.values()))
    assert tr.info["edge_contact_fraction"] == pytest.approx(np.any(list(per.values()), axis=0).mean(), abs=1e-12)
    assert tr.info["edge_contact_basis"].startswith("surrogate")
