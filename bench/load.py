#!/usr/bin/env python3
"""Load benchmark: one contact_node per backend, N concurrent client processes.

Each client (knee_contact.ros.client.LoadsClient) sends ``--requests`` batches of poses,
re-sends one left unanswered (after 0.25 s, then twice as long each time, for up to
``--timeout``), and checks every answer against the same backend in its own process
(bitwise: the same code on the same inputs). Prints JSON per backend and N: requests
sent, answered, wrong (must be 0), lost (never answered, must be 0), retried (requests
sent again), refused, latency median and p99, poses per second, the contact node's peak
RSS (VmHWM) and the responses it logged as not delivered (dropped by the middleware).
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

    from knee_contact.config import load_config
    from knee_contact.ros.client import LoadsClient, ServiceError
    from knee_contact.service import LOADS_OUTPUTS, LoadService
    from knee_contact_interfaces.srv import ComputeLoads

    ref = LoadService(load_config(), backend, model or None)
    rclpy.init()
    node = rclpy.create_node(f"load_client_{seed}")
    # The package's client: an unanswered request is sent again after 0.25 s, then after
    # twice as long each time (at most 10 s), for up to ``timeout`` in all.
    client = LoadsClient(node, service, timeout_s=min(10.0, timeout), retry_s=timeout)
    if not client.wait(60):
        print(json.dumps({"error": "service not found"}))
        return
    from knee_contact.ros.convert import float_array

    rng = np.random.default_rng(seed)
    out = {"sent": 0, "answered": 0, "wrong": 0, "lost": 0, "refused": 0, "retried": 0, "latency_s": [],
           "poses": 0}
    for _ in range(requests):
        x = rng.uniform(-5e-3, 2e-3, batch)
        z = np.radians(rng.uniform(0, 60, batch))
        y = np.full(batch, 0.0199) + rng.uniform(-1e-4, 1e-4, batch)
        req = ComputeLoads.Request()
        req.x_t, req.y_t, req.z_r = float_array(x), float_array(y), float_array(z)
        t0 = time.perf_counter()
        out["sent"] += 1
        try:
            r = client.call(req)
        except ServiceError:
            out["lost"] += 1  # never answered within ``timeout``, re-sends included
            continue
        out["latency_s"].append(time.perf_counter() - t0)
        out["answered"] += 1
        expect = ref.compute_loads(x, y, z)
        if r.success != expect.success:
            out["wrong"] += 1
        elif not r.success:
            out["refused"] += 1
        elif not all(np.array_equal(np.asarray(getattr(r, k)), expect.arrays[k]) for k in LOADS_OUTPUTS):
            out["wrong"] += 1
        else:
            out["poses"] += batch
    out["retried"] = client.retries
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
                                                                       "retried", "refused", "poses")}
                    results.append({
                        "backend": backend, "clients": n, "batch": batch, **tot,
                        "latency_median_ms": statistics.median(lat) * 1e3 if lat else None,
                        "latency_p99_ms": lat[min(len(lat) - 1, int(0.99 * len(lat)))] * 1e3 if lat else None,
                        "poses_per_s": tot["poses"] / wall, "wall_s": wall,
                        "contact_node_peak_rss_mb": peak_rss_mb(node.proc.pid),
                        "dropped_responses_logged": node.log.read_text(errors="replace").count("not delivered"),
                        "errors": [o["error"] for o in outs if "error" in o]})
            finally:
                node.stop()
    print(json.dumps({"runs": results, "cpus": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
