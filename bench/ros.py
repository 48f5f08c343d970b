#!/usr/bin/env python3
"""Benchmark: gait cycles with forces over the ROS 2 service against in process, one run.

Starts a contact_node per backend (kriging, ef) on a private domain, runs dynamics_node
against it (every force and Jacobian over ComputeLoads), and the same cycle in process;
reports the wall time of each integration (dynamics_node's own figure), their ratio, and
the median service round trip of a one-pose request measured from this process. JSON.
Run: .venv/bin/python bench/ros.py [--model DIR] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from knee_contact.backends import make_backend, run_gait
from knee_contact.bag import read_run
from knee_contact.config import load_config
from knee_contact.dynamics import simulate
from knee_contact.ros.orchestrate import DomainReservation, NodeProcess, ros_env, start_node, wait_log
from knee_contact.surrogate.build import build_surrogate


def round_trip_ms(service: str, n: int) -> float:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from knee_contact_interfaces.srv import ComputeLoads

    rclpy.init()
    node = rclpy.create_node("bench_client")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    cli = node.create_client(ComputeLoads, service)
    assert cli.wait_for_service(timeout_sec=30)
    times = []
    for i in range(n + 5):
        req = ComputeLoads.Request(x_t=[0.0], y_t=[0.0199 - 1e-6 * (i % 7)], z_r=[0.5])
        t0 = time.perf_counter()
        fut = cli.call_async(req)
        ex.spin_until_future_complete(fut, timeout_sec=10)
        times.append(time.perf_counter() - t0)
    node.destroy_node()
    rclpy.try_shutdown()
    return statistics.median(times[5:]) * 1e3  # the first calls include discovery


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", help="surrogate model directory (else built in a temporary one)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per backend and transport (medians)")
    args = ap.parse_args()
    cfg = load_config()
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model = Path(args.model) if args.model else tmp / "model"
        build_surrogate(cfg, model, progress=False)
        domain = DomainReservation().__enter__().domain_id  # held until the process ends
        env = ros_env(domain, tmp)
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")})
        gait = run_gait(cfg)
        for backend in ("kriging", "ef"):
            svc = f"/bench_{backend}/compute_loads"
            contact: NodeProcess = start_node("contact_node", backend,
                                              {"backend": backend, "model_dir": str(model), "service": svc},
                                              env, tmp / f"{backend}_contact.log")
            try:
                wait_log(contact, "serving", 60)
                ros_wall, ros_cpu, calls = [], [], 0
                for i in range(args.repeat):
                    bag = tmp / f"{backend}_{i}"
                    d = start_node("dynamics_node", backend, {"service": svc, "output_bag": str(bag)}, env,
                                   tmp / f"{backend}_dyn_{i}.log")
                    if d.proc.wait(timeout=600) != 0:
                        sys.exit(f"dynamics_node failed:\n{d.tail()}")
                    info = read_run(bag).info
                    ros_wall.append(info["wall_s"])
                    ros_cpu.append(info["cpu_s"])
                    calls = info["service_calls"]
                if backend == "kriging":
                    out["service_round_trip_median_ms"] = round_trip_ms(svc, 300)
            finally:
                contact.stop()
            local = [simulate(make_backend(cfg, backend, model), gait, cfg.dynamics).info["wall_s"]
                     for _ in range(args.repeat)]
            out[f"{backend}_ros_wall_s"] = statistics.median(ros_wall)
            out[f"{backend}_ros_dynamics_cpu_s"] = statistics.median(ros_cpu)
            out[f"{backend}_in_process_wall_s"] = statistics.median(local)
            out[f"{backend}_ros_over_in_process"] = out[f"{backend}_ros_wall_s"] / out[f"{backend}_in_process_wall_s"]
            out[f"{backend}_service_calls"] = calls
    out.update(repeat=args.repeat, domain_id=domain)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
