"""The surrogate's analysis engine and adaptive design: Dask clusters of real processes, a
build killed with SIGKILL and resumed, refusals, and the Kriging predictive variance."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import BIN, SMALL_SCENE

from knee_contact.config import load_config
from knee_contact.surrogate.engine import JOURNAL
from knee_contact.surrogate.fields import Kriging, kriging_variance

LOADS = [10.0, 1010.0, 2010.0, 3010.0]


def _config(tmp_path: Path, name: str, **surrogate) -> Path:
    data = {**SMALL_SCENE, "surrogate": {**SMALL_SCENE["surrogate"], "holdout_poses": 5, **surrogate}}
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def _exe(name: str) -> str:
    return str(BIN / name)


def _journal(out: Path) -> tuple[dict, list[dict]]:
    lines = (out / JOURNAL).read_text().splitlines()
    return json.loads(lines[0]), [json.loads(ln) for ln in lines[1:]]


def _popen(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    # Own session: the whole group (a local cluster's workers too) can be killed by its id.
    return subprocess.Popen(args, cwd=cwd, start_new_session=True, env={**os.environ, "PYTHONWARNINGS": "ignore"},
                            **kw)


def _kill_group(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=30)


def _wait_records(out: Path, proc: subprocess.Popen, count: int, timeout: float = 120) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        path = out / JOURNAL
        if path.is_file() and path.read_bytes().count(b"\n") > count:
            return
        assert proc.poll() is None, "the build ended before it could be interrupted"
        time.sleep(0.02)
    raise AssertionError(f"no {count} analyses journalled in {timeout} s")


@pytest.mark.slow
def test_build_killed_then_resumed_computes_each_analysis_once_refuses_another_implant_refits_from_it(cli, tmp_path):
    points = 36
    cfg = _config(tmp_path, "a.yaml", points=points, loads_n=LOADS, workers=1)
    out = tmp_path / "m"
    proc = _popen([_exe("knee-contact"), "build-surrogate", "--config", str(cfg), "--out", str(out), "--json"],
                  tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_records(out, proc, 8)
        still_running = proc.poll() is None
    finally:
        _kill_group(proc)
    assert still_running and not (out / "model.json").exists()
    _, before = _journal(out)
    assert 8 <= len(before) < 2 * points

    # Another implant or contact law may not take over the interrupted build: both hashes named.
    other = _config(tmp_path, "b.yaml", points=points, loads_n=LOADS, workers=1)
    data = yaml.safe_load(other.read_text())
    data["contact"]["elastic_modulus_pa"] = 500.0e6
    other.write_text(yaml.safe_dump(data))
    r = cli("build-surrogate", "--config", str(other), "--out", str(out), "--json")
    head, _ = _journal(out)
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1, r.err
    assert "interrupted build" in r.err and head["hash"] == load_config(cfg).analyses_hash()
    assert head["hash"][:12] in r.err and load_config(other).analyses_hash()[:12] in r.err

    r = cli("build-surrogate", "--config", str(cfg), "--out", str(out), "--json")
    assert r.code == 0, r.err
    rep = r.json()
    resumed_points = sum(1 for rec in before if len(rec["loads"]) == len(LOADS))
    assert rep["resumed_analyses"] == resumed_points * len(LOADS) > 0
    # Each design point is analysed per condyle (2), alone.
    assert rep["static_analyses"] + rep["resumed_analyses"] == 2 * points * len(LOADS) == rep["design_analyses"]
    _, after = _journal(out)
    keys = [(rec["x"], rec["z_r"], tuple(rec["loads"]), rec.get("region", "")) for rec in after]
    assert len(keys) == len(set(keys)) == 2 * points + 5  # each design point per condyle and hold-out pose once
    assert after[:len(before)] == before  # appended to, never rewritten

    # Other fits of the same implant (another Kriging start count) take every analysis from the
    # journal: none computed, no EF model built, nothing appended, the same rows fitted.
    samples = dict(np.load(out / "samples.npz"))
    refit = _config(tmp_path, "c.yaml", points=points, loads_n=LOADS, workers=1, kriging={"starts": 2})
    r = cli("build-surrogate", "--config", str(refit), "--out", str(out), "--json")
    assert r.code == 0, r.err
    rep2 = r.json()
    assert rep2["reused"] is False and rep2["static_analyses"] == 0
    assert rep2["resumed_analyses"] == rep["design_analyses"] and rep2["engine"]["ef_models_built"] == 0
    assert _journal(out) == (head, after)
    again = np.load(out / "samples.npz")
    assert set(again.files) == set(samples) and all(np.array_equal(again[k], samples[k]) for k in samples)

    # The resumed model is the one an uninterrupted build makes.
    r = cli("build-surrogate", "--config", str(cfg), "--out", str(tmp_path / "fresh"), "--json")
    assert r.code == 0, r.err
    a, b = np.load(out / "kriging.npz"), np.load(tmp_path / "fresh" / "kriging.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_journals_of_older_versions_are_taken_over_refused_or_started_anew(tmp_path):
    """A version-2 journal was bound to a whole build's hash: it is taken over (records kept,
    header rewritten to this version's analyses hash) when it is this build's, or the finished
    model's on the same implant and contact law; refused when it is another build's interrupted
    one; started anew when it is the finished model's of another implant."""
    from knee_contact.config import MODEL_SECTIONS, recorded_analyses_hash
    from knee_contact.errors import ModelMismatchError
    from knee_contact.surrogate.engine import JOURNAL_FORMAT, JOURNAL_VERSION, Journal, Task

    cfg = load_config(_config(tmp_path, "a.yaml"))
    binding, mine = cfg.model_binding(MODEL_SECTIONS[3]), cfg.analyses_hash()
    rec = {"x": 0.001, "z_r": 0.2, "loads": [10.0], "rows": [[10.0, 0.02, 0.1, 10.0, 0.0, 5.0, 0.0]], "error": ""}
    out = tmp_path / "m"
    out.mkdir()

    def write(version: int, h: str) -> None:
        head = {"format": JOURNAL_FORMAT, "version": version, "hash": h}
        (out / JOURNAL).write_text(json.dumps(head) + "\n" + json.dumps(rec) + "\n")

    def opened(**kw) -> Journal:
        j = Journal.open(out, mine, fresh=False, build_hash=binding["hash"], **kw)
        j.close()
        return j

    taken = ({"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION, "hash": mine}, [rec])
    write(2, binding["hash"])
    assert list(opened().records) == [Task.from_record(rec).key] and _journal(out) == taken
    assert list(opened().records) == [Task.from_record(rec).key] and _journal(out) == taken  # now this version's
    other_fits = {**binding, "hash": "f" * 64}  # the same sections' digests: another build of the same analyses
    write(2, "f" * 64)
    assert len(opened(finished=other_fits).records) == 1 and _journal(out) == taken
    write(2, "e" * 64)
    with pytest.raises(ModelMismatchError, match=f"{'e' * 12}.*{mine[:12]}"):
        opened(finished=other_fits)
    write(JOURNAL_VERSION, "e" * 64)
    with pytest.raises(ModelMismatchError, match="interrupted build for another implant or contact law"):
        opened()
    other_implant = {"hash": "d" * 64, "sections": {**binding["sections"], "contact": "c" * 64}}
    theirs = recorded_analyses_hash(other_implant)
    assert theirs is not None and theirs != mine
    for version, h in ((2, "d" * 64), (JOURNAL_VERSION, theirs)):
        write(version, h)
        assert opened(finished=other_implant).records == {}
        head, recs = _journal(out)
        assert head["hash"] == mine and recs == []
    write(1, binding["hash"])  # rows without edge shares: never resumed
    assert opened().records == {} and _journal(out)[1] == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_build_on_a_separately_started_scheduler_survives_a_killed_worker(cli, tmp_path):
    sched_file = tmp_path / "scheduler.json"
    procs = [_popen([_exe("dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(sched_file)], tmp_path,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    build = None
    try:
        t0 = time.monotonic()
        while not sched_file.is_file() and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(_popen([_exe("dask"), "worker", "--scheduler-file", str(sched_file), "--nthreads", "1",
                                 "--no-nanny", "--no-dashboard"], tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        # Both workers connected before the build starts, so that each gets tasks before one is
        # killed (on a loaded machine the second could connect late and compute nothing).
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        points = 100  # 205 tasks: the worker is killed while most remain (at 50 the fits once finished first)
        cfg = _config(tmp_path, "c.yaml", points=points, loads_n=LOADS)
        out = tmp_path / "m"
        build = _popen([_exe("knee-contact"), "build-surrogate", "--config", str(cfg), "--out", str(out),
                        "--scheduler", address, "--json"], tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True)
        _wait_records(out, build, 10, timeout=180)
        victim = procs[1]
        # The victim must have built its EF model and delivered results before it dies: a worker
        # whose model build ran late could otherwise be killed before its first 17 ms task
        # returned, while the other had journalled 10 (it failed so once on this machine).
        def _models_built() -> int:  # on a worker (nested: pickled by value, not by this test's module)
            from knee_contact.surrogate import engine

            return engine._BUILT

        with Client(address, timeout="30s") as client:
            addr = next(a for a, pid in client.run(os.getpid).items() if pid == victim.pid)
            t0 = time.monotonic()
            while client.run(_models_built, workers=[addr])[addr] < 1 and time.monotonic() - t0 < 120:
                time.sleep(0.05)
        done = (out / JOURNAL).read_bytes().count(b"\n")
        _wait_records(out, build, done + 20, timeout=180)
        os.kill(victim.pid, signal.SIGKILL)  # a worker lost mid-task: its tasks go to the other
        victim.wait(timeout=30)
        assert build.poll() is None
        stdout, stderr = build.communicate(timeout=300)
        assert build.returncode == 0, stderr
        rep = json.loads(stdout)
        assert rep["engine"]["kind"] == "dask-scheduler" and rep["engine"]["scheduler"] == address
        assert rep["static_analyses"] == 2 * points * len(LOADS) and rep["resumed_analyses"] == 0
        # Both workers computed, and each built each EF model it used (a condyle's, the joint's for
        # the hold-out) once for all its tasks.
        assert rep["engine"]["worker_processes"] == 2 and 4 <= rep["engine"]["ef_models_built"] <= 2 * 3
        _, recs = _journal(out)
        keys = [(rec["x"], rec["z_r"], tuple(rec["loads"]), rec.get("region", "")) for rec in recs]
        assert len(keys) == len(set(keys)) == 2 * points + 5
    finally:
        if build is not None:
            _kill_group(build)
        for p in reversed(procs):
            _kill_group(p)


@pytest.mark.slow
def test_unreachable_scheduler_is_refused(cli, tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    r = cli("build-surrogate", "--out", str(tmp_path / "m"), "--scheduler", address, "--json")
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1, r.err
    assert r.err.startswith("knee-contact: error:") and address in r.err


def test_adaptive_build_learning_curve_and_budget(cli, tmp_path):
    budget = 210  # 6 analyses a point: 3 loads x 2 condyles; the model needs 30 points
    cfg = _config(tmp_path, "d.yaml", design="adaptive", workers=1, holdout_poses=20,
                  adaptive={"initial_points": 20, "batch_points": 5, "max_analyses": budget,
                            "tolerance_fy_rel": 1e-6, "candidates": 400})
    out = tmp_path / "m"
    r = cli("build-surrogate", "--config", str(cfg), "--out", str(out), "--json", timeout=400)
    assert r.code == 0, r.err
    rep = r.json()
    assert rep["design"] == "adaptive" and rep["adaptive"]["stopped_by"] == "budget"
    assert rep["design_analyses"] == rep["static_analyses"] <= budget
    assert rep["design_analyses"] > budget - 5 * 6  # spent up to the last batch that fits
    curve = json.loads((out / "learning_curve.json").read_text())
    sizes = [n for n, _ in curve["adaptive"]]
    assert sizes == sorted(set(sizes)) and sizes[0] == 20 * 6 and sizes[-1] == rep["design_analyses"]
    assert curve["adaptive"] == rep["learning_curve"]
    assert [n for n, _ in curve["lhs"]] == [n for n in sizes if n // 6 > 15]
    assert curve["adaptive"][-1][1] == pytest.approx(rep["holdout"]["kriging"]["fy_rel_rms"])
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pts = np.load(out / "samples.npz")["design"]
    assert len(pts) * 6 == rep["design_analyses"] and len(np.unique(pts, axis=0)) == len(pts)  # none twice
    # The model answers with a configuration that does not repeat how its design was chosen (the
    # same implant and contact law, the default LHS design keys), and says how it was chosen.
    base = _config(tmp_path, "base.yaml")
    r = cli("loads", "--config", str(base), "--model", str(out), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30", "--json")
    assert r.code == 0, r.err
    ans = r.json()
    assert ans["backend"] == "kriging" and ans["fy"] > 0
    assert ans["model_design"]["section"] == "surrogate" and ans["model_design"]["design"] == "adaptive"
    assert ans["model_design"]["adaptive"]["max_analyses"] == budget
    r = cli("simulate", "--config", str(base), "--model", str(out), "--out", str(tmp_path / "run"), "--json")
    assert r.code == 0, r.err
    assert r.json()["backend"] == "kriging"
    # What the model is valid for is still checked: another contact law is refused in one line.
    other = tmp_path / "e.yaml"
    other.write_text(yaml.safe_dump({**SMALL_SCENE, "contact": {**SMALL_SCENE.get("contact", {}),
                                                                "elastic_modulus_pa": 600e6}}))
    r = cli("loads", "--config", str(other), "--model", str(out), "--x-mm", "0", "--y-mm", "19.9",
            "--flexion-deg", "30")
    assert r.code == 2 and "contact differs (first at contact.elastic_modulus_pa)" in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_kriging_variance_matches_the_explicit_formula_and_vanishes_at_sites():
    from knee_contact.surrogate.fields import monomial_exponents, monomials

    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (25, 2))
    theta, exps, nugget = np.array([2.0, 5.0]), monomial_exponents(2), 1e-10
    q = rng.uniform(-1, 1, (7, 2))
    got = kriging_variance(x, q, theta, exps, nugget)
    # DACE eq. 3.14 with explicit inverses, well conditioned at these length scales.
    big_r = np.exp(-((x[:, None, :] - x[None, :, :]) ** 2) @ theta) + np.eye(len(x)) * (nugget + 10 * 2.2e-16 * 25)
    ri = np.linalg.inv(big_r)
    f = monomials(x, exps)
    for i, p in enumerate(q):
        r = np.exp(-((p - x) ** 2) @ theta)
        u = f.T @ ri @ r - monomials(p[None], exps)[0]
        want = 1 + u @ np.linalg.solve(f.T @ ri @ f, u) - r @ ri @ r
        assert got[i] == pytest.approx(want, rel=1e-6, abs=1e-9)
    assert np.all(got > 0) and np.all(kriging_variance(x, x[:5], theta, exps, nugget) < 1e-8)
    # A fitted field scales it by its process variance.
    k = Kriging(load_config().surrogate.kriging).fit(x, np.sin(2 * x[:, 0]) + x[:, 1] ** 2)
    want = k.sigma2 * k.std**2 * kriging_variance(k.x, q, k.theta, k.exps, k.options.nugget)
    assert np.allclose(k.predict_variance(q), want)


def test_python_api_in_process_and_local_cluster_give_the_same_model(tmp_path):
    from knee_contact.surrogate.build import build_surrogate

    cfg = load_config(overrides={**SMALL_SCENE, "surrogate": {**SMALL_SCENE["surrogate"], "holdout_poses": 0,
                                                               "workers": 2}})
    a = build_surrogate(cfg, tmp_path / "a", progress=False)
    b = build_surrogate(cfg, tmp_path / "b", progress=False, in_process=True)
    assert a["engine"]["kind"] == "dask-local" and b["engine"]["kind"] == "in-process"
    assert a["engine"]["ef_models_built"] <= 2 * 2  # per worker, one per condyle
    ka, kb = np.load(tmp_path / "a" / "kriging.npz"), np.load(tmp_path / "b" / "kriging.npz")
    assert all(np.array_equal(ka[k], kb[k]) for k in ka.files)


@pytest.mark.slow
def test_six_dof_adaptive_build_killed_then_resumed_chooses_the_same_design(cli, tmp_path):
    """SIGKILL halfway through a six-DOF adaptive build; the rerun computes only what is not in
    the journal, each analysis once, and makes the model an uninterrupted build makes."""
    budget = 2 * 3 * (30 + 2 * 8)
    data = {"contact": SMALL_SCENE["contact"], "surrogate": {"workers": 1}, "surrogate6": {
        "design": "adaptive", "kriging": {"trend_degree": 1, "starts": 1}, "holdout_poses": 15,
        "adaptive": {"initial_points": 30, "batch_points": 8, "max_analyses": budget, "tolerance_fy_rel": 1e-6,
                     "candidates": 300, "compare_lhs": False}}}
    cfg = tmp_path / "six.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "m6"
    args = [_exe("knee-contact"), "build-surrogate", "--dof", "6", "--config", str(cfg), "--out", str(out), "--json"]
    proc = _popen(args, tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_records(out, proc, 90)  # past the hold-out and the initial design, into the batches
        still_running = proc.poll() is None
    finally:
        _kill_group(proc)
    assert still_running and not (out / "model.json").exists()
    _, before = _journal(out)
    r = cli("build-surrogate", "--dof", "6", "--config", str(cfg), "--out", str(out), "--json")
    assert r.code == 0, r.err
    rep = r.json()
    done_before = sum(len(rec["loads"]) for rec in before if len(rec["loads"]) == 3)
    assert rep["resumed_analyses"] == done_before > 0
    assert rep["static_analyses"] + rep["resumed_analyses"] == rep["design_analyses"] == budget
    _, after = _journal(out)
    keys = [(rec["x"], rec["z_r"], tuple(rec["loads"]), rec["z"], rec["adduction"], rec["rotation"], rec["region"])
            for rec in after]
    assert len(keys) == len(set(keys)) == budget // 3 + 2 * 15
    r = cli("build-surrogate", "--dof", "6", "--config", str(cfg), "--out", str(tmp_path / "fresh"), "--json")
    assert r.code == 0, r.err
    a, b = np.load(out / "kriging.npz"), np.load(tmp_path / "fresh" / "kriging.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)
