"""replay_node: republishes a bag on its original topics, with /clock from its timestamps.

``knee-contact replay BAG [--rate R]`` runs it; R = 1 is real time, 0 as fast as
possible. Messages are published as the bag stores them (CDR bytes), with reliable QoS.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from ..bag import iter_raw
from ..errors import KneeContactError
from .common import LATCHED, RELIABLE_ALL, StopFlag
from .convert import stamp


def message_class(msgtype: str):
    """The rclpy message class of 'pkg/msg/Type'."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        raise KneeContactError(f"message type {msgtype} is not available in this ROS 2 environment") from None


class ReplayNode(Node):
    def __init__(self, bag: str, rate: float, wait_subscribers: int, timeout: float):
        super().__init__("replay_node")
        self.bag, self.rate, self.wait_subscribers, self.timeout = bag, rate, wait_subscribers, timeout
        self.messages = list(iter_raw(bag))
        if not self.messages:
            raise KneeContactError(f"bag '{bag}' holds no messages")
        self.pubs = {}
        for topic, _, _, msgtype in self.messages:
            if topic not in self.pubs:
                qos = LATCHED if topic.endswith("run_info") else RELIABLE_ALL
                self.pubs[topic] = self.create_publisher(message_class(msgtype), topic, qos)
        self.clock = self.create_publisher(Clock, "/clock", RELIABLE_ALL)

    def run(self, stop: StopFlag) -> int:
        log = self.get_logger()
        if self.wait_subscribers:
            deadline = time.monotonic() + self.timeout
            while any(p.get_subscription_count() < self.wait_subscribers for p in self.pubs.values()):
                if time.monotonic() > deadline or stop.stopped:
                    log.fatal(f"fewer than {self.wait_subscribers} subscribers after {self.timeout:g} s")
                    return 5
                time.sleep(0.02)
        t0_bag = self.messages[0][1]
        t0 = time.monotonic()
        last_clock = None
        counts: dict[str, int] = {}
        for topic, t_ns, data, _ in self.messages:
            if stop.stopped:
                break
            if self.rate > 0:
                delay = t0 + (t_ns - t0_bag) * 1e-9 / self.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if t_ns != last_clock:
                self.clock.publish(Clock(clock=stamp(t_ns * 1e-9)))
                last_clock = t_ns
            self.pubs[topic].publish(data)
            counts[topic] = counts.get(topic, 0) + 1
        for p in (*self.pubs.values(), self.clock):
            p.wait_for_all_acked(rclpy.duration.Duration(seconds=self.timeout))
        log.info(f"replayed {self.bag}: {counts}")
        return 0


def main(argv: list[str] | None = None) -> int:
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv[1:] if argv is None else argv
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    own = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    ap = argparse.ArgumentParser(prog="replay_node", description=__doc__)
    ap.add_argument("bag")
    ap.add_argument("--rate", type=float, default=1.0, help="playback rate (1 = real time, 0 = no pacing)")
    ap.add_argument("--wait-subscribers", type=int, default=0, help="wait for this many subscribers per topic")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for subscribers and acks")
    args = ap.parse_args(own)
    if args.rate < 0:
        print(f"replay: --rate {args.rate}: expected 0 (no pacing) or a positive rate", file=sys.stderr)
        return 2
    rclpy.init(args=["replay_node", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    stop = StopFlag()
    node = None
    try:
        node = ReplayNode(args.bag, args.rate, args.wait_subscribers, args.timeout)
        return node.run(stop)
    except KneeContactError as e:
        print(f"replay: error: {e}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
