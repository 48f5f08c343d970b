"""Six-coordinate pose of the femoral component on the tibial insert (joint coordinate system).

The insert frame is fixed to ground: x anterior, y superior, z lateral for a right knee.
A femoral point ``p`` (femoral frame) maps to the insert frame as::

    R_y(rotation) @ R_x(adduction) @ R_z(flexion) @ p + (x_t, y_t, z_t)

This product is a Grood & Suntay (1983) decomposition: flexion turns about the
femur-fixed medio-lateral axis (the femoral z axis), internal-external rotation about
the insert-fixed long axis (y), adduction about the floating axis (the insert's x axis
turned by the rotation). The pose vector everywhere in the package is

    q = (x_t, y_t, z_t, flexion, adduction, rotation)   (m, m, m, rad, rad, rad)

and the planar pose (x_t, y_t, z_r) is q = (x_t, y_t, 0, z_r, 0, 0).

Signs for a right knee (z lateral):

* flexion > 0 turns the femur's anterior (+x) towards superior (knee flexion);
* adduction > 0 tilts the femoral shaft (+y) laterally and presses the lateral condyle
  down: **valgus** (abduction). Varus (adduction of the tibia) is negative;
* rotation > 0 turns the femur's anterior towards medial: **internal rotation of the
  femur**, i.e. external rotation of the tibia relative to the femur.

For a left knee, z points medially and both adduction and rotation change meaning.
"""

from __future__ import annotations

import math

import numpy as np

POSE6 = ("x_t", "y_t", "z_t", "flexion", "adduction", "rotation")
POSE6_UNITS = ("m", "m", "m", "rad", "rad", "rad")
WRENCH6 = ("fx", "fy", "fz", "mx", "my", "mz")
# The planar pose's coordinates: their indices into q (x_t, y_t, flexion of POSE6) and the names
# the planar interfaces give them (ComputeLoads, Trajectory: flexion is z_r there).
PLANAR_INDEX = (0, 1, 3)
PLANAR_NAMES = ("x_t", "y_t", "z_r")


def limit_problem(v: float, lo: float, hi: float, unit: str) -> str:
    """Why a pose coordinate of value v is refused: ``"= v is not a finite number"`` or ``"= v
    unit is outside contact.pose_limits [lo, hi] unit"``; "" if it is not. The one wording of a
    pose refusal: callers put the coordinate's name before it (``pose x_t``, ``x_t[3]``)."""
    if not math.isfinite(v):
        return f"= {v} is not a finite number"
    if not lo <= v <= hi:
        return f"= {v:.6g} {unit} is outside contact.pose_limits [{lo:.6g}, {hi:.6g}] {unit}"
    return ""


def check_pose(values, limits=None, names=None, only=None) -> None:
    """Raise :class:`~knee_contact.errors.ContactError` for the first coordinate of a pose that is
    not finite or (given ``limits``, entries ``(name, (lo, hi), unit)`` as
    ``contact.pose_limits.si()`` gives them, one per coordinate of ``values``) outside its limits.
    ``only``: the indices to check (default all); ``names``, if given, name the checked
    coordinates (in ``only``'s order) in the message instead of the limits' names."""
    from .errors import ContactError

    for k, i in enumerate(range(len(values)) if only is None else only):
        if limits is not None:
            name, (lo, hi), unit = limits[i]
        else:
            name, lo, hi, unit = "", -math.inf, math.inf, ""
        name = names[k] if names is not None else name
        why = limit_problem(values[i], lo, hi, unit)
        if why:
            raise ContactError(f"pose {name} {why}")


def refuse_pose(q, limits) -> None:
    """Raise ContactError for the first coordinate of pose q outside ``limits`` (pose_limits.si()),
    where a faster test (a box in compiled code, unrolled comparisons) found one."""
    from .errors import ContactError

    check_pose(q, limits)
    raise ContactError(f"pose {tuple(q)} is outside contact.pose_limits")


def refuse_off_plane(name: str, q) -> None:
    """A planar model's one line for pose q off the plane (z_t, adduction or rotation not 0)."""
    from .errors import ContactError

    off = ", ".join(f"{POSE6[i]} = {q[i]!r}" for i in (2, 4, 5) if q[i] != 0.0)
    raise ContactError(f"backend '{name}' is planar: it answers poses with z_t, adduction and rotation 0, "
                       f"not {off} (a six-DOF backend: the EF, or a model of build-surrogate --dof 6)")


def planar(x: float, y: float, zr: float) -> tuple[float, float, float, float, float, float]:
    """The 6-coordinate pose of a planar one."""
    return (x, y, 0.0, zr, 0.0, 0.0)


def planar_limits(limits: tuple) -> tuple:
    """The entries of six-coordinate pose limits (``contact.pose_limits.si()``) for the planar
    pose (x_t, y_t, z_r), in its names."""
    return tuple((name, limits[i][1], limits[i][2]) for name, i in zip(PLANAR_NAMES, PLANAR_INDEX, strict=True))


def rotation_matrix(flexion: float, adduction: float, rotation: float) -> np.ndarray:
    """R = R_y(rotation) R_x(adduction) R_z(flexion), (3, 3): femoral to insert frame."""
    ca, sa = math.cos(flexion), math.sin(flexion)
    cb, sb = math.cos(adduction), math.sin(adduction)
    cg, sg = math.cos(rotation), math.sin(rotation)
    # Multiplied out by hand: three 3x3 products per evaluation cost more than the EF's
    # per-element work at small contact patches.
    return np.array([
        [cg * ca + sg * sb * sa, -cg * sa + sg * sb * ca, sg * cb],
        [cb * sa, cb * ca, -sb],
        [-sg * ca + cg * sb * sa, sg * sa + cg * sb * ca, cg * cb],
    ])


def joint_axes(flexion: float, adduction: float, rotation: float) -> np.ndarray:
    """Unit axes (3, 3), rows in the insert frame, of the three rotation coordinates.

    Row k is the angular velocity of the femur per unit rate of coordinate k (flexion,
    adduction, rotation): the femoral z axis, the floating axis R_y(rotation) e_x, and
    the insert's y axis. The generalized force of a moment M on coordinate k is M . row k.
    """
    cb, sb = math.cos(adduction), math.sin(adduction)
    cg, sg = math.cos(rotation), math.sin(rotation)
    return np.array([[sg * cb, -sb, cg * cb], [cg, 0.0, -sg], [0.0, 1.0, 0.0]])


def quaternion(flexion: float, adduction: float, rotation: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of :func:`rotation_matrix`, as geometry_msgs orders it."""
    def q_axis(axis: int, angle: float) -> np.ndarray:
        q = np.zeros(4)
        q[axis] = math.sin(angle / 2)
        q[3] = math.cos(angle / 2)
        return q

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return np.array([aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw,
                         aw * bw - ax * bx - ay * by - az * bz])

    q = mul(mul(q_axis(1, rotation), q_axis(0, adduction)), q_axis(2, flexion))
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def angles_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """(flexion, adduction, rotation) of R = R_y R_x R_z, for |adduction| < 90 deg."""
    adduction = math.asin(max(-1.0, min(1.0, -float(r[1, 2]))))
    flexion = math.atan2(float(r[1, 0]), float(r[1, 1]))
    rotation = math.atan2(float(r[0, 2]), float(r[2, 2]))
    return flexion, adduction, rotation
