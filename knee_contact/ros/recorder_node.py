"""recorder_node: records the knee topics to an MCAP bag with rosbags, losing nothing.

Parameters: ``output_bag`` (a new directory), ``exit_when_complete`` (finish once the
run info has arrived and every sample it announces has been recorded),
``complete_timeout_s`` (how long to wait for missing samples after the run info),
``flush_period_s`` (how often what was received is put on disk; 0, the default, after
every message; after a SIGKILL, ``knee-contact bag-recover BAG`` rebuilds a complete bag),
``scene`` (default true: once the run is complete, add its 3D scene, ``/tf`` and
``/knee/markers`` of :mod:`knee_contact.scene`, made from the recorded joint states and the
run info's configuration; ``config_file``, if given, says where its relative mesh paths
resolve) and ``marker_rate_hz`` (the pressure markers' rate, default 50). What the run
publishes itself of ``/tf`` and ``/knee/markers`` (dynamics_node publishes both) is recorded
and not made again: the scene adds only the topics the run did not publish (nothing is
written twice on one topic). The per-region wrench topics of a six-DOF run
(``/knee/contact_wrench/<region>``), ``/tf`` and ``/knee/markers`` are subscribed to as they
appear in the ROS graph (dynamics_node waits for its subscribers). Subscriptions are
reliable with the whole history kept. SIGINT or SIGTERM finalise the bag and exit 0; the bag
then holds every message received before the signal.
"""

from __future__ import annotations

import json
import sys
import time

from geometry_msgs.msg import WrenchStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from ..bag import (
    REGION_PREFIX,
    TOPIC_APPLIED,
    TOPIC_CONTACT,
    TOPIC_INFO,
    TOPIC_JOINTS,
    TOPIC_WEAR,
    RunBagWriter,
    reliable_qos,
)
from ..bag import typestore as bag_typestore
from ..cdr import header_stamp_ns
from ..errors import KneeContactError
from ..scene import MARKER_RATE_HZ, SCENE_TOPICS, SCENE_TYPES, TOPIC_MARKERS, TOPIC_TF, check_marker_rate
from .common import LATCHED, RELIABLE_ALL, StopFlag, run_node
from .convert import MarkerArray, TFMessage

WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"


class _Writer(RunBagWriter):
    """The run's bag writer, with topics beyond the fixed layout added as they come."""

    def write_raw_typed(self, topic: str, msgtype: str, t_ns: int, data: bytes) -> None:
        if topic not in self._conns:
            assert self._writer is not None
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=bag_typestore(),
                                                             offered_qos_profiles=[reliable_qos()])
            self.counts.setdefault(topic, 0)
        self.write_raw(topic, t_ns, data)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder_node")
        path = self.declare_parameter("output_bag", "").value
        self.exit_when_complete = self.declare_parameter("exit_when_complete", True).value
        self.complete_timeout = self.declare_parameter("complete_timeout_s", 30.0).value
        self.flush_period = self.declare_parameter("flush_period_s", 0.0).value
        self.scene = self.declare_parameter("scene", True).value
        self.marker_rate = check_marker_rate(float(self.declare_parameter("marker_rate_hz", MARKER_RATE_HZ).value),
                                             "parameter marker_rate_hz")
        self.config_file = self.declare_parameter("config_file", "").value
        self.poses: list[tuple[float, ...]] = []  # (t, joint positions) for the scene
        self.info: dict = {}
        if not path:
            raise KneeContactError("parameter output_bag is required (a new bag directory)")
        self.writer = _Writer(path).__enter__()
        self.path = path
        self.expected: dict[str, int] | None = None
        self.info_time: float | None = None
        self.last_ns = 0
        # Raw subscriptions: the CDR bytes go to the bag as they came, their stamps read from the
        # front (knee_contact.cdr); a typed one would build every element (a mesh marker's 10^5
        # points) as a Python object and serialise it back.
        for topic, mtype in ((TOPIC_JOINTS, JointState), (TOPIC_CONTACT, WrenchStamped),
                             (TOPIC_APPLIED, WrenchStamped)):
            self.create_subscription(mtype, topic, lambda m, t=topic: self._sample(t, m), RELIABLE_ALL, raw=True)
        self.create_subscription(String, TOPIC_INFO, self._info, LATCHED)
        self.create_subscription(String, TOPIC_WEAR, lambda m: self.writer.write_raw_typed(
            TOPIC_WEAR, "std_msgs/msg/String", self.last_ns, serialize_message(m)), LATCHED)
        self.extra_topics: dict[str, str] = {}  # topic -> msgtype, subscribed to as they appear
        self.create_timer(0.1, self._discover)
        self.get_logger().info(f"recording to {path}")

    def _discover(self) -> None:
        """Subscribe to region wrench topics, /tf and /knee/markers once a publisher offers them."""
        scene_classes = {TOPIC_TF: TFMessage, TOPIC_MARKERS: MarkerArray}
        for topic, types in self.get_topic_names_and_types():
            if topic in self.extra_topics:
                continue
            if topic.startswith(REGION_PREFIX) and WRENCH_TYPE in types:
                mtype, msgtype = WrenchStamped, WRENCH_TYPE
            elif topic in SCENE_TYPES and SCENE_TYPES[topic] in types and scene_classes[topic] is not None:
                mtype, msgtype = scene_classes[topic], SCENE_TYPES[topic]
            else:
                continue
            self.extra_topics[topic] = msgtype
            self.create_subscription(mtype, topic, lambda m, t=topic, mt=msgtype: self._extra(t, mt, m),
                                     RELIABLE_ALL, raw=True)

    def _extra(self, topic: str, msgtype: str, data: bytes) -> None:
        # TFMessage and MarkerArray have no header: their first element's stamp is the message's.
        t = header_stamp_ns(data, sequence=topic in SCENE_TYPES)
        t = self.last_ns if t is None else t  # an empty array: the time of what came before it
        self.last_ns = max(self.last_ns, t)
        self.writer.write_raw_typed(topic, msgtype, t, data)

    def _sample(self, topic: str, data: bytes) -> None:
        t = header_stamp_ns(data)
        assert t is not None
        self.last_ns = max(self.last_ns, t)
        self.writer.write_raw(topic, t, data)
        if topic == TOPIC_JOINTS:
            position = deserialize_message(data, JointState).position
            if len(position) in (3, 6):
                self.poses.append((t * 1e-9, *map(float, position)))

    def _info(self, msg: String) -> None:
        self.writer.write_raw(TOPIC_INFO, self.last_ns, serialize_message(msg))
        try:
            info = json.loads(msg.data)
            self.info = info if isinstance(info, dict) else {}
            self.writer.set_info_text(msg.data)  # the same place as in-process bags
            self.expected = {k: int(v) for k, v in info.get("published", {}).items() if k != "/clock"}
        except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
            self.get_logger().warning("run info is not the JSON of a knee_contact run")
            self.expected = {}
        self.info_time = time.monotonic()

    def complete(self) -> bool:
        if self.expected is None:
            return False
        return all(self.writer.counts.get(k, 0) >= v for k, v in self.expected.items())

    def write_scene(self) -> None:
        """/tf and /knee/markers of the complete run (after it: the run is unchanged by them),
        those of them that the run did not publish itself."""
        topics = tuple(t for t in SCENE_TOPICS if not self.writer.counts.get(t))
        if not topics:
            self.get_logger().info(f"scene recorded as published: {', '.join(SCENE_TOPICS)}")
            return
        # Imported only here (~1 s: the EF and geometry), not when the run published its scene.
        import numpy as np

        from ..config import load_config
        from ..contact_maps import config_of_run
        from ..scene import scene_messages
        from ..trajectory import Trajectory

        if not self.poses or len({len(p) for p in self.poses}) != 1:
            return
        a = np.array(sorted(self.poses)).T
        zero = np.zeros_like(a[0])
        if len(a) == 4:
            t, x, y, zr = a
            traj = Trajectory(t, x, y, zr, *([zero] * 8), info=self.info)
        else:
            t, x, y, z, zr, ad, ro = a
            traj = Trajectory(t, x, y, zr, *([zero] * 8), info=self.info, z_t=z, adduction=ad, rotation=ro)
        t0 = time.monotonic()
        try:
            base = load_config(self.config_file) if self.config_file else None
            msgs = scene_messages(traj, config_of_run(traj, base), self.marker_rate, topics=topics)
            for m in msgs:
                self.writer.write_message(*m)
        except KneeContactError as e:  # the run's own data are in the bag; the scene is extra
            self.get_logger().error(f"no 3D scene in the bag: {e}")
            return
        per_topic = {t: sum(m[0] == t for m in msgs) for t in dict.fromkeys(m[0] for m in msgs)}
        self.get_logger().info(f"scene written: {json.dumps(per_topic)} in {time.monotonic() - t0:.1f} s")

    def finish(self) -> dict[str, int]:
        counts = dict(self.writer.counts)
        self.writer.__exit__(None, None, None)
        return counts

    def drain(self, ex: SingleThreadedExecutor, quiet: float = 0.3, limit: float = 10.0) -> None:
        """Take what DDS has already delivered (acknowledged to the publisher) before the
        signal: spin until nothing new arrives for ``quiet`` seconds."""
        end = time.monotonic() + limit
        last, still = sum(self.writer.counts.values()), time.monotonic()
        while time.monotonic() < end and time.monotonic() - still < quiet:
            ex.spin_once(timeout_sec=0.02)
            now = sum(self.writer.counts.values())
            if now != last:
                last, still = now, time.monotonic()

    def loop(self, stop: StopFlag) -> int:
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        code = 0
        next_flush = time.monotonic() + self.flush_period
        while not stop.stopped:
            ex.spin_once(timeout_sec=0.05)
            if time.monotonic() >= next_flush:
                # On disk after every message (flush_period_s 0) or every period: a
                # SIGKILL then loses nothing that was written, or at most one period.
                self.writer.flush()
                next_flush = time.monotonic() + self.flush_period
            if self.exit_when_complete and self.expected is not None:
                if self.complete():
                    if self.scene:
                        self.write_scene()
                    break
                if time.monotonic() - self.info_time > self.complete_timeout:
                    self.get_logger().error(f"missing samples after {self.complete_timeout:g} s: recorded "
                                            f"{self.writer.counts}, announced {self.expected}")
                    code = 6
                    break
        if stop.stopped:
            self.drain(ex)
        counts = self.finish()
        why = f"signal {stop.signal}" if stop.stopped else "run complete"
        self.get_logger().info(f"bag finalised ({why}): {self.path} {json.dumps(counts)}")
        return code


def main(argv: list[str] | None = None) -> int:
    return run_node(RecorderNode, loop=lambda node, stop: node.loop(stop), argv=argv)


if __name__ == "__main__":
    sys.exit(main())
