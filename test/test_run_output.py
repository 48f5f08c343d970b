"""A run's output for any DOF: one Sample, one bag layout, one OpenSim export.

A planar run's bag and files are the projection of the six-DOF code path onto the plane. They
are checked against test/data/run_output_reference.json: the SHA-256 of every bag message and
of the exported .sto/.mot files, written by commit 4fe8af0 (before the planar and six-DOF
twins were one code path) for the synthetic runs of :func:`synthetic_run` (by
:func:`write_outputs` of this file run with that commit's package), and against the
trajectories themselves.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from knee_contact.dynamics import Trajectory

REFERENCE = Path(__file__).parent / "data" / "run_output_reference.json"
KINDS = ("planar", "six", "six_load_line")
INFO = {"backend": "ef", "cpu_s": 0.5, "axial_offset_m": 0.0042, "solver_status": 0}


def synthetic_run(kind: str, n: int = 23) -> Trajectory:
    """A seeded random run (not a simulation: every value is exercised, none is special).

    ``planar``: dof 3; ``six``: dof 6 with its own applied wrench and two regions;
    ``six_load_line``: dof 6 whose applied wrench is built from the load line (AP, axial, IE).
    """
    rng = np.random.default_rng(KINDS.index(kind) + 20)
    t = np.sort(rng.uniform(0.0, 1.3, n))
    col = [rng.normal(size=n) * s for s in (1e-3, 1e-3, 0.3, 1e-2, 1e-2, 1.0, 300.0, 2000.0, 5.0, 50.0, 2000.0)]
    traj = Trajectory(t, *col, info=dict(INFO))
    if kind == "planar":
        return traj
    traj.z_t, traj.adduction, traj.rotation = (rng.normal(size=n) * s for s in (1e-3, 0.02, 0.05))
    traj.fz, traj.mx, traj.my = (rng.normal(size=n) * s for s in (100.0, 3.0, 2.0))
    traj.extra_rates = rng.normal(size=(n, 3)) * [1e-2, 0.1, 0.2]
    if kind == "six":
        traj.applied = rng.normal(size=(n, 6)) * [50, 2000, 10, 5, 3, 1]
        traj.regions = {r: rng.normal(size=(n, 6)) * [20, 1000, 5, 2, 1, 1] for r in ("medial", "lateral")}
    else:
        traj.applied_ie = rng.normal(size=n) * 4.0
    return traj


def output_digest(bag: Path, export: Path) -> dict[str, object]:
    """SHA-256 of the bag's messages in order (topic, stamp, CDR bytes) and of the exported files."""
    from knee_contact.bag import iter_raw

    h = hashlib.sha256()
    topics: dict[str, str] = {}
    for topic, t_ns, data, msgtype in iter_raw(bag):
        topics[topic] = msgtype
        h.update(f"{topic} {t_ns} {len(data)}\n".encode())
        h.update(data)
    files = {f: hashlib.sha256((export / f).read_bytes()).hexdigest() for f in ("coordinates.sto", "contact_loads.mot")}
    return {"messages": h.hexdigest(), "topics": topics, **files}


def write_outputs(kind: str, d: Path) -> dict[str, object]:
    """The bag (write_trajectory) and OpenSim export (export_opensim) of a synthetic run, digested."""
    from knee_contact.bag import write_trajectory
    from knee_contact.opensim_io import export_opensim

    write_trajectory(d / "bag", synthetic_run(kind), INFO)
    export_opensim(d / "bag", d / "osim")
    return output_digest(d / "bag", d / "osim")


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, tuple[Path, dict[str, object]]]:
    """Each synthetic run's directory (bag/, osim/) and its digest, written once."""
    out = {}
    for kind in KINDS:
        d = tmp_path_factory.mktemp(kind)
        out[kind] = (d, write_outputs(kind, d))
    return out


def test_bags_and_opensim_files_are_those_of_the_twin_code(written):
    """Planar and six-DOF runs give, message for message and byte for byte, the bags and
    .sto/.mot files that the separate planar and six-DOF functions of commit 4fe8af0 wrote."""
    ref = json.loads(REFERENCE.read_text())
    for kind in KINDS:
        assert written[kind][1] == ref[kind], kind


def test_a_planar_bag_holds_the_planar_trajectory_to_the_bit(written):
    from knee_contact.bag import JOINTS, TOPIC_APPLIED, TOPIC_CONTACT, TOPIC_JOINTS, iter_raw, read_run, typestore

    traj = synthetic_run("planar")
    bag = written["planar"][0] / "bag"
    rec = read_run(bag)
    assert rec.dof == 3 and rec.regions is None
    assert np.max(np.abs(rec.t - traj.t)) <= 0.5e-9 + 1e-15  # stamps are whole nanoseconds
    for f in ("x", "y", "z_r", "vx", "vy", "vz", "fx", "fy", "mz", "applied_fx", "applied_fy"):
        assert np.array_equal(getattr(rec, f), getattr(traj, f)), f
    ts = typestore()
    got: dict[str, list] = {}
    for topic, _, data, msgtype in iter_raw(bag):
        got.setdefault(topic, []).append(ts.deserialize_cdr(data, msgtype))
    assert {m.name[k] for m in got[TOPIC_JOINTS] for k in range(3)} == set(JOINTS)
    assert all(list(m.name) == list(JOINTS) for m in got[TOPIC_JOINTS])
    assert np.array_equal([m.position for m in got[TOPIC_JOINTS]], np.stack([traj.x, traj.y, traj.z_r], 1))
    assert np.array_equal([m.velocity for m in got[TOPIC_JOINTS]], np.stack([traj.vx, traj.vy, traj.vz], 1))
    assert np.array_equal([m.effort for m in got[TOPIC_JOINTS]], np.stack([traj.fx, traj.fy, traj.mz], 1))

    def six(msgs):
        return np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z,
                          m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z] for m in msgs])

    zero = np.zeros_like(traj.t)
    assert np.array_equal(six(got[TOPIC_CONTACT]), np.stack([traj.fx, traj.fy, zero, zero, zero, traj.mz], 1))
    assert np.array_equal(six(got[TOPIC_APPLIED]), np.stack([traj.applied_fx, traj.applied_fy, *[zero] * 4], 1))


def test_a_six_dof_bag_reads_back_as_its_trajectory(written):
    from knee_contact.bag import read_run

    for kind in ("six", "six_load_line"):
        traj, rec = synthetic_run(kind), read_run(written[kind][0] / "bag")
        assert rec.dof == 6
        assert np.array_equal(rec.pose(), traj.pose()), kind
        for f in ("vx", "vy", "vz", "extra_rates", "fx", "fy", "fz", "mx", "my", "mz"):
            assert np.array_equal(getattr(rec, f), getattr(traj, f)), (kind, f)
        assert (rec.regions or {}).keys() == (traj.regions or {}).keys()
        for r, w in (traj.regions or {}).items():
            assert np.array_equal(rec.regions[r], w), (kind, r)
        if traj.applied is not None:
            assert np.array_equal(rec.applied_fx, traj.applied[:, 0])
        else:  # the load line's IE torque, about the femoral origin and back
            assert np.allclose(rec.applied_ie, traj.applied_ie, rtol=0, atol=1e-12)


def test_a_planar_run_is_the_six_dof_run_projected_on_the_plane():
    """A six-DOF run's samples taken as planar (dof 3) give, byte for byte, the messages of the
    same run with its off-plane coordinates and loads dropped (the planar code path's input)."""
    from knee_contact.bag import TYPES, make_messages, trajectory_samples, typestore

    six = synthetic_run("six_load_line")
    planar = dataclasses.replace(six, z_t=None, adduction=None, rotation=None, fz=None, mx=None, my=None,
                                 applied_ie=None, extra_rates=None)
    assert planar.dof == 3
    ts = typestore()
    n = 0
    for s6, s3 in zip(trajectory_samples(six), trajectory_samples(planar), strict=True):
        s6.dof = 3
        m6, m3 = make_messages(s6), make_messages(s3)
        assert m6.keys() == m3.keys() and len(m3) == 3
        for topic in m3:
            assert bytes(ts.serialize_cdr(m6[topic], TYPES[topic])) == bytes(ts.serialize_cdr(m3[topic], TYPES[topic]))
            n += 1
    assert n == 3 * len(six.t)


def test_a_sample_of_another_dof_is_refused():
    from knee_contact.bag import BagError, Sample

    with pytest.raises(BagError, match="sample dof 4: expected 3"):
        Sample(0.0, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), dof=4)
