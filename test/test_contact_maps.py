"""Pressure maps and contact paths: what they print is the EF model's, the centre of pressure
lies in the contact patch, and a surrogate run gets the EF map at its own poses."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import SMALL_SCENE

from knee_contact.backends import make_backend, run_gait
from knee_contact.bag import write_trajectory
from knee_contact.compare import compare
from knee_contact.config import load_config
from knee_contact.contact_maps import region_maps
from knee_contact.dynamics import simulate
from knee_contact.ef import ef_model_from_config
from knee_contact.pose import planar

SMALL = SMALL_SCENE


@pytest.fixture(scope="module")
def runs(tmp_path_factory, small_scene_model):
    """EF and Kriging gait runs of the small configuration, as bags, and their comparison (the
    model: conftest's small_scene_model, of the same configuration)."""
    d = tmp_path_factory.mktemp("maps")
    cfg = load_config(overrides=SMALL)
    model = small_scene_model[1]
    bags = {}
    for b in ("ef", "kriging"):
        traj = simulate(make_backend(cfg, b, model if b != "ef" else None), run_gait(cfg), cfg.dynamics)
        bags[b] = d / b
        write_trajectory(bags[b], traj, {**traj.info, "config": cfg.to_dict()})
    res = compare(bags["ef"], [bags["kriging"]], d / "cmp")
    return cfg, bags, res, d


def test_pressures_integrate_to_the_loads(default_model):
    """The per-element pressure is what loads() integrates: forces, area and peak agree."""
    m = default_model
    for pose in [(0.0, 0.0199, 0.3), (-0.002, 0.0196, 0.05), (0.001, 0.0197, 0.9)]:
        ref = m.loads(*pose)
        p, frac = m.pressures(planar(*pose))
        f = p * m.grid.areas
        assert ref.peak_pressure > 0
        assert p.max() == ref.peak_pressure
        assert np.dot(f, m.grid.normals[:, 1]) == pytest.approx(ref.fy, rel=1e-12)
        assert np.dot(f, m.grid.normals[:, 0]) == pytest.approx(ref.fx, rel=1e-10, abs=1e-9)
        assert np.dot(frac, m.grid.areas) == pytest.approx(ref.contact_area, rel=1e-12)
        maps = region_maps(m, *pose)
        for rm in maps:
            assert rm.peak_pressure == ref.regions[rm.name].peak_pressure
            assert rm.contact_area == pytest.approx(ref.regions[rm.name].contact_area, rel=1e-12)
    assert not np.any(m.pressures(planar(0.0, 0.03, 0.3))[0])  # lifted off: no pressure anywhere


def test_printed_peak_is_the_runs_peak_pressure_and_cop_is_in_the_patch(runs):
    cfg, bags, res, d = runs
    figs = res["contact_figures"]
    for name in ("pressure_maps", "contact_paths"):
        with open(figs[name], "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((d / "cmp" / "contact_figures.json").read_text())
    model = ef_model_from_config(cfg)
    panels = summary["pressure_maps"]
    assert panels[0]["label"].startswith("peak axial load") and len(panels) >= 4
    for panel in panels:
        pose = panel["pose"]
        ref = model.loads(pose["x_t"], pose["y_t"], pose["z_r"])
        assert panel["peak_pressure"] == ref.peak_pressure
        total = re.search(r"peak ([\d.]+) MPa", panel["text"]["total"])
        assert float(total.group(1)) == round(ref.peak_pressure / 1e6, 2)
        maps = {m.name: m for m in region_maps(model, pose["x_t"], pose["y_t"], pose["z_r"])}
        for name, r in panel["regions"].items():
            printed = re.search(r"([\d.]+) mm², peak ([\d.]+) MPa", panel["text"][name])
            assert float(printed.group(2)) == round(ref.regions[name].peak_pressure / 1e6, 2)
            assert float(printed.group(1)) == round(ref.regions[name].contact_area * 1e6, 1)
            # The centre of pressure lies in a cell that is in contact.
            m = maps[name]
            ix = np.searchsorted(m.x_edges, r["cop"][0]) - 1
            iz = np.searchsorted(m.z_edges, r["cop"][1]) - 1
            assert m.in_contact[ix, iz], f"{panel['label']}, {name}: CoP {r['cop']} outside the patch"
    # The peak-load panel is the instant of the run's largest contact F_y.
    assert panels[0]["pose"]["x_t"] == pytest.approx(float(np.asarray(_run(bags["ef"]).x)[panels[0]["index"]]))


def _run(bag):
    from knee_contact.bag import read_run

    return read_run(bag)


def test_contact_paths_follow_each_run(runs):
    cfg, bags, _, d = runs
    summary = json.loads((d / "cmp" / "contact_figures.json").read_text())
    paths = {p["backend"]: p for p in summary["contact_paths"]}
    assert set(paths) == {"ef", "kriging"}
    model = ef_model_from_config(cfg)
    ef = _run(bags["ef"])
    tr = paths["ef"]
    phase = np.array(tr["phase"])
    assert phase[0] == 0 and phase[-1] == pytest.approx(100) and np.all(np.diff(phase) > 0)
    for name, reg in cfg.contact.regions.items():
        x = np.array(tr["regions"][name]["x"], dtype=float)
        z = np.array(tr["regions"][name]["z"], dtype=float)
        assert np.isfinite(x).mean() > 0.9  # in contact nearly all the cycle
        ok = np.isfinite(x)
        assert np.all((x[ok] >= reg.x_mm[0] / 1e3) & (x[ok] <= reg.x_mm[1] / 1e3))
        assert np.all((z[ok] >= reg.z_mm[0] / 1e3) & (z[ok] <= reg.z_mm[1] / 1e3))
        # The contact moves with the femur over the cycle (AP travel of millimetres).
        assert np.ptp(x[ok]) > 2e-3
        # A point of the track is the pressure map's CoP at that instant of the run.
        k = len(phase) // 3
        i = int(np.argmin(np.abs((ef.t - ef.t[0]) / (ef.t[-1] - ef.t[0]) * 100 - phase[k])))
        m = {r.name: r for r in region_maps(model, ef.x[i], ef.y[i], ef.z_r[i])}[name]
        assert (x[k], z[k]) == pytest.approx(m.cop, abs=1e-12)
    # The surrogate's track: EF pressure at the Kriging run's poses, close to the EF's but its own.
    kx = np.array(paths["kriging"]["regions"]["medial"]["x"], dtype=float)
    ex = np.array(tr["regions"]["medial"]["x"], dtype=float)
    ok = np.isfinite(kx) & np.isfinite(ex)
    assert 0 < np.max(np.abs(kx[ok] - ex[ok])) < 2e-3


def test_surrogate_reference_gets_the_ef_map_at_its_poses(runs, tmp_path):
    cfg, bags, _, _ = runs
    res = compare(bags["kriging"], [bags["ef"]], tmp_path / "cmp")
    summary = json.loads((tmp_path / "cmp" / "contact_figures.json").read_text())
    kr = _run(bags["kriging"])
    model = ef_model_from_config(cfg)
    p = summary["pressure_maps"][0]
    assert p["index"] == int(np.argmax(kr.fy))  # the surrogate run's own peak-load instant
    assert p["pose"]["y_t"] == kr.y[p["index"]]
    assert p["peak_pressure"] == model.loads(kr.x[p["index"]], kr.y[p["index"]], kr.z_r[p["index"]]).peak_pressure
    assert res["contact_figures"]["pressure_maps"].endswith("pressure_maps.png")
