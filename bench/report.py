"""Regenerate the tables of figures in README.md and docs/benchmarks.md from the benchmarks' JSON.

Each benchmark prints one JSON object; save runs and pass them here (repeat an option
for repeated runs: the table then lists each run's figure, as "a, b"):

    .venv/bin/python bench/ef.py > runs/ef1.json            # and again > runs/ef2.json
    .venv/bin/python bench/report.py --ef runs/ef1.json runs/ef2.json \\
        --surrogate runs/s1.json --simulate runs/sim1.json --ros runs/ros1.json \\
        --load runs/load.json --build runs/build.json --demo out/demo-*/demo.json

or let it run them: ``bench/report.py --run 2 --save runs/`` (ef, surrogate, simulate
and ros, twice each; load, build and demo are given as files). Tables for which no JSON
is given are left out; a figure missing from a JSON (another version of a benchmark) is
shown as "-", never invented.

In a Markdown file, a table between marker comments names its JSON files (paths from the
repository root; several runs of one benchmark comma-separated):

    <!-- report:benchmarks ef=docs/bench/ef.json simulate=docs/bench/simulate.json -->
    ...generated table...
    <!-- /report -->

``bench/report.py --update README.md docs/benchmarks.md`` rewrites every such table from its
files; ``--check`` instead exits 1 naming each file whose tables differ from their JSON.
Kinds: benchmarks (ef, surrogate, simulate, ros, dask), ros_modes (ros), ros_six (ros6), build (build),
load (load), demo, demo_modes, demo_ros, demo_six and demo_six_sur (demo), study (study).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from knee_contact.tables import (
    MISSING,
    NAMES,
    demo_modes_table,
    demo_ros_table,
    demo_six_sur_table,
    demo_six_table,
    demo_table,
    fmt,
    get,
    table,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def runs(values: Sequence[dict[str, Any]], path: str, spec: str = ".3g", scale: float = 1.0,
         suffix: str = "") -> str:
    """One figure of every run, 'a, b'; '-' when no run has it."""
    got = [fmt(get(v, path), spec, scale, suffix) for v in values]
    return MISSING if all(g == MISSING for g in got) else ", ".join(got)


def benchmarks_table(ef: Sequence[dict], sur: Sequence[dict], sim: Sequence[dict], ros: Sequence[dict],
                     dask: Sequence[dict] = ()) -> str:
    """The "Benchmarks" table of docs/benchmarks.md."""
    rows: list[list[str]] = []
    if ef:
        rows += [["`bench/ef.py`", "`ef_eval_median_ms` (one EF evaluation, 2.6 kN, "
                  f"~{runs(ef[:1], 'peak_load_pose.elements_in_contact', '.0f')} elements in contact)",
                  runs(ef, "ef_eval_median_ms", ".2f", suffix=" ms"), "<= 2 ms"],
                 ["", "`static_median_ms` (one static analysis)", runs(ef, "static_median_ms", ".1f", suffix=" ms"),
                  "<= 30 ms"],
                 ["", "`ef6_eval_median_ms` (six DOF with the 6 x 6 Jacobian, adduction and rotation) / ratio to "
                  "`ef_eval_median_ms`", f"{runs(ef, 'ef6_eval_median_ms', '.2f', suffix=' ms')} / "
                  f"{runs(ef, 'ef6_eval_ratio', '.2f', suffix='x')}", "<= 2x"]]
    if sur:
        rows += [["`bench/surrogate.py`", f"`build_wall_s` ({runs(sur[:1], 'static_analyses', '.0f')} analyses + fits, "
                  f"{runs(sur[:1], 'workers', '.0f')} processes)",
                  runs(sur, "build_wall_s", ".1f", suffix=" s"), "<= 60 s"]]
        for fam in ("kriging", "polyfourier"):
            rows.append(["", f"`{fam}.eval_median_us` / `.batch_us_per_pose`",
                         f"{runs(sur, f'{fam}.eval_median_us', '.1f')} us / "
                         f"{runs(sur, f'{fam}.batch_us_per_pose', '.1f')} us", "<= 20 / <= 2 us"])
    if sim:
        rows += [["`bench/simulate.py`", "`ef_cpu_s` / `kriging_cpu_s` / `polyfourier_cpu_s`",
                  " / ".join(runs(sim, f"{b}_cpu_s", ".3g") for b in ("ef", "kriging", "polyfourier")) + " s",
                  "<= 60 / <= 0.5 / <= 0.5 s"],
                 ["", "`kriging_speedup` / `polyfourier_speedup`",
                  " / ".join(runs(sim, f"{b}_speedup", ".0f", suffix="x") for b in ("kriging", "polyfourier")),
                  ">= 300x"],
                 ["", "`ef6_cpu_s` (knee-simulator cycle, six DOF, EF) / `ef6_cpu_ratio` (to `ef_cpu_s`)",
                  f"{runs(sim, 'ef6_cpu_s', '.3g', suffix=' s')} / {runs(sim, 'ef6_cpu_ratio', '.2f', suffix='x')}",
                  "<= 10x"],
                 ["", "`ef6_force_evaluations` / `ef6_rhs_calls` / `ef6_medial_share_stance`",
                  f"{runs(sim, 'ef6_force_evaluations', '.0f')} / {runs(sim, 'ef6_rhs_calls', '.0f')} / "
                  f"{runs(sim, 'ef6_medial_share_stance', '.1f', 100, ' %')}", ""]]
        if any(get(v, "wear_cpu_s") is not None for v in sim):
            rows.append(["", "`wear_cpu_s` (Archard wear of one EF 3D cycle from its poses) / `wear_cpu_over_ef6` / "
                         "`ef6_wear_volume_mm3_per_mc` (at the run's `wear_k_mm3_per_nm`; 1.0e-6 in runs before it "
                         "was recorded)",
                         f"{runs(sim, 'wear_cpu_s', '.3g', suffix=' s')} / "
                         f"{runs(sim, 'wear_cpu_over_ef6', '.2f', suffix='x')} / "
                         f"{runs(sim, 'ef6_wear_volume_mm3_per_mc', '.3g', suffix=' mm³/Mc')}", "<= 1x"])
        if any(get(v, "ef_cpu_s_markers_on") is not None for v in sim):
            rows.append(["", "`ef_cpu_s_markers_on` / `_off` (EF cycle with the 3D scene made after it, and "
                         "without) / `scene_cpu_s` / `ef_bag_mb`",
                         f"{runs(sim, 'ef_cpu_s_markers_on', '.3g', suffix=' s')} / "
                         f"{runs(sim, 'ef_cpu_s_markers_off', '.3g', suffix=' s')} / "
                         f"{runs(sim, 'scene_cpu_s', '.2g', suffix=' s')} / "
                         f"{runs(sim, 'ef_bag_mb', '.1f', suffix=' MB')}",
                         ""])
        if any(get(v, "kriging6_speedup") is not None for v in sim):  # only when the run built or had --model6
            rows += [["", "`kriging6_speedup` (the 3D cycle, EF over the six-DOF Kriging surrogate)",
                      runs(sim, "kriging6_speedup", ".0f", suffix="x"), ">= 200x"],
                     ["", "`kriging6_wrench6_no_jacobian_us` / `kriging6_wrench6_us` (both condyles)",
                      f"{runs(sim, 'kriging6_wrench6_no_jacobian_us', '.0f')} / "
                      f"{runs(sim, 'kriging6_wrench6_us', '.0f')} us", ""]]
            if any(get(v, "kriging6_wear_volume_rel_diff") is not None for v in sim):
                rows.append(["", "`kriging6_wear_volume_rel_diff` (wear volume of the Kriging 3D cycle against the "
                             "EF cycle's, EF pressure at each run's poses)",
                             runs(sim, "kriging6_wear_volume_rel_diff", "+.2f", 100, " %"), "within 1.5 %"])
        if any(get(v, "surrogate_first_call_compile_s_each") is not None for v in sim):
            names = ("kriging", "polyfourier", "kriging6", "polyfourier6")
            rows.append(["", "`surrogate_first_call_compile_s_each` (load to first answers, empty numba cache: "
                         + " / ".join(names) + ") / `_cached_s_each`",
                         " / ".join(runs(sim, f"surrogate_first_call_compile_s_each.{n}", ".1f") for n in names)
                         + " s / " + " / ".join(runs(sim, f"surrogate_first_call_cached_s_each.{n}", ".2f")
                                                for n in names) + " s", "< 10 s each"])
        if any(get(v, "polyfourier6_speedup") is not None for v in sim):  # runs since the six-DOF poly-Fourier
            rows += [["", "`polyfourier6_speedup` (the 3D cycle, EF over the six-DOF poly-Fourier surrogate)",
                      runs(sim, "polyfourier6_speedup", ".0f", suffix="x"), ">= 200x"],
                     ["", "`polyfourier6_wrench6_no_jacobian_us` / `polyfourier6_wrench6_us` (both condyles)",
                      f"{runs(sim, 'polyfourier6_wrench6_no_jacobian_us', '.1f')} / "
                      f"{runs(sim, 'polyfourier6_wrench6_us', '.1f')} us", "<= 5 us (no Jacobian)"],
                     ["", "`polyfourier6_wear_volume_rel_diff` (wear volume of the poly-Fourier 3D cycle against "
                      "the EF cycle's)", runs(sim, "polyfourier6_wear_volume_rel_diff", "+.2f", 100, " %"),
                      "within 1.5 %"]]
    if dask:
        rows += [["`bench/dask_engine.py`", "`speedup_2_over_1` (static analyses per second, 2 Dask workers against 1; "
                  "`workers_1` / `workers_2` `.analyses_per_s_median` in brackets)",
                  ", ".join(f"{fmt(get(d, 'speedup_2_over_1'), '.2f', suffix='x')} "
                            f"({fmt(get(d, 'workers_1.analyses_per_s_median'), '.0f')} and "
                            f"{fmt(get(d, 'workers_2.analyses_per_s_median'), '.0f')} analyses/s)" for d in dask),
                  ">= 1.7x"]]
    if ros:
        rows += [["`bench/ros.py`", "`model.kriging.wall_s` / `in_process.kriging.wall_s` (Kriging cycle, "
                  "model mode)", runs(ros, "ratios.model_kriging_over_in_process", ".2f", suffix="x"), "<= 2x"],
                 ["", "`model.ef.wall_s` / `model.kriging.wall_s` (EF/Kriging over ROS, model mode)",
                  runs(ros, "ratios.model_ef_over_kriging", ".0f", suffix="x"), ">= 100x"],
                 ["", "`service.ef.wall_s` / `in_process.ef.wall_s` (EF cycle, service mode)",
                  runs(ros, "ratios.service_ef_over_in_process", ".2f", suffix="x"), "<= 1.5x"],
                 ["", "`service.kriging.wall_s` (Kriging cycle, one request per evaluation)",
                  runs(ros, "service.kriging.wall_s", ".2f", suffix=" s"), "<= 10 s"],
                 ["", "`round_trip_median_ms` (one pose, Kriging)",
                  runs(ros, "round_trip_median_ms", ".2f", suffix=" ms"), ""],
                 ["", "`batch.5000.poses_per_s` / `in_process_batch_poses_per_s` (Kriging)",
                  runs(ros, "ratios.batch_5000_over_in_process", ".2f", suffix="x"), ">= 0.8x"],
                 ["", "the same with two batches in flight (`pipelined_poses_per_s`)",
                  runs(ros, "ratios.batch_5000_pipelined_over_in_process", ".2f", suffix="x"), ""]]
    n = max(len(ef), len(sur), len(sim), len(ros), len(dask))
    return table(["benchmark", "figure", f"measured ({n} run{'s' if n != 1 else ''})", "bar"], rows)


def ros_modes_table(ros: dict) -> str:
    """bench/ros.py in full: integration wall per backend in process and in each contact mode."""
    backends = list(get(ros, "in_process") or {})
    rows = [["in process", *(fmt(get(ros, f"in_process.{b}.wall_s"), ".3g") for b in backends)]]
    for mode in ("model", "service"):
        cells = []
        for b in backends:
            calls = get(ros, f"{mode}.{b}.calls")
            cells.append(fmt(get(ros, f"{mode}.{b}.wall_s"), ".3g") + (f" ({calls} calls)" if calls else ""))
        rows.append([f"ROS, `{mode}` mode", *cells])
    return table(["", *(NAMES.get(b, b) for b in backends)], rows)


def load_table(load: dict) -> str:
    """docs/benchmarks.md's table of bench/load.py (contact_node under concurrent clients)."""
    rows = []
    last = None
    for r in load.get("runs", []):
        label = f"{r.get('backend', '?')}, {r.get('batch', '?')} poses"
        rows.append([label if label != last else "", fmt(r.get("clients"), "d"), fmt(r.get("sent"), "d"),
                     fmt(r.get("answered"), "d"), fmt(r.get("wrong"), "d"), fmt(r.get("lost"), "d"),
                     f"{fmt(r.get('latency_median_ms'), '.2g')} / {fmt(r.get('latency_p99_ms'), '.2g')}",
                     fmt(r.get("poses_per_s"), ".0f"), fmt(r.get("contact_node_peak_rss_mb"), ".0f", suffix=" MB")])
        last = label
    return table(["backend, batch", "N", "sent", "answered", "wrong", "lost", "latency median / p99 (ms)",
                  "poses/s", "contact_node peak RSS"], rows)


def build_table(builds: Sequence[dict]) -> str:
    """The surrogate build's table, from `knee-contact build-surrogate --json`."""
    fams = ("kriging", "polyfourier")
    rows = [[f"`holdout.*.{k}`", *(runs(builds, f"holdout.{f}.{k}", ".3g", 100, " %") for f in fams), bar]
            for k, bar in (("fy_rel_rms", "<= 2 %"), ("fx_rel_rms", "<= 10 %"))]
    # Per condyle (a model of one law for the joint: its one region, "joint").
    for nm in (get(builds[0], "loo.kriging") or {}) if builds else ():
        rows.append([f"LOO RMS of y_max, {nm}", *(runs(builds, f"loo.{f}.{nm}.y_max.rms", ".2g", 1e6, " um")
                                                  for f in fams), ""])
        logf_n = [f"{runs(builds, f'loo.{f}.{nm}.log_f.rms', '.2g')}, {runs(builds, f'loo.{f}.{nm}.n.rms', '.2g')}"
                  for f in fams]
        rows.append([f"LOO RMS of log_f, n, {nm}", *logf_n, ""])
    rows.append(["build (DOE + analyses + fits), `wall_s`", runs(builds, "wall_s", ".2g", suffix=" s"), "",
                 "<= 60 s"])
    return table(["figure", "Kriging", "poly-Fourier", "bar"], rows)


def ros_six_table(ros6: dict) -> str:
    """bench/ros.py --only-six-dof: the six-DOF surrogates' 3D cycle over ROS (model mode) and in process."""
    rows = []
    for fam, r in (ros6.get("six_dof") or {}).items():
        rows.append([NAMES.get(fam, fam), f"{fmt(r.get('ros_wall_s'), '.4f')} / {fmt(r.get('ros_cpu_s'), '.4f')}",
                     f"{fmt(r.get('in_process_wall_s'), '.4f')} / {fmt(r.get('in_process_cpu_s'), '.4f')}",
                     fmt(r.get("model_over_in_process"), ".2f", suffix="x"), "<= 1.2x"])
    return table(["six-DOF surrogate", "over ROS, model mode: wall / CPU (s)", "in process: wall / CPU (s)",
                  "ROS / in-process wall", "bar"], rows)


def read_json(path: str | Path) -> dict:
    text = Path(path).read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        # A benchmark's stdout may carry log lines: take its last JSON object.
        return json.loads(text[text.rindex("\n{") + 1:] if "\n{" in text else text[text.index("{"):])


def run_benchmarks(repeat: int, save: Path | None) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for name in ("ef", "surrogate", "simulate", "ros"):
        for i in range(repeat):
            proc = subprocess.run([sys.executable, str(HERE / f"{name}.py")], capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"bench/{name}.py failed ({proc.returncode}): {proc.stderr.strip()[-500:]}", file=sys.stderr)
                continue
            if save is not None:
                save.mkdir(parents=True, exist_ok=True)
                (save / f"{name}{i + 1}.json").write_text(proc.stdout)
            out.setdefault(name, []).append(json.loads(proc.stdout[proc.stdout.index("{"):]))
    return out


def study_table(studies: Sequence[dict]) -> str:
    """docs/benchmarks.md's table of bench/study.py: the study's wall time on one and two workers."""
    rows = [["1 (in this process, `--workers 1`)", runs(studies, "wall_s_1_worker", ".0f", suffix=" s"),
             runs(studies, "run_1_worker.cycle_cpu_s_median", ".3f", suffix=" s"), "<= 300 s"],
            ["2 (Dask LocalCluster)", runs(studies, "wall_s_2_workers", ".0f", suffix=" s"),
             runs(studies, "run_2_workers.cycle_cpu_s_median", ".3f", suffix=" s"), ""],
            ["`scaling` (one worker's wall over two's)", runs(studies, "scaling", ".2f", suffix="x"), "", ">= 1.7x"]]
    n = len(studies)
    return table(["workers", f"wall of {fmt(get(studies[0], 'cycles'), '.0f')} cycles ({n} run{'s' if n != 1 else ''})",
                  "median integration CPU per cycle", "bar"], rows)


KINDS = ("benchmarks", "ros_modes", "ros_six", "build", "load", "demo", "demo_modes", "demo_ros", "demo_six",
         "demo_six_sur", "study")
MARKER = re.compile(r"(<!-- report:(\w+)((?: [\w]+=[^\s>]+)*) -->\n)(.*?)(<!-- /report -->)", re.S)


def render(kind: str, files: dict[str, list[Path]]) -> str:
    """The table of one marker: its kind and its JSON files by role."""
    if kind not in KINDS:
        raise ValueError(f"unknown report kind {kind!r}; expected one of {', '.join(KINDS)}")

    def read(p: Path) -> dict:
        try:
            return read_json(p)
        except (OSError, ValueError) as e:
            raise ValueError(f"report:{kind}: cannot read {p}: {e}") from None

    data = {k: [read(p) for p in v] for k, v in files.items()}
    one = {k: v[0] for k, v in data.items()}
    makers: dict[str, Callable[[], str]] = {
        "benchmarks": lambda: benchmarks_table(*(data.get(k, []) for k in ("ef", "surrogate", "simulate", "ros",
                                                                           "dask"))),
        "ros_modes": lambda: ros_modes_table(one["ros"]),
        "ros_six": lambda: ros_six_table(one["ros6"]),
        "build": lambda: build_table(data["build"]),
        "load": lambda: load_table(one["load"]),
        "demo": lambda: demo_table(one["demo"]),
        "demo_modes": lambda: demo_modes_table(one["demo"]),
        "demo_ros": lambda: demo_ros_table(one["demo"]),
        "demo_six": lambda: demo_six_table(one["demo"]),
        "demo_six_sur": lambda: demo_six_sur_table(one["demo"]),
        "study": lambda: study_table(data["study"]),
    }
    try:
        return makers[kind]()
    except KeyError as e:
        raise ValueError(f"report:{kind} needs a {e.args[0]}=FILE.json argument") from None


def update_text(text: str, root: Path = ROOT) -> str:
    """text with every marked table regenerated from the JSON files its marker names."""
    def one(m: re.Match) -> str:
        files: dict[str, list[Path]] = {}
        for arg in m.group(3).split():
            key, _, paths = arg.partition("=")
            files[key] = [root / p for p in paths.split(",")]
        return f"{m.group(1)}{render(m.group(2), files)}\n{m.group(5)}"
    return MARKER.sub(one, text)


def update_files(paths: Sequence[Path], check: bool) -> int:
    stale = []
    for p in paths:
        old = p.read_text()
        new = update_text(old)
        if new != old:
            stale.append(p)
            if not check:
                p.write_text(new)
    if check and stale:
        print("tables differ from their JSON (run bench/report.py --update): "
              + ", ".join(str(p) for p in stale), file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, what in (("ef", "bench/ef.py"), ("surrogate", "bench/surrogate.py"), ("simulate", "bench/simulate.py"),
                       ("ros", "bench/ros.py"), ("build", "knee-contact build-surrogate --json")):
        ap.add_argument(f"--{name}", nargs="+", default=[], metavar="JSON", help=f"output of {what}, one per run")
    ap.add_argument("--load", metavar="JSON", help="output of bench/load.py")
    ap.add_argument("--demo", metavar="JSON", help="demo.json of a `knee-contact demo` run")
    ap.add_argument("--run", type=int, default=0, metavar="N", help="run ef, surrogate, simulate and ros N times")
    ap.add_argument("--save", type=Path, metavar="DIR", help="with --run: keep each run's JSON in DIR")
    ap.add_argument("--dask", nargs="+", default=[], metavar="JSON", help="output of bench/dask_engine.py, one per run")
    ap.add_argument("--update", nargs="+", type=Path, metavar="MD",
                    help="rewrite the marked tables of these Markdown files from the JSON their markers name")
    ap.add_argument("--check", action="store_true", help="with --update: change nothing, exit 1 if a table differs")
    args = ap.parse_args(argv)
    if args.update:
        try:
            return update_files(args.update, args.check)
        except (OSError, ValueError) as e:
            print(f"report.py: error: {e}", file=sys.stderr)
            return 2
    data = {k: [read_json(p) for p in getattr(args, k)] for k in ("ef", "surrogate", "simulate", "ros", "build",
                                                                    "dask")}
    if args.run:
        for k, v in run_benchmarks(args.run, args.save).items():
            data[k] += v
    sections: list[tuple[str, Callable[[], str]]] = []
    if args.demo:
        sections.append((f"Demo (`bench/report.py --demo {args.demo}`)", lambda: demo_table(read_json(args.demo))))
        sections.append(("Demo, contact modes", lambda: demo_modes_table(read_json(args.demo))))
        sections.append(("Demo, over ROS", lambda: demo_ros_table(read_json(args.demo))))
        if read_json(args.demo).get("six_dof"):
            sections.append(("Demo, six DOF", lambda: demo_six_table(read_json(args.demo))))
            sections.append(("Demo, six-DOF surrogates", lambda: demo_six_sur_table(read_json(args.demo))))
    if data["build"]:
        sections.append(("Surrogate build (`knee-contact build-surrogate --json`)", lambda: build_table(data["build"])))
    if args.load:
        sections.append(("Load (`bench/load.py`)", lambda: load_table(read_json(args.load))))
    if any(data[k] for k in ("ef", "surrogate", "simulate", "ros", "dask")):
        sections.append(("Benchmarks", lambda: benchmarks_table(data["ef"], data["surrogate"], data["simulate"],
                                                                data["ros"], data["dask"])))
    if len(data["ros"]) == 1:
        sections.append(("bench/ros.py in full (integration wall, s)", lambda: ros_modes_table(data["ros"][0])))
    if not sections:
        ap.error("no JSON given: pass --ef/--surrogate/--simulate/--ros/--dask/--build/--load/--demo files, "
                 "--run N or --update FILE.md")
    print("\n\n".join(f"### {title}\n\n{make()}" for title, make in sections))
    return 0


if __name__ == "__main__":
    sys.exit(main())
