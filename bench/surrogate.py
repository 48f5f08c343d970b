#!/usr/bin/env python3
"""Benchmark of the surrogate: build (DOE + static analyses + fits) and evaluation speed.

Builds the default model (2 x 100 x 100 grid, 150 points x 7 loads x 2 condyles) into a temporary
directory, then times, for each family, one single-pose evaluation (the dynamics' hot
path, ``force``) and a batch of 1000 poses (``evaluate``). Medians of repeated runs;
prints JSON. Run: .venv/bin/python bench/surrogate.py [--repeat N] [--model DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from knee_contact.config import load_config
from knee_contact.surrogate import FAMILIES, load_surrogate
from knee_contact.surrogate.build import build_surrogate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--model", help="reuse this model directory instead of building one (no build timing)")
    args = ap.parse_args()
    cfg = load_config()
    out: dict = {"cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = Path(args.model) if args.model else Path(tmp) / "model"
        if not args.model:
            rep = build_surrogate(cfg, model_dir, rebuild=True, progress=False)
            out.update(build_wall_s=rep["wall_s"], doe_wall_s=rep["doe_wall_s"], fit_wall_s=rep["fit_wall_s"],
                       static_analyses=rep["static_analyses"], workers=rep["workers"],
                       holdout={f: {k: rep["holdout"][f][k] for k in ("fy_rel_rms", "fx_rel_rms")}
                                for f in FAMILIES})
        rng = np.random.default_rng(0)
        n = 1000
        s = cfg.surrogate
        x = rng.uniform(s.x_range_mm[0], s.x_range_mm[1], n) * 1e-3
        zr = np.radians(rng.uniform(s.flexion_range_deg[0], s.flexion_range_deg[1], n))
        for fam in FAMILIES:
            sur = load_surrogate(model_dir, fam)
            onset = np.max([f["y_max"] for f in sur.field_values(x, zr).values()], axis=0)  # the first condyle's
            y = onset - rng.uniform(0, 2e-4, n)
            single = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                for i in range(n):
                    sur.wrench((x[i], y[i], 0.0, zr[i], 0.0, 0.0), True, False)
                single.append((time.perf_counter() - t0) / n)
            batch = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                sur.evaluate(x, y, zr)
                batch.append((time.perf_counter() - t0) / n)
            out[fam] = {"eval_median_us": statistics.median(single) * 1e6,
                        "batch_us_per_pose": statistics.median(batch) * 1e6, "batch_size": n}
    out["repeat"] = args.repeat
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
