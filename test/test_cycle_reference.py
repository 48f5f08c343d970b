"""Every cycle the simulator runs, against trajectories stored before the simulator was made one.

test/data/cycle_reference holds the two small surrogate models (planar Kriging and poly-Fourier;
six-DOF Kriging) and the configurations they were built for, so these references do not depend
on a refit: the planar EF, Kriging and poly-Fourier cycles and the six-DOF EF and Kriging cycles
must stay within 1e-9 m (and 1e-9 rad) of what commit 4fe8af0 computed. (The planar EF cycle's
own reference, older still, is test/data/planar_cycle_reference.npz, checked in test_dynamics6.)

The surrogate cycles miss that bar since the surrogates have one compiled evaluator
(knee_contact/surrogate/evaluate.py): its sums run in another order than the BLAS products and
numpy expressions before it, and its Kriging correlations take their exponent expanded, so the
loads differ in the last bits (1e-15 to 1e-14 relative), and the stiff integrator turns that into
2.6e-8 m (planar Kriging), 2.6e-8 m (poly-Fourier) and 4.4e-7 rad (six-DOF rotation). That is
the cycles' rounding floor, not a change of model: scaling the old evaluators' loads by
(1 + 1e-15) moves the cycles by 1.2e-8 m, 2.3e-8 m and 4.3e-7 rad (docs/design.md, section 6).
The 1e-9 bar is kept for them as a strict xfail, beside a bound (ROUNDING_TOL) far above that
floor and far below any error of the model (its bars are 5 um and more).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from knee_contact.backends import insert_width, make_backend, run_gait
from knee_contact.config import load_config
from knee_contact.dynamics import simulate

REF = Path(__file__).parent / "data" / "cycle_reference"
TOL = 1e-9  # m and rad: the bar for a change of structure
ROUNDING_TOL = 1e-6  # m and rad: the surrogate cycles since their evaluator changed (see above)
NEW_EVALUATOR = {"planar_kriging", "planar_polyfourier", "six_kriging"}


def _unchanged(key: str, err: float, request) -> None:
    """err within TOL; for a cycle of the new evaluator within ROUNDING_TOL, and TOL a strict xfail."""
    if key in NEW_EVALUATOR:
        assert err <= ROUNDING_TOL, (key, err)
        request.node.add_marker(pytest.mark.xfail(strict=True, reason=f"{key} moved {err:.2g} by rounding"))
    assert err <= TOL, (key, err)


@pytest.fixture(scope="module")
def stored():
    return np.load(REF / "cycles.npz")


@pytest.mark.parametrize("family", ["kriging", "polyfourier"])
def test_the_planar_surrogate_cycle_is_unchanged(stored, family, request):
    cfg = load_config(REF / "planar.yaml")
    tr = simulate(make_backend(cfg, family, REF / "planar_model"), run_gait(cfg), cfg.dynamics)
    assert tr.dof == 3
    err = max(np.max(np.abs(tr.x - stored[f"planar_{family}_x"])), np.max(np.abs(tr.y - stored[f"planar_{family}_y"])))
    _unchanged(f"planar_{family}", float(err), request)


@pytest.mark.parametrize("backend", ["ef", "kriging"])
def test_the_six_dof_cycle_is_unchanged(stored, backend, request):
    cfg = load_config(REF / "six.yaml")
    model = REF / "six_model" if backend != "ef" else None
    tr = simulate(make_backend(cfg, backend, model), run_gait(cfg), cfg.dynamics, insert_width(cfg))
    assert tr.dof == 6
    _unchanged(f"six_{backend}", float(np.max(np.abs(tr.pose() - stored[f"six_{backend}_q"]))), request)
