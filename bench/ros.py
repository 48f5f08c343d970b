#!/usr/bin/env python3
"""Benchmark: gait cycles over ROS 2 in both contact modes against in process, one run.

For each backend (ef, kriging, polyfourier) it starts a contact_node on a private domain and
runs dynamics_node against it ``--repeat`` times in each mode:

- ``service``: every force and Jacobian of the integrator is one ComputeLoads request;
- ``model``: dynamics_node builds the backend from the published ContactModel and
  integrates in its own process;

and the same cycle in this process. Wall times are the integration's own (dynamics_node's
figure; the model's set-up, discovery included, is reported apart as ``model_setup_s``).
Against the Kriging node it also measures the one-pose round trip and the throughput of
batches of 1, 64, 1000 and 5000 poses, sent one after the other (``poses_per_s``) and with
two in flight (``pipelined_poses_per_s``: the node computes one while the next crosses),
beside the same batches in process (LoadService.compute: the node's own validation and
evaluation), alternating with them. Prints one JSON object,
medians of ``--repeat`` (SI units), and the ratios the bars are stated in.

Live markers (``markers``; ``--only-markers`` runs just this part): EF cycles of dynamics_node
in model mode with ``publish_markers`` on and off, runs alternating (``--repeat`` of each):
the cycle's CPU (the run info's ``cpu_s``) of each, ``cycle_cpu_change`` (median on / median
off - 1; ``_paired_median``: the median over each on-run against the off-run before it), the
CPU of making the markers (``markers_cpu_s``, after the integration) and the node process's
whole CPU (``node_cpu_s_on``/``_off``, start-up included).
Six DOF (``--model6 DIR``, a ``build-surrogate --dof 6`` model; ``--only-six-dof`` runs just
this part): each family's 3D cycle by dynamics_node in model mode and in this process, runs
alternating: ``six_dof.<family>`` medians of wall and CPU and ``model_over_in_process``.
Run: .venv/bin/python bench/ros.py [--model DIR] [--model6 DIR] [--repeat N] [--only-markers] [--only-six-dof]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from knee_contact.backends import make_backend, run_gait
from knee_contact.bag import read_run
from knee_contact.config import load_config
from knee_contact.dynamics import simulate
from knee_contact.ros.orchestrate import DomainReservation, NodeProcess, ros_env, start_node, wait_log
from knee_contact.service import LoadService
from knee_contact.surrogate.build import build_surrogate

BACKENDS = ("ef", "kriging", "polyfourier")
BATCHES = (1, 64, 1000, 5000)


def batch_poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-5e-3, 2e-3, n), rng.uniform(0.0197, 0.0201, n), np.radians(rng.uniform(0, 60, n))


def client_figures(service: str, cfg, model: Path, repeat: int) -> dict:
    """One-pose round trip and batch throughput over the service, with the same batches in
    process alternating with them (so both see the same machine load)."""
    import rclpy

    from knee_contact.ros.client import LoadsClient
    from knee_contact.ros.convert import float_array
    from knee_contact_interfaces.srv import ComputeLoads

    rclpy.init()
    node = rclpy.create_node("bench_client")
    client = LoadsClient(node, service, timeout_s=30.0, retry_s=30.0)
    local = LoadService(cfg, "kriging", model)
    try:
        assert client.wait(30.0), f"{service} not found"
        x, y, z = batch_poses(1, 0)
        times = []
        for i in range(305):
            y[0] = 0.0199 - 1e-6 * (i % 7)
            t0 = time.perf_counter()
            client.loads(x, y, z)
            times.append(time.perf_counter() - t0)
        out: dict = {"round_trip_median_ms": statistics.median(times[5:]) * 1e3, "batch": {}}
        for b in BATCHES:
            x, y, z = batch_poses(b, b)
            reps = max(5, min(200, 20000 // b))
            ros_rates, piped_rates, local_rates = [], [], []
            req = ComputeLoads.Request()
            req.x_t, req.y_t, req.z_r = float_array(x), float_array(y), float_array(z)
            for _ in range(repeat):
                t0 = time.perf_counter()
                for _ in range(reps):
                    client.loads(x, y, z)
                ros_rates.append(reps * b / (time.perf_counter() - t0))
                t0 = time.perf_counter()
                for r in client.stream([req] * reps, depth=2):
                    assert r.success and len(r.fy) == b
                    np.frombuffer(r.fy)  # as loads() hands them over
                piped_rates.append(reps * b / (time.perf_counter() - t0))
                t0 = time.perf_counter()
                for _ in range(reps):
                    ans = local.compute_loads(x, y, z)
                local_rates.append(reps * b / (time.perf_counter() - t0))
                assert ans.success, ans.message
            out["batch"][str(b)] = {"poses_per_s": statistics.median(ros_rates),
                                    "pipelined_poses_per_s": statistics.median(piped_rates),
                                    "in_process_poses_per_s": statistics.median(local_rates)}
        out["in_process_batch_poses_per_s"] = out["batch"]["5000"]["in_process_poses_per_s"]
        return out
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def live_markers(env: dict[str, str], tmp: Path, repeat: int) -> dict:
    """dynamics_node (EF, model mode, default configuration) with live /knee/markers on and off,
    alternating: medians of the cycle's CPU, the markers' CPU and the node process's CPU."""
    svc, topic = "/bench_markers/compute_loads", "/bench_markers/model"
    contact = start_node("contact_node", "ef", {"backend": "ef", "service": svc, "model_topic": topic}, env,
                         tmp / "markers_contact.log")
    runs: dict[bool, list[tuple[float, float, float]]] = {False: [], True: []}
    try:
        wait_log(contact, "serving", 60)
        for i in range(2 * repeat):
            on = i % 2 == 1
            bag = tmp / f"markers_{i}"
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # contact_node is reaped only at the end
            d = start_node("dynamics_node", "ef", {"service": svc, "model_topic": topic, "contact_mode": "model",
                                                   "output_bag": str(bag), "publish_markers": str(on).lower()},
                           env, tmp / f"markers_{i}.log")
            if d.proc.wait(timeout=900) != 0:
                sys.exit(f"dynamics_node (live markers {'on' if on else 'off'}) failed:\n{d.tail()}")
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            info = read_run(bag).info
            node_cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
            runs[on].append((float(info["cpu_s"]), float(info.get("markers_cpu_s", 0.0)), node_cpu))
    finally:
        contact.stop()
    med = {on: [statistics.median(r[k] for r in rows) for k in range(3)] for on, rows in runs.items()}
    # Each on-run against the off-run just before it: drifts of the machine's load cancel.
    paired = [b[0] / a[0] - 1.0 for a, b in zip(runs[False], runs[True], strict=True)]
    return {"cycle_cpu_s_off": med[False][0], "cycle_cpu_s_on": med[True][0],
            "cycle_cpu_change": med[True][0] / med[False][0] - 1.0,
            "cycle_cpu_change_paired_median": statistics.median(paired),
            "cycle_cpu_s_runs": {"off": [r[0] for r in runs[False]], "on": [r[0] for r in runs[True]]},
            "markers_cpu_s": med[True][1], "node_cpu_s_off": med[False][2], "node_cpu_s_on": med[True][2],
            "runs_each": repeat}


def six_dof_model_mode(env: dict[str, str], tmp: Path, model6: Path, repeat: int) -> dict:
    """The six-DOF surrogates (both families of ``model6``) in the 3D cycle: dynamics_node in model
    mode against the same cycle in this process, runs alternating; medians of the integration's
    wall and CPU (the node's own figures), and the ratio over ROS / in process."""
    from knee_contact.backends import insert_width

    cfg = load_config()
    cfg6 = cfg.with_dof(6)
    gait, width = run_gait(cfg6), insert_width(cfg6)
    out: dict = {}
    for fam in ("kriging", "polyfourier"):
        svc, topic = f"/bench6_{fam}/compute_loads", f"/bench6_{fam}/model"
        contact = start_node("contact_node", fam, {"backend": fam, "model_dir": str(model6), "service": svc,
                                                   "model_topic": topic}, env, tmp / f"{fam}6_contact.log")
        local = make_backend(cfg6, fam, model6)
        ros, here = [], []
        try:
            wait_log(contact, "serving", 60)
            for i in range(repeat):
                bag = tmp / f"{fam}6_{i}"
                d = start_node("dynamics_node", fam, {"service": svc, "model_topic": topic, "contact_mode": "model",
                                                      "dof": 6, "output_bag": str(bag)}, env, tmp / f"{fam}6_{i}.log")
                if d.proc.wait(timeout=900) != 0:
                    sys.exit(f"dynamics_node ({fam}, six DOF, model) failed:\n{d.tail()}")
                ros.append(read_run(bag).info)
                here.append(simulate(local, gait, cfg6.dynamics, width).info)
        finally:
            contact.stop()
        row = {f"{where}_{k}": statistics.median(float(i[k]) for i in runs)
               for where, runs in (("ros", ros), ("in_process", here)) for k in ("wall_s", "cpu_s")}
        row["model_over_in_process"] = row["ros_wall_s"] / row["in_process_wall_s"]
        out[fam] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="surrogate model directory (else built in a temporary one)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per backend and mode (medians); default 3")
    ap.add_argument("--only-markers", action="store_true", help="run only the live-markers on/off part")
    ap.add_argument("--model6", help="a six-DOF model (build-surrogate --dof 6): its surrogates' 3D cycle in "
                                     "model mode against in process (six_dof)")
    ap.add_argument("--only-six-dof", action="store_true", help="run only that part (needs --model6)")
    args = ap.parse_args()
    if args.only_six_dof:
        if not args.model6:
            ap.error("--only-six-dof needs --model6 DIR")
        with tempfile.TemporaryDirectory() as tmp:
            domain = DomainReservation().__enter__().domain_id
            env = ros_env(domain, Path(tmp))
            print(json.dumps({"six_dof": six_dof_model_mode(env, Path(tmp), Path(args.model6), args.repeat),
                              "repeat": args.repeat, "domain_id": domain}, indent=2))
        return
    if args.only_markers:
        with tempfile.TemporaryDirectory() as tmp:
            domain = DomainReservation().__enter__().domain_id
            env = ros_env(domain, Path(tmp))
            print(json.dumps({"markers": live_markers(env, Path(tmp), args.repeat), "domain_id": domain}, indent=2))
        return
    cfg = load_config()
    out: dict = {"in_process": {}, "service": {}, "model": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model = Path(args.model) if args.model else tmp / "model"
        build_surrogate(cfg, model, progress=False)
        domain = DomainReservation().__enter__().domain_id  # held until the process ends
        env = ros_env(domain, tmp)
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")})
        gait = run_gait(cfg)
        for backend in BACKENDS:
            svc, topic = f"/bench_{backend}/compute_loads", f"/bench_{backend}/model"
            contact: NodeProcess = start_node("contact_node", backend,
                                              {"backend": backend, "model_dir": str(model), "service": svc,
                                               "model_topic": topic}, env, tmp / f"{backend}_contact.log")
            try:
                wait_log(contact, "serving", 60)
                for mode in ("service", "model"):
                    infos = []
                    for i in range(args.repeat):
                        bag = tmp / f"{backend}_{mode}_{i}"
                        d = start_node("dynamics_node", backend, {"service": svc, "model_topic": topic,
                                                                  "contact_mode": mode, "output_bag": str(bag)},
                                       env, tmp / f"{backend}_{mode}_{i}.log")
                        if d.proc.wait(timeout=900) != 0:
                            sys.exit(f"dynamics_node ({backend}, {mode}) failed:\n{d.tail()}")
                        infos.append(read_run(bag).info)
                    row = {k: statistics.median(float(i[k]) for i in infos) for k in ("wall_s", "cpu_s")}
                    row.update(calls=infos[0]["service_calls"], force_evaluations=infos[0]["force_evaluations"])
                    if mode == "model":
                        row["model_setup_s"] = statistics.median(i["model_setup_s"] for i in infos)
                        row["model_bytes"] = infos[0]["model_bytes"]
                    out[mode][backend] = row
                if backend == "kriging":
                    out.update(client_figures(svc, cfg, model, args.repeat))
            finally:
                contact.stop()
            local = [simulate(make_backend(cfg, backend, model), gait, cfg.dynamics).info
                     for _ in range(args.repeat)]
            out["in_process"][backend] = {k: statistics.median(i[k] for i in local) for k in ("wall_s", "cpu_s")}
        out["markers"] = live_markers(env, tmp, args.repeat)
        if args.model6:
            out["six_dof"] = six_dof_model_mode(env, tmp, Path(args.model6), args.repeat)
    ip, sv, md = out["in_process"], out["service"], out["model"]
    out["ratios"] = {
        "model_kriging_over_in_process": md["kriging"]["wall_s"] / ip["kriging"]["wall_s"],
        "model_ef_over_kriging": md["ef"]["wall_s"] / md["kriging"]["wall_s"],
        "model_ef_over_polyfourier": md["ef"]["wall_s"] / md["polyfourier"]["wall_s"],
        "service_ef_over_in_process": sv["ef"]["wall_s"] / ip["ef"]["wall_s"],
        "service_ef_over_kriging": sv["ef"]["wall_s"] / sv["kriging"]["wall_s"],
        "in_process_ef_over_kriging": ip["ef"]["wall_s"] / ip["kriging"]["wall_s"],
        "batch_5000_over_in_process": out["batch"]["5000"]["poses_per_s"] / out["in_process_batch_poses_per_s"],
        "batch_5000_pipelined_over_in_process": (out["batch"]["5000"]["pipelined_poses_per_s"]
                                                 / out["in_process_batch_poses_per_s"]),
    }
    out.update(repeat=args.repeat, domain_id=domain)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
