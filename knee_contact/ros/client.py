"""A ComputeLoads and ComputeWrench client: batched queries as numpy arrays, unanswered
requests re-sent.

For any node that asks a contact node for loads (dynamics_node, the benchmarks, a user's
own node)::

    client = LoadsClient(node, "/knee_contact/compute_loads", service6="/knee_contact/compute_wrench")
    client.wait(10.0)                    # ComputeLoads
    out = client.loads(x, y, z)          # dict of (n,) arrays: fx, fy, mz, dfx_dx, ...
    client.wait(10.0, dof=6)             # ComputeWrench
    w = client.wrench(q)                 # q (n, 6); dict: wrench (n, 6), jacobian (n, 6, 6), ...

Why re-send: a service response can be lost without any error on either side when the
server's response writer has not yet matched a new client's response reader (Fast DDS
drops it after ~100 ms: ros2/ros2#1253, rmw_fastrtps#842), most likely when many clients
start at once on busy cores. The service is stateless, so asking again is safe. The first
attempt waits ``first_timeout_s``, each further one twice as long (at most ``timeout_s``),
until ``retry_s`` has passed; every request sent stays pending, so a late answer to an
earlier attempt is taken as well (each answer matches its own request's sequence number).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator

import numpy as np
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from knee_contact_interfaces.srv import ComputeLoads, ComputeWrench

from ..errors import KneeContactError
from ..service import LOADS_OUTPUTS, WRENCH_OUTPUTS
from . import lean
from .common import SERVICE_QOS
from .convert import float_array


class ServiceError(KneeContactError):
    """The contact service is missing, stopped answering, or refused a request."""


class _Channel:
    """One service client and its lean wait (None: the executor path)."""

    def __init__(self, node: Node, srv_type, service: str, use_lean: bool):
        self.service = service
        self.client = node.create_client(srv_type, service, qos_profile=SERVICE_QOS)
        self.lean = lean.ClientWait(self.client, node.context) if use_lean and lean.available() else None


class LoadsClient:
    """ComputeLoads requests from ``node`` (and ComputeWrench ones on ``service6``, its
    client made on first use): lean waits on its client, or spins of the node's executor
    (a private single-threaded one if it has none) where rclpy lacks them."""

    def __init__(self, node: Node, service: str, timeout_s: float = 10.0, retry_s: float = 0.0,
                 first_timeout_s: float = 0.25, stopped: Callable[[], bool] | None = None,
                 use_lean: bool = True, service6: str = ""):
        self.node = node
        self.service = service
        self.service6 = service6
        self._use_lean = use_lean
        self._six: _Channel | None = None
        self.timeout_s = float(timeout_s)
        self.retry_s = float(retry_s)
        self.first_timeout_s = min(float(first_timeout_s), self.timeout_s)
        self.stopped = stopped or (lambda: False)
        self._planar = _Channel(node, ComputeLoads, service, use_lean)
        self.client = self._planar.client
        # The node's own executor if it has one (adding a node to another executor would take
        # it from the one its owner spins), else a private one.
        self.executor = node.executor
        if self.executor is None:
            self.executor = SingleThreadedExecutor()
            self.executor.add_node(node)
        # Lean waits on this one client (knee_contact.ros.lean), else the executor's.
        self._lean = self._planar.lean
        self.calls = 0  # answered requests
        self.retries = 0  # requests sent again

    def wait(self, timeout: float, dof: int = 3) -> bool:
        """Whether the service of poses of ``dof`` coordinates is there within ``timeout`` s:
        ComputeLoads (3, the plane) or ComputeWrench on ``service6`` (6)."""
        if dof not in (3, 6):
            raise ServiceError(f"dof {dof!r}: expected 3 (ComputeLoads) or 6 (ComputeWrench)")
        ch = self.six if dof == 6 else self._planar
        return ch.client.wait_for_service(timeout_sec=timeout)

    @property
    def six(self) -> _Channel:
        """The ComputeWrench client on ``service6``."""
        if self._six is None:
            if not self.service6:
                raise ServiceError("no six-DOF service: give LoadsClient(..., service6=NAME)")
            self._six = _Channel(self.node, ComputeWrench, self.service6, self._use_lean)
        return self._six

    def call(self, req, channel: _Channel | None = None):
        """One answered request (success or not) on the ComputeLoads service, or on
        ``channel``; ServiceError when none came in time."""
        ch = channel or self._planar
        client, lean_wait, service = ch.client, ch.lean, ch.service
        start = time.monotonic()
        give_up = start + max(self.retry_s, self.timeout_s)
        wait = self.first_timeout_s
        sent: list = []  # sequence numbers (lean path) or futures (executor path)
        try:
            while True:
                if self.stopped():
                    raise ServiceError("interrupted")
                sent.append(lean_wait.send(req) if lean_wait else client.call_async(req))
                resp = self._answer(sent, min(time.monotonic() + wait, give_up), ch)
                if resp is not None:
                    self.calls += 1
                    return resp
                if time.monotonic() >= give_up or self.stopped():
                    raise ServiceError(f"contact service {service} did not answer request "
                                       f"{self.calls + 1}: {len(sent)} attempt(s) over "
                                       f"{time.monotonic() - start:.3g} s (time-out {self.timeout_s:g} s, "
                                       f"retry window {self.retry_s:g} s)")
                self.retries += 1
                self.node.get_logger().warning(
                    f"no answer from {service} in {wait:g} s; sending the request again "
                    f"(attempt {len(sent) + 1})")
                wait = min(2.0 * wait, self.timeout_s)
                if not client.service_is_ready():
                    client.wait_for_service(timeout_sec=max(0.0, give_up - time.monotonic()))
        finally:
            if not lean_wait:
                for f in sent:
                    if not f.done():
                        client.remove_pending_request(f)

    def _answer(self, sent: list, deadline: float, ch: _Channel):
        """The first answer to any request in ``sent`` before ``deadline``, else None."""
        if ch.lean:
            wanted = set(sent)
            while True:
                left = deadline - time.monotonic()
                resp = ch.lean.take(wanted, min(max(left, 0.0), 0.1))
                if resp is not None or left <= 0 or self.stopped():
                    return resp
        spin = self.executor.spin_once
        while True:
            done = next((f for f in sent if f.done()), None)
            left = deadline - time.monotonic()
            if done is not None or left <= 0 or self.stopped():
                return None if done is None else done.result()
            spin(timeout_sec=left)

    def stream(self, requests: Iterable[ComputeLoads.Request], depth: int = 2,
               timeout_s: float | None = None) -> Iterator[ComputeLoads.Response]:
        """Answers to ``requests`` in order, with up to ``depth`` of them in flight: the
        service computes one batch while the next crosses the transport. Needs the lean
        path; no re-sending (a request unanswered within ``timeout_s`` raises ServiceError)."""
        if not self._lean:
            for req in requests:
                yield self.call(req)
            return
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        it = iter(requests)
        order: list[int] = []
        done: dict[int, ComputeLoads.Response] = {}
        for req in it:
            order.append(self._lean.send(req))
            if len(order) >= depth:
                break
        while order:
            deadline = time.monotonic() + timeout_s
            while order[0] not in done:
                got = self._lean.take_numbered(set(order) - set(done), max(0.0, min(0.1, deadline - time.monotonic())))
                if got is not None:
                    done[got[0]] = got[1]
                elif time.monotonic() > deadline or self.stopped():
                    raise ServiceError(f"contact service {self.service} did not answer a streamed request "
                                       f"within {timeout_s:g} s")
            self.calls += 1
            yield done.pop(order.pop(0))
            nxt = next(it, None)
            if nxt is not None:
                order.append(self._lean.send(nxt))

    def loads(self, x, y, z) -> dict[str, np.ndarray]:
        """Loads at poses x_t, y_t (m), z_r (rad): arrays (n,) per output and ``in_domain``.
        Raises ServiceError for a request the service refused, with its message."""
        req = ComputeLoads.Request()
        req.x_t, req.y_t, req.z_r = float_array(x), float_array(y), float_array(z)
        r = self.call(req)
        if not r.success:
            raise ServiceError(f"contact service {self.service} refused a request: {r.message}")
        out = {k: np.frombuffer(getattr(r, k), dtype=np.float64) for k in LOADS_OUTPUTS}
        out["in_domain"] = np.asarray(r.in_domain, bool)
        return out

    # Poses per ComputeWrench request in wrench(): an EF answer takes 0.5-2 ms a pose, so a
    # request of this many comes back within the first time-out (0.25 s) and is not re-sent
    # while it is still being computed (1000 poses in one request were sent four times).
    WRENCH_CHUNK = 32

    def wrench(self, q, jacobian: bool = True, regions: bool = True) -> dict:
        """Six-DOF loads at poses q (n, 6) = (x_t, y_t, z_t, flexion, adduction, rotation)
        (m, rad), over ComputeWrench on ``service6``: ``wrench`` (n, 6) [F (N); M about the
        femoral origin (N*m)], ``jacobian`` (n, 6, 6), ``contact_area``, ``peak_pressure``,
        ``max_penetration`` (n,), and per region (``region_names``, R of them)
        ``region_wrench`` (n, R, 6), ``region_jacobian`` (n, R, 6, 6), ``center_of_pressure``
        (n, R, 3), ``region_contact_area`` and ``region_peak_pressure`` (n, R); ``in_domain``
        (n,). ``jacobian``/``regions`` False leave those arrays out. Sent as requests of
        :attr:`WRENCH_CHUNK` poses; raises ServiceError for a request the service refused, with
        its message (pose numbers in it count from the start of that request)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 6)
        parts = []
        for a in range(0, max(len(q), 1), self.WRENCH_CHUNK):
            part = q[a:a + self.WRENCH_CHUNK]
            req = ComputeWrench.Request(jacobian=bool(jacobian), regions=bool(regions))
            req.x_t, req.y_t, req.z_t, req.flexion, req.adduction, req.rotation = (
                float_array(part[:, k]) for k in range(6))
            r = self.call(req, self.six)
            if not r.success:
                where = f" (poses {a}..{a + len(part) - 1} of {len(q)})" if len(q) > self.WRENCH_CHUNK else ""
                raise ServiceError(f"contact service {self.service6} refused a request{where}: {r.message}")
            parts.append(wrench_arrays(r, len(part)))
        if len(parts) == 1:
            return parts[0]
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "region_names"}
        out["region_names"] = parts[0]["region_names"]
        return out


def wrench_arrays(r: ComputeWrench.Response, n: int) -> dict:
    """The arrays of a successful ComputeWrench response, shaped as WRENCH_OUTPUTS says (n poses)."""
    names = tuple(r.region_names)
    out: dict = {"region_names": names, "in_domain": np.asarray(r.in_domain, bool)}
    for k, shape in WRENCH_OUTPUTS.items():
        a = np.frombuffer(getattr(r, k), dtype=np.float64)
        if a.size:
            out[k] = a.reshape(n, *(len(names) if d == "R" else d for d in shape))
    return out
