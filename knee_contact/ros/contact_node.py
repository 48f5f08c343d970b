"""contact_node: serves ComputeLoads (batch of planar poses in, loads and Jacobians out)
and ComputeWrench (batch of six-DOF poses in, wrenches, per-region wrenches and Jacobians out).

Parameters: ``backend`` (ef | kriging | polyfourier), ``model_dir`` (surrogates),
``config_file`` (YAML merged over the defaults), ``max_batch`` (0 = ros.max_batch),
``service`` ('' = ros.service), ``service6`` ('' = ros.service6), ``model_topic`` ('' =
ros.model_topic). A bad request, or a backend that could not be loaded, is answered with
success = false and a message; the node keeps serving. A six-DOF surrogate (a model
directory built with ``build-surrogate --dof 6``) answers ComputeWrench with its wrenches and
Jacobians (NaN for the contact areas, pressures and centres of pressure it does not have) and
ComputeLoads with its restriction to the plane (z_t, adduction, rotation 0); a planar
surrogate's ComputeWrench answers are success = false, saying so.

It also publishes what it serves on ``model_topic``, latched (transient local): a
ContactModel with the backend, the configuration, the model's files and their SHA-256, from
which a client builds the same backend in its own process (knee_contact.model_bundle).
"""

from __future__ import annotations

import array
import sys

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from knee_contact_interfaces.msg import ContactModel
from knee_contact_interfaces.srv import ComputeLoads, ComputeWrench

from ..errors import KneeContactError
from ..model_bundle import make_bundle
from ..service import LOADS_OUTPUTS, LoadService
from . import lean
from .common import LATCHED, SERVICE_QOS, StopFlag, node_config, run_node
from .convert import float_array, model_message, wrench_response


class ContactNode(Node):
    def __init__(self) -> None:
        super().__init__("contact_node")
        cfg = node_config(self)
        backend = self.declare_parameter("backend", "ef").value
        model_dir = self.declare_parameter("model_dir", "").value
        max_batch = self.declare_parameter("max_batch", 0).value
        service = self.declare_parameter("service", "").value or cfg.ros.service
        service6 = self.declare_parameter("service6", "").value or cfg.ros.service6
        if service6 == service:
            raise KneeContactError(f"parameters service and service6 are both '{service}': the two services "
                                   "have different types and need different names")
        topic = self.declare_parameter("model_topic", "").value or cfg.ros.model_topic
        self.loads = LoadService(cfg, backend, model_dir or None, max_batch or None)
        self.pub_model = self.create_publisher(ContactModel, topic, LATCHED)
        if self.loads.ok:
            try:
                bundle = make_bundle(cfg, backend, model_dir or None)
                self.pub_model.publish(model_message(bundle))
                self.get_logger().info(f"model published on {topic} ({len(bundle.files)} files, "
                                       f"{bundle.size} bytes, sha256 {bundle.sha256[:12]})")
            except (KneeContactError, OSError) as e:
                self.get_logger().error(f"model not published on {topic}: {e}")
            self.get_logger().info(f"backend {backend}: {self.loads.description}; serving {service} and "
                                   f"{service6} (max batch {self.loads.max_batch})")
        else:
            self.get_logger().error(f"backend not available, every request will be refused: {self.loads.error}")
        self.requests = 0
        self.dropped = 0  # responses the middleware could not deliver
        self.srv_loads = self.create_service(ComputeLoads, service, self._on_compute_loads, qos_profile=SERVICE_QOS)
        self.srv_wrench = self.create_service(ComputeWrench, service6, self._on_compute_wrench, qos_profile=SERVICE_QOS)

    def serve(self, stop: StopFlag) -> int:
        """Answer requests until stopped: lean waits on the ComputeLoads and ComputeWrench
        services (knee_contact.ros.lean), the executor for everything else (parameter
        services) when idle and at least every 64 requests."""
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        w = lean.ServiceWait(self.srv_loads, self.context, more=(self.srv_wrench,)) if lean.available() else None
        handlers = ((self._on_compute_loads, ComputeLoads.Response), (self._on_compute_wrench, ComputeWrench.Response))
        busy = 0
        while rclpy.ok() and not stop.stopped:
            if w is None:
                ex.spin_once(timeout_sec=0.1)
                continue
            w.wait(0.05)
            answered = 0
            while (taken := w.take_any()) is not None:
                which, req, header = taken
                handle, response = handlers[which]
                try:
                    why = w.send(handle(req, response()), header, which)
                except Exception as e:  # the middleware refused it: log, keep serving
                    why = f"{type(e).__name__}: {e}"
                if why:
                    self.dropped += 1
                    self.get_logger().error(
                        f"response to request {header.request_id.sequence_number} not delivered: {why} "
                        f"({self.dropped} dropped so far); the client must send it again")
                answered += 1
            busy += answered
            if not answered or busy >= 64:
                ex.spin_once(timeout_sec=0.0)
                busy = 0
        return 0

    def _on_compute_loads(self, req: ComputeLoads.Request, resp: ComputeLoads.Response) -> ComputeLoads.Response:
        self.requests += 1
        try:
            if len(req.x_t) == len(req.y_t) == len(req.z_r) == 1:
                return self._one(req, resp)
            ans = self.loads.compute_loads(np.asarray(req.x_t), np.asarray(req.y_t), np.asarray(req.z_r))
        except Exception as e:  # a bug must not take the service down: answer and log it
            self.get_logger().error(f"request {self.requests} failed: {type(e).__name__}: {e}")
            resp.success, resp.message = False, f"internal error: {type(e).__name__}: {e}"
            return resp
        resp.success, resp.message = ans.success, ans.message
        if ans.success:
            for k in LOADS_OUTPUTS:
                setattr(resp, k, float_array(ans.arrays[k]))
            resp.in_domain = ans.in_domain.tolist()
        else:
            self.get_logger().warning(f"request {self.requests} refused: {ans.message}")
        return resp

    def _one(self, req: ComputeLoads.Request, resp: ComputeLoads.Response) -> ComputeLoads.Response:
        """A one-pose request (the dynamics' case) without numpy: the same answer as compute()."""
        why, vals, inside = self.loads.one(req.x_t[0], req.y_t[0], req.z_r[0])
        if why:
            resp.success, resp.message = False, why
            self.get_logger().warning(f"request {self.requests} refused: {why}")
            return resp
        resp.success = True
        resp.fx, resp.fy, resp.mz, resp.dfx_dx, resp.dfx_dy, resp.dfy_dx, resp.dfy_dy = (
            array.array("d", (v,)) for v in vals)
        resp.in_domain = [inside]
        return resp


    def _on_compute_wrench(self, req: ComputeWrench.Request,
                           resp: ComputeWrench.Response) -> ComputeWrench.Response:
        self.requests += 1
        try:
            ans = self.loads.compute_wrench(np.asarray(req.x_t), np.asarray(req.y_t), np.asarray(req.z_t),
                                      np.asarray(req.flexion), np.asarray(req.adduction), np.asarray(req.rotation),
                                      jacobian=bool(req.jacobian), regions=bool(req.regions))
            if ans.success:
                return wrench_response(ans, resp)
        except Exception as e:  # a bug must not take the service down: answer and log it
            self.get_logger().error(f"request {self.requests} failed: {type(e).__name__}: {e}")
            resp.success, resp.message = False, f"internal error: {type(e).__name__}: {e}"
            return resp
        resp.success, resp.message = False, ans.message
        self.get_logger().warning(f"request {self.requests} refused: {ans.message}")
        return resp


def main(argv: list[str] | None = None) -> int:
    return run_node(ContactNode, loop=lambda node, stop: node.serve(stop), argv=argv)


if __name__ == "__main__":
    sys.exit(main())
