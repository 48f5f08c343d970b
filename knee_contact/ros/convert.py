"""Conversions between core samples and ROS messages (standard types only)."""

from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Vector3, Wrench, WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from knee_contact_interfaces.msg import ContactModel, ModelFile

from ..bag import FRAME, JOINTS, Sample
from ..model_bundle import ModelBundle
from ..model_bundle import ModelFile as BundleFile


def stamp(t: float) -> Time:
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=round((t - sec) * 1e9) % 1_000_000_000)


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def sample_messages(s: Sample) -> tuple[Clock, JointState, WrenchStamped, WrenchStamped]:
    """/clock, /knee/joint_states, /knee/contact_wrench, /knee/applied_wrench at a sample."""
    st = stamp(s.t)
    header = Header(stamp=st, frame_id=FRAME)
    js = JointState(header=header, name=list(JOINTS), position=[s.x, s.y, s.z_r], velocity=[s.vx, s.vy, s.vz],
                    effort=[s.fx, s.fy, s.mz])
    contact = WrenchStamped(header=header, wrench=Wrench(force=Vector3(x=s.fx, y=s.fy, z=0.0),
                                                         torque=Vector3(x=0.0, y=0.0, z=s.mz)))
    applied = WrenchStamped(header=header, wrench=Wrench(force=Vector3(x=s.applied_fx, y=s.applied_fy, z=0.0),
                                                         torque=Vector3(x=0.0, y=0.0, z=0.0)))
    return Clock(clock=st), js, contact, applied


def float_array(a) -> array.array:
    """A float64[] field value from any float sequence. An array.array passes the message's
    C conversion as one memory copy; a numpy array there is read element by element
    (2 ms for 5000 values against 0.01 ms)."""
    return array.array("d", np.ascontiguousarray(a, dtype=np.float64).tobytes())


def model_message(b: ModelBundle) -> ContactModel:
    return ContactModel(backend=b.backend, config_json=b.config_json, config_hash=b.config_hash,
                        files=[ModelFile(name=f.name, data=array.array("B", f.data), sha256=f.sha256)
                               for f in b.files],
                        sha256=b.sha256)


def model_bundle(msg: ContactModel) -> ModelBundle:
    files = tuple(BundleFile(f.name, bytes(f.data), f.sha256) for f in msg.files)
    return ModelBundle(msg.backend, msg.config_json, msg.config_hash, files, msg.sha256)
