"""Shared pieces of the nodes: QoS, configuration parameters, clean shutdown."""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..config import Config, load_config
from ..errors import KneeContactError

# Every sample must reach the recorder: reliable delivery with the whole history kept
# until it is acknowledged (KEEP_LAST could drop samples a slow subscriber has not read).
RELIABLE_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
# Services: the default profile keeps the last 10 requests, so 16 clients asking at once
# lost requests under load (bench/load.py); keep every one until it is served.
SERVICE_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# The run info is published once, at the end; late joiners still get it.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def node_config(node: Node) -> Config:
    """Declare ``config_file`` and load it (merged over the defaults)."""
    path = node.declare_parameter("config_file", "").value
    return load_config(path or None)


class StopFlag:
    """SIGINT/SIGTERM set a flag that the node's loop polls, so it can finish cleanly
    (finalise a bag, answer the last request) instead of being torn down mid-write."""

    def __init__(self) -> None:
        self.stopped = False
        self.signal = 0
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._handler)

    def _handler(self, signum, frame) -> None:
        self.stopped = True
        self.signal = signum


# Seconds a node may take to shut down once its work is done (rclpy teardown, DDS threads).
EXIT_GRACE_S = 5.0


def exit_watchdog(code: int, grace_s: float = EXIT_GRACE_S) -> None:
    """Make the process end within ``grace_s`` from now, whatever the shutdown of rclpy or
    the DDS layer does: past it, every thread's stack goes to stderr (the node's log) and
    the process exits with ``code``. A C-level faulthandler timer backs this up in case the
    hang holds the GIL (it exits with status 1)."""
    def bite() -> None:
        time.sleep(grace_s)
        print(f"[WARN] still shutting down {grace_s:g} s after the work was done (exit status {code}); "
              "every thread's stack:", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    threading.Thread(target=bite, name="exit_watchdog", daemon=True).start()
    faulthandler.dump_traceback_later(2 * grace_s, exit=True, file=sys.stderr)


def run_node(make: Callable[[], Node], loop: Callable[[Node, StopFlag], int] | None = None,
             argv: list[str] | None = None) -> int:
    """Init rclpy without its signal handlers, build the node, spin until stopped. Run as a
    program (``argv`` None), the process then ends within EXIT_GRACE_S (exit_watchdog)."""
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=argv if argv is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopFlag()
    code = 0
    node = None
    try:
        node = make()
        if loop is not None:
            code = loop(node, stop)
        else:
            from rclpy.executors import SingleThreadedExecutor

            executor = SingleThreadedExecutor()
            executor.add_node(node)
            while rclpy.ok() and not stop.stopped:
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, SystemExit):
        raise
    except (KneeContactError, ParameterException) as e:
        # Bad configuration or a parameter of the wrong type (-p backend:=3): one line.
        if node is not None:
            node.get_logger().fatal(str(e))
        else:
            print(f"[FATAL] {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if argv is None:
            exit_watchdog(code)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if argv is None:
        # Interpreter teardown joins whatever threads the middleware left; nothing of ours
        # is left to write (bags are finalised by now), so end here.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
