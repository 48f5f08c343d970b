"""Gait input, dynamics against closed-form solutions, bags and comparison."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from conftest import SpringBackend

from knee_contact.backends import EFBackend
from knee_contact.bag import TOPIC_APPLIED, TOPIC_CONTACT, TOPIC_INFO, TOPIC_JOINTS, read_run, write_trajectory
from knee_contact.compare import compare
from knee_contact.config import load_config
from knee_contact.dynamics import GaitSimulation, simulate
from knee_contact.gait import GaitError, default_gait, load_gait
from knee_contact.static import static_analysis


def _constant_gait(tmp_path, flexion_deg=30.0, axial=2000.0, ap=0.0, period=1.0):
    f = tmp_path / "const.csv"
    rows = ["time_s,flexion_deg,axial_n,ap_n"]
    for i in range(6):
        rows.append(f"{i * period / 5:.6f},{flexion_deg},{axial},{ap}")
    f.write_text("\n".join(rows) + "\n")
    return load_gait(f)


# ------------------------------------------------------------------------ gait input
def test_default_gait_is_periodic_at_iso_levels():
    g = default_gait()
    s = g.sample(2001)
    assert s["axial_n"].max() == pytest.approx(2600, abs=30)
    assert 150 < s["axial_n"][s["t"] > 0.7].min() and s["axial_n"][s["t"] > 0.7].max() < 200
    assert 0 <= s["flexion_deg"].min() < 0.5 and 57 < s["flexion_deg"].max() < 59
    assert -275 < s["ap_n"].min() < -255 and 105 < s["ap_n"].max() < 115
    for sp in (g.flexion, g.axial, g.ap):  # smooth and periodic: value and slope close up
        assert sp(0.0) == pytest.approx(sp(1.0)) and sp(0.0, 1) == pytest.approx(sp(1.0, 1))


def test_gait_sampler_matches_the_splines():
    g = default_gait()
    s = g.sampler()
    for t in np.linspace(0, 2.0, 97):
        zr, dzr, fx, fy = s(t)
        assert zr == pytest.approx(float(g.z_r(t)), abs=1e-14)
        assert dzr == pytest.approx(float(g.z_r(t, 1)), abs=1e-12)
        assert fx == pytest.approx(float(g.ap(t % 1.0)), abs=1e-9)
        assert fy == pytest.approx(-float(g.axial(t % 1.0)), abs=1e-9)


def test_percent_csv_and_closing_row(tmp_path):
    f = tmp_path / "g.csv"
    f.write_text("percent,flexion_deg,axial_n,ap_n\n0,0,200,0\n25,20,2000,-100\n50,5,2500,80\n"
                 "75,50,170,0\n100,0,200,0\n")
    g = load_gait(f, period=2.0)
    assert g.period == 2.0
    assert math.degrees(float(g.z_r(0.5))) == pytest.approx(20.0)
    assert float(g.axial(1.0)) == pytest.approx(2500.0)


@pytest.mark.parametrize("text,match", [
    ("time_s,flexion_deg,axial_n\n0,0,1\n", "missing column 'ap_n'"),
    ("flexion_deg,axial_n,ap_n\n0,1,2\n", "exactly one time column"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.1,abc,100,0\n0.2,0,100,0\n0.3,0,100,0\n",
     "row 3, column 'flexion_deg': 'abc' is not a number"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.1,0,nan,0\n0.2,0,100,0\n0.3,0,100,0\n",
     "row 3, column 'axial_n': 'nan' is not finite"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.2,0,100,0\n0.1,0,100,0\n0.3,0,100,0\n",
     "row 4, column 'time_s': time 0.1 does not increase"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.1,0,100,0\n0.2,0,100\n0.3,0,100,0\n",
     "row 4, column 'ap_n': '' is not a number"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.1,0,-5,0\n0.2,0,100,0\n0.3,0,100,0\n",
     "row 3, column 'axial_n': a negative axial force"),
    ("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n", "at least 4"),
    ("", "is empty"),
])
def test_bad_gait_files_are_refused_with_row_and_column(tmp_path, text, match):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(GaitError, match=match):
        load_gait(f)
    with pytest.raises(GaitError, match=match):  # closing a cycle never excuses bad data
        load_gait(f, close="blend")


# A recorded cycle: its last row (the cycle's end) is near, not at, its first.
OPEN_CYCLE = ("time_s,flexion_deg,axial_n,ap_n\n0.0,2,300,10\n0.25,20,2400,-200\n0.5,8,1500,60\n"
              "0.8,55,200,5\n0.9,40,190,0\n1.0,3.5,330,14\n")


def test_an_open_cycle_is_refused_naming_gait_close(tmp_path):
    f = tmp_path / "open.csv"
    f.write_text(OPEN_CYCLE)
    with pytest.raises(GaitError, match=r"row 7: .* differs by flexion \+1\.5 deg, axial \+30 N, AP \+4 N.*"
                                        r"--gait-close blend"):
        load_gait(f)


def test_blend_closes_an_open_cycle_over_the_stated_fraction(tmp_path):
    f = tmp_path / "open.csv"
    f.write_text(OPEN_CYCLE)
    g = load_gait(f, close="blend", fraction=0.2)
    assert g.period == 1.0
    assert "+1.5 deg" in g.note and "+30 N" in g.note and "+4 N" in g.note and "20 %" in g.note
    # Rows before the last 20 % are kept as they are; at the window's middle (t = 0.9, the
    # quintic step's w = 1/2) half the jump is taken off; the end is the start.
    for t, flex, axial, ap in ((0.0, 2, 300, 10), (0.25, 20, 2400, -200), (0.5, 8, 1500, 60), (0.8, 55, 200, 5),
                               (0.9, 40 - 0.75, 190 - 15, 0 - 2), (1.0, 2, 300, 10)):
        assert math.degrees(float(g.z_r(t))) == pytest.approx(flex, abs=1e-9), t
        assert float(g.axial(t % 1.0)) == pytest.approx(axial, abs=1e-9), t
        assert float(g.ap(t % 1.0)) == pytest.approx(ap, abs=1e-9), t
    closed = tmp_path / "closed.csv"
    closed.write_text(OPEN_CYCLE.replace("1.0,3.5,330,14", "1.0,2,300,10"))
    assert load_gait(closed, close="blend").note is None  # nothing to close


# Gait files as labs have them: unit suffixes, OpenSim .mot/.sto, a second loads file, six components.
LBF = 0.45359237 * 9.80665  # N per lbf, from its definition (the pound mass under standard gravity)


def _wave(s):
    """A smooth cycle at fractions s of it: flexion (deg), axial, AP (N), IE torque (N m)."""
    s = np.asarray(s, float)
    return (5 + 40 * np.sin(np.pi * s) ** 2, 300 + 2000 * np.sin(np.pi * s) ** 2, -100 * np.sin(2 * np.pi * s),
            3 * np.sin(2 * np.pi * s))


def _rows(*cols):
    """Rows of plain floats (their repr is the number) from columns."""
    return zip(*(np.asarray(c, float).tolist() for c in cols), strict=True)


def _sto(path, name, columns, data, in_degrees=None, extra=()):
    """An OpenSim storage file as OpenSim writes one: key=value header, endheader, tab-separated rows."""
    head = [name, "version=1", f"nRows={len(data)}", f"nColumns={len(columns)}"]
    head += [f"inDegrees={in_degrees}"] if in_degrees else []
    path.write_text("\n".join([*head, *extra, "endheader", "\t".join(columns),
                               *("\t".join(repr(float(v)) for v in row) for row in data)]) + "\n")
    return path


def test_unit_suffixes_convert_once_to_si(tmp_path):
    """The same cycle in SI and in lab units (ms, rad, lbf, kN, lbf in) is the same gait."""
    s = np.linspace(0, 1, 21)
    flex, axial, ap, ie = _wave(s)
    si = tmp_path / "si.csv"
    si.write_text("time_s,flexion_deg,axial_n,ap_n,ie_torque_nm\n" + "".join(
        f"{0.8 * a!r},{b!r},{c!r},{d!r},{e!r}\n" for a, b, c, d, e in _rows(s, flex, axial, ap, ie)))
    lab = tmp_path / "lab.csv"
    lab.write_text("Time_ms,flexion_rad,AXIAL_LBF,ap_kn,ie_torque_lbfin\n" + "".join(
        f"{800 * a!r},{math.radians(b)!r},{c / LBF!r},{d / 1000!r},{e / (LBF * 0.0254)!r}\n"
        for a, b, c, d, e in _rows(s, flex, axial, ap, ie)))
    g0, g1 = load_gait(si), load_gait(lab)
    assert g0.period == pytest.approx(0.8, abs=1e-15) and g1.period == pytest.approx(0.8, abs=1e-12)
    t = np.linspace(0, 0.8, 57)
    assert np.max(np.abs(g1.z_r(t) - g0.z_r(t))) < 1e-12
    for a, b in ((g1.axial, g0.axial), (g1.ap, g0.ap), (g1.ie_torque, g0.ie_torque)):
        assert np.max(np.abs(a(t) - b(t))) < 1e-9
    assert float(g1.axial(0.4)) == pytest.approx(2300.0, rel=1e-12)  # the row at mid-cycle, in N


def test_opensim_mot_honours_in_degrees_and_the_column_mapping(tmp_path):
    s = np.linspace(0, 1, 26)
    flex, axial, ap, _ = _wave(s)
    cols = ["time", "hip_flexion_r", "knee_angle_r", "knee_r_on_tibia_r_in_tibia_r_fx",
            "knee_r_on_tibia_r_in_tibia_r_fy"]
    mapping = {"flexion": "knee_angle_r", "axial": "-knee_r_on_tibia_r_in_tibia_r_fy",
               "ap": "knee_r_on_tibia_r_in_tibia_r_fx"}
    deg = _sto(tmp_path / "deg.mot", "Coordinates", cols, np.column_stack([s, 0 * s, flex, ap, -axial]), "yes",
               ["", "Units are S.I. units (second, meters, Newtons, ...)", "Angles are in degrees.", ""])
    rad = _sto(tmp_path / "rad.sto", "Coordinates", cols, np.column_stack([s, 0 * s, np.radians(flex), ap, -axial]),
               "no")
    g = load_gait(deg, columns=mapping)
    assert math.degrees(float(g.z_r(0.2))) == pytest.approx(flex[5], abs=1e-12)  # degrees converted
    assert float(g.axial(0.2)) == pytest.approx(axial[5], abs=1e-9)  # the joint's -fy on the tibia
    assert float(g.ap(0.2)) == pytest.approx(ap[5], abs=1e-9)
    t = np.linspace(0, 1, 41)
    assert np.max(np.abs(load_gait(rad, columns=mapping).z_r(t) - g.z_r(t))) < 1e-14
    # A constant instead of a column, in SI units.
    assert np.all(load_gait(deg, columns={**mapping, "ap": 0}).ap(t) == 0)


def test_a_loads_file_joins_the_gait_on_its_own_times(tmp_path):
    """An inverse-kinematics .mot and a JointReaction .sto: on the same times the rows are taken as
    they are; on other times the loads are interpolated (a cubic spline: close to the function)."""
    s = np.linspace(0, 1, 51)
    flex, axial, ap, _ = _wave(s)
    ik = _sto(tmp_path / "ik.mot", "Coordinates", ["time", "knee_angle_r"], np.column_stack([1.2 + s, flex]), "yes")
    jr_cols = ["time", "knee_r_on_tibia_r_in_tibia_r_fx", "knee_r_on_tibia_r_in_tibia_r_fy"]
    same = _sto(tmp_path / "same.sto", "JointReaction", jr_cols, np.column_stack([1.2 + s, ap, -axial]), "no")
    mapping = {"flexion": "knee_angle_r", "axial": "-knee_r_on_tibia_r_in_tibia_r_fy",
               "ap": "knee_r_on_tibia_r_in_tibia_r_fx"}
    g = load_gait(ik, columns=mapping, loads=same)
    assert g.source == f"{ik} + {same}"
    assert [float(g.axial(v)) for v in s[:-1:7]] == pytest.approx(list(axial[:-1:7]), abs=1e-9)
    s2 = np.linspace(-0.02, 1.03, 80)  # other times, spanning the trial
    _, a2, p2, _ = _wave(s2)
    other = _sto(tmp_path / "other.sto", "JointReaction", jr_cols, np.column_stack([1.2 + s2, p2, -a2]), "no")
    g2 = load_gait(ik, columns=mapping, loads=other, close="blend")  # the end row is interpolated too
    assert "axial" in g2.note
    # A cubic spline's error bound, (5/384) h^4 max|f''''| with h = 1.05/79 and f = 1000 (1 - cos 2 pi s) N,
    # is 6.3e-4 N (measured 5.0e-4 N), before the blend window.
    assert np.max(np.abs(g2.axial(s[:45]) - axial[:45])) < 1e-3
    # The same from the configuration: paths relative to its file, the mapping under dynamics.
    user = tmp_path / "user.yaml"
    user.write_text("dynamics:\n  gait_file: ik.mot\n  gait_loads_file: same.sto\n  gait_columns: {flexion: "
                    "knee_angle_r, axial: -knee_r_on_tibia_r_in_tibia_r_fy, ap: knee_r_on_tibia_r_in_tibia_r_fx}\n")
    from knee_contact.backends import run_gait

    gc = run_gait(load_config(user))
    assert gc.source == g.source and float(gc.axial(0.3)) == float(g.axial(0.3))
    short = _sto(tmp_path / "short.sto", "JointReaction", jr_cols, np.column_stack([1.3 + s, ap, -axial]), "no")
    with pytest.raises(GaitError, match=r"covers t = 0\.1\.\.1\.1 s of the gait file's 0\.\.1 s"):
        load_gait(ik, columns=mapping, loads=short)


_MOT = "Coordinates\nversion=1\nnRows=4\nnColumns=3\ninDegrees=yes\nendheader\ntime\tknee_angle_r\tload_n\n" + "".join(
    f"{t}\t{10 + t}\t{900 + t}\n" for t in (0, 1, 2, 3))


@pytest.mark.parametrize("name,text,mapping,match", [
    ("g.mot", _MOT.replace("endheader\n", ""), {}, "no 'endheader' line"),
    ("g.mot", _MOT.replace("nRows=4", "nRows=5"), {}, "header nRows=5, but the file has 4 data rows"),
    ("g.mot", _MOT.replace("inDegrees=yes\n", ""), {"flexion": "knee_angle_r", "axial": "load_n", "ap": 0},
     "column 'knee_angle_r' .flexion. is an angle, but the header has no inDegrees"),
    ("g.mot", _MOT, {"flexion": "knee_angle_l", "axial": "load_n", "ap": 0},
     r"no column 'knee_angle_l'; '.*g\.mot' has time, knee_angle_r, load_n$"),
    ("g.mot", _MOT, {"axial": "load_n", "ap": 0},
     r"missing column 'flexion_deg' .*--gait-columns flexion=COLUMN.*has time, knee_angle_r, load_n$"),
    ("g.csv", "time_s,flexion,axial_n,ap_n\n0,0,1,0\n", {}, "column 'flexion' .flexion. carries no unit: name it "
     "flexion_deg"),
    ("g.csv", "time_s,flexion_deg,axial_mm,ap_n\n0,0,1,0\n", {}, "column 'axial_mm' is in mm .a length., but axial "
     "needs a force"),
    ("g.csv", "time_s,flexion_deg,axial_n,ap_n,fx_n\n0,0,1,0,0\n", {}, "has both load-line columns"),
    ("g.csv", "time_s,flexion_deg,axial_n,axial_lbf,ap_n\n0,0,1,1,0\n", {}, "2 columns for axial"),
    ("g.csv", "time_s,flexion_deg,fx_n,fy_n\n0,0,1,0\n", {}, "missing column 'fz_n'"),
    ("g.csv", "time_s,flexion_deg,axial_n,ap_n\n0,0,1,0\n", {"fx": "a", "axial": "b"}, "no axial beside the six"),
    ("g.csv", "time_s,flexion_deg,axial_n,ap_n\n0,0,1,0\n", {"flex": "a"}, "expected a role among time, flexion"),
    ("g.csv", "time_s,flexion_deg,axial_n,ap_n\n0,0,1,0\n", {"time": "-time_s"}, "time cannot be negated"),
    ("g.xlsx", "", {}, r"expected a \.csv, \.mot or \.sto file"),
])
def test_bad_gait_inputs_are_refused_in_one_line(tmp_path, name, text, mapping, match):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(GaitError, match=match) as err:
        load_gait(f, columns=mapping)
    assert "\n" not in str(err.value)


def test_a_six_component_gait_and_the_planar_cycle(tmp_path):
    """fx..mz give the loads on the femur; axial and ap follow from fy and fx; a planar run refuses them."""
    from knee_contact.dynamics import DynamicsError

    s = np.linspace(0, 1, 11)
    flex, axial, ap, ie = _wave(s)
    f = tmp_path / "six.csv"
    f.write_text("percent,flexion_deg,fx_n,fy_lbf,fz_n,mx_nm,my_nm,mz_nm\n" + "".join(
        f"{100 * a!r},{b!r},{c!r},{-d / LBF!r},5,{0.01 * d!r},{e!r},0.5\n"
        for a, b, c, d, e in _rows(s, flex, ap, axial, ie)))
    g = load_gait(f)
    assert g.applied_wrench is not None and len(g.applied_wrench) == 6
    assert float(g.axial(0.3)) == pytest.approx(axial[3], rel=1e-12) and float(g.ap(0.3)) == pytest.approx(ap[3])
    assert float(g.ie_torque(0.3)) == pytest.approx(ie[3])
    assert float(g.applied_wrench[3](0.3)) == pytest.approx(0.01 * axial[3])
    extra = g.sampler(applied_wrench=True).extra(0.3)
    assert extra == pytest.approx([ap[3], -axial[3], 5.0, 0.01 * axial[3], ie[3], 0.5], abs=1e-9)
    with pytest.raises(DynamicsError, match=r"six-component loads .* only the six-DOF cycle applies \(--dof 6\)"):
        GaitSimulation(SpringBackend(4e7, 0.02), g, load_config().dynamics)
    bad = tmp_path / "up.csv"
    bad.write_text(f.read_text().replace(f",{-float(axial[4]) / LBF!r},", ",10,"))
    with pytest.raises(GaitError, match=r"row 6, column 'fy_lbf': fy > 0 .* pulls the femur off the insert"):
        load_gait(bad)


class _BrokenBelow(SpringBackend):
    """A spring that fails below y0 - 20 um: NaN loads, or a refused pose (as the EF refuses one)."""

    def __init__(self, k, y0, how):
        super().__init__(k, y0)
        self.how = how

    def wrench(self, q, jacobian=False, detail=True):
        if q[1] < self.y0 - 2e-5:
            if self.how == "nan":
                from knee_contact.wrench import Wrench

                return Wrench(np.full(6, math.nan), np.full((6, 6), math.nan) if jacobian else None)
            from knee_contact.errors import ContactError

            raise ContactError(f"pose y_t = {q[1]:.6g} m refused")
        return super().wrench(q, jacobian, detail)


@pytest.mark.parametrize("method", ["LSODA", "BDF"])
@pytest.mark.parametrize("how,match", [("nan", "gave a non-finite load"), ("refuse", "refused")])
def test_integration_failure_is_an_error_naming_the_time(tmp_path, method, how, match):
    from knee_contact.dynamics import DynamicsError

    dyn = dataclasses.replace(load_config().dynamics, method=method)
    g = _constant_gait(tmp_path, axial=2000.0)  # equilibrium 50 um down: the spring breaks on the way
    with pytest.raises(DynamicsError, match=rf"integration stopped near t = (\S+) s: .*{match}") as err:
        GaitSimulation(_BrokenBelow(4e7, 0.02, how), g, dyn).run(initial=(0.0, 0.02, 0.0, 0.0))
    # Free fall from rest under 2000 N on 5 kg (the spring helps, so a little later): 20 um at ~0.3 ms.
    t_fail = float(err.value.args[0].split("t = ")[1].split(" s")[0])
    assert math.sqrt(2 * 2e-5 / (2000.0 / 5.0)) < t_fail < 1e-3


# ------------------------------------------------------------------------ closed forms
def test_damped_linear_spring_matches_the_analytic_solution(tmp_path):
    cfg = load_config()
    k, m, c, axial = 1e5, 5.0, 50.0, 1000.0
    dyn = dataclasses.replace(cfg.dynamics, mass_kg=m, damping_y_ns_per_m=c, ap_stiffness_n_per_mm=0.0,
                              rtol=1e-9, atol_m=1e-12, atol_m_per_s=1e-10)
    g = _constant_gait(tmp_path, axial=axial)
    y0 = 0.02
    y_eq = y0 - axial / k
    a0 = 1e-4
    traj = GaitSimulation(SpringBackend(k, y0), g, dyn).run(initial=(0.0, y_eq + a0, 0.0, 0.0))
    w = math.sqrt(k / m)
    z = c / (2 * math.sqrt(k * m))
    wd = w * math.sqrt(1 - z * z)
    t = traj.t
    exact = y_eq + a0 * np.exp(-z * w * t) * (np.cos(wd * t) + z * w / wd * np.sin(wd * t))
    assert np.max(np.abs(traj.y - exact)) < 1e-4 * a0
    assert traj.info["solver_status"] == 0
    # It oscillates (zero crossings at the damped frequency) and decays.
    crossings = np.count_nonzero(np.diff(np.sign(traj.y - y_eq)))
    assert crossings == pytest.approx(2 * wd / (2 * math.pi) * t[-1], abs=2)
    assert abs(traj.y[-1] - y_eq) < a0 * math.exp(-z * w * t[-1]) * 1.01


def test_undamped_spring_conserves_energy(tmp_path):
    cfg = load_config()
    k, m = 2e5, 5.0
    dyn = dataclasses.replace(cfg.dynamics, mass_kg=m, damping_y_ns_per_m=0.0, damping_x_ns_per_m=0.0,
                              ap_stiffness_n_per_mm=0.0, rtol=1e-10, atol_m=1e-13, atol_m_per_s=1e-11)
    g = _constant_gait(tmp_path, axial=500.0)
    sim = GaitSimulation(SpringBackend(k, 0.02, kx=3e4), g, dyn)
    y_eq = 0.02 - 500.0 / k
    traj = sim.run(initial=(1e-4, y_eq - 5e-5, 0.0, 0.01))
    energy = 0.5 * m * (traj.vx**2 + traj.vy**2) + 0.5 * k * (traj.y - y_eq) ** 2 + 0.5 * 3e4 * traj.x**2
    # BDF is slightly dissipative; at rtol 1e-10 over 32 periods the drift stays tiny.
    assert np.ptp(energy) < 1e-5 * energy[0]


def test_constant_load_settles_at_the_static_analysis(tmp_path, default_model, default_config):
    """EF contact, constant 2 kN at 30 deg: released from 20 um above the static y_t, the
    run settles where the static analysis puts it (and F_y carries the load)."""
    zr = math.radians(30.0)
    (res,) = static_analysis(default_model, 0.0, zr, [2000.0])
    dyn = dataclasses.replace(default_config.dynamics, ap_stiffness_n_per_mm=0.0, cycle_s=0.3)
    g = _constant_gait(tmp_path, flexion_deg=30.0, axial=2000.0, period=0.3)
    sim = GaitSimulation(EFBackend(default_model), g, dyn)
    x0, y0 = sim.equilibrium(0.0)
    assert x0 == pytest.approx(0.0, abs=1e-9) and y0 == pytest.approx(res.y, abs=1e-10)
    traj = sim.run(initial=(0.0, res.y + 2e-5, 0.0, 0.0))
    assert traj.y[-1] == pytest.approx(res.y, abs=2e-8)
    assert traj.fy[-1] == pytest.approx(2000.0, rel=1e-3)
    assert abs(traj.x[-1]) < 1e-7


def test_bdf_and_lsoda_agree_on_the_default_cycle_with_a_spring(tmp_path):
    cfg = load_config()
    g = default_gait()
    back = SpringBackend(4e7, 0.02, kx=5e4)
    runs = {}
    for method in ("LSODA", "BDF"):
        dyn = dataclasses.replace(cfg.dynamics, method=method)
        runs[method] = simulate(back, g, dyn)
    assert np.max(np.abs(runs["LSODA"].y - runs["BDF"].y)) < 1e-8
    assert np.max(np.abs(runs["LSODA"].x - runs["BDF"].x)) < 1e-7


# ------------------------------------------------------------------------ bags
@pytest.fixture(scope="module")
def spring_run():
    cfg = load_config()
    return simulate(SpringBackend(4e7, 0.02, kx=5e4), default_gait(), cfg.dynamics)


def test_bag_round_trip_with_rosbags_and_mcap(tmp_path, spring_run):
    info = {**spring_run.info, "note": "test"}
    counts = write_trajectory(tmp_path / "run", spring_run, info)
    n = len(spring_run.t)
    assert counts == {TOPIC_JOINTS: n, TOPIC_CONTACT: n, TOPIC_APPLIED: n, TOPIC_INFO: 1}
    rec = read_run(tmp_path / "run")
    for key in ("t", "x", "y", "z_r", "vx", "vy", "vz", "fx", "fy", "mz", "applied_fx", "applied_fy"):
        assert np.allclose(getattr(rec, key), getattr(spring_run, key), rtol=0, atol=1e-9 if key == "t" else 0)
    assert rec.info["note"] == "test" and rec.info["backend"] == "spring"
    # The mcap reader with its own ROS 2 decoder sees the same samples.
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    mcaps = list((tmp_path / "run").glob("*.mcap"))
    assert len(mcaps) == 1
    ys, fys, seen = [], [], set()
    with open(mcaps[0], "rb") as fh:
        for _, channel, _, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            seen.add(channel.topic)
            if channel.topic == TOPIC_JOINTS:
                assert list(msg.name) == ["x_t", "y_t", "z_r"]
                ys.append(msg.position[1])
            elif channel.topic == TOPIC_CONTACT:
                assert msg.header.frame_id == "tibia"
                fys.append(msg.wrench.force.y)
    assert seen == {TOPIC_JOINTS, TOPIC_CONTACT, TOPIC_APPLIED, TOPIC_INFO}
    assert np.array_equal(ys, spring_run.y) and np.array_equal(fys, spring_run.fy)
    meta = (tmp_path / "run" / "metadata.yaml").read_text()
    assert "knee_contact.run_info" in meta and "mcap" in meta


def test_bag_is_never_overwritten(tmp_path, spring_run):
    from knee_contact.bag import BagError

    write_trajectory(tmp_path / "run", spring_run, spring_run.info)
    with pytest.raises(BagError, match="already exists"):
        write_trajectory(tmp_path / "run", spring_run, spring_run.info)
    with pytest.raises(BagError, match="does not exist"):
        write_trajectory(tmp_path / "nodir" / "run", spring_run, spring_run.info)


def test_compare_measures_a_known_offset(tmp_path, spring_run):
    # A sine on y_t (RMS = amplitude / sqrt 2 over whole periods) and a constant on F_x.
    t = spring_run.t
    dy = 3e-6 * np.sin(2 * np.pi * 5 * t / t[-1])
    shifted = dataclasses.replace(spring_run, y=spring_run.y + dy, fx=spring_run.fx - 2.0)
    write_trajectory(tmp_path / "a", spring_run, spring_run.info)
    write_trajectory(tmp_path / "b", shifted, {**spring_run.info, "cpu_s": spring_run.info["cpu_s"] / 4})
    res = compare(tmp_path / "a", [tmp_path / "b"], tmp_path / "cmp")
    (run,) = res["runs"]
    assert run["rms"]["y_t"] == pytest.approx(3e-6 / math.sqrt(2), rel=1e-3)
    assert run["max"]["y_t"] == pytest.approx(3e-6, rel=1e-3)
    assert run["rms"]["fx"] == pytest.approx(2.0) and run["max"]["fx"] == pytest.approx(2.0)
    assert run["rms"]["x_t"] == 0.0 and run["cpu_ratio"] == pytest.approx(4.0)
    assert (tmp_path / "cmp" / "comparison.png").stat().st_size > 10000
    saved = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert saved["runs"][0]["rms"]["y_t"] == pytest.approx(run["rms"]["y_t"])


@pytest.mark.slow
def test_cli_simulate_and_compare(cli, tmp_path):
    gait = tmp_path / "g.csv"
    gait.write_text("percent,flexion_deg,axial_n,ap_n\n0,10,800,0\n25,30,1500,-50\n50,20,1000,40\n"
                    "75,40,300,0\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dynamics:\n  cycle_s: 0.2\n")
    bag = tmp_path / "runs" / "deep" / "ef"  # parents created, as ros2 bag record -o does
    r = cli("simulate", "--backend", "ef", "--gait", str(gait), "--config", str(cfg), "--out",
            str(bag), "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert d["solver_status"] == 0 and d["samples"] == 201 and d["force_evaluations"] > 0
    assert d["cpu_s"] > 0 and d["wall_s"] > 0 and d["in_domain"] is True
    rec = read_run(bag)  # the bag holds what the run reported
    assert len(rec.t) == d["samples"] and [rec.y.min(), rec.y.max()] == pytest.approx(d["y_range"], abs=1e-12)
    before = sorted(p.name for p in bag.iterdir())
    r = cli("simulate", "--backend", "ef", "--out", str(bag))
    assert r.code == 2 and "already exists" in r.err
    assert sorted(p.name for p in bag.iterdir()) == before
    r = cli("simulate", "--backend", "kriging", "--out", str(tmp_path / "k"))
    assert r.code == 2 and "needs a surrogate model directory" in r.err
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,flexion_deg,axial_n,ap_n\n0,0,100,0\n0.1,x,100,0\n0.2,0,100,0\n0.3,0,100,0\n")
    r = cli("simulate", "--backend", "ef", "--gait", str(bad), "--out", str(tmp_path / "b"))
    assert r.code == 2 and "row 3, column 'flexion_deg'" in r.err and "Traceback" not in r.err


def test_cli_gait_close(cli, tmp_path):
    gait = tmp_path / "open.csv"  # the open cycle in 0.2 s, to keep the EF run short
    head, *rows = OPEN_CYCLE.strip().splitlines()
    gait.write_text("\n".join([head, *(f"{float(r.split(',')[0]) * 0.2:g},{r.split(',', 1)[1]}" for r in rows)]))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dynamics:\n  output_step_s: 0.01\n")
    r = cli("simulate", "--backend", "ef", "--gait", str(gait), "--config", str(cfg), "--out", str(tmp_path / "a"))
    assert r.code == 2 and "--gait-close" in r.err and len(r.err.strip().splitlines()) == 1
    assert not (tmp_path / "a").exists()
    r = cli("simulate", "--backend", "ef", "--gait", str(gait), "--config", str(cfg), "--gait-close", "blend",
            "--out", str(tmp_path / "b"), "--json")
    assert r.code == 0, r.err
    assert "note:" in r.err and "+1.5 deg" in r.err and "10 %" in r.err
    assert r.json()["solver_status"] == 0 and "+30 N" in r.json()["gait_note"]
    cfg.write_text("dynamics:\n  output_step_s: 0.01\n  gait_close: blend\n  gait_close_fraction: 0.25\n")
    r = cli("config", "--config", str(cfg), "--json")
    assert r.json()["config"]["dynamics"]["gait_close"] == "blend"


@pytest.mark.slow
def test_lab_gaits_run_with_the_documented_command_lines(cli, tmp_path, default_model, default_config):
    """The documented command lines (docs/reference.md, README): a lab CSV in lbf over seconds
    whose trial does not close; an OpenSim inverse-kinematics .mot with a JointReaction .sto; the
    pair's six components in six DOF (in process). Short trials (0.25 s) and --no-scene keep the
    EF runs short."""
    from knee_contact.backends import insert_width
    from knee_contact.compare import medial_share
    from knee_contact.dynamics import GaitSimulation

    s = np.linspace(0, 1, 21)
    flex, axial, ap, ie = _wave(s)
    t = 0.4 + 0.25 * s  # the trial starts at 0.4 s
    lab = tmp_path / "lab_gait.csv"
    rows = [f"{a!r},{b!r},{c / LBF!r},{d / LBF!r}" for a, b, c, d in _rows(t, flex, axial, ap)]
    rows[-1] = ",".join(repr(float(v)) for v in (t[-1], flex[0] + 1.5, axial[0] / LBF + 20, ap[0] / LBF))  # open
    lab.write_text("time_s,flexion_deg,axial_lbf,ap_lbf\n" + "\n".join(rows) + "\n")
    bag = tmp_path / "runs" / "lab" / "ef"
    r = cli("simulate", "--backend", "ef", "--gait", str(lab), "--gait-close", "blend", "--out", str(bag), "--json",
            "--no-scene")
    assert r.code == 0, r.err
    assert "+1.5 deg" in r.json()["gait_note"] and f"{20 * LBF:+.4g} N" in r.json()["gait_note"]  # in N
    rec = read_run(bag)
    assert rec.t[-1] == pytest.approx(0.25) and len(rec.t) == 251
    assert rec.applied_fy[125] == pytest.approx(-axial[10], abs=1e-6)  # mid-trial row, lbf read as N

    coords = ["time", "pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r"]
    ik = _sto(tmp_path / "ik.mot", "Coordinates", coords, np.column_stack([t, 0 * t, 20 + 0 * t, flex, 0 * t]), "yes",
              ["", "Units are S.I. units (second, meters, Newtons, ...)", "Angles are in degrees.", ""])
    jr = "knee_r_on_tibia_r_in_tibia_r_"
    jr_cols = ["time", *(jr + c for c in ("fx", "fy", "fz", "mx", "my", "mz", "px", "py", "pz"))]
    # A medial load line's moment on the femur (-axial 5.6 mm) and the IE torque: on the tibia, as on the femur.
    sto = _sto(tmp_path / "jr.sto", "JointReaction", jr_cols, np.column_stack(
        [t, ap, -axial, 0 * t, -0.0056 * axial, ie, 0 * t, 0 * t, 0.02 + 0 * t, 0 * t]), "no")
    bag = tmp_path / "runs" / "osim" / "ef"
    r = cli("simulate", "--backend", "ef", "--gait", str(ik), "--gait-loads", str(sto), "--gait-columns",
            f"flexion=knee_angle_r,axial=-{jr}fy,ap={jr}fx", "--out", str(bag), "--json", "--no-scene")
    assert r.code == 0, r.err
    rec = read_run(bag)
    assert rec.z_r[125] == pytest.approx(math.radians(flex[10]), abs=1e-12)
    assert (rec.applied_fx[125], rec.applied_fy[125]) == pytest.approx((ap[10], -axial[10]), abs=1e-9)
    six = {"flexion": "knee_angle_r", **{c: jr + c for c in ("fx", "fy", "fz", "mx", "my", "mz")}}
    dyn6 = dataclasses.replace(default_config.dynamics, dof=6)
    tr = GaitSimulation(EFBackend(default_model), load_gait(ik, columns=six, loads=sto), dyn6,
                         insert_width(default_config)).run()
    # The split follows the given adduction moment: 0.5 + 5.6 / 42 to the medial condyle (lever rule).
    assert medial_share(tr) == pytest.approx(0.5 + 5.6 / 42, abs=0.01)
    r = cli("simulate", "--backend", "ef", "--gait", str(ik), "--gait-loads", str(sto), "--gait-columns",
            f"flexion=knee_angle_l,axial=-{jr}fy,ap={jr}fx", "--out", str(tmp_path / "bad"))
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err
    assert "no column 'knee_angle_l'" in r.err and "knee_angle_r" in r.err and f"{jr}fy" in r.err
    r = cli("simulate", "--backend", "ef", "--gait", str(ik), "--gait-columns", "knee_angle_r", "--out",
            str(tmp_path / "bad"))
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1 and "expected ROLE=COLUMN pairs" in r.err


def test_unwritable_output_is_refused_before_the_run(cli, tmp_path):
    r = cli("simulate", "--backend", "ef", "--out", "/proc/knee_contact_test/bag")
    assert r.code == 2 and "cannot create directory '/proc/knee_contact_test'" in r.err
    assert "Traceback" not in r.err
    r = cli("build-surrogate", "--out", "/proc/knee_contact_test_model")
    assert r.code == 2 and "cannot write the model" in r.err and "Traceback" not in r.err
    r = cli("compare", str(tmp_path / "none"), str(tmp_path / "none"), "--out", str(tmp_path / "cmp"))
    assert r.code == 2 and "cannot read bag" in r.err


@pytest.fixture
def full_disk(tmp_path):
    """A 120 kB file system: a run's bag with its 3D scene (the meshes alone are MBs) does not fit."""
    import subprocess

    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=120k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


@pytest.mark.slow
def test_disk_full_stops_the_run_with_a_clear_error(cli, tmp_path, full_disk):
    (full_disk / "earlier.txt").write_text("an earlier result")
    gait = tmp_path / "g.csv"
    gait.write_text("percent,flexion_deg,axial_n,ap_n\n0,10,800,0\n25,30,1500,-50\n50,20,1000,40\n75,40,300,0\n")
    cfg = tmp_path / "c.yaml"  # a 0.2 s cycle: its bag with the 3D scene's meshes (MBs) still does not fit
    cfg.write_text("dynamics:\n  cycle_s: 0.2\n")
    r = cli("simulate", "--backend", "ef", "--gait", str(gait), "--config", str(cfg), "--out", str(full_disk / "bag"))
    assert r.code == 2, r.err
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in r.err
    assert (full_disk / "earlier.txt").read_text() == "an earlier result"
