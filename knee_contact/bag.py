"""rosbag2 bags (MCAP) of a gait run, written and read with ``rosbags`` (no ROS needed).

Layout, standard messages only, timestamps = simulated time from 0 at the cycle start:

=========================  =============================  ====================================
topic                      type                           content
=========================  =============================  ====================================
``/knee/joint_states``     sensor_msgs/msg/JointState     joints x_t, y_t, z_r: position (m,
                                                          m, rad), velocity, effort = contact
                                                          F_x, F_y (N) and M_z (N*m)
``/knee/contact_wrench``   geometry_msgs/msg/WrenchStamped  contact load on the femur, frame
                                                          ``tibia``
``/knee/applied_wrench``   geometry_msgs/msg/WrenchStamped  applied gait load on the femur
``/knee/contact_wrench/``  geometry_msgs/msg/WrenchStamped  six-DOF runs: one topic per contact
``<region>``                                              region (``medial``, ``lateral``)
``/knee/run_info``         std_msgs/msg/String            one JSON message: backend, model
                                                          hash, config, CPU and wall time,
                                                          force evaluations, solver status
``/knee/wear``             std_msgs/msg/String            runs made with wear (simulate --wear,
                                                          dynamics_node wear:=true): one JSON
                                                          message, the cycle's wear summary
                                                          (:func:`knee_contact.wear.summary`)
=========================  =============================  ====================================

A six-DOF run (``dynamics.dof: 6``) names the six joints of :data:`knee_contact.pose.POSE6`
(x_t, y_t, z_t, flexion, adduction, rotation; m and rad) on /knee/joint_states, with their
rates, and as effort the contact's generalized forces on them (F_x, F_y, F_z in N, then the
moment about the femoral origin projected on the flexion, floating and IE axes, N*m). Its
wrenches carry all six components: forces in the tibia (insert) frame, torques about the
femoral origin, in the same frame; the applied wrench holds the AP and axial forces, the
axial load's moment from its medial offset and the IE torque; in a displacement-controlled
run (run info ``control: displacement``) the AP force and IE torque are those the prescribed
motion needed (force.x, and torque.y about the femoral origin, T - z_t F_ap).

The same JSON is stored as ``custom_data['knee_contact.run_info']`` in metadata.yaml.
The ROS recorder node writes this layout too, from the messages it receives.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from .errors import KneeContactError
from .fsutil import json_default
from .pose import POSE6, joint_axes
from .trajectory import Trajectory, applied_about_origin

JOINTS = ("x_t", "y_t", "z_r")
FRAME = "tibia"
TOPIC_JOINTS = "/knee/joint_states"
TOPIC_CONTACT = "/knee/contact_wrench"
TOPIC_APPLIED = "/knee/applied_wrench"
TOPIC_INFO = "/knee/run_info"
TOPIC_WEAR = "/knee/wear"
REGION_PREFIX = TOPIC_CONTACT + "/"
INFO_KEY = "knee_contact.run_info"


def region_topic(name: str) -> str:
    """The per-region contact wrench topic of a six-DOF run, e.g. /knee/contact_wrench/medial."""
    return REGION_PREFIX + name

TYPES = {
    TOPIC_JOINTS: "sensor_msgs/msg/JointState",
    TOPIC_CONTACT: "geometry_msgs/msg/WrenchStamped",
    TOPIC_APPLIED: "geometry_msgs/msg/WrenchStamped",
    TOPIC_INFO: "std_msgs/msg/String",
}


class BagError(KneeContactError):
    """A bag cannot be written, read, or lacks what a knee_contact run records."""


_TYPESTORE = None


def typestore():
    """The ROS 2 Kilted typestore of rosbags (message classes and CDR (de)serialisers)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_KILTED)
    return _TYPESTORE


def cdr_bytes(msg: Any, msgtype: str) -> bytes:
    """The CDR bytes of a typestore message of type ``msgtype``; bytes are taken as they are."""
    if isinstance(msg, bytes | bytearray | memoryview):
        return bytes(msg)
    return bytes(typestore().serialize_cdr(msg, msgtype))


def reliable_qos():
    """Reliable, volatile, keep-last-1000 profile recorded as the topics' offered QoS."""
    from rosbags.rosbag2.metadata import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)
    return Qos(QosHistory.KEEP_LAST, 1000, QosReliability.RELIABLE, QosDurability.VOLATILE, inf, inf,
               QosLiveliness.AUTOMATIC, inf, False)


def _stamp(ts, t: float):
    Time = ts.types["builtin_interfaces/msg/Time"]
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=round((t - sec) * 1e9) % 1_000_000_000)


# A planar run within the six-DOF layout: its coordinates among POSE6's and its load components
# among a wrench's [F; M]. A planar run's messages are the six-DOF ones projected on these.
PLANAR_COORDS = (0, 1, 3)  # x_t, y_t, flexion (z_r)
PLANAR_WRENCH = (0, 1, 5)  # F_x, F_y, M_z


@dataclass
class Sample:
    """One instant of a run, SI units: pose q (6,) in :data:`~knee_contact.pose.POSE6` order
    and its rates v (6,), the contact wrench (6,) [F; M about the femoral origin], the applied
    wrench (6,), and per region its contact wrench (6,).

    ``dof`` 3 (a planar run): its messages are the projection on the sagittal plane, the joints
    x_t, y_t, z_r and the wrenches' F_x, F_y, M_z (the other components zero), no regions.
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    wrench: np.ndarray
    applied: np.ndarray
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    dof: int = 6

    def __post_init__(self) -> None:
        if self.dof not in (3, 6):
            raise BagError(f"sample dof {self.dof!r}: expected 3 (planar) or 6")

    def joint_state(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
        """(names, position, velocity, effort) of /knee/joint_states. Six DOF: effort = the
        generalized contact forces, F then M . (flexion, floating, IE axis); planar: x_t, y_t,
        z_r with F_x, F_y, M_z (M_z is the flexion axis's component in the plane)."""
        if self.dof == 3:
            i = list(PLANAR_COORDS)
            return JOINTS, np.asarray(self.q, float)[i], np.asarray(self.v, float)[i], \
                np.asarray(self.wrench, float)[list(PLANAR_WRENCH)]
        effort = np.concatenate([self.wrench[:3], joint_axes(*self.q[3:]) @ self.wrench[3:]])
        return POSE6, np.asarray(self.q, float), np.asarray(self.v, float), effort

    def wrenches(self) -> dict[str, np.ndarray]:
        """The wrench (6,) of each wrench topic, by topic: contact, applied, then per region."""
        if self.dof == 3:
            return {TOPIC_CONTACT: _in_plane(self.wrench), TOPIC_APPLIED: _in_plane(self.applied)}
        return {TOPIC_CONTACT: self.wrench, TOPIC_APPLIED: self.applied,
                **{region_topic(name): w for name, w in self.regions.items()}}


def _in_plane(w) -> np.ndarray:
    """A wrench's projection on the plane: F_x, F_y, M_z kept, the rest zero."""
    i = list(PLANAR_WRENCH)
    p = np.zeros(6)
    p[i] = np.asarray(w, float)[i]
    return p


def _wrench_msg(ts, stamp, w) -> Any:
    V, W = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Wrench"]
    return ts.types["geometry_msgs/msg/WrenchStamped"](
        header=ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=FRAME),
        wrench=W(force=V(x=float(w[0]), y=float(w[1]), z=float(w[2])),
                 torque=V(x=float(w[3]), y=float(w[4]), z=float(w[5]))))


def make_messages(s: Sample) -> dict[str, Any]:
    """The per-sample messages of a run (rosbags message objects), by topic: /knee/joint_states,
    /knee/contact_wrench, /knee/applied_wrench and (six DOF) /knee/contact_wrench/<region>."""
    ts = typestore()
    stamp = _stamp(ts, s.t)
    names, position, velocity, effort = s.joint_state()
    js = ts.types["sensor_msgs/msg/JointState"](
        header=ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=FRAME), name=list(names),
        position=position, velocity=velocity, effort=effort)
    return {TOPIC_JOINTS: js, **{topic: _wrench_msg(ts, stamp, w) for topic, w in s.wrenches().items()}}


def pose_rates(traj: Trajectory) -> np.ndarray:
    """(n, 6) rates of :meth:`~knee_contact.trajectory.Trajectory.pose`'s coordinates; zero off
    the plane in planar runs."""
    zero = np.zeros_like(traj.x)
    v = np.stack([traj.vx, traj.vy, zero, traj.vz, zero, zero], axis=1)
    if traj.extra_rates is not None:
        v[:, 2], v[:, 4], v[:, 5] = traj.extra_rates.T
    return v


def trajectory_samples(traj: Trajectory) -> Iterator[Sample]:
    """The :class:`Sample` of each output time of a trajectory, planar or six-DOF (a planar
    trajectory's off-plane coordinates, rates and loads are zero)."""
    q, v = traj.pose(), pose_rates(traj)
    zero = np.zeros_like(traj.x)
    w = np.stack([traj.fx, traj.fy, *(zero if c is None else c for c in (traj.fz, traj.mx, traj.my)), traj.mz],
                 axis=1)
    if traj.applied is not None:  # the cycle's own record (six given components, or the load line's)
        app = traj.applied
    else:
        off = float(traj.info.get("axial_offset_m", 0.0))
        axial = -np.asarray(traj.applied_fy, float)
        app = applied_about_origin(np.stack([traj.applied_fx, traj.applied_fy, zero, axial * off,
                                             traj.applied_ie if traj.applied_ie is not None else zero, zero],
                                            axis=1), q[:, 2])
    regions = traj.regions or {}
    dof = traj.dof
    for i in range(len(traj.t)):
        yield Sample(float(traj.t[i]), q[i], v[i], w[i], app[i], {k: r[i] for k, r in regions.items()}, dof)


def check_new_bag(path: Path, make_parents: bool = False) -> None:
    """Refuse a bag path that exists (nothing is overwritten) or whose directory does not.

    ``make_parents``: create missing parent directories instead, as ``ros2 bag record -o``
    does; the bag itself must still be new.
    """
    if path.exists():
        raise BagError(f"bag '{path}' already exists; choose a new path (nothing is overwritten)")
    if make_parents and not path.parent.is_dir():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BagError(f"cannot write bag '{path}': cannot create directory '{path.parent}' "
                           f"({e.strerror or e})") from None
    if not path.parent.is_dir():
        raise BagError(f"cannot write bag '{path}': directory '{path.parent}' does not exist")


class RunBagWriter:
    """Context manager that writes a run's bag; an exception aborts it cleanly.

    ``path`` must not exist yet (rosbag2 bags are directories): nothing is overwritten.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._writer: Writer | None = None
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {t: 0 for t in TYPES}

    def __enter__(self) -> RunBagWriter:
        check_new_bag(self.path)
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except Exception as e:
            raise BagError(f"cannot write bag '{self.path}': {e}") from None
        ts = typestore()
        for topic, msgtype in TYPES.items():
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=ts,
                                                             offered_qos_profiles=[reliable_qos()])
        return self

    def write_raw(self, topic: str, t_ns: int, data: bytes) -> None:
        """Write already CDR-serialised bytes (as rclpy or the typestore produce them)."""
        assert self._writer is not None
        try:
            self._writer.write(self._conns[topic], t_ns, data)
        except OSError as e:
            raise BagError(f"cannot write bag '{self.path}': {e.strerror or e}") from None
        self.counts[topic] += 1

    def write_message(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        """Write a typestore message, or its CDR bytes, on any topic (its connection added on first use)."""
        if topic not in self._conns:
            assert self._writer is not None
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                                             offered_qos_profiles=[reliable_qos()])
            self.counts.setdefault(topic, 0)
        self.write_raw(topic, t_ns, cdr_bytes(msg, msgtype))

    def write_sample(self, s: Sample) -> None:
        ts = typestore()
        t_ns = round(s.t * 1e9)
        msgs = make_messages(s)
        for topic, msg in msgs.items():
            if topic in self._conns:
                self.write_raw(topic, t_ns, bytes(ts.serialize_cdr(msg, TYPES.get(topic, TYPES[TOPIC_CONTACT]))))
            else:
                self.write_message(topic, TYPES[TOPIC_CONTACT], t_ns, msg)

    def write_info(self, info: dict[str, Any], t: float = 0.0) -> None:
        ts = typestore()
        text = json.dumps(info, sort_keys=True, default=json_default)
        msg = ts.types["std_msgs/msg/String"](data=text)
        self.write_raw(TOPIC_INFO, round(t * 1e9), bytes(ts.serialize_cdr(msg, TYPES[TOPIC_INFO])))
        assert self._writer is not None
        self._writer.set_custom_data(INFO_KEY, text)

    def flush(self) -> bool:
        """Put every message written so far on disk, so that it survives a SIGKILL.

        rosbags' MCAP writer keeps up to 1 MiB of messages in an open chunk and has no
        public flush; closing that chunk early (what it does when the chunk is full) and
        flushing the file is the only way. Returns whether anything was written.
        """
        storage = getattr(self._writer, "storage", None)
        chunk = getattr(storage, "chunk", None)
        if storage is None or chunk is None or not getattr(chunk, "msgs", None):
            return False
        storage.close_chunk()
        storage.bio.flush()
        return True

    def set_info_text(self, text: str) -> None:
        """Store the run info JSON in metadata.yaml's custom_data (written at close)."""
        assert self._writer is not None
        self._writer.set_custom_data(INFO_KEY, text)

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._writer is None:
            return
        try:
            self._writer.close()
        except OSError as e:
            raise BagError(f"cannot finalise bag '{self.path}': {e.strerror or e}") from None
        self._writer = None


def write_trajectory(path: str | Path, traj: Trajectory, info: dict[str, Any],
                     extra: list[tuple[str, str, int, Any]] | None = None) -> dict[str, int]:
    """Write a :class:`~knee_contact.trajectory.Trajectory` and its run info; message counts.

    ``extra``: more messages, (topic, msgtype, t_ns, typestore message) in time order (the
    3D scene of :mod:`knee_contact.scene`), interleaved with the samples by time.
    """
    extra = extra or []
    k = 0
    samples = list(trajectory_samples(traj))
    with RunBagWriter(path) as w:
        w.write_info(info)
        for s in samples:
            t_ns = round(s.t * 1e9)
            while k < len(extra) and extra[k][2] <= t_ns:
                w.write_message(*extra[k])
                k += 1
            w.write_sample(s)
        for e in extra[k:]:
            w.write_message(*e)
    return dict(w.counts)


def wear_message(wear: dict[str, Any], t: float) -> tuple[str, str, int, Any]:
    """The /knee/wear message of a run's wear summary at time t (s), as
    :func:`write_trajectory`'s ``extra`` takes it."""
    ts = typestore()
    text = json.dumps(wear, sort_keys=True, default=json_default)
    return TOPIC_WEAR, "std_msgs/msg/String", round(t * 1e9), ts.types["std_msgs/msg/String"](data=text)


@dataclass
class RunRecord(Trajectory):
    """A run read back from its bag: the trajectory, its run info, message counts and, if it
    was recorded, its wear summary (/knee/wear)."""

    counts: dict[str, int] = field(default_factory=dict)
    wear: dict[str, Any] | None = None


def iter_raw(path: str | Path) -> Iterator[tuple[str, int, bytes, str]]:
    """(topic, timestamp ns, CDR bytes, msgtype) of every message, in time order."""
    try:
        with Reader(Path(path)) as reader:
            for conn, t_ns, data in reader.messages():
                yield conn.topic, t_ns, bytes(data), conn.msgtype
    except BagError:
        raise
    except Exception as e:  # rosbags raises several reader errors on a damaged bag
        raise BagError(f"cannot read bag '{path}': {e}") from None


def read_run(path: str | Path) -> RunRecord:
    """Read a knee_contact run bag with rosbags."""
    ts = typestore()
    js, cw, aw, info = [], {}, {}, {}
    wear = None
    regions: dict[str, dict[int, tuple[float, ...]]] = {}
    counts: dict[str, int] = {}
    joints: list[str] | None = None
    for topic, t_ns, data, msgtype in iter_raw(path):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == TOPIC_JOINTS:
            m = ts.deserialize_cdr(data, msgtype)
            names = list(m.name)
            if joints is None:
                if names not in (list(JOINTS), list(POSE6)):
                    raise BagError(f"bag '{path}': {TOPIC_JOINTS} has joints {names}, expected {list(JOINTS)} "
                                   f"(planar) or {list(POSE6)} (six DOF)")
                joints = names
            elif names != joints:
                raise BagError(f"bag '{path}': {TOPIC_JOINTS} changes its joints from {joints} to {names}")
            t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            js.append((t, *m.position, *m.velocity, *m.effort))
        elif topic in (TOPIC_CONTACT, TOPIC_APPLIED) or topic.startswith(REGION_PREFIX):
            m = ts.deserialize_cdr(data, msgtype)
            f, tq = m.wrench.force, m.wrench.torque
            w6 = (f.x, f.y, f.z, tq.x, tq.y, tq.z)
            if topic.startswith(REGION_PREFIX):
                regions.setdefault(topic[len(REGION_PREFIX):], {})[t_ns] = w6
            else:
                (cw if topic == TOPIC_CONTACT else aw)[t_ns] = w6
        elif topic in (TOPIC_INFO, TOPIC_WEAR):
            try:
                value = json.loads(ts.deserialize_cdr(data, msgtype).data)
            except json.JSONDecodeError:
                raise BagError(f"bag '{path}': {topic} is not JSON") from None
            if topic == TOPIC_INFO:
                info = value
            else:
                wear = value
    if not js:
        raise BagError(f"bag '{path}' has no {TOPIC_JOINTS} messages: not a knee_contact run")
    a = np.array(js)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    n = len(a)
    app = np.array([aw[k] for k in sorted(aw)]) if aw else np.full((n, 6), np.nan)
    if len(app) != n:
        app = np.full((n, 6), np.nan)
    # One layout for both: a planar bag's joints are POSE6's PLANAR_COORDS, their efforts its
    # contact wrench's PLANAR_WRENCH; a six-DOF bag's wrench is its /knee/contact_wrench.
    six = joints == list(POSE6)
    nj = len(joints)
    cols = list(range(6)) if six else list(PLANAR_COORDS)
    q, v = np.zeros((n, 6)), np.zeros((n, 6))
    q[:, cols], v[:, cols] = a[:, 1:1 + nj], a[:, 1 + nj:1 + 2 * nj]
    if six:
        wr = np.array([cw[k] for k in sorted(cw)]) if len(cw) == n else np.full((n, 6), np.nan)
    else:
        wr = np.zeros((n, 6))
        wr[:, list(PLANAR_WRENCH)] = a[:, 1 + 2 * nj:]
    off_plane: dict[str, Any] = {}
    if six:
        regs = {name: np.array([r[k] for k in sorted(r)]) for name, r in regions.items() if len(r) == n}
        off_plane = dict(z_t=q[:, 2], adduction=q[:, 4], rotation=q[:, 5], fz=wr[:, 2], mx=wr[:, 3], my=wr[:, 4],
                         applied_ie=applied_about_origin(app, -q[:, 2])[:, 4], regions=regs or None,
                         extra_rates=v[:, [2, 4, 5]])
    return RunRecord(t=a[:, 0], x=q[:, 0], y=q[:, 1], z_r=q[:, 3], vx=v[:, 0], vy=v[:, 1], vz=v[:, 3],
                     fx=wr[:, 0], fy=wr[:, 1], mz=wr[:, 5], applied_fx=app[:, 0], applied_fy=app[:, 1],
                     info=info, counts=counts, wear=wear, **off_plane)


def recover(path: str | Path, out: str | Path | None = None) -> dict[str, Any]:
    """Rebuild a complete bag from a bag whose writer died (no metadata.yaml, no MCAP summary).

    Reads the MCAP records in order (every chunk the recorder flushed), stops at the first
    truncated record, and writes the messages to a new bag ``out`` (default: ``<path>-recovered``).
    The damaged bag is left as it is. Returns the new path and the message counts.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    mcaps = [path] if path.suffix == ".mcap" else sorted(path.glob("*.mcap"))
    if not mcaps:
        raise BagError(f"'{path}' holds no .mcap file to recover")
    out = Path(out) if out is not None else path.with_name(path.name + "-recovered")
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    messages: list[tuple[int, int, bytes]] = []
    truncated = False
    for f in mcaps:
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh, record_size_limit=1 << 30).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                    elif isinstance(rec, Message):
                        messages.append((rec.log_time, rec.channel_id, bytes(rec.data)))
            except (McapError, EOFError, ValueError, OSError, struct.error):
                truncated = True
    if not messages:
        raise BagError(f"no complete message could be read from '{path}'")
    ts = typestore()
    counts: dict[str, int] = {}
    info_text = ""
    try:
        writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except Exception as e:
        raise BagError(f"cannot write the recovered bag '{out}': {e}") from None
    try:
        conns = {}
        for cid, (topic, msgtype) in channels.items():
            if msgtype not in ts.types:
                raise BagError(f"channel {topic} has type {msgtype!r}, unknown to the ROS 2 Kilted typestore")
            conns[cid] = writer.add_connection(topic, msgtype, typestore=ts, offered_qos_profiles=[reliable_qos()])
        for t_ns, cid, data in sorted(messages, key=lambda m: m[0]):
            writer.write(conns[cid], t_ns, data)
            topic = channels[cid][0]
            counts[topic] = counts.get(topic, 0) + 1
            if topic == TOPIC_INFO:
                info_text = ts.deserialize_cdr(data, TYPES[TOPIC_INFO]).data
        if info_text:
            writer.set_custom_data(INFO_KEY, info_text)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return {"recovered": str(out), "source": str(path), "messages": counts, "truncated_tail": truncated}
