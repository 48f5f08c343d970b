"""Every cycle the simulator runs, against trajectories stored before the simulator was made one.

test/data/cycle_reference holds the two small surrogate models (planar Kriging and poly-Fourier;
six-DOF Kriging) and the configurations they were built for, so these references do not depend
on a refit: the planar EF, Kriging and poly-Fourier cycles and the six-DOF EF and Kriging cycles
must stay within 1e-9 m (and 1e-9 rad) of what commit 4fe8af0 computed. (The planar EF cycle's
own reference, older still, is test/data/planar_cycle_reference.npz, checked in test_dynamics6.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from knee_contact.backends import insert_width, make_backend, run_gait
from knee_contact.config import load_config
from knee_contact.dynamics import simulate

REF = Path(__file__).parent / "data" / "cycle_reference"
TOL = 1e-9  # m and rad: issue 20's bar for a change of structure


@pytest.fixture(scope="module")
def stored():
    return np.load(REF / "cycles.npz")


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_the_planar_surrogate_cycle_is_unchanged(stored, family):
    cfg = load_config(REF / "planar.yaml")
    tr = simulate(make_backend(cfg, family, REF / "planar_model"), run_gait(cfg), cfg.dynamics)
    assert tr.dof == 3
    assert np.max(np.abs(tr.x - stored[f"planar_{family}_x"])) <= TOL
    assert np.max(np.abs(tr.y - stored[f"planar_{family}_y"])) <= TOL


@pytest.mark.parametrize("backend", ["ef", "kriging"])
def test_the_six_dof_cycle_is_unchanged(stored, backend):
    cfg = load_config(REF / "six.yaml")
    model = REF / "six_model" if backend != "ef" else None
    tr = simulate(make_backend(cfg, backend, model), run_gait(cfg), cfg.dynamics, insert_width(cfg))
    assert tr.dof == 6
    assert np.max(np.abs(tr.pose() - stored[f"six_{backend}_q"])) <= TOL
