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

from ..bag import FRAME, TOPIC_JOINTS, Sample
from ..model_bundle import ModelBundle
from ..model_bundle import ModelFile as BundleFile
from ..scene import transforms

try:  # built from tools/tf2_msgs by `make` (no wheel has it); without it no live /tf
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - a ROS 2 environment without tf2_msgs
    TFMessage = None
try:  # without visualization_msgs no live /knee/markers (the bags still get them)
    from visualization_msgs.msg import MarkerArray
except ImportError:  # pragma: no cover - a ROS 2 environment without visualization_msgs
    MarkerArray = None


def stamp(t: float) -> Time:
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=round((t - sec) * 1e9) % 1_000_000_000)


def wrench_response(ans, resp):
    """Fill a ComputeWrench response from a successful :meth:`LoadService.compute_wrench` answer."""
    resp.success, resp.message = True, ""
    resp.region_names = list(ans.region_names)
    for k, v in ans.arrays.items():
        setattr(resp, k, float_array(v.ravel()))
    resp.in_domain = ans.in_domain.tolist()
    return resp


def _wrench(header: Header, w) -> WrenchStamped:
    return WrenchStamped(header=header, wrench=Wrench(
        force=Vector3(x=float(w[0]), y=float(w[1]), z=float(w[2])),
        torque=Vector3(x=float(w[3]), y=float(w[4]), z=float(w[5]))))


def sample_messages(s: Sample) -> tuple[Clock, dict[str, object]]:
    """/clock and the per-sample messages of a run by topic, planar or six-DOF, as
    :func:`knee_contact.bag.make_messages` makes them for a bag: /knee/joint_states,
    /knee/contact_wrench, /knee/applied_wrench and (six DOF) /knee/contact_wrench/<region>."""
    st = stamp(s.t)
    header = Header(stamp=st, frame_id=FRAME)
    names, position, velocity, effort = s.joint_state()
    js = JointState(header=header, name=list(names), position=float_array(position), velocity=float_array(velocity),
                    effort=float_array(effort))
    out: dict[str, object] = {TOPIC_JOINTS: js}
    for topic, w in s.wrenches().items():
        out[topic] = _wrench(header, w)
    return Clock(clock=st), out


def tf_message(t: float, q) -> object:
    """TFMessage at pose q (six coordinates): tibia -> femoral_component and world -> tibia,
    the transforms of :func:`knee_contact.scene.transform_message` (the bag's /tf)."""
    from geometry_msgs.msg import Quaternion, Transform, TransformStamped

    x, y, z, fl, ad, ro = (float(v) for v in q)
    st = stamp(t)
    return TFMessage(transforms=[
        TransformStamped(header=Header(stamp=st, frame_id=parent), child_frame_id=child,
                         transform=Transform(translation=Vector3(x=xyz[0], y=xyz[1], z=xyz[2]),
                                             rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3])))
        for parent, child, xyz, r in transforms(x, y, fl, z, ad, ro)])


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
