"""Displacement control (dynamics.control: displacement, ISO 14243-3 manner): flexion, AP translation
and IE rotation prescribed, the axial force applied; the AP force and IE torque are outputs.

The bars: a periodic force-controlled 3D run, exported by export-sto and read back as the input of a
displacement-controlled run, gives back the AP load and IE torque the force-controlled machine put on
the femur, and the same contact forces per condyle, each within 1 % (RMS of the difference over the
peak), with the EF and with the six-DOF Kriging surrogate; its flexion comes back to 1e-9 rad.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import SpringBackend
from scipy.interpolate import CubicSpline

from knee_contact.backends import insert_width, make_backend, run_gait
from knee_contact.bag import read_run, write_trajectory
from knee_contact.config import load_config
from knee_contact.dynamics import DynamicsError, GaitSimulation
from knee_contact.errors import ConfigError
from knee_contact.gait import Gait, GaitError, default_gait, load_gait
from knee_contact.opensim_io import export_opensim


def rel_rms(a: np.ndarray, ref: np.ndarray) -> float:
    """RMS of the difference over the reference's peak magnitude (the bars' measure)."""
    return float(np.sqrt(np.mean((np.asarray(a) - ref) ** 2)) / np.max(np.abs(ref)))


def periodic(sim: GaitSimulation, first) -> object:
    """The cycle of ``sim`` started from the end state of ``first`` (a cycle of the same gait):
    the second cycle, which ends where it starts to 1e-9-1e-8 m (a cycle from rest does not: its
    start transient and the blend that closes its export were 1.1 % of the AP load, measured)."""
    rates = {"x_t": first.vx, "y_t": first.vy, "z_t": first.extra_rates[:, 0],
             "adduction": first.extra_rates[:, 1], "rotation": first.extra_rates[:, 2]}
    coords = {"x_t": first.x, "y_t": first.y, "z_t": first.z_t, "adduction": first.adduction,
              "rotation": first.rotation}
    return sim.run([coords[c][-1] for c in sim.free] + [rates[c][-1] for c in sim.free])


def machine_loads(run, dyn) -> tuple[np.ndarray, np.ndarray]:
    """What a six-DOF run's machine put on the femur along x and about y at the femoral origin (the
    applied wrench's force.x and torque.y, /knee/applied_wrench) plus, in force control, the AP and
    IE restraints' (a prescribed coordinate has none: the displacement-controlled machine's
    actuators carry all of it). The AP restraint acts at the femoral origin, the AP force in the
    midplane, so about the midplane point the two runs' IE torques differ by z_t k_ap (x_t - x_0)."""
    k_ie = math.degrees(dyn.ie_stiffness_nm_per_deg)
    if run.info["control"] == "displacement":
        return run.applied[:, 0], run.applied[:, 4]
    return (run.applied[:, 0] - dyn.ap_stiffness_n_per_mm * 1e3 * (run.x - dyn.ap_neutral_mm * 1e-3),
            run.applied[:, 4] - k_ie * run.rotation)


def exported_as_displacement(run, tmp_path) -> tuple[Gait, object]:
    """``run`` written to a bag, exported by export-sto and read back as a displacement gait with
    the default column names (coordinates.sto, --gait-loads contact_loads.mot); and the bag."""
    write_trajectory(tmp_path / "bag", run, run.info)
    export_opensim(tmp_path / "bag", tmp_path / "osim")
    g = load_gait(tmp_path / "osim" / "coordinates.sto", close="blend", loads=tmp_path / "osim" / "contact_loads.mot",
                  control="displacement")
    return g, read_run(tmp_path / "bag")


def check_round_trip(force, disp, dyn, tol: float) -> dict[str, float]:
    """The displacement run's AP force and IE torque against the force run's machine loads, and
    its contact forces per condyle against the force run's: each within ``tol``; the figures."""
    ap, ie = machine_loads(force, dyn)
    ap_d, ie_d = machine_loads(disp, dyn)
    assert np.array_equal(ap_d, disp.applied_fx)  # the needed AP force is the applied wrench's force.x
    got = {"ap": rel_rms(ap_d, ap), "ie": rel_rms(ie_d, ie)}
    for name, w in force.regions.items():
        for k, c in enumerate("xyz"):
            got[f"{name}_f{c}"] = rel_rms(disp.regions[name][:, k], w[:, k])
    assert max(got.values()) <= tol, got
    # The prescribed coordinates are the force run's motion, to the blend that closes its period:
    # never further from it than its closing jump (~1e-9 to 1e-8 m, 1e-8 rad; and rounding).
    for key in ("x", "rotation"):
        jump = abs(getattr(force, key)[-1] - getattr(force, key)[0])
        assert np.max(np.abs(getattr(disp, key) - getattr(force, key))) <= jump + 1e-12, key
    return got


# ------------------------------------------------------------------------------ configuration, gait
def test_control_is_validated_and_defaults_to_force(tmp_path):
    assert load_config().dynamics.control == "force"
    f = tmp_path / "c.yaml"
    f.write_text("dynamics:\n  control: position\n")
    with pytest.raises(ConfigError, match=r"dynamics.control' = 'position': expected one of force \| displacement"):
        load_config(f)
    f.write_text("dynamics:\n  control: displacement\n")
    assert load_config(f).dynamics.control == "displacement"


def test_default_displacement_cycle_is_iso_14243_3_like():
    """Without a gait file: the 14243-1-like flexion and axial force, and x_t and rotation minus the
    tibia's AP displacement (0..5.2 mm) and internal rotation (-1.9..+5.7 deg), periodic and C2."""
    cfg = load_config(overrides={"dynamics": {"control": "displacement", "ap_neutral_mm": 0.5}})
    g, ref = run_gait(cfg), default_gait()
    assert g.control == "displacement" and "14243-3" in g.source
    t = np.linspace(0.0, 1.0, 2001)
    assert np.array_equal(g.z_r(t), ref.z_r(t)) and np.array_equal(g.axial(t), ref.axial(t))
    assert np.all(g.ap(t) == 0) and g.ie is None
    x_mm, rot_deg = g.sample(2001)["ap_mm"], g.sample(2001)["ie_deg"]
    d_mm = 0.5 - x_mm  # x_t = x_0 - d
    assert -0.05 < d_mm.min() <= 0.0 and d_mm.max() == pytest.approx(5.2, abs=0.05)
    assert -rot_deg.max() == pytest.approx(-1.9, abs=0.02) and -rot_deg.min() == pytest.approx(5.7, abs=0.02)
    for c, sp in g.prescribed.items():
        for nu in range(3):
            assert sp(0.0, nu) == pytest.approx(sp(1.0, nu), abs=1e-9), (c, nu)


def test_a_displacement_gait_file_and_its_sampler(tmp_path):
    """ap_mm and ie_deg are read as lengths and angles into SI; the sampler's values, rates and
    accelerations are the splines' own derivatives."""
    s = np.linspace(0.0, 1.0, 41)
    f = tmp_path / "d.csv"
    f.write_text("percent,flexion_deg,axial_n,ap_mm,ie_deg\n" + "".join(
        f"{100 * v!r},{20 * math.sin(math.pi * v) ** 2!r},{500 + 1500 * math.sin(math.pi * v) ** 2!r},"
        f"{-3 * math.sin(math.pi * v) ** 2!r},{4 * math.sin(2 * math.pi * v)!r}\n" for v in s.tolist()))
    g = load_gait(f, period=2.0, control="displacement")
    assert g.control == "displacement" and set(g.prescribed) == {"x_t", "rotation"}
    assert g.prescribed["x_t"](0.5) == pytest.approx(-3e-3 * math.sin(math.pi / 4) ** 2, abs=1e-12)
    assert g.prescribed["rotation"](0.5) == pytest.approx(math.radians(4.0), abs=1e-12)
    sampler = g.sampler(motion=True)
    for tt in (0.0, 0.37, 1.23, 1.999):
        for (v, d, dd), c in zip(sampler.motion(tt), sampler.prescribed, strict=True):
            sp = g.prescribed[c]
            assert (v, d, dd) == pytest.approx([float(sp(tt, nu)) for nu in range(3)], rel=1e-9, abs=1e-12)
    # The same file in force control: ap_mm is a length where a force is expected.
    with pytest.raises(GaitError, match=r"column 'ap_mm' is in mm \(a length\), but ap needs a force"):
        load_gait(f)


@pytest.mark.parametrize("header, row, mapping, match", [
    ("percent,flexion_deg,axial_n,ie_deg", "{p},10,800,1", None,
     r"missing column 'ap_mm' or 'knee_tx' \(ap: ap_<unit>, a unit of length"),
    ("percent,flexion_deg,axial_n,ap_n,ie_deg", "{p},10,800,1,1", None,
     r"column 'ap_n' is in n \(a force\), but ap needs a length"),
    ("percent,flexion_deg,fx_n,fy_n,fz_n,mx_nm,my_nm,mz_nm", "{p},10,1,-800,0,0,0,0",
     {"fx": "fx_n", "fy": "fy_n"}, "displacement control reads flexion, axial, ap"),
])
def test_bad_displacement_gaits_are_refused_in_one_line(tmp_path, header, row, mapping, match):
    f = tmp_path / "bad.csv"
    f.write_text(header + "\n" + "".join(row.format(p=p) + "\n" for p in (0, 25, 50, 75, 100)))
    with pytest.raises(GaitError, match=match) as e:
        load_gait(f, columns=mapping, control="displacement")
    assert "\n" not in str(e.value)


def test_the_cycles_refuse_a_gait_of_the_other_control(tmp_path, ef_backend, default_config):
    planar_only = tmp_path / "p.csv"
    rows = "".join(f"{p},10,800,0\n" for p in range(0, 101, 25))
    planar_only.write_text("percent,flexion_deg,axial_n,ap_mm\n" + rows)
    g = load_gait(planar_only, control="displacement")
    disp = dataclasses.replace(default_config.dynamics, control="displacement")
    with pytest.raises(DynamicsError, match=r"needs the gait's IE rotation, but gait '.*' has none") as e:
        GaitSimulation(ef_backend, g, dataclasses.replace(disp, dof=6), 0.08)
    assert "\n" not in str(e.value)
    with pytest.raises(DynamicsError, match=r"prescribes x_t \(displacement control\): run it with --control"):
        GaitSimulation(ef_backend, g, default_config.dynamics)
    with pytest.raises(DynamicsError, match="needs the gait's AP translation"):
        GaitSimulation(ef_backend, default_gait(), disp)


# ------------------------------------------------------------------------------ planar: closed form
def test_planar_displacement_control_needs_the_closed_form_ap_force():
    """x_t = A sin(w t) prescribed against F_x = -kx x_t: the needed AP force is
    m x'' + c_x x' + kx x (no AP restraint on a prescribed coordinate, though ap_stiffness is
    30 N/mm), from the analytic derivatives; y_t, decoupled, stays at the static y."""
    cfg = load_config(overrides={"dynamics": {"control": "displacement"}})
    dyn, base = cfg.dynamics, default_gait()
    amp, w, kx, k, axial = 2e-3, 2 * math.pi, 4e4, 4e7, 1500.0
    knots = np.linspace(0.0, 1.0, 201)
    flat = CubicSpline(knots, np.zeros_like(knots), bc_type="periodic")
    g = Gait(1.0, base.flexion, CubicSpline(knots, np.full_like(knots, axial), bc_type="periodic"), flat, "sine",
             prescribed={"x_t": CubicSpline(knots, amp * np.sin(w * knots), bc_type="periodic")})
    tr = GaitSimulation(SpringBackend(k, 0.02, kx), g, dyn).run()
    t = tr.t
    x, v, a = amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
    exact = dyn.mass_kg * a + dyn.damping_x_ns_per_m * v + kx * x
    assert rel_rms(tr.applied_fx, exact) < 1e-4 and np.max(np.abs(tr.applied_fx - exact)) < 1e-3 * np.ptp(exact)
    assert np.max(np.abs(tr.x - x)) < 1e-9 and np.max(np.abs(tr.vx - v)) < 1e-6
    assert np.max(np.abs(tr.y - (0.02 - axial / k))) < dyn.atol_m  # the integrator's tolerance
    assert tr.info["control"] == "displacement" and tr.info["prescribed"] == ["x_t"]


# ------------------------------------------------------------------------------ the bars
@pytest.fixture(scope="module")
def ef_round_trip(cycle6, ef_backend, default_config, tmp_path_factory):
    """The periodic force-controlled 3D EF cycle and the displacement-controlled re-run of its
    export (~12 s of EF cycles beside conftest's cycle6)."""
    dyn = dataclasses.replace(default_config.dynamics, dof=6)
    cfg = dataclasses.replace(default_config, dynamics=dyn)
    width = insert_width(cfg)
    force = periodic(GaitSimulation(ef_backend, run_gait(cfg), dyn, width), cycle6)
    tmp = tmp_path_factory.mktemp("ef_round_trip")
    g, bag = exported_as_displacement(force, tmp)
    disp = GaitSimulation(ef_backend, g, dataclasses.replace(dyn, control="displacement"), width).run()
    return force, bag, g, disp, dyn, tmp


@pytest.mark.slow
def test_ef_export_read_back_in_displacement_control_gives_back_the_loads(ef_round_trip):
    """Bars 1 and 2 with the EF: AP force 1.6e-4, IE torque 1.5e-4, condyle forces <= 1.5e-4 (measured)."""
    force, bag, g, disp, dyn, _ = ef_round_trip
    assert np.max(np.abs(g.z_r(bag.t) - bag.z_r)) <= 1e-9  # coordinates.sto read back: the same flexion
    assert disp.info["control"] == "displacement" and disp.info["prescribed"] == ["x_t", "rotation"]
    assert disp.info["free"] == ["y_t", "z_t", "adduction"]
    check_round_trip(force, disp, dyn, 0.01)
    # The axial force is the force run's applied one (export-sto's axial column), not its contact F_y.
    assert np.max(np.abs(-disp.applied_fy - (-force.applied_fy))) < 1e-6 * np.max(-force.applied_fy)


@pytest.mark.slow
def test_the_needed_loads_are_on_the_applied_wrench_topic(ef_round_trip):
    """The displacement run's bag: /knee/applied_wrench force.x is the AP force it needed and
    torque.y the IE torque T about the femoral origin, T - z_t F_ap (T is about the flexion axis's
    midplane point); the axial load line's moment as in force control."""
    _, _, _, disp, _, tmp = ef_round_trip
    write_trajectory(tmp / "disp_bag", disp, disp.info)
    rec = read_run(tmp / "disp_bag")
    assert np.array_equal(rec.applied_fx, disp.applied_fx)
    # torque.y is about the femoral origin, T - z_t F_ap; read back, applied_ie is T again
    assert np.allclose(rec.applied_ie, disp.applied_ie, rtol=0, atol=1e-12)
    assert np.ptp(rec.applied_fx) > 100.0 and np.ptp(rec.applied_ie) > 1.0
    assert rec.info["control"] == "displacement"
    axial = -disp.applied_fy
    assert np.allclose(disp.applied[:, 3], axial * (disp.info["axial_offset_m"] - disp.z_t), rtol=0, atol=1e-9)


def test_kriging_export_read_back_in_displacement_control_gives_back_the_loads(surrogate6_model, tmp_path):
    """Bars 1 and 2 with the six-DOF Kriging surrogate (conftest's small model, half-second cycle):
    AP force 3.5e-4, IE torque 5.2e-4, condyle forces <= 6.8e-3 (medial F_z; measured)."""
    cfg0, _, model = surrogate6_model
    cfg = cfg0.with_dof(6)
    be, width = make_backend(cfg, "kriging", model), insert_width(cfg)
    first = GaitSimulation(be, run_gait(cfg), cfg.dynamics, width).run()
    force = periodic(GaitSimulation(be, run_gait(cfg), cfg.dynamics, width), first)
    assert force.info["in_domain"]
    g, bag = exported_as_displacement(force, tmp_path)
    assert np.max(np.abs(g.z_r(bag.t) - bag.z_r)) <= 1e-9
    disp = GaitSimulation(be, g, dataclasses.replace(cfg.dynamics, control="displacement"), width).run()
    check_round_trip(force, disp, cfg.dynamics, 0.01)


@pytest.mark.slow
def test_cli_simulate_control_displacement(cli, tmp_path, surrogate6_model):
    """simulate --control displacement: the built-in ISO 14243-3-like cycle with the six-DOF
    surrogate, the needed loads' ranges in the JSON and on the bag's applied wrench; a gait
    without the AP translation is refused in one line, exit 2."""
    _, cfg_file, model = surrogate6_model
    r = cli("simulate", "--backend", "kriging", "--model", str(model), "--config", str(cfg_file), "--dof", "6",
            "--control", "displacement", "--no-scene", "--out", str(tmp_path / "run"), "--json")
    assert r.code == 0, r.err
    out = r.json()
    rec = read_run(tmp_path / "run")
    assert out["control"] == "displacement" and rec.info["control"] == "displacement"
    assert out["ap_force_range"] == [rec.applied_fx.min(), rec.applied_fx.max()]
    ie = rec.applied_ie
    assert out["ie_torque_range"] == pytest.approx([ie.min(), ie.max()], abs=1e-9)
    # The built-in curves: x_t from 0 to -5.2 mm, rotation from +1.9 to -5.7 deg.
    assert rec.x.min() == pytest.approx(-5.2e-3, abs=5e-5) and math.degrees(rec.rotation.min()) == pytest.approx(
        -5.7, abs=0.02)
    bad = tmp_path / "g.csv"
    bad.write_text("percent,flexion_deg,axial_n,ap_n\n" + "".join(f"{p},10,800,0\n" for p in range(0, 101, 25)))
    r = cli("simulate", "--backend", "kriging", "--model", str(model), "--config", str(cfg_file), "--dof", "6",
            "--control", "displacement", "--gait", str(bad), "--out", str(tmp_path / "run2"))
    assert r.code == 2 and r.err.count("\n") == 1 and "ap_n" in r.err and "length" in r.err, r.err
