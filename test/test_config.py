"""Configuration: defaults, merging, validation with errors that name the key."""

from __future__ import annotations

import pytest

from knee_contact.config import load_config
from knee_contact.errors import ConfigError


def test_defaults_are_the_documented_ones(default_config):
    c = default_config.contact
    assert (c.law, c.elastic_modulus_pa, c.poisson_ratio, c.layer_thickness_mm) == ("linear", 463e6, 0.46, 6.0)
    assert set(c.regions) == {"medial", "lateral"}
    assert all(r.cells == (100, 100) for r in c.regions.values())
    assert default_config.geometry.femoral_mesh is None
    # K = (1 - nu) E / ((1 + nu)(1 - 2 nu))
    assert c.aggregate_modulus == pytest.approx(0.54 * 463e6 / (1.46 * 0.08))


def test_user_file_merges_over_defaults(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("contact:\n  law: nonlinear\n  elastic_modulus_pa: 5.0e8\n"
                 "  regions:\n    all: {x_mm: [-20, 20], z_mm: [-30, 30], cells: [50, 60]}\n")
    cfg = load_config(f)
    assert cfg.contact.law == "nonlinear" and cfg.contact.elastic_modulus_pa == 5e8
    assert cfg.contact.poisson_ratio == 0.46  # kept from the defaults
    assert list(cfg.contact.regions) == ["all"]  # regions are replaced as a whole
    assert cfg.contact.regions["all"].cells == (50, 60)
    assert cfg.hash() != load_config().hash()


@pytest.mark.parametrize("text,match", [
    ("contact:\n  lawz: linear\n", "unknown config key 'contact.lawz'"),
    ("contact:\n  elastic_modulus_pa: -1.0\n", "'contact.elastic_modulus_pa' = -1.0: expected a positive"),
    ("contact:\n  poisson_ratio: 0.5\n", "'contact.poisson_ratio' = 0.5"),
    ("contact:\n  law: elastic\n", "'contact.law' = 'elastic': expected one of linear | nonlinear"),
    ("contact:\n  layer_thickness_mm: six\n", "'contact.layer_thickness_mm' = 'six': expected a finite number"),
    ("contact:\n  elastic_modulus_pa: .nan\n", "expected a finite number"),
    ("contact:\n  regions:\n    a: {x_mm: [5, 1], z_mm: [0, 1]}\n", "'contact.regions.a.x_mm'"),
    ("contact:\n  regions:\n    a: {x_mm: [0, 1], z_mm: [0, 1], cells: [10]}\n", "expected a list of 2"),
    ("geometry:\n  femoral_mesh: a.stl\n", "both femoral_mesh and tibial_mesh"),
    ("geometry:\n  mesh_units: inch\n", "expected one of mm | m"),
    ("geometry:\n  insert_feature_angle_deg: 200\n", r"'geometry.insert_feature_angle_deg' = 200.0: expected an angle"),
    ("- a\n- b\n", "must hold a mapping"),
    ("contact: [1, 2\n", "not valid YAML"),
    ("dynamics:\n  gait_columns: {flex: a}\n", "'dynamics.gait_columns.flex' = 'a': expected a role among time, "
     "flexion"),
    ("dynamics:\n  gait_columns: {ap: [1]}\n", r"'dynamics.gait_columns.ap' = \[1\]: expected a string or a number"),
    ("dynamics:\n  gait_columns: {fx: a, ie: b}\n", "'dynamics.gait_columns.ie' = 'b': expected no ie beside"),
    ("dynamics:\n  gait_loads_file: jr.sto\n", "'dynamics.gait_loads_file' = 'jr.sto': expected null unless "
     "dynamics.gait_file"),
])
def test_bad_config_is_refused_with_the_key(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(f)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "none.yaml")


def test_model_hash_follows_the_mesh_files_bytes_not_their_paths(tmp_path):
    import shutil

    from knee_contact.config import check_model_binding
    from knee_contact.errors import GeometryError, ModelMismatchError
    from knee_contact.geometry import export_meshes, load_implant

    a = tmp_path / "a"
    export_meshes(load_implant(load_config().geometry), a)
    shutil.copytree(a, tmp_path / "b")

    def cfg(d):
        f = tmp_path / f"{d}.yaml"
        f.write_text(f"geometry:\n  femoral_mesh: {d}/femoral_component.stl\n  tibial_mesh: {d}/tibial_insert.stl\n")
        return load_config(f)

    built = cfg("a").model_binding()
    assert cfg("b").model_hash() == built["hash"]  # a moved copy is the same implant
    assert built["determined_by"]["geometry"]["femoral_mesh"]["bytes"] == (a / "femoral_component.stl").stat().st_size
    assert "implant" not in built["determined_by"]["geometry"]  # unused with meshes
    check_model_binding(built, cfg("b"), "model 'x'")
    data = bytearray((tmp_path / "b" / "femoral_component.stl").read_bytes())
    data[-10] ^= 1  # one bit of one vertex
    (tmp_path / "b" / "femoral_component.stl").write_bytes(bytes(data))
    with pytest.raises(ModelMismatchError, match=r"geometry differs \(first at geometry\.femoral_mesh\.sha256\)"):
        check_model_binding(built, cfg("b"), "model 'x'")
    with pytest.raises(ModelMismatchError, match="records no configuration hash"):
        check_model_binding({"hash": 3}, cfg("a"), "model 'x'")
    (tmp_path / "b" / "tibial_insert.stl").unlink()
    with pytest.raises(GeometryError, match=r"tibial mesh .* does not exist"):
        cfg("b").model_hash()


def test_a_planar_hypercube_too_small_for_the_fields_is_refused():
    """A planar Latin hypercube of fewer points than a condyle's fields are fitted on is refused
    before any analysis (it used to run them all, then stop at the fit), naming the key; an
    adaptive design takes its own initial points."""
    with pytest.raises(ConfigError, match=r"surrogate\.points.*29.*at least 30 with design lhs"):
        load_config(overrides={"surrogate": {"points": 29}})
    assert load_config(overrides={"surrogate": {"points": 30}}).surrogate.points == 30
    assert load_config(overrides={"surrogate": {"points": 20, "design": "adaptive"}}).surrogate.points == 20


def test_a_six_dof_design_too_small_for_the_poly_fourier_global_form_is_refused():
    """The six-DOF model fits both families: a design with no more points than the poly-Fourier
    global form's terms (a quadratic in five inputs, 21, and one harmonic pair, 8) is refused
    before any analysis, naming the key."""
    small = {"surrogate6": {"design": "lhs", "points": 29, "kriging": {"trend_degree": 1}}}
    with pytest.raises(ConfigError, match=r"surrogate6\.points.*29.*poly-Fourier global form's 29 terms"):
        load_config(overrides=small)
    assert load_config(overrides={"surrogate6": {**small["surrogate6"], "points": 30}}).surrogate6.points == 30
