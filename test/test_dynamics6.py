"""The six-DOF knee-simulator cycle: its planar restriction, its statics, its Jacobian, the CLI.

The planar references in test/data were computed by the planar model and cycle before the
six-DOF code existed (commit 6fae37d, default configuration).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from knee_contact.backends import insert_width, run_gait
from knee_contact.bag import read_run
from knee_contact.compare import medial_share
from knee_contact.config import load_config
from knee_contact.dynamics import GaitSimulation, applied_about_origin
from knee_contact.errors import KneeContactError
from knee_contact.gait import default_gait, load_gait
from knee_contact.pose import joint_axes

DATA = Path(__file__).parent / "data"


def test_planar_cycle_is_unchanged(ef_backend, default_config):
    ref = np.load(DATA / "planar_cycle_reference.npz")
    tr = GaitSimulation(ef_backend, run_gait(default_config), default_config.dynamics).run()
    assert np.max(np.abs(tr.x - ref["x"])) <= 1e-9
    assert np.max(np.abs(tr.y - ref["y"])) <= 1e-9


def test_the_planar_cycle_is_the_six_dof_equations_restricted_to_the_plane(ef_backend, default_config):
    """One simulator: the planar run's right-hand side and Jacobian (plain floats, for speed) are
    the general six-DOF generalized forces with x_t and y_t free, to the bit, at any state; its
    Trajectory is the planar projection.

    (An LSODA run moves by ~5e-8 m when its loads change by one ulp, so the planar reference
    above holds only because the two agree to the bit.)
    """
    sim = GaitSimulation(ef_backend, run_gait(default_config), default_config.dynamics)
    assert sim.free == ("x_t", "y_t") and sim.dof == 3
    rng = np.random.default_rng(20)
    for _ in range(12):
        t = float(rng.uniform(0.0, 1.0))
        s = np.array([rng.uniform(-4e-3, 2e-3), rng.uniform(0.0200, 0.0207), *rng.normal(0.0, 1e-3, 2)])
        g, _ = GaitSimulation.generalized(sim, t, s[:2], jacobian=False)
        general = np.concatenate([s[2:], (g - sim.damp * s[2:]) / sim.mass])
        assert np.array_equal(np.array(sim.rhs(t, s)), general)
        _, jg = GaitSimulation.generalized(sim, t, s[:2])
        jac = np.array(sim.jac(t, s))
        assert np.array_equal(jac[2:, :2], jg / sim.mass[:, None])
        assert np.array_equal(np.diag(jac[2:, 2:]), -sim.damp / sim.mass)


def test_without_offset_and_torque_a_symmetric_knee_stays_in_the_plane(ef_backend, default_config):
    """Mirror symmetry of the dynamics: the default implant is symmetric about z = 0, so with no
    medial offset and no IE torque the free z_t, adduction and rotation stay at zero and the
    cycle is the planar one."""
    dyn = dataclasses.replace(default_config.dynamics, dof=6, axial_offset_medial_fraction=0.0)
    gait = dataclasses.replace(run_gait(default_config), ie=None)
    tr = GaitSimulation(ef_backend, gait, dyn, 0.08).run()
    ref = np.load(DATA / "planar_cycle_reference.npz")
    assert np.max(np.abs(tr.z_t)) < 1e-7
    assert np.max(np.abs(tr.adduction)) < 1e-6 and np.max(np.abs(tr.rotation)) < 1e-6
    assert np.max(np.abs(tr.x - ref["x"])) < 2e-6 and np.max(np.abs(tr.y - ref["y"])) < 2e-7
    assert abs(medial_share(tr) - 0.5) < 1e-3


def test_the_default_regions_see_no_edge_contact_over_the_default_3d_cycle(cycle6):
    """The run info reports the EF's edge contact at every output pose, per region: none here."""
    info = cycle6.info
    assert info["edge_contact"] is False and info["edge_contact_fraction"] == 0.0
    assert info["edge_contact_regions"] == {"medial": 0.0, "lateral": 0.0}
    assert info["edge_contact_basis"].startswith("ef")


def test_the_recorded_cycle_satisfies_its_rotational_equations_of_motion(cycle6, default_config):
    """Rebuilt from the output alone (the regions' moments about the femoral origin, the axial
    load's medial offset, the IE torque and restraint): I a'' + c a' = (M + M_axial) . e_k on the
    adduction and rotation axes, a'' by central differences of the recorded rates."""
    tr, dyn = cycle6, default_config.dynamics
    assert tr.info["axial_offset_m"] == pytest.approx(-0.07 * 0.080)
    dt = tr.t[1] - tr.t[0]
    k_ie = math.degrees(dyn.ie_stiffness_nm_per_deg)
    for i in (60, 122, 300, 450, 520):
        axial = -tr.applied_fy[i]
        moment = tr.regions["medial"][i, 3:] + tr.regions["lateral"][i, 3:]
        # The applied loads' moment about the femoral origin: the axial force on its line, the AP
        # force in the insert's midplane (z = 0), so both at lever -z_t medio-laterally.
        moment = moment + np.array([axial * (tr.info["axial_offset_m"] - tr.z_t[i]),
                                    -tr.z_t[i] * tr.applied_fx[i], 0.0])
        axes = joint_axes(tr.z_r[i], tr.adduction[i], tr.rotation[i])
        rate = tr.extra_rates[i]
        r = tr.extra_rates  # a'' by the five-point stencil: the three-point one's error reached 1e-3 N m
        acc = (-r[i + 2] + 8 * r[i + 1] - 8 * r[i - 1] + r[i - 2]) / (12 * dt)
        add = moment @ axes[1] - dyn.damping_adduction_nms_per_rad * rate[1] - dyn.inertia_adduction_kgm2 * acc[1]
        rot = (moment @ axes[2] + tr.applied_ie[i] - k_ie * tr.rotation[i]
               - dyn.damping_rotation_nms_per_rad * rate[2] - dyn.inertia_rotation_kgm2 * acc[2])
        assert abs(add) < 1e-3 and abs(rot) < 1e-3, (i, add, rot)


def test_the_medial_offset_loads_the_medial_condyle_by_the_lever_rule(cycle6, default_config):
    """With the centres of pressure near the condyles' centres, a load line z_off medial of
    the midline splits the axial load 0.5 + |z_off| / spacing to the medial condyle."""
    share = medial_share(cycle6)
    spacing = default_config.geometry.implant.condyle_spacing_mm * 1e-3
    assert share == pytest.approx(0.5 + 0.07 * 0.080 / spacing, abs=0.01)
    stance = cycle6.t < 0.55
    assert np.all(cycle6.regions["medial"][stance, 1] >= cycle6.regions["lateral"][stance, 1] - 1.0)


def test_six_component_loads_reproduce_the_load_line_cycle(cycle6, ef_backend, default_config, tmp_path):
    """The load-line cycle's applied load as six constant-in-the-pose components in a gait file --
    fx the AP force, fy minus the axial force, mx = F_axial z_off from the load line's 0.07 w
    medial offset, my the IE torque, all about the flexion axis in the insert's midplane
    (x_t, y_t, 0) -- applied as given, gives the same motion. (Taken about the moving femoral
    origin instead, mx = F_axial z_off alone differed by 2.7e-5 m in x_t, measured: that origin
    moves medially by up to 0.55 mm.)"""
    cfg = default_config.with_dof(6)
    g = run_gait(cfg)
    t = np.arange(1000) / 1000.0  # percent rows short of 100 wrap round to the first: no closing row
    axial = g.axial(t)
    mx = axial * cycle6.info["axial_offset_m"]
    zero = np.zeros_like(t)
    f = tmp_path / "six.csv"
    f.write_text("percent,flexion_rad,fx_n,fy_n,fz_n,mx_nm,my_nm,mz_nm\n" + "".join(
        ",".join(map(repr, row)) + "\n" for row in np.column_stack(
            [100 * t, g.z_r(t), g.ap(t), -axial, zero, mx, g.ie_torque(t), zero]).tolist()))
    six = GaitSimulation(ef_backend, load_gait(f), cfg.dynamics, insert_width(cfg)).run()
    assert six.info["applied_loads"] == "six-component" and cycle6.info["applied_loads"] == "load line"
    # The recorded applied loads are about each run's own femoral origin; moved back to (x_t, y_t, 0)
    # they are the given ones (the last sample is where the rows wrap round).
    given = [applied_about_origin(r.applied, -r.z_t)[:-1] for r in (six, cycle6)]
    assert np.max(np.abs(given[0] - given[1])) < 1e-6
    for k in ("x", "y", "z_t"):
        assert np.max(np.abs(getattr(six, k) - getattr(cycle6, k))) <= 1e-6, k
    for k in ("adduction", "rotation"):  # 1e-6 m at the condyles' 21 mm lever
        assert np.max(np.abs(getattr(six, k) - getattr(cycle6, k))) <= 1e-6 / 0.021, k


def test_generalized_force_jacobian_matches_finite_differences(ef_backend, default_config):
    dyn = dataclasses.replace(default_config.dynamics, dof=6)
    sim = GaitSimulation(ef_backend, run_gait(default_config), dyn, 0.08)
    q0 = sim.equilibrium(0.12)
    q = q0 + np.array([2e-4, -2e-6, 1e-4, 2e-3, 0.02])
    _, jg = sim.generalized(0.12, q)
    steps = np.array([1e-7, 1e-8, 1e-7, 1e-6, 1e-5])
    fd = np.zeros_like(jg)
    for k, h in enumerate(steps):
        dq = np.zeros(5)
        dq[k] = h
        fd[:, k] = (sim.generalized(0.12, q + dq)[0] - sim.generalized(0.12, q - dq)[0]) / (2 * h)
    scale = np.abs(fd).max(axis=1, keepdims=True)
    # The EF Jacobian neglects the tangent-plane factor's change with the pose (test_ef6 bounds it).
    assert np.max(np.abs(jg - fd) / scale) < 0.01


def test_static_equilibrium_at_the_start(ef_backend, default_config):
    dyn = dataclasses.replace(default_config.dynamics, dof=6)
    sim = GaitSimulation(ef_backend, run_gait(default_config), dyn, 0.08)
    q = sim.equilibrium(0.13)  # near the first axial peak
    g, _ = sim.generalized(0.13, q)
    axial = float(sim.gait.axial(0.13))
    assert np.all(np.abs(g[:3]) < 1e-5 * axial) and np.all(np.abs(g[3:]) < 1e-5 * axial * 0.05)


def test_gait_csv_with_ie_torque(tmp_path):
    rows = ["percent,flexion_deg,axial_n,ap_n,ie_torque_nm"]
    for p in range(0, 101, 10):
        rows.append(f"{p},{20 * math.sin(math.pi * p / 100) ** 2},{1000 + 500 * math.sin(2 * math.pi * p / 100)},"
                    f"0,{3 * math.sin(2 * math.pi * p / 100)}")
    f = tmp_path / "g.csv"
    f.write_text("\n".join(rows) + "\n")
    g = load_gait(f)
    at_row = 3 * math.sin(2 * math.pi * 0.3)  # the 30 % row: the spline passes through it
    assert float(g.ie_torque(0.3)) == pytest.approx(at_row, abs=1e-9)
    assert g.sampler(ie=True).ie_torque(0.3) == pytest.approx(at_row, abs=1e-9)
    assert g.sampler(ie=True).ie_torque(0.43) == pytest.approx(float(g.ie_torque(0.43)), abs=1e-9)


# ---------------------------------------------------------------------------------- command line
def test_cli_loads_and_static_in_six_dof(cli):
    st = cli("static", "--x-mm", "0", "--flexion-deg", "20", "--z-mm", "0.5", "--adduction-deg", "-0.1",
             "--rotation-deg", "3", "--load-n", "2000", "--json")
    assert st.code == 0, st.err
    s = st.json()
    assert s["fy"] == pytest.approx(2000.0, rel=1e-6)
    assert s["adduction"] == pytest.approx(math.radians(-0.1))
    y_mm = s["y"] * 1e3
    r = cli("loads", "--x-mm", "0", "--y-mm", repr(y_mm), "--flexion-deg", "20", "--z-mm", "0.5",
            "--adduction-deg", "-0.1", "--rotation-deg", "3", "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert d["force"][1] == pytest.approx(2000.0, rel=1e-5)
    assert len(d["force"]) == 3 and len(d["moment"]) == 3
    total = np.zeros(3)
    for name in ("medial", "lateral"):
        reg = d["regions"][name]
        assert set(reg) >= {"force", "moment", "center_of_pressure", "contact_area", "peak_pressure"}
        total += reg["force"]
        # Centre of pressure on the condyle's own side of the insert.
        assert (reg["center_of_pressure"][2] < 0) == (name == "medial")
    assert np.allclose(total, d["force"], rtol=1e-9, atol=1e-9)
    assert d["regions"]["medial"]["force"][1] > d["regions"]["lateral"]["force"][1]  # varus tilt


@pytest.mark.parametrize("args, match", [
    (["--adduction-deg", "nan"], "--adduction-deg = nan"),
    (["--rotation-deg", "40"], "rotation = 0.698132 rad is outside contact.pose_limits"),
    (["--z-mm", "25"], "z_t = 0.025 m is outside contact.pose_limits"),
])
def test_cli_refuses_bad_six_dof_poses(cli, args, match):
    r = cli("loads", "--x-mm", "0", "--y-mm", "20", "--flexion-deg", "10", *args)
    assert r.code == 2
    assert r.err.count("\n") == 1 and match in r.err


@pytest.mark.slow
def test_cli_simulate_six_dof_writes_a_six_joint_bag(cli, tmp_path, cycle6, default_model, default_config,
                                                    default_ef_runs):
    from knee_contact.wear import run_wear

    # conftest's run of `simulate --backend ef --dof 6 --no-scene --json --wear` (exit 0, or the fixture fails)
    d = json.loads((default_ef_runs / "ef6.json").read_text())
    assert d["dof"] == 6 and d["messages"]["/knee/contact_wrench/medial"] == d["samples"]
    run6 = default_ef_runs / "ef6"
    rec = read_run(run6)
    assert rec.dof == 6
    # The installed CLI and this process integrate the same equations: the same trajectory.
    assert np.max(np.abs(rec.z_t - cycle6.z_t)) < 1e-9 and np.max(np.abs(rec.rotation - cycle6.rotation)) < 1e-9
    assert d["medial_share_stance"] == pytest.approx(medial_share(cycle6), abs=1e-9)
    # --wear: the cycle's wear on /knee/wear, the wear of the recorded poses (stamps in whole ns).
    assert rec.counts["/knee/wear"] == 1 and rec.wear == d["wear"]
    expected = run_wear(default_model, rec, default_config.wear)
    assert rec.wear["volume_mm3_per_mc"] == pytest.approx(expected.volume * 1e15, rel=1e-9)
    assert rec.wear["regions"]["medial"]["volume_mm3_per_mc"] == pytest.approx(
        expected.region_volume("medial") * 1e15, rel=1e-9)
    c = cli("compare", str(run6), str(run6), "--out", str(tmp_path / "cmp"), "--json")
    assert c.code == 0, c.err
    run = c.json()["runs"][0]
    assert set(run["rms"]) >= {"x_t", "y_t", "z_t", "adduction", "rotation", "medial_fy", "lateral_fy",
                               "mx", "my", "mz"}
    assert all(v == 0.0 for v in run["rms"].values())
    assert (tmp_path / "cmp" / "comparison.png").stat().st_size > 10_000


def test_cli_simulate_six_dof_refuses_what_is_no_model(cli, tmp_path):
    r = cli("simulate", "--backend", "kriging", "--model", str(tmp_path), "--dof", "6", "--out",
            str(tmp_path / "x"))
    assert r.code == 2 and "model.json" in r.err and r.err.count("\n") == 1


def test_config_refuses_rotation_limits_beyond_the_geometry(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(json.dumps({"contact": {"pose_limits": {"rotation_deg": [-60, 60]}}}))
    with pytest.raises(Exception, match="rotation_deg"):
        load_config(f)


def test_right_hand_side_forces_are_those_of_the_jacobian_path_to_the_bit(ef_backend, default_config):
    """The right-hand side (no Jacobian, plain floats) and the Jacobian path (arrays) give the
    generalized forces with the same bits: the integrator sees one function."""
    dyn = dataclasses.replace(default_config.dynamics, dof=6)
    sim = GaitSimulation(ef_backend, default_gait(dyn.cycle_s), dyn, 0.08)
    rng = np.random.default_rng(12)
    for _ in range(8):
        qf = np.array([-1e-3, 0.0199, 2e-4, 0.002, -0.03]) + rng.normal(0, [1e-3, 3e-5, 3e-4, 2e-3, 3e-2])
        t = float(rng.uniform(0, dyn.cycle_s))
        g_rhs, none = sim.generalized(t, qf, jacobian=False)
        g_jac, jg = sim.generalized(t, qf)
        assert none is None and jg.shape == (5, 5)
        assert np.array_equal(g_rhs, g_jac)


def _six_component_gait(cfg, z_off: float, tmp_path):
    """The load-line cycle's applied load as six given components (as the test above writes it)."""
    g = run_gait(cfg)
    t = np.arange(1000) / 1000.0
    axial, zero = g.axial(t), np.zeros(1000)
    f = tmp_path / "six.csv"
    f.write_text("percent,flexion_rad,fx_n,fy_n,fz_n,mx_nm,my_nm,mz_nm\n" + "".join(
        ",".join(map(repr, row)) + "\n" for row in np.column_stack(
            [100 * t, g.z_r(t), g.ap(t), -axial, zero, axial * z_off, g.ie_torque(t), zero]).tolist()))
    return load_gait(f)


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
@pytest.mark.parametrize("loads", ["load line", "tilted", "six-component"])
def test_the_compiled_right_hand_side_is_the_python_one_to_the_bit(surrogate6_model, family, loads, tmp_path):
    """On a compiled six-DOF surrogate the force-controlled cycle's right-hand side is one compiled
    call (knee_contact/rhs6.py): at random states and times it equals the Python path's to the
    bit, and so does its Jacobian, for each way of applying the loads; a pose outside the limits is
    refused by the Python path's message; and one cycle is the Python path's cycle, bit for bit."""
    from knee_contact.backends import make_backend

    cfg, _, model = surrogate6_model
    dyn = dataclasses.replace(cfg.dynamics, dof=6, axial_tilt_deg=2.0 if loads == "tilted" else 0.0)
    backend = make_backend(cfg, family, model)
    gait = _six_component_gait(cfg, -dyn.axial_offset_medial_fraction * 0.08, tmp_path) \
        if loads == "six-component" else run_gait(cfg)
    sim = GaitSimulation(backend, gait, dyn, 0.08)
    assert sim.rhs.__name__ == "_rhs_compiled"
    rng = np.random.default_rng(5)
    q0 = sim.equilibrium(0.1)
    for _ in range(200):
        s = np.concatenate([q0 + rng.normal(0, [2e-4, 2e-6, 1e-4, 1e-3, 1e-2]), rng.normal(0, 0.01, 5)])
        t = float(rng.uniform(0.0, 2.0 * gait.period))
        assert np.array_equal(sim.rhs(t, s), np.asarray(sim._rhs_python(t, s)))
        assert np.array_equal(sim.jac(t, s), sim._jac_python(t, s))
    far = np.concatenate([q0, np.zeros(5)])
    far[4] = math.radians(60)  # rotation beyond contact.pose_limits
    with pytest.raises(KneeContactError, match="rotation") as e:
        sim.rhs(0.1, far)
    assert "\n" not in str(e.value)
    if loads == "load line":
        compiled = sim.run()
        python = GaitSimulation(backend, gait, dyn, 0.08)
        python.rhs, python.jac = python._rhs_python, python._jac_python
        ref = python.run()
        for key in ("x", "y", "z_t", "adduction", "rotation", "fx", "fy", "fz", "mx", "my", "mz"):
            assert np.array_equal(getattr(compiled, key), getattr(ref, key)), key


def test_a_backend_without_a_compiled_kernel_keeps_the_python_right_hand_side(ef_backend, default_config):
    dyn = dataclasses.replace(default_config.dynamics, dof=6)
    assert GaitSimulation(ef_backend, default_gait(dyn.cycle_s), dyn, 0.08).rhs.__name__ == "rhs"


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_the_planar_cycle_on_a_compiled_surrogate_is_its_python_path_to_the_bit(family):
    """The planar restriction's compiled right-hand side and Jacobian (knee_contact/rhs6.py with
    the planar kernels) against GaitSimulation._rhs_plane and _jac_plane, at random states and
    over a cycle (the stored planar model of test/data/cycle_reference)."""
    from knee_contact.backends import make_backend

    ref = DATA / "cycle_reference"
    cfg = load_config(ref / "planar.yaml")
    backend = make_backend(cfg, family, ref / "planar_model")
    sim = GaitSimulation(backend, run_gait(cfg), cfg.dynamics)
    assert sim.rhs.__name__ == "_rhs_compiled"
    rng = np.random.default_rng(8)
    q0 = sim.equilibrium(0.2)
    for _ in range(200):
        s = np.concatenate([q0 + rng.normal(0, [2e-4, 2e-6]), rng.normal(0, 0.01, 2)])
        t = float(rng.uniform(0.0, 2.0 * cfg.dynamics.cycle_s))
        assert np.array_equal(sim.rhs(t, s), np.asarray(sim._rhs_python(t, s)))
        assert np.array_equal(sim.jac(t, s), np.asarray(sim._jac_python(t, s)))
    python = GaitSimulation(backend, run_gait(cfg), cfg.dynamics)
    python.rhs, python.jac = python._rhs_python, python._jac_python
    a, b = sim.run(), python.run()
    for key in ("x", "y", "fx", "fy", "mz"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    with pytest.raises(KneeContactError, match="x_t"):
        sim.rhs(0.1, np.array([0.2, q0[1], 0.0, 0.0]))  # x_t 200 mm: outside contact.pose_limits
