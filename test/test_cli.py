"""The knee-contact command line, run as a user runs it (a subprocess)."""

from __future__ import annotations

import math

import pytest


def test_help_lists_the_subcommands(cli):
    r = cli("--help")
    assert r.code == 0
    for cmd in ("loads", "static", "export-geometry", "demo", "config"):
        assert cmd in r.out


def test_loads_json_in_si(cli):
    r = cli("loads", "--backend", "ef", "--x-mm", "0", "--y-mm", "19.9", "--flexion-deg", "30", "--json")
    assert r.code == 0, r.err
    d = r.json()
    assert d["pose"] == {"x_t": 0.0, "y_t": pytest.approx(0.0199), "z_r": pytest.approx(math.radians(30))}
    assert d["fy"] > 100 and abs(d["fx"]) < 1.0
    assert set(d["regions"]) == {"medial", "lateral"}
    assert d["regions"]["medial"]["fy"] + d["regions"]["lateral"]["fy"] == pytest.approx(d["fy"])
    assert 0 < d["contact_area"] < 1e-3 and d["peak_pressure"] > 1e6
    assert "mz" in d


def test_static_json_agrees_with_loads(cli):
    r = cli("static", "--x-mm", "1", "--flexion-deg", "25", "--load-n", "2000", "--json")
    assert r.code == 0, r.err
    s = r.json()
    assert s["fy"] == pytest.approx(2000.0, rel=1e-7) and s["evaluations"] > 0
    r2 = cli("loads", "--x-mm", "1", "--y-mm", repr(s["y"] * 1e3), "--flexion-deg", "25", "--json")
    assert r2.json()["fy"] == pytest.approx(2000.0, rel=1e-6)
    assert r2.json()["fx"] == pytest.approx(s["fx"], rel=1e-6, abs=1e-9)


def test_text_output_and_export(cli, tmp_path):
    r = cli("static", "--x-mm", "0", "--flexion-deg", "30", "--load-n", "1000")
    assert r.code == 0 and "y_t =" in r.out and "EF evaluations" in r.out
    r = cli("export-geometry", "--out", str(tmp_path / "geo"))
    assert r.code == 0, r.err
    assert (tmp_path / "geo" / "femoral_component.stl").stat().st_size > 1000


def _one_line_error(r, *needles: str) -> None:
    assert r.code != 0
    lines = r.err.strip().splitlines()
    assert len(lines) == 1, r.err
    assert lines[0].startswith("knee-contact: error: ")
    assert "Traceback" not in r.err
    for n in needles:
        assert n in lines[0], lines[0]


def test_nan_pose(cli):
    _one_line_error(cli("loads", "--x-mm", "nan", "--y-mm", "20", "--flexion-deg", "0"), "--x-mm = nan")


def test_out_of_range_pose(cli):
    _one_line_error(cli("loads", "--x-mm", "0", "--y-mm", "20", "--flexion-deg", "200"),
                    "z_r = 3.49066 rad is outside contact.pose_limits")


def test_missing_stl(cli, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("geometry: {femoral_mesh: none.stl, tibial_mesh: none2.stl}\n")
    _one_line_error(cli("loads", "--config", str(cfg), "--x-mm", "0", "--y-mm", "20", "--flexion-deg", "0"),
                    "femoral mesh", "none.stl", "does not exist")


def test_broken_stl(cli, tmp_path):
    (tmp_path / "f.stl").write_bytes(b"\x00" * 90)
    (tmp_path / "t.stl").write_bytes(b"\x00" * 90)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("geometry: {femoral_mesh: f.stl, tibial_mesh: t.stl}\n")
    _one_line_error(cli("static", "--config", str(cfg), "--x-mm", "0", "--flexion-deg", "0", "--load-n", "10"),
                    "femoral mesh", "f.stl")


def test_unknown_config_key(cli, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("contact:\n  modulus: 1.0\n")
    _one_line_error(cli("static", "--config", str(cfg), "--x-mm", "0", "--flexion-deg", "0", "--load-n", "10"),
                    "unknown config key 'contact.modulus'")


def test_negative_modulus(cli, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("contact:\n  elastic_modulus_pa: -463.0e6\n")
    _one_line_error(cli("loads", "--config", str(cfg), "--x-mm", "0", "--y-mm", "20", "--flexion-deg", "0"),
                    "contact.elastic_modulus_pa", "-463000000.0", "positive")


def test_load_too_large(cli):
    _one_line_error(cli("static", "--x-mm", "0", "--flexion-deg", "30", "--load-n", "1e8"),
                    "cannot be carried", "layer thickness")


def test_argparse_errors_are_one_usage_line_and_nonzero(cli):
    r = cli("loads", "--x-mm", "abc", "--y-mm", "1", "--flexion-deg", "0")
    assert r.code == 2 and "invalid float value: 'abc'" in r.err and "Traceback" not in r.err


def test_demo_report_names_what_was_run(tmp_path):
    """report.md says which implant and gait a run used, and never calls a surrogate the reference."""
    from knee_contact.config import load_config
    from knee_contact.ros.orchestrate import report_markdown

    mode = {"cpu_s": 0.5, "integration_wall_s": 0.6, "recorded": {"/knee/joint_states": 11}, "service_calls": 40,
            "vs_in_process": {"rms": {"y_t": 0.0}, "in_process_cpu_s": 0.02, "in_process_wall_s": 0.03}}
    run = dict(mode, bag=str(tmp_path / "kriging"), modes={"service": mode}, warnings=[])
    res = {"runs": {"kriging": run}, "modes": ["service"], "comparison": {}}
    assert "Default implant" not in report_markdown(res, load_config())
    text = report_markdown(res, load_config())
    assert "built-in parametric implant and the built-in ISO 14243-1-like gait (default configuration)" in text
    row = next(line for line in text.splitlines() if line.startswith("| Kriging"))
    assert "reference" not in row and "EF was not run" in text and "comparison.png" not in text
    (tmp_path / "g.csv").write_text("percent,flexion_deg,axial_n,ap_n\n0,10,800,0\n50,20,900,0\n75,5,300,0\n"
                                    "90,8,400,0\n")
    user = tmp_path / "user.yaml"
    user.write_text("dynamics:\n  gait_file: g.csv\n  gait_close: blend\n")
    text = report_markdown(res, load_config(user))
    assert "the gait file g.csv (closed by blending) (configuration user.yaml)" in text


def test_demo_report_tables_the_six_dof_surrogates_against_the_ef(tmp_path):
    """The six-DOF section of report.md: one row per surrogate with its errors against the EF
    run (in um, degrees, N, N m), its hold-out, its CPU and the EF's over it, its ROS wall over
    its in-process wall, and its wear against the EF's."""
    import math

    from knee_contact.config import load_config
    from knee_contact.ros.orchestrate import report_markdown

    rms = {"x_t": 2e-6, "y_t": 3e-7, "z_t": 4e-6, "adduction": math.radians(0.002), "rotation": math.radians(0.01),
           "medial_fy": 1.5, "lateral_fy": 1.25, "mx": 0.04, "my": 0.008, "mz": 0.02}
    sur = {"integration_wall_s": 0.066, "cpu_s": 0.06, "recorded": {}, "bag": str(tmp_path / "kriging_6dof"),
           "vs_ef": {"rms": rms, "max": rms},
           "vs_in_process": {"rms": {"x_t": 0.0}, "in_process_cpu_s": 0.05, "in_process_wall_s": 0.06},
           "holdout_fy_rel_rms": {"medial": 0.0144, "lateral": 0.013}, "wear_volume_mm3_per_mc": 35.6,
           "wear_volume_rel_diff": 0.003}
    six = {"vs_in_process": {"rms": {"x_t": 0.0, "z_t": 0.0, "rotation": 0.0, "medial_fy": 0.0},
                             "in_process_cpu_s": 10.0, "in_process_wall_s": 10.5},
           "ranges": {"z_t": [-5e-4, 5e-5], "adduction": [-0.002, 0.005], "rotation": [-0.08, 0.02]},
           "medial_share_stance": 0.63, "integration_wall_s": 10.6, "cpu_s": 10.1, "recorded": {},
           "surrogates": {"kriging": sur}, "model6_dir": str(tmp_path / "model6")}
    res = {"runs": {}, "modes": ["model"], "comparison": {}, "six_dof": six}
    text = report_markdown(res, load_config())
    row = next(line for line in text.splitlines() if line.startswith("| Kriging"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == ["Kriging", "2.00", "0.300", "4.00", "0.0020", "0.0100", "1.50 / 1.25", "0.040 / 0.008 / 0.020",
                     "medial 1.44, lateral 1.30", "0.05", "200x", "1.10x", "35.6 (+0.30 %)"]
    assert "model6" in text and "![six DOF](six_dof.png)" in text
