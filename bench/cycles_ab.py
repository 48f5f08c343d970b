#!/usr/bin/env python3
"""Benchmark: every cycle's CPU time, this working tree against another commit, in one sitting.

For a change that must not make any cycle slower (a refactoring), measured as the brief asks:
the two codes run interleaved, round after round (ABBA order), each round in fresh processes,
on the default implant and gait, with the same surrogate models. Cycles: the planar EF, Kriging
and poly-Fourier cycles and the six-DOF EF and Kriging cycles. Prints JSON: per cycle the median
CPU of each code (``before_s``, ``after_s``), their ``ratio`` (after / before), and all runs.

    .venv/bin/python bench/cycles_ab.py --before 4fe8af0 --model M --model6 M6 --rounds 8

``--model`` / ``--model6``: a planar and a six-DOF model directory of the default configuration
(``knee-contact build-surrogate --out M``, ``--dof 6 --out M6``); both codes must read them. The
other commit is checked out in a temporary git worktree, removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# One round in a fresh process, with the code on PYTHONPATH: {cycle: [cpu_s, ...]} as JSON.
ROUND = r"""
import dataclasses, json, sys
from knee_contact.backends import insert_width, make_backend, run_gait
from knee_contact.config import load_config
from knee_contact.dynamics import simulate
planar, six, reps = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = load_config()
# dataclasses.replace, not Config.with_dof: the other commit may predate it
cfg6 = dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, dof=6))
out = {}
def run(key, backend, c, n):
    g, w = run_gait(c), insert_width(c)
    out[key] = [simulate(backend, g, c.dynamics, w).info["cpu_s"] for _ in range(n)]
run("ef", make_backend(cfg, "ef"), cfg, 1)
run("kriging", make_backend(cfg, "kriging", planar), cfg, reps)
run("polyfourier", make_backend(cfg, "polyfourier", planar), cfg, reps)
run("ef6", make_backend(cfg6, "ef"), cfg6, 1)
run("kriging6", make_backend(cfg6, "kriging", six), cfg6, max(1, reps // 2))
print(json.dumps(out))
"""


def one_round(tree: Path, model: str, model6: str, reps: int) -> dict[str, list[float]]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", ROUND, model, model6, str(reps)], env=env, cwd=tempfile.gettempdir(),
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"cycles_ab: a round in {tree} failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="the commit to compare against (any git revision)")
    ap.add_argument("--model", required=True, help="planar surrogate model directory (default configuration)")
    ap.add_argument("--model6", required=True, help="six-DOF surrogate model directory (default configuration)")
    ap.add_argument("--rounds", type=int, default=8, help="rounds per code (EF: one cycle a round)")
    ap.add_argument("--repeat", type=int, default=5, help="surrogate cycles per round")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="knee_contact_ab_") as tmp:
        old = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), args.before], check=True,
                       capture_output=True)
        try:
            trees = {"before": old, "after": ROOT}
            runs: dict[str, dict[str, list[float]]] = {"before": {}, "after": {}}
            for r in range(args.rounds):
                for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
                    for k, v in one_round(trees[name], args.model, args.model6, args.repeat).items():
                        runs[name].setdefault(k, []).extend(v)
                print(f"round {r + 1}/{args.rounds}", file=sys.stderr)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], check=False,
                           capture_output=True)
    summary = {}
    for k in runs["before"]:
        b, a = statistics.median(runs["before"][k]), statistics.median(runs["after"][k])
        summary[k] = {"before_s": b, "after_s": a, "ratio": a / b}
    print(json.dumps({"before": args.before, "rounds": args.rounds, "summary": summary, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
