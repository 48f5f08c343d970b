"""Bad input, fuzzed (hypothesis, derandomised, bounded): every input ends in a result or
a knee_contact error with a message -- never another exception, never code run from a file.
The number of inputs tried per kind is printed at the end of the session."""

from __future__ import annotations

import json
import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from conftest import FUZZ_COUNTS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from knee_contact.cli import main as cli_main
from knee_contact.config import load_config
from knee_contact.errors import KneeContactError
from knee_contact.gait import load_gait
from knee_contact.geometry import load_mesh
from knee_contact.service import LoadService
from knee_contact.surrogate import load_surrogate
from knee_contact.surrogate.model import content_hash

FUZZ = settings(derandomize=True, deadline=None, max_examples=120,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _count(kind: str) -> None:
    FUZZ_COUNTS[kind] = FUZZ_COUNTS.get(kind, 0) + 1


def _one_line(capsys, code: int) -> None:
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("knee-contact: error: "), err


# --------------------------------------------------------------------------- config files
KEYS = ["geometry", "contact", "surrogate", "dynamics", "ros", "law", "elastic_modulus_pa", "regions",
        "cells", "x_mm", "points", "mass_kg", "rtol", "loads_n", "max_batch", "femoral_mesh", "bogus"]
leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9), st.floats(allow_nan=True),
                 st.text(max_size=8), st.lists(st.floats(-1e3, 1e3), max_size=3))
tree = st.recursive(leaf, lambda ch: st.dictionaries(st.sampled_from(KEYS), ch, max_size=4), max_leaves=12)


@FUZZ
@given(doc=st.one_of(tree, st.text(max_size=200)))
def test_fuzzed_config_files(tmp_path_factory, doc):
    _count("config files")
    f = tmp_path_factory.mktemp("cfg") / "c.yaml"
    f.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    try:
        load_config(f)
    except KneeContactError as e:
        assert str(e)


def test_fuzzed_config_through_the_cli(tmp_path, capsys):
    for i, text in enumerate(["contact: {law: 3}", "surrogate: {points: -1}", "dynamics: {rtol: .nan}",
                              "ros: {service: 'no slash'}", "{{{", "contact:\n  regions: {}\n"]):
        _count("config files")
        f = tmp_path / f"c{i}.yaml"
        f.write_text(text)
        _one_line(capsys, cli_main(["config", "--config", str(f)]))


# --------------------------------------------------------------------------- gait CSVs
cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 200).map(str),
                 st.sampled_from(["", "x", "1e400", "-", "0x10", " 3 "]))
header = st.lists(st.sampled_from(["time_s", "percent", "flexion_deg", "axial_n", "ap_n", "other"]),
                  min_size=0, max_size=5)


@FUZZ
@given(head=header, rows=st.lists(st.lists(cell, max_size=6), max_size=12))
def test_fuzzed_gait_csvs(tmp_path_factory, head, rows):
    _count("gait CSVs")
    f = tmp_path_factory.mktemp("gait") / "g.csv"
    f.write_text("\n".join([",".join(head), *(",".join(r) for r in rows)]))
    try:
        g = load_gait(f)
    except KneeContactError as e:
        assert str(e)
    else:
        t = np.linspace(0, g.period, 11)
        assert np.all(np.isfinite(g.axial(t)))


# --------------------------------------------------------------------------- STL files
def _box_bytes(scale: float = 1.0) -> bytes:
    m = trimesh.creation.box(extents=[60 * scale, 20 * scale, 80 * scale])
    return m.export(file_type="stl")


@FUZZ
@given(kind=st.sampled_from(["truncate", "nan", "empty", "huge", "tiny", "noise", "flip"]),
       cut=st.integers(0, 2000), seed=st.integers(0, 2**16))
def test_fuzzed_stl_files(tmp_path_factory, kind, cut, seed):
    _count("STL files")
    rng = np.random.default_rng(seed)
    data = bytearray(_box_bytes())
    if kind == "truncate":
        data = data[: min(cut, len(data) - 1)]
    elif kind == "nan":
        off = 84 + 12 + 4 * int(rng.integers(0, 9))
        data[off:off + 4] = struct.pack("<f", math.nan)
    elif kind == "empty":
        data = bytearray()
    elif kind == "huge":
        data = bytearray(_box_bytes(1e4))
    elif kind == "tiny":
        data = bytearray(_box_bytes(1e-4))
    elif kind == "noise":
        data = bytearray(rng.integers(0, 256, cut + 1, dtype=np.uint8).tobytes())
    else:
        i = int(rng.integers(0, len(data)))
        data[i] ^= 0xFF
    f = tmp_path_factory.mktemp("stl") / "m.stl"
    f.write_bytes(bytes(data))
    try:
        mesh = load_mesh(f, 1e-3, "tibial")
    except KneeContactError as e:
        assert "tibial mesh" in str(e)
    else:
        assert np.all(np.isfinite(mesh.vertices)) and 0.01 <= max(mesh.extents) <= 0.5


# --------------------------------------------------------------------------- model directories
@pytest.fixture(scope="module")
def model_dir(surrogate_small_model):
    """test_surrogate.py's SMALL model (conftest: built once for the session); copied before any change."""
    return surrogate_small_model[1]


class _Evil:
    """Unpickling this would create a marker file: proof that code ran from a file."""

    marker = ""

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@FUZZ
@given(action=st.sampled_from(["delete", "json", "shape", "pickle", "hash", "version", "garbage"]),
       name=st.sampled_from(["kriging.npz", "polyfourier.npz", "model.json", "samples.npz"]),
       seed=st.integers(0, 2**16))
def test_fuzzed_model_directories(tmp_path_factory, model_dir, action, name, seed):
    import hashlib

    _count("model directories")
    rng = np.random.default_rng(seed)
    m = tmp_path_factory.mktemp("m") / "model"
    shutil.copytree(model_dir, m)
    marker = m.parent / "pwned"
    meta = json.loads((m / "model.json").read_text())
    target = m / name
    if action == "delete":
        target.unlink()
    elif action == "json":
        keys = list(meta)
        meta[keys[int(rng.integers(0, len(keys)))]] = [None, "x", -1, {"a": 1}][int(rng.integers(0, 4))]
        if rng.integers(0, 2):
            meta["content_hash"] = content_hash(meta)  # half of them re-sealed: the layout checks hold
        (m / "model.json").write_text(json.dumps(meta))
    elif action in ("shape", "pickle") and name.endswith(".npz"):
        arrays = dict(np.load(target))
        k = sorted(arrays)[int(rng.integers(0, len(arrays)))]
        if action == "shape":
            arrays[k] = np.zeros(int(rng.integers(0, 7)))
        else:
            _Evil.marker = str(marker)
            arrays[k] = np.array([_Evil()], dtype=object)
        np.savez(target, **arrays)
        fam = name.removesuffix(".npz")
        meta["files"][fam]["sha256"] = hashlib.sha256(target.read_bytes()).hexdigest()  # a careful attacker
        meta["content_hash"] = content_hash(meta)  # who re-records the content hash too
        (m / "model.json").write_text(json.dumps(meta))
    elif action == "hash":
        target.write_bytes(target.read_bytes() + b"\0")
    elif action == "version":
        meta["version"] = int(rng.integers(2, 99))
        (m / "model.json").write_text(json.dumps(meta))
    else:
        target.write_bytes(rng.integers(0, 256, 200, dtype=np.uint8).tobytes())
    for family in ("kriging", "polyfourier"):
        try:
            s = load_surrogate(m, family)
        except KneeContactError as e:
            assert str(e)
        else:
            assert np.isfinite(s.evaluate(np.array([0.0]), np.array([0.0199]), np.array([0.5])).fy[0])
    assert not marker.exists(), "code ran from a model file"


def test_the_pickle_payload_is_real(tmp_path):
    """The payload of the fuzzer does run code when a reader allows pickles; ours does not."""
    _Evil.marker = str(tmp_path / "pwned")
    np.savez(tmp_path / "a.npz", x=np.array([_Evil()], dtype=object))
    with np.load(tmp_path / "a.npz", allow_pickle=True) as z:
        z["x"]
    assert (tmp_path / "pwned").exists()
    (tmp_path / "pwned").unlink()
    with pytest.raises(ValueError), np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        z["x"]
    assert not (tmp_path / "pwned").exists()


# --------------------------------------------------------------------------- service requests
@pytest.fixture(scope="module")
def services(model_dir):
    from test_surrogate import SMALL

    cfg = load_config(overrides={**SMALL, "ros": {"max_batch": 64}})  # the model's configuration
    services = [LoadService(cfg, "ef"), LoadService(cfg, "kriging", model_dir),
                LoadService(cfg, "polyfourier", model_dir)]
    assert all(s.ok for s in services), [s.error for s in services]
    return services


num = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-0.05, 0.1))
arr = st.lists(num, max_size=80)


@FUZZ
@given(x=arr, y=arr, z=arr, which=st.integers(0, 2))
def test_fuzzed_service_requests(services, x, y, z, which):
    _count("service requests")
    ans = services[which].compute_loads(x, y, z)
    if ans.success:
        assert len({len(x), len(y), len(z)}) == 1 and 0 < len(x) <= 64
        assert all(np.all(np.isfinite(v)) and len(v) == len(x) for v in ans.arrays.values())
    else:
        assert ans.message



@pytest.fixture(scope="module")
def service6(surrogate6_model):
    cfg, _, model = surrogate6_model
    svc = LoadService(cfg, "kriging", model, max_batch=32)
    assert svc.ok, svc.error
    return svc


# Any pose within the default contact.pose_limits (far outside the surrogate's domain too).
LIMITS6 = load_config().contact.pose_limits.si()
pose6 = st.tuples(*[st.floats(lo, hi) for _, (lo, hi), _ in LIMITS6])


@FUZZ
@given(q=st.lists(pose6, max_size=40), jac=st.booleans(), reg=st.booleans(), short=st.integers(0, 20),
       bad=st.one_of(st.none(), st.tuples(st.integers(0, 5), st.floats(allow_nan=True, allow_infinity=True))))
def test_fuzzed_six_dof_surrogate_requests(service6, q, jac, reg, short, bad):
    """compute_wrench of a six-DOF surrogate, and compute of its plane: an answer, finite where the
    surrogate models the value (NaN where it does not), or a one-line message."""
    _count("six-DOF surrogate requests")
    cols = [[p[k] for p in q] for k in range(6)]
    if bad is not None and q:
        cols[bad[0]][-1] = bad[1]  # any float, NaN and inf included, in the last pose
    cut = short < 6 and len(q) > 0
    if cut:
        cols[short] = cols[short][:-1]  # one coordinate short: refused
    ans = service6.compute_wrench(*cols, jacobian=jac, regions=reg)
    if ans.success:
        n = len(q)
        assert not cut and 0 < n <= 32 and ans.in_domain.shape == (n,)
        for k in ("wrench", *(("jacobian",) if jac else ()), *(("region_wrench",) if reg else ())):
            assert ans.arrays[k].shape[0] == n and np.all(np.isfinite(ans.arrays[k])), k
        assert np.isnan(ans.arrays["contact_area"]).all()
    else:
        assert ans.message and "\n" not in ans.message
    planar = service6.compute_loads(cols[0], cols[1], cols[3])
    assert planar.success or planar.message
    if planar.success:
        assert all(np.all(np.isfinite(v)) and len(v) == len(cols[0]) for v in planar.arrays.values())
