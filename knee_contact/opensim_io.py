"""OpenSim files of a run: coordinates (.sto) and contact loads (.mot + ExternalLoads XML).

``export_opensim(bag, out)`` reads a knee_contact bag and writes three files to ``out``:

``coordinates.sto``
    OpenSim storage (STOFileAdapter format, ``inDegrees=yes``): ``time`` (s),
    ``knee_flexion`` = z_r in degrees (+ = flexion), ``knee_tx`` = x_t and ``knee_ty`` = y_t
    in metres, and their speeds ``*_u`` (deg/s, m/s). A six-DOF run adds ``knee_adduction``
    and ``knee_rotation`` (degrees; + valgus and femur internal for a right knee) and
    ``knee_tz`` (m), with their speeds.
``contact_loads.mot``
    The contact load as two ExternalForce data sets: the insert's load on the femoral
    component (``insert_on_femur_*``) and its reaction on the insert (``femur_on_insert_*``).
    Force (N) and torque (N*m) are expressed in the insert frame (x anterior, y superior,
    z lateral) and applied at the femoral origin, ``(x_t, y_t, 0)`` in that frame; the
    torque is then the bag's M_z about the femoral origin, so force, point and torque
    together are the exact resultant. A six-DOF run fills all six components, applied at
    (x_t, y_t, z_t), with the moment about the femoral origin. Its last column, ``axial`` (N,
    + pressing the femur onto the insert), is the run's applied axial force (minus the applied
    wrench's F_y): the input a displacement-controlled re-run of the coordinates needs, which
    the contact's F_y is not (it differs by the damping force c_y y_t', tens of N at heel strike).
    It is left out when the bag has no applied wrench.
``contact_loads.xml``
    OpenSim ``ExternalLoads`` that reads ``contact_loads.mot``: ``insert_on_femur`` applied
    to ``femur_body``, ``femur_on_insert`` applied to ``tibia_body``, both expressed in
    ``tibia_body`` (the insert is rigidly fixed to the tibia; its frame is the insert frame).

Numbers are written with 17 significant digits, so the files carry the bag's values exactly
(degrees are ``math.degrees`` of the bag's radians). Nothing is overwritten.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

import numpy as np

from .bag import PLANAR_COORDS, pose_rates, read_run
from .errors import KneeContactError
from .trajectory import Trajectory

COORDINATES = "coordinates.sto"
LOADS = "contact_loads.mot"
LOADS_XML = "contact_loads.xml"
# The OpenSim coordinate of each pose coordinate (its index in POSE6), angles first.
KNEE_COORDINATES = (("knee_flexion", 3), ("knee_adduction", 4), ("knee_rotation", 5), ("knee_tx", 0),
                    ("knee_ty", 1), ("knee_tz", 2))


def _coordinates(dof: int) -> list[tuple[str, int]]:
    """A run's coordinates by its DOF: all six, or the plane's (PLANAR_COORDS)."""
    return [(name, i) for name, i in KNEE_COORDINATES if dof == 6 or i in PLANAR_COORDS]


# coordinates.sto's columns after time, by DOF: the coordinates, then their speeds.
COORD_COLUMNS = {dof: tuple(n for n, _ in _coordinates(dof)) + tuple(f"{n}_u" for n, _ in _coordinates(dof))
                 for dof in (3, 6)}
FORCES = ("insert_on_femur", "femur_on_insert")


class ExportError(KneeContactError):
    """An OpenSim export cannot be written."""


def _table(name: str, in_degrees: bool, columns: list[str], data: np.ndarray) -> str:
    """STOFileAdapter text: a name line, key=value header, endheader, tab-separated rows."""
    head = [name, "version=1", f"nRows={data.shape[0]}", f"nColumns={data.shape[1]}",
            f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(columns)]
    rows = ["\t".join(f"{v:.17g}" for v in row) for row in data]
    return "\n".join(head + rows) + "\n"


def coordinates_table(run: Trajectory) -> str:
    """The joint coordinates of a run, planar or six-DOF (angles in degrees), and their speeds."""
    deg = np.vectorize(math.degrees, otypes=[float])
    q, v = run.pose(), pose_rates(run)
    coords = _coordinates(run.dof)
    data = np.column_stack([run.t, *(deg(a[:, i]) if i >= 3 else a[:, i] for a in (q, v) for _, i in coords)])
    return _table("knee_contact_coordinates", True, ["time", *COORD_COLUMNS[run.dof]], data)


AXIAL = "axial"  # contact_loads.mot's column of the applied axial force (N), the gait role's default name


def loads_columns(axial: bool = False) -> list[str]:
    cols = ["time"]
    for f in FORCES:
        cols += [f"{f}_force_v{a}" for a in "xyz"] + [f"{f}_force_p{a}" for a in "xyz"] \
            + [f"{f}_torque_{a}" for a in "xyz"]
    return cols + ([AXIAL] if axial else [])


def loads_table(run: Trajectory, axial: np.ndarray | None = None) -> str:
    """The contact wrench of a run, planar or six-DOF, on the femur and (Newton's third law, at
    the same point) on the insert, applied at the femoral origin (x_t, y_t, z_t) with the moment
    about it; with ``axial`` (n,) the applied axial force as a last column. A planar run's
    off-plane components are zero (never negated: -0 is not written for them)."""
    zero = np.zeros_like(run.t)
    force, torque = (run.fx, run.fy, run.fz), (run.mx, run.my, run.mz)
    point = [zero if c is None else c for c in (run.x, run.y, run.z_t)]

    def on(sign: float, cs) -> list[np.ndarray]:
        return [zero if c is None else (c if sign > 0 else -c) for c in cs]

    data = np.column_stack([run.t, *on(1, force), *point, *on(1, torque), *on(-1, force), *point, *on(-1, torque),
                            *([] if axial is None else [axial])])
    return _table("knee_contact_loads", False, loads_columns(axial is not None), data)


def external_loads_xml(femur_body: str, tibia_body: str, datafile: str = LOADS) -> str:
    def force(name: str, body: str) -> str:
        return f"""\
			<ExternalForce name="{name}">
				<applied_to_body>{escape(body)}</applied_to_body>
				<force_expressed_in_body>{escape(tibia_body)}</force_expressed_in_body>
				<point_expressed_in_body>{escape(tibia_body)}</point_expressed_in_body>
				<force_identifier>{name}_force_v</force_identifier>
				<point_identifier>{name}_force_p</point_identifier>
				<torque_identifier>{name}_torque_</torque_identifier>
				<data_source_name>Unassigned</data_source_name>
			</ExternalForce>
"""

    return f"""\
<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
	<ExternalLoads name="knee_contact_loads">
		<objects>
{force(FORCES[0], femur_body)}{force(FORCES[1], tibia_body)}\
		</objects>
		<groups />
		<datafile>{escape(datafile)}</datafile>
	</ExternalLoads>
</OpenSimDocument>
"""


def _check_body(name: str, what: str) -> str:
    if not name or any(c.isspace() for c in name) or any(c in name for c in "<>&\"'/"):
        raise ExportError(f"{what} {name!r}: expected an OpenSim body name (no spaces, no / < > & or quotes)")
    return name


def export_opensim(bag: str | Path, out: str | Path, femur_body: str = "femur_r",
                   tibia_body: str = "tibia_r") -> dict[str, Any]:
    """Write coordinates.sto, contact_loads.mot and contact_loads.xml of ``bag`` into ``out``."""
    _check_body(femur_body, "--femur-body")
    _check_body(tibia_body, "--tibia-body")
    out = Path(out)
    paths = {k: out / k for k in (COORDINATES, LOADS, LOADS_XML)}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing:
        raise ExportError(f"{', '.join(existing)} already exist(s); choose a new --out (nothing is overwritten)")
    run = read_run(bag)
    axial = -np.asarray(run.applied_fy, float)
    axial = axial if np.all(np.isfinite(axial)) else None  # a bag without /knee/applied_wrench
    texts = {COORDINATES: coordinates_table(run), LOADS: loads_table(run, axial),
             LOADS_XML: external_loads_xml(femur_body, tibia_body)}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for k, text in texts.items():
            with open(paths[k], "x") as fh:  # "x": never overwrite, even in a race
                fh.write(text)
    except OSError as e:
        raise ExportError(f"cannot write to '{out}': {e.strerror or e}") from None
    return {"bag": str(bag), "backend": run.info.get("backend"), "rows": len(run.t), "dof": run.dof,
            "files": {k: str(p) for k, p in paths.items()}, "femur_body": femur_body, "tibia_body": tibia_body}
