#!/usr/bin/env python3
"""Stress: N demos in a row while CPU hogs load every core; reports successes.

Each demo runs ``knee-contact demo --backends ...`` (default kriging,polyfourier) in its own
output directory with a prebuilt model; a hog process per core spins meanwhile. After each
demo it looks for knee_contact node processes left running (there must be none) and for
warnings (lingering nodes stopped by the orchestrator, stack dumps of nodes that did not
exit promptly). Prints JSON: runs, succeeded, failed (with the last lines of each failure),
warnings, leftover processes, wall time per demo.
Run: .venv/bin/python bench/demo_stress.py --runs 30 [--backends kriging,polyfourier] [--hogs N]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def hog(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:  # bounded: stops by itself
        x = (x * 1103515245 + 12345) % 2147483648


def leftover_nodes(root: Path) -> list[str]:
    """Node processes of these demos still running: their ROS_LOG_DIR lies under ``root``
    (other knee_contact runs on the machine are not counted)."""
    out = subprocess.run(["pgrep", "-af", r"knee_contact[.]ros[.](contact|dynamics|recorder|replay)_node"],
                         capture_output=True, text=True)
    left = []
    for line in out.stdout.splitlines():
        try:
            env = Path(f"/proc/{line.split()[0]}/environ").read_bytes().split(b"\0")
        except OSError:
            continue  # exited meanwhile
        if any(e.startswith(b"ROS_LOG_DIR=" + str(root).encode()) for e in env):
            left.append(line)
    return left


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--backends", default="kriging,polyfourier")
    ap.add_argument("--modes", default="model,service")
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 2, help="CPU hog processes (default: cores)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per demo before it counts as hung")
    args = ap.parse_args()
    exe = Path(sys.executable).parent / "knee-contact"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build = subprocess.run([str(exe), "build-surrogate", "--out", str(tmp / "model"), "--json"],
                               capture_output=True, text=True)
        if build.returncode != 0:
            sys.exit(f"build-surrogate failed: {build.stderr.strip()}")
        stop_at = time.time() + args.timeout * args.runs
        hogs = [mp.Process(target=hog, args=(stop_at,), daemon=True) for _ in range(args.hogs)]
        for h in hogs:
            h.start()
        res = {"runs": args.runs, "succeeded": 0, "failed": [], "warnings": [], "leftover": [], "wall_s": [],
               "hogs": args.hogs, "backends": args.backends}
        try:
            for i in range(args.runs):
                out = tmp / f"demo{i}"
                t0 = time.monotonic()
                try:
                    p = subprocess.run([str(exe), "demo", "--backends", args.backends, "--modes", args.modes,
                                        "--model", str(tmp / "model"), "--out", str(out), "--json"],
                                       capture_output=True, text=True, timeout=args.timeout)
                    code, err = p.returncode, p.stderr
                except subprocess.TimeoutExpired as e:
                    code, err = -1, f"hung for {args.timeout:g} s: {(e.stderr or b'')[-2000:]!r}"
                res["wall_s"].append(time.monotonic() - t0)
                if code == 0:
                    res["succeeded"] += 1
                    demo = json.loads((out / "demo.json").read_text())
                    res["warnings"] += [f"run {i}: {w}" for w in demo.get("warnings", [])]
                else:
                    res["failed"].append({"run": i, "code": code, "tail": err.strip().splitlines()[-8:]})
                for log in (out / "logs").glob("*.log") if (out / "logs").is_dir() else []:
                    if "still shutting down" in log.read_text(errors="replace"):
                        res["warnings"].append(f"run {i}: {log.name} holds a stack dump (slow shutdown)")
                time.sleep(1.0)
                left = leftover_nodes(tmp)
                if left:
                    res["leftover"].append({"run": i, "processes": left})
                print(f"demo {i + 1}/{args.runs}: {'ok' if code == 0 else f'FAILED ({code})'} "
                      f"in {res['wall_s'][-1]:.0f} s", file=sys.stderr, flush=True)
        finally:
            for h in hogs:
                h.terminate()
        res["wall_s"] = {"median": statistics.median(res["wall_s"]), "max": max(res["wall_s"])}
        print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
