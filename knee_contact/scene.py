"""A run's 3D scene for Foxglove and RViz: ``/tf`` and ``/knee/markers``, as rosbags messages.

Made after the integration, from the output trajectory (the integration never sees it): by
``knee-contact simulate`` into its bag, by dynamics_node for live publication (its
``/knee/markers``: these messages' CDR bytes, as a bag stores them) and by recorder_node for
what a run did not publish itself:

=====================  ================================  ==========================================
topic                  type                              content
=====================  ================================  ==========================================
``/tf``                tf2_msgs/msg/TFMessage            ``tibia`` (the insert frame) ->
                                                         ``femoral_component``: rotation z_r about z,
                                                         translation (x_t, y_t, 0); one per sample,
                                                         with ``world`` -> ``tibia`` (+90 deg about
                                                         x: superior is up in a viewer)
``/knee/markers``      visualization_msgs/msg/MarkerArray  at t = 0: both components' meshes as
                                                         TRIANGLE_LIST markers (self-contained: no
                                                         mesh file on the viewer's machine), the
                                                         femoral one in ``femoral_component`` with
                                                         ``frame_locked`` (it moves with /tf); for an
                                                         EF run, then at ``rate_hz``: the insert's
                                                         contact patch coloured by EF pressure
=====================  ================================  ==========================================

Marker namespaces: ``femoral_component`` and ``tibial_insert`` (id 0, the meshes, in the
exported STL's triangles: 3 points per triangle, metres), ``contact_pressure`` (id 0: the EF
grid's cells in contact, two triangles each, 0.05 mm above the insert surface, one colour
per cell from the ``inferno`` map over 0 .. the run's peak pressure; DELETE while nothing is
in contact). The meshes are sent once, at t = 0, with an infinite lifetime.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from .bag import FRAME, cdr_bytes, typestore
from .cdr import splice_sequences
from .config import Config
from .errors import ConfigError
from .pose import quaternion
from .trajectory import Trajectory

TOPIC_TF = "/tf"
TOPIC_MARKERS = "/knee/markers"
FRAME_FEMUR = "femoral_component"
FRAME_WORLD = "world"
SCENE_TYPES = {TOPIC_TF: "tf2_msgs/msg/TFMessage", TOPIC_MARKERS: "visualization_msgs/msg/MarkerArray"}
SCENE_TOPICS = tuple(SCENE_TYPES)
MARKER_RATE_HZ = 50.0
NS_FEMUR, NS_INSERT, NS_PRESSURE = "femoral_component", "tibial_insert", "contact_pressure"
FEMUR_RGBA = (0.80, 0.80, 0.85, 1.0)
INSERT_RGBA = (0.95, 0.95, 0.90, 0.6)
LIFT = 5e-5  # m: the pressure patch lies this far above the insert surface (no z-fighting)
TRIANGLE_LIST, ADD, DELETE = 11, 0, 2


def check_marker_rate(rate_hz: float, name: str) -> float:
    """``rate_hz`` if it is a pressure-marker rate (finite, >= 0; 0 = the meshes only), else a
    ConfigError naming ``name`` (the CLI option or node parameter it came from)."""
    if not (math.isfinite(rate_hz) and rate_hz >= 0):
        raise ConfigError(f"{name} {rate_hz}: expected a rate >= 0 Hz (0: no pressure markers)")
    return float(rate_hz)


def _t(t: float):
    ts = typestore()
    sec = math.floor(t)
    return ts.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=round((t - sec) * 1e9) % 1_000_000_000)


def _header(t: float, frame: str):
    return typestore().types["std_msgs/msg/Header"](stamp=_t(t), frame_id=frame)


def _transform(t: float, parent: str, child: str, xyz: tuple[float, float, float],
               quat: tuple[float, float, float, float]):
    ty = typestore().types
    return ty["geometry_msgs/msg/TransformStamped"](
        header=_header(t, parent), child_frame_id=child,
        transform=ty["geometry_msgs/msg/Transform"](
            translation=ty["geometry_msgs/msg/Vector3"](**dict(zip("xyz", xyz, strict=True))),
            rotation=ty["geometry_msgs/msg/Quaternion"](**dict(zip("xyzw", quat, strict=True)))))


def transform_message(t: float, x: float, y: float, zr: float, z: float = 0.0, adduction: float = 0.0,
                      rotation: float = 0.0):
    """TFMessage: tibia -> femoral_component at the pose (x_t, y_t, z_r; or the six
    coordinates of :mod:`knee_contact.pose`), and world -> tibia.

    ``world`` is the insert frame turned +90 deg about x, so that superior (+y) is a
    viewer's up (+z): 3D viewers orbit about +z.
    """
    return typestore().types["tf2_msgs/msg/TFMessage"](transforms=[
        _transform(t, *tf) for tf in transforms(x, y, zr, z, adduction, rotation)])


def transforms(x: float, y: float, zr: float, z: float = 0.0, adduction: float = 0.0, rotation: float = 0.0
               ) -> list[tuple[str, str, tuple[float, float, float], tuple[float, float, float, float]]]:
    """(parent, child, translation, quaternion (x, y, z, w)) of the two transforms of
    :func:`transform_message`; the ROS nodes publish the same ones live."""
    h = math.sqrt(0.5)
    if z == 0.0 and adduction == 0.0 and rotation == 0.0:
        quat = (0.0, 0.0, math.sin(zr / 2), math.cos(zr / 2))
    else:
        quat = quaternion(zr, adduction, rotation)
    return [(FRAME, FRAME_FEMUR, (x, y, z), quat), (FRAME_WORLD, FRAME, (0.0, 0.0, 0.0), (h, 0.0, 0.0, h))]


# Sentinel elements of a marker's points and colours (see marker_array_cdr): finite values
# whose bytes spell what they are, numbered per marker so that each occurs once.
def _sentinels(i: int) -> tuple[bytes, bytes]:
    return b"knee_contact_pts_%07d" % i, b"knee_rgba_%06d" % i


def marker(t: float, frame: str, ns: str, points: np.ndarray, rgba: tuple[float, ...] = (1, 1, 1, 1),
           colors: np.ndarray | None = None, action: int = ADD) -> Marker:
    """A TRIANGLE_LIST marker (points (3k, 3) m; optional per-point colours (3k, 4))."""
    return Marker(t, frame, ns, np.asarray(points, float).reshape(-1, 3),
                  None if colors is None else np.asarray(colors, float).reshape(-1, 4), tuple(map(float, rgba)), action)


@dataclasses.dataclass(frozen=True)
class Marker:
    """One TRIANGLE_LIST marker of :func:`marker`, its arrays kept as arrays."""

    t: float
    frame: str
    ns: str
    points: np.ndarray  # (3k, 3) m
    colors: np.ndarray | None  # (3k, 4) RGBA, or None: the marker's one colour
    rgba: tuple[float, ...]
    action: int

    def message(self, i: int = 0):
        """The typestore message, with each non-empty array replaced by its sentinel element
        (``i``: the marker's place in its array)."""
        ty = typestore().types
        P, C = ty["geometry_msgs/msg/Point"], ty["std_msgs/msg/ColorRGBA"]
        sp, sc = _sentinels(i)
        pts = [P(*np.frombuffer(sp, "<f8").tolist())] if len(self.points) else []
        cols = [C(*np.frombuffer(sc, "<f4").tolist())] if self.colors is not None and len(self.colors) else []
        return ty["visualization_msgs/msg/Marker"](
            header=_header(self.t, self.frame), ns=self.ns, id=0, type=TRIANGLE_LIST, action=self.action,
            pose=ty["geometry_msgs/msg/Pose"](
                position=P(x=0.0, y=0.0, z=0.0),
                orientation=ty["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=ty["geometry_msgs/msg/Vector3"](x=1.0, y=1.0, z=1.0),
            color=C(**dict(zip("rgba", self.rgba, strict=True))),
            lifetime=ty["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=self.frame != FRAME,
            points=pts, colors=cols, texture_resource="",
            texture=ty["sensor_msgs/msg/CompressedImage"](header=_header(0.0, ""), format="",
                                                           data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=ty["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False)

    def arrays(self, i: int = 0) -> list[tuple[bytes, bytes, int]]:
        """(sentinel, contents, count) of its non-empty arrays, for :func:`~knee_contact.cdr.splice_sequences`:
        Point is three float64 (24 bytes), ColorRGBA four float32 (16)."""
        sp, sc = _sentinels(i)
        out = [(sp, self.points.astype("<f8").tobytes(), len(self.points))] if len(self.points) else []
        if self.colors is not None and len(self.colors):
            out.append((sc, self.colors.astype("<f4").tobytes(), len(self.colors)))
        return out


def marker_array_cdr(markers: list[Marker]) -> bytes:
    """The CDR bytes of a MarkerArray of ``markers``: rosbags serialises it with one sentinel
    element per array, and each array's bytes go in in its place (a mesh's 10^5 points as
    Python objects took 2 s, section 6 of docs/design.md)."""
    mtype = SCENE_TYPES[TOPIC_MARKERS]
    msg = typestore().types[mtype](markers=[m.message(i) for i, m in enumerate(markers)])
    data = bytes(typestore().serialize_cdr(msg, mtype))
    return splice_sequences(data, [a for i, m in enumerate(markers) for a in m.arrays(i)])


def triangles(mesh) -> np.ndarray:
    """(3 * faces, 3) points of a trimesh mesh, three per triangle (a TRIANGLE_LIST)."""
    return np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)].reshape(-1, 3)


class PressurePatch:
    """Coloured triangles of the EF grid cells in contact, on the insert surface."""

    def __init__(self, model, insert):
        self.model = model
        self.corners = []  # per region: (nx + 1, nz + 1, 3) cell corners on the insert surface
        for reg in model.contact.regions.values():
            (x0, x1), (z0, z1), (nx, nz) = reg.x_mm, reg.z_mm, reg.cells
            xe, ze = np.linspace(x0, x1, nx + 1) * 1e-3, np.linspace(z0, z1, nz + 1) * 1e-3
            xx, zz = np.meshgrid(xe, ze, indexing="ij")
            y, _ = insert.project(xx.ravel(), zz.ravel())
            # A corner off the insert (a region touching its edge) gets the highest corner's height.
            y = np.where(np.isfinite(y), y, np.nanmax(y) if np.any(np.isfinite(y)) else 0.0)
            self.corners.append(np.stack([xx, y.reshape(xx.shape) + LIFT, zz], axis=-1))

    def pressures(self, q: tuple[float, ...]) -> np.ndarray:
        """Per-element EF pressure (Pa) at the 6-coordinate pose q."""
        return self.model.pressures(q)[0]

    def triangles(self, p: np.ndarray, p_max: float) -> tuple[np.ndarray, np.ndarray]:
        """(points (6k, 3), colours (6k, 4)) of the k cells with pressure > 0."""
        import matplotlib

        cmap = matplotlib.colormaps["inferno"]
        pts, cols = [], []
        for r, c in enumerate(self.corners):
            pr = self.model.grid.region_field(p, r)  # zero off the insert
            ix, iz = np.nonzero(pr > 0)
            if ix.size == 0:
                continue
            a, b, cc, d = c[ix, iz], c[ix + 1, iz], c[ix + 1, iz + 1], c[ix, iz + 1]
            # Two triangles per cell, wound counter-clockwise seen from above (+y).
            tri = np.stack([a, d, cc, a, cc, b], axis=1).reshape(-1, 3)
            rgba = cmap(np.clip(pr[ix, iz] / (p_max or 1.0), 0.0, 1.0))
            pts.append(tri)
            cols.append(np.repeat(rgba, 6, axis=0))
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 4))
        return np.concatenate(pts), np.concatenate(cols)


def scene_messages(traj: Trajectory, cfg: Config, rate_hz: float = MARKER_RATE_HZ,
                   pressure: bool | None = None, topics: tuple[str, ...] = SCENE_TOPICS
                   ) -> list[tuple[str, str, int, Any]]:
    """(topic, msgtype, t_ns, message) of /tf (every sample) and /knee/markers, in time order:
    a /tf message is a typestore message, a /knee/markers one its CDR bytes already
    (:func:`marker_array_cdr`; :func:`cdr_messages` and the bag writer take both).

    ``pressure``: colour the insert by EF pressure (default: for EF runs only). ``topics``:
    which of the two to make (dynamics_node makes its /tf itself; a recorder makes what the
    run did not publish).
    """
    unknown = [t for t in topics if t not in SCENE_TYPES]
    if unknown:
        raise ValueError(f"scene topic {unknown[0]!r}: expected one of {', '.join(SCENE_TOPICS)}")
    out: list[tuple[str, int, Any]] = []
    q = traj.pose()
    if TOPIC_TF in topics:
        for i in range(len(traj.t)):
            t = float(traj.t[i])
            x, y, z, fl, ad, ro = (float(v) for v in q[i])
            out.append((TOPIC_TF, round(t * 1e9), transform_message(t, x, y, fl, z, ad, ro)))
    if TOPIC_MARKERS in topics:
        meshes, *patches = _marker_messages(traj, cfg, rate_hz, pressure)
        out = [meshes, *out, *patches]
    out.sort(key=lambda m: m[1])  # stable: the meshes stay first at t0
    return [(topic, SCENE_TYPES[topic], t_ns, msg) for topic, t_ns, msg in out]


def _marker_messages(traj: Trajectory, cfg: Config, rate_hz: float = MARKER_RATE_HZ,
                    pressure: bool | None = None) -> list[tuple[str, int, Any]]:
    """(/knee/markers, t_ns, MarkerArray's CDR bytes): the meshes at t0, then the EF pressure patch at
    ``rate_hz`` of simulated time (at the output samples nearest to it)."""
    from .geometry import load_implant

    if pressure is None:
        pressure = traj.info.get("backend") == "ef"
    implant = load_implant(cfg.geometry, Path(cfg.source).parent if cfg.source else None)
    femur_mesh, insert_mesh = implant.meshes()
    t0 = float(traj.t[0])
    out: list[tuple[str, int, Any]] = [
        (TOPIC_MARKERS, round(t0 * 1e9), marker_array_cdr([
            marker(t0, FRAME_FEMUR, NS_FEMUR, triangles(femur_mesh), FEMUR_RGBA),
            marker(t0, FRAME, NS_INSERT, triangles(insert_mesh), INSERT_RGBA)]))]
    q = traj.pose()
    if pressure and rate_hz > 0:
        from .ef import ef_model_from_config

        patch = PressurePatch(ef_model_from_config(cfg), implant.insert)
        period = float(traj.t[-1] - traj.t[0])
        times = t0 + np.arange(0.0, period + 1e-9, 1.0 / rate_hz)
        idx = np.unique(np.abs(traj.t[None, :] - times[:, None]).argmin(axis=1))
        ps = [patch.pressures(tuple(float(v) for v in q[i])) for i in idx]
        p_max = max(float(p.max()) for p in ps)
        for i, p in zip(idx, ps, strict=True):
            t = float(traj.t[i])
            pts, cols = patch.triangles(p, p_max)
            m = (marker(t, FRAME, NS_PRESSURE, pts, colors=cols) if len(pts)
                 else marker(t, FRAME, NS_PRESSURE, pts, action=DELETE))
            out.append((TOPIC_MARKERS, round(t * 1e9), marker_array_cdr([m])))
    return out


def cdr_messages(messages: list[tuple[str, str, int, Any]]) -> list[tuple[str, str, int, bytes]]:
    """(topic, msgtype, t_ns, CDR bytes) of :func:`scene_messages`' messages: what a bag stores
    for them, and what dynamics_node publishes live (rclpy publishes serialized bytes as they are)."""
    return [(topic, mtype, t_ns, cdr_bytes(msg, mtype)) for topic, mtype, t_ns, msg in messages]
