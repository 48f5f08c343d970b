"""A run's output for any DOF: one Sample, one bag layout, one OpenSim export.

A planar run's bag and files are the projection of the six-DOF code path onto the plane. They
are checked against test/data/run_output_reference.json: the SHA-256 of every bag message and
of the exported .sto/.mot files, written by commit 4fe8af0 (before the planar and six-DOF
twins were one code path) for the synthetic runs of :func:`synthetic_run`
(``tools/run_output_reference.py`` wrote it), and against the trajectories themselves.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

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


def test_bags_and_opensim_files_are_those_of_the_twin_code(tmp_path):
    """Planar and six-DOF runs give, message for message and byte for byte, the bags and
    .sto/.mot files that the separate planar and six-DOF functions of commit 4fe8af0 wrote."""
    ref = json.loads(REFERENCE.read_text())
    for kind in KINDS:
        (tmp_path / kind).mkdir()
        assert write_outputs(kind, tmp_path / kind) == ref[kind], kind
