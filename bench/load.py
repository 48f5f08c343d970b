#!/usr/bin/env python3
"""Load benchmark: one contact_node per backend, N concurrent client processes.

Each client sends ``--requests`` batches of poses, waits for each answer (time-out
``--timeout``), and checks every answer against the same backend in its own process
(bitwise: the same code on the same inputs). Prints JSON per backend and N: requests
sent, answered, wrong (must be 0), lost (unanswered, must be 0), refused, latency median
and p99, poses per second, and the contact node's peak RSS (VmHWM).
Run: .venv/bin/python bench/load.py [--clients 1,4,16] [--model DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def worker(service: str, backend: str, model: str, requests: int, batch: int, seed: int, timeout: float) -> None:
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from knee_contact.config import load_config
    from knee_contact.service import OUTPUTS, LoadService
    from knee_contact_interfaces.srv import ComputeLoads

    ref = LoadService(load_config(), backend, model or None)
    rclpy.init()
    node = rclpy.create_node(f"load_client_{seed}")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    from knee_contact.ros.common import SERVICE_QOS

    cli = node.create_client(ComputeLoads, service, qos_profile=SERVICE_QOS)
    if not cli.wait_for_service(timeout_sec=60):
        print(json.dumps({"error": "service not found"}))
        return
    rng = np.random.default_rng(seed)
    out = {"sent": 0, "answered": 0, "wrong": 0, "lost": 0, "refused": 0, "latency_s": [], "poses": 0}
    for _ in range(requests):
        x = rng.uniform(-5e-3, 2e-3, batch)
        z = np.radians(rng.uniform(0, 60, batch))
        y = np.full(batch, 0.0199) + rng.uniform(-1e-4, 1e-4, batch)
        t0 = time.perf_counter()
        fut = cli.call_async(ComputeLoads.Request(x_t=x, y_t=y, z_r=z))
        out["sent"] += 1
        deadline = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=max(0.0, deadline - time.monotonic()))
        if not fut.done():
            cli.remove_pending_request(fut)
            out["lost"] += 1
            continue
        out["latency_s"].append(time.perf_counter() - t0)
        out["answered"] += 1
        r = fut.result()
        expect = ref.compute(x, y, z)
        if r.success != expect.success:
            out["wrong"] += 1
        elif not r.success:
            out["refused"] += 1
        elif not all(np.array_equal(np.asarray(getattr(r, k)), expect.arrays[k]) for k in OUTPUTS):
            out["wrong"] += 1
        else:
            out["poses"] += batch
    node.destroy_node()
    rclpy.try_shutdown()
    print(json.dumps(out))


def peak_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--backends", default="kriging,ef")
    ap.add_argument("--requests", type=int, default=40, help="requests per client")
    ap.add_argument("--batch", type=int, default=16, help="poses per request (EF: a quarter)")
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--model", help="surrogate model directory (else built in a temporary one)")
    ap.add_argument("--worker", nargs=6, metavar=("SERVICE", "BACKEND", "MODEL", "REQUESTS", "BATCH", "SEED"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        s, b, m, r, n, seed = args.worker
        worker(s, b, m, int(r), int(n), int(seed), args.timeout)
        return

    from knee_contact.config import load_config
    from knee_contact.ros.orchestrate import DomainReservation, ros_env, start_node, wait_log
    from knee_contact.surrogate.build import build_surrogate

    cfg = load_config()
    results = []
    with tempfile.TemporaryDirectory() as tmp, DomainReservation() as dom:
        tmp = Path(tmp)
        model = Path(args.model) if args.model else tmp / "model"
        build_surrogate(cfg, model, progress=False)
        env = ros_env(dom.domain_id, tmp)
        for backend in args.backends.split(","):
            svc = f"/load_{backend}/compute_loads"
            node = start_node("contact_node", backend, {"backend": backend, "model_dir": str(model),
                                                        "service": svc}, env, tmp / f"{backend}.log")
            try:
                wait_log(node, "serving", 60)
                batch = max(1, args.batch // 4) if backend == "ef" else args.batch
                for n in (int(c) for c in args.clients.split(",")):
                    t0 = time.perf_counter()
                    procs = [subprocess.Popen([sys.executable, __file__, "--timeout", str(args.timeout), "--worker",
                                               svc, backend, str(model), str(args.requests), str(batch),
                                               str(1000 * n + i)], stdout=subprocess.PIPE, text=True, env=env)
                             for i in range(n)]
                    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
                    wall = time.perf_counter() - t0
                    lat = sorted(x for o in outs for x in o.get("latency_s", []))
                    tot = {k: sum(o.get(k, 0) for o in outs) for k in ("sent", "answered", "wrong", "lost",
                                                                       "refused", "poses")}
                    results.append({
                        "backend": backend, "clients": n, "batch": batch, **tot,
                        "latency_median_ms": statistics.median(lat) * 1e3 if lat else None,
                        "latency_p99_ms": lat[min(len(lat) - 1, int(0.99 * len(lat)))] * 1e3 if lat else None,
                        "poses_per_s": tot["poses"] / wall, "wall_s": wall,
                        "contact_node_peak_rss_mb": peak_rss_mb(node.proc.pid),
                        "errors": [o["error"] for o in outs if "error" in o]})
            finally:
                node.stop()
    print(json.dumps({"runs": results, "cpus": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
