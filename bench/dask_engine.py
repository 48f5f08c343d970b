#!/usr/bin/env python3
"""Benchmark of the surrogate's Dask engine: static analyses per second on 1 and 2 workers.

One run starts a LocalCluster of 1 worker process, then one of 2 (threads_per_worker=1 each),
builds the default EF model on every worker first (``Engine.warm_up``: the timing is of the
analyses, not of the start-up, which is reported apart), then times ``--points`` design
points of an LHS at all 7 loads (other points in each repeat, the same for both). Medians of
``--repeat`` runs; the ratio of the 2-worker rate to the 1-worker rate. Prints JSON.
Run: .venv/bin/python bench/dask_engine.py [--repeat N] (not bench/dask.py: that name would
shadow the dask package for a script run from bench/)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from knee_contact.config import load_config
from knee_contact.surrogate.design import design, planar_poses, region_tasks
from knee_contact.surrogate.engine import Engine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--points", type=int, default=50)
    args = ap.parse_args()
    cfg = load_config()
    loads = cfg.surrogate.loads_n
    # Other points in each repeat: a task of a key seen before might be served from memory.
    pts = design(cfg, args.points * args.repeat)
    regions = list(cfg.contact.regions)
    runs = [region_tasks(planar_poses(pts[r * args.points:(r + 1) * args.points]), regions, loads)
            for r in range(args.repeat)]
    out: dict = {"cpus": os.cpu_count(), "points": args.points, "loads": len(loads), "regions": len(regions),
                 "analyses_per_run": args.points * len(loads) * len(regions), "repeat": args.repeat}
    for workers in (1, 2):
        t0 = time.perf_counter()
        # No journal: every repeat computes every analysis.
        with Engine(cfg, None, workers=workers, in_process=False) as eng:
            eng.warm_up()
            startup = time.perf_counter() - t0
            rates = []
            for tasks in runs:
                t1 = time.perf_counter()
                eng.run(tasks)
                rates.append(len(tasks) * len(loads) / (time.perf_counter() - t1))
        out[f"workers_{workers}"] = {"analyses_per_s_median": statistics.median(rates), "analyses_per_s": rates,
                                     "startup_s": startup}
    out["speedup_2_over_1"] = out["workers_2"]["analyses_per_s_median"] / out["workers_1"]["analyses_per_s_median"]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
