#!/usr/bin/env python3
"""Benchmark of the EF model: one evaluation near peak load, and one static analysis.

Default implant, default 2 x 100 x 100 grid. Prints JSON with medians of repeated runs
(the machine is shared and noisy). Run: .venv/bin/python bench/ef.py [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time

from knee_contact.config import load_config
from knee_contact.ef import ef_model_from_config
from knee_contact.static import static_analysis


def _median_s(fn, repeat: int, inner: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        runs.append((time.perf_counter() - t0) / inner)
    return statistics.median(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    cfg = load_config()
    t0 = time.perf_counter()
    model = ef_model_from_config(cfg)
    build_s = time.perf_counter() - t0
    zr = math.radians(15.0)
    (peak,) = static_analysis(model, 0.0, zr, [2600.0])  # ISO 14243-1 stance peak
    out = model.loads(0.0, peak.y, zr)
    eval_s = _median_s(lambda: model.loads(0.0, peak.y, zr), args.repeat, 50)
    eval_jac_s = _median_s(lambda: model.loads(0.0, peak.y, zr, jacobian=True, detail=False), args.repeat, 50)
    poses = [(0.002 * math.sin(i), math.radians(5 + 50 * ((i * 0.37) % 1))) for i in range(10)]
    static_runs = []
    evals = []
    for _ in range(args.repeat):
        t1 = time.perf_counter()
        for x, z in poses:
            (r,) = static_analysis(model, x, z, [2000.0])
            evals.append(r.evaluations)
        static_runs.append((time.perf_counter() - t1) / len(poses))
    print(json.dumps({
        "elements": model.n_elements,
        "model_build_s": build_s,
        "peak_load_pose": {"x_t": 0.0, "y_t": peak.y, "z_r": zr, "fy": out.fy,
                           "elements_in_contact": out.elements_in_contact},
        "ef_eval_median_ms": eval_s * 1e3,
        "ef_eval_jacobian_median_ms": eval_jac_s * 1e3,
        "static_median_ms": statistics.median(static_runs) * 1e3,
        "static_evaluations_median": statistics.median(evals),
        "repeat": args.repeat,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }, indent=2))


if __name__ == "__main__":
    main()
