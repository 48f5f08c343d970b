"""``knee-contact``: the command-line tool.

Every subcommand takes ``--config FILE`` (merged over config/default.yaml) and
``--json`` (one JSON object on stdout, SI units). Bad input ends with one line on
stderr, ``knee-contact: error: ...``, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from .errors import KneeContactError

EPILOG = """\
examples:
  knee-contact loads --backend ef --x-mm 0 --y-mm 19.9 --flexion-deg 30
  knee-contact build-surrogate --out model/ --json
  knee-contact loads --backend kriging --model model/ --x-mm 0 --y-mm 19.9 --flexion-deg 30
  knee-contact static --x-mm 0 --flexion-deg 30 --load-n 2000 --json
  knee-contact simulate --backend kriging --model model/ --out runs/kriging
  knee-contact simulate --backend ef --gait lab.csv --gait-close blend --out runs/lab/ef
  knee-contact compare runs/ef runs/kriging --out cmp/
  knee-contact demo                        # everything, over ROS 2 nodes (make demo)
  knee-contact replay runs/ef --rate 1 --wait-subscribers 1 --wait-topics /knee/joint_states
  knee-contact export-geometry --out implant/
  knee-contact export-sto runs/ef --out runs/ef-opensim   # OpenSim .sto/.mot/ExternalLoads XML
  knee-contact config                      # the effective configuration, as YAML

Poses: x_t (AP, +anterior) and y_t (SI, +superior) of the femoral origin in the
insert frame, and flexion z_r (rotation about the lateral z axis, + = flexion).
The built-in implant's femoral origin is the centre of its posterior condylar arcs;
the insert's dish bottoms lie at y = 0, so contact starts near y_t = 20 mm.
"""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML file merged over config/default.yaml")
    p.add_argument("--json", action="store_true", help="print one JSON object (SI units) on stdout")


def _off_plane_flags(p: argparse.ArgumentParser) -> None:
    """--z-mm, --adduction-deg, --rotation-deg: the pose's off-plane coordinates (default 0)."""
    p.add_argument("--z-mm", type=float, default=0.0, help="medio-lateral translation z_t in mm (default 0; "
                   "+ lateral for a right knee)")
    p.add_argument("--adduction-deg", type=float, default=0.0,
                   help="adduction about the floating axis in degrees (default 0; + is valgus for a right knee)")
    p.add_argument("--rotation-deg", type=float, default=0.0,
                   help="internal-external rotation in degrees (default 0; + turns the femur internally, "
                        "the tibia externally, for a right knee)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="knee-contact",
        description="Deformable contact of a total knee replacement: an elastic-foundation "
                    "model and cheap surrogates of it, for dynamic simulation.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("loads", help="contact loads at one pose",
                       description="Contact loads that the insert applies to the femoral "
                                   "component at one pose.")
    p.add_argument("--backend", choices=["ef", "kriging", "polyfourier"],
                   help="contact model (default: kriging with --model, else ef); a surrogate needs --model")
    p.add_argument("--model", metavar="DIR", help="surrogate model directory (from build-surrogate)")
    p.add_argument("--x-mm", type=float, required=True, help="AP translation x_t in mm")
    p.add_argument("--y-mm", type=float, required=True, help="SI translation y_t in mm")
    p.add_argument("--flexion-deg", type=float, required=True, help="flexion z_r in degrees")
    _off_plane_flags(p)
    _common(p)
    p.set_defaults(func=cmd_loads)

    p = sub.add_parser("static", help="static analysis: y_t that carries an axial load",
                       description="Find the y_t at which the EF axial force F_y equals the "
                                   "applied load, for fixed x_t and flexion.")
    p.add_argument("--x-mm", type=float, required=True, help="AP translation x_t in mm")
    p.add_argument("--flexion-deg", type=float, required=True, help="flexion z_r in degrees")
    _off_plane_flags(p)
    p.add_argument("--load-n", type=float, required=True, help="applied axial load in N (> 0)")
    _common(p)
    p.set_defaults(func=cmd_static)

    p = sub.add_parser("build-surrogate", help="fit the Kriging and poly-Fourier surrogates to the EF model",
                       description="Design of experiments (Latin hypercube), static EF analyses at "
                                   "every load, Hertzian fits per point, Kriging and poly-Fourier fields, "
                                   "and a hold-out validation. Reuses DIR when its config hash matches.")
    p.add_argument("--out", required=True, metavar="DIR", help="model directory to write (or reuse)")
    p.add_argument("--rebuild", action="store_true", help="rebuild even if DIR matches the config")
    p.add_argument("--workers", type=int, help="Dask worker processes of the local cluster (default: "
                                                 "surrogate.workers, 0 = all cores; 1 = in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="use the running Dask scheduler at ADDRESS (tcp://HOST:PORT) instead of a local cluster")
    p.add_argument("--design", choices=["lhs", "adaptive"],
                   help="Latin hypercube, or adaptive batches by Kriging variance (default: surrogate.design)")
    p.add_argument("--dof", type=int, choices=[3, 6], default=3,
                   help="3: the planar surrogate (section surrogate); 6: the six-DOF surrogate per condyle "
                        "(section surrogate6, Kriging)")
    p.add_argument("--range-from", metavar="RUN",
                   help="design ranges from a run's bag (its motion with a margin, docs/design.md section 5) "
                        "instead of the configuration's x_range_mm, flexion_range_deg (and, with --dof 6, "
                        "z_range_mm, adduction_range_deg, rotation_range_deg; a six-DOF run is needed for those)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _common(p)
    p.set_defaults(func=cmd_build_surrogate)

    p = sub.add_parser("import-implant", help="place a manufacturer's STL pair and write its configuration",
                       description="Find the insert's superior axis, outline and dish bottoms, the femoral "
                                   "component's flexion axis (posterior condylar arcs), contact regions inside "
                                   "the outline and, from pilot EF cycles of the gait, the surrogates' design "
                                   "ranges; write them as a configuration with a figure (implant.png) to check.")
    p.add_argument("femur", metavar="FEMUR", help="femoral component mesh (STL or another trimesh format)")
    p.add_argument("insert", metavar="INSERT", help="tibial insert mesh (the whole insert or its articular surface)")
    p.add_argument("--out", required=True, metavar="FILE", help="configuration (YAML) to write; implant.png beside it")
    p.add_argument("--units", choices=["auto", "mm", "m"], default="auto",
                   help="the meshes' units (default auto: by their size)")
    p.add_argument("--no-pilot", action="store_true",
                   help="skip the pilot EF cycles on the built-in gait (the design ranges stay at the defaults)")
    p.add_argument("--json", action="store_true", help="print one JSON object (SI units) on stdout")
    p.set_defaults(func=cmd_import_implant)

    p = sub.add_parser("simulate", help="one gait cycle driven by a backend, recorded to a bag",
                       description="Integrate one gait cycle (prescribed flexion, gait loads) with "
                                   "the chosen contact backend and record it as an MCAP rosbag2 bag.")
    p.add_argument("--backend", choices=["ef", "kriging", "polyfourier"],
                   help="contact model (default: kriging with --model, else ef)")
    p.add_argument("--model", metavar="DIR", help="surrogate model directory (kriging, polyfourier)")
    p.add_argument("--dof", type=int, choices=[3, 6],
                   help="3: the planar cycle; 6: the knee-simulator cycle in six DOF (default: 6 with a six-DOF "
                        "--model, else dynamics.dof, 3)")
    p.add_argument("--control", choices=["force", "displacement"],
                   help="force: AP force and IE torque applied (ISO 14243-1 manner); displacement: AP translation "
                        "and IE rotation prescribed by the gait (ap_mm, ie_deg; or export-sto's coordinates.sto), "
                        "the AP force and IE torque they need recorded on /knee/applied_wrench (ISO 14243-3 "
                        "manner; default: dynamics.control, force)")
    p.add_argument("--gait", metavar="FILE", help="gait file: .csv (time_s|time_ms|percent, flexion_deg, axial_n, "
                   "ap_n, optional ie_torque_nm; unit suffixes _deg/_rad, _n/_lbf/_kn, _nm, _s/_ms), or OpenSim "
                   ".mot/.sto (inDegrees honoured); six-component fx..mz instead of axial, ap and ie for --dof 6")
    p.add_argument("--gait-loads", metavar="FILE",
                   help="a second gait file whose columns join --gait's, e.g. a JointReaction .sto beside an "
                        "inverse-kinematics .mot (its rows are read onto --gait's times)")
    p.add_argument("--gait-columns", metavar="ROLE=COL,...",
                   help="map roles to columns, e.g. flexion=knee_angle_r,axial=-knee_r_on_tibia_r_in_tibia_r_fy,"
                        "ap=0 (-COL negates, a number is a constant in SI units; roles time, flexion, axial, ap, "
                        "ie, fx, fy, fz, mx, my, mz); replaces dynamics.gait_columns")
    p.add_argument("--gait-close", choices=["none", "blend"],
                   help="a CSV cycle whose last row differs from its first: none refuses it, blend closes it "
                        "smoothly over the cycle's last dynamics.gait_close_fraction (default 10 %%) and notes "
                        "the jump (default: dynamics.gait_close, none)")
    p.add_argument("--out", required=True, metavar="BAG",
                   help="bag directory to create (must not exist; missing parent directories are created)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (shown only on a terminal, never with --json)")
    p.add_argument("--markers-hz", type=float, default=50.0, metavar="HZ",
                   help="rate of the EF pressure markers on /knee/markers (default 50; the meshes are sent "
                        "once, /tf with every sample)")
    p.add_argument("--no-scene", action="store_true", help="record no /tf and no /knee/markers")
    p.add_argument("--wear", action="store_true",
                   help="also the cycle's wear (EF pressure at the run's poses, the configuration's wear law), "
                        "recorded on /knee/wear and printed as wear.* (knee-contact wear RUN for its figures)")
    _common(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("wear", help="wear of the insert over a recorded run (Archard on the EF grid)",
                       description="Archard wear of every EF grid element over a run's cycle, from the EF pressure "
                                   "at the run's poses and the sliding velocity of its pose rates (a run of any "
                                   "backend); with --to-mc, the insert's surface evolves over millions of cycles "
                                   "(the cycle rerun with the EF on the worn surface after each step).")
    p.add_argument("run", metavar="RUN", help="a run's bag (simulate --out; planar or six-DOF, any backend)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="directory for wear.json, wear.npz (per element), wear_map.png and wear_cycles.png "
                        "(created; files in it are replaced)")
    p.add_argument("--to-mc", type=float, metavar="MC",
                   help="surface evolution to MC million cycles (wear.to_mc is the default when --step-mc is "
                        "given); writes DIR/wear_state.npz, a worn insert for contact.wear_state_file")
    p.add_argument("--step-mc", metavar="S[,S...]",
                   help="steps in million cycles between surface updates, the last repeating (e.g. 0.5, or "
                        "0.1,0.4,0.5 for a variable step; default wear.step_mc)")
    p.add_argument("--gait", metavar="FILE",
                   help="the gait of the reruns (--to-mc); default: the run's own gait file, else the "
                        "configuration's")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _common(p)
    p.set_defaults(func=cmd_wear)

    p = sub.add_parser("study", help="many cycles with varied inputs: Monte Carlo, LHS or Sobol sensitivity (Dask)",
                       description="Run (or resume) the study of SPEC (YAML, root 'study:'): its sampled cycles as "
                                   "Dask tasks, journalled in DIR/study.jsonl; the results table (CSV, Parquet), "
                                   "envelopes, Sobol indices or rank correlations, figures and DIR/summary.json.")
    p.add_argument("spec", metavar="SPEC", help="study spec (docs/reference.md, 'Studies')")
    p.add_argument("--out", required=True, metavar="DIR", help="results directory (a study there is resumed)")
    p.add_argument("--workers", type=int, help="Dask worker processes (default: the spec's workers; 0: all cores; "
                   "1 without --scheduler: in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="tcp://HOST:PORT of a running Dask scheduler")
    p.add_argument("--fresh", action="store_true", help="discard DIR's journal and compute every cycle")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object (SI units)")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("compare", help="compare runs with a reference run (table, figure)",
                       description="RMS and max differences of x_t, y_t, F_x, F_y of each BAG "
                                   "against REF_BAG, CPU time ratios, and comparison.png/.json in DIR.")
    p.add_argument("ref_bag", metavar="REF_BAG")
    p.add_argument("bags", metavar="BAG", nargs="+")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for comparison.png/.json")
    _common(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("bag-recover", help="rebuild a complete bag from one whose recorder was killed",
                       description="Read every message that reached the disk of a bag whose writer died "
                                   "(no metadata.yaml, no MCAP summary) and write a complete new bag. The "
                                   "damaged bag is left as it is.")
    p.add_argument("bag", metavar="BAG")
    p.add_argument("--out", metavar="NEW", help="new bag directory (default: BAG-recovered)")
    _common(p)
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("export-geometry", help="write the implant meshes as STL",
                       description="Write the femoral component and tibial insert meshes "
                                   "(STL, in mm) so that they can be viewed.")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _common(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("export-sto", help="write a run as OpenSim files (coordinates .sto, external loads .mot/.xml)",
                       description="Write the run's coordinates as an OpenSim storage file (coordinates.sto: "
                                   "flexion in degrees, translations in metres) and its contact load as OpenSim "
                                   "external loads (contact_loads.mot and contact_loads.xml: the insert's load on "
                                   "the femur and its reaction, in the insert frame, at the femoral origin).")
    p.add_argument("bag", metavar="BAG")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created; no file is overwritten)")
    p.add_argument("--femur-body", default="femur_r", help="OpenSim body of the femoral component (default femur_r)")
    p.add_argument("--tibia-body", default="tibia_r",
                   help="OpenSim body of the insert, whose frame is the insert frame (default tibia_r)")
    _common(p)
    p.set_defaults(func=cmd_export_sto)

    p = sub.add_parser("demo", help="the EF-versus-surrogate comparison over ROS 2 (run by `make demo`)",
                       description="Build or reuse the surrogate; for EF and each surrogate start "
                                   "contact_node, then per contact mode recorder_node and dynamics_node, as "
                                   "processes on a private ROS domain; compare the bags of the first mode "
                                   "(comparison.png/.json) and write report.md with both modes side by side.")
    p.add_argument("--out", metavar="DIR", help="new output directory (default out/demo-<date-time>)")
    p.add_argument("--model", metavar="DIR", help="surrogate model directory (default: out/model, reused "
                                                  "when its config matches)")
    p.add_argument("--backends", default="ef,kriging,polyfourier",
                   help="comma-separated backends to run (default: ef,kriging,polyfourier)")
    p.add_argument("--modes", default="model,service",
                   help="comma-separated contact modes of dynamics_node, the first one compared "
                        "(default: model,service; 'model' evaluates the published model in process, "
                        "'service' asks the contact node for every evaluation)")
    p.add_argument("--model6", metavar="DIR", help="six-DOF surrogate model directory (default: the --model "
                                                   "directory's name with a 6, out/model6; reused when its config "
                                                   "matches)")
    p.add_argument("--no-six-dof", action="store_true",
                   help="skip the knee-simulator cycle in six DOF (the EF and the six-DOF surrogates over ROS in "
                        "model mode, six_dof.png)")
    _common(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("replay", help="republish a bag on its topics with /clock",
                       description="Republish a knee_contact (or any rosbag2) bag on its original topics, "
                                   "with /clock from the bag's timestamps. Needs ROS 2 (rclpy).")
    p.add_argument("bag", metavar="BAG")
    p.add_argument("--rate", type=float, default=1.0, help="playback rate: 1 real time, 0 as fast as possible")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="hold the replay until N subscribers are there: on every topic of --wait-topics, or "
                        "else on any one topic of the bag (or /clock); 0 = start at once. Too few after "
                        "ros.startup_timeout_s: exit status 5")
    p.add_argument("--wait-topics", metavar="TOPICS",
                   help="comma-separated topics that --wait-subscribers waits on (each in the bag, or /clock)")
    _common(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("config", help="print the effective configuration",
                       description="Print the configuration after merging --config over "
                                   "the defaults (YAML, or JSON with --json).")
    _common(p)
    p.set_defaults(func=cmd_config)
    return parser


def _finite(name: str, v: float) -> float:
    if not math.isfinite(v):
        raise KneeContactError(f"{name} = {v}: expected a finite number")
    return v


def _load(args: argparse.Namespace):
    from .config import load_config

    return load_config(args.config)


def _emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    if args.json:
        print(json.dumps(obj, indent=2, sort_keys=False))
    else:
        print(text)


def _off_plane(args: argparse.Namespace) -> tuple[float, float, float]:
    """(z_t m, adduction rad, rotation rad) of --z-mm, --adduction-deg, --rotation-deg."""
    return (_finite("--z-mm", args.z_mm) * 1e-3, math.radians(_finite("--adduction-deg", args.adduction_deg)),
            math.radians(_finite("--rotation-deg", args.rotation_deg)))


def _default_backend(args: argparse.Namespace) -> None:
    """--backend left out: the model's family when a model is given (kriging), else the EF."""
    if args.backend is None:
        args.backend = "kriging" if args.model else "ef"
    elif args.backend == "ef" and args.model:
        raise KneeContactError(f"--model {args.model} with --backend ef: the EF needs no model (give --backend "
                               "kriging or polyfourier, or leave --backend out to use the model)")


def cmd_loads(args: argparse.Namespace) -> None:
    _default_backend(args)
    x = _finite("--x-mm", args.x_mm) * 1e-3
    y = _finite("--y-mm", args.y_mm) * 1e-3
    zr = math.radians(_finite("--flexion-deg", args.flexion_deg))
    z, ad, ro = _off_plane(args)
    if args.backend == "ef":
        obj, lines = _ef_loads(args, (x, y, z, zr, ad, ro))
    else:
        from .surrogate.files import model_dof

        if not args.model:
            raise KneeContactError(f"--backend {args.backend} needs --model DIR (make one with build-surrogate)")
        if model_dof(args.model) == 6:
            obj, lines = _surrogate6_loads(args, (x, y, z, zr, ad, ro))
        elif (z, ad, ro) != (0.0, 0.0, 0.0):
            raise KneeContactError(f"--backend {args.backend}: the model in {args.model} is planar; --z-mm, "
                                   "--adduction-deg and --rotation-deg need --backend ef or a six-DOF model "
                                   "(build-surrogate --dof 6)")
        else:
            obj, lines = _surrogate_loads(args, x, y, zr)
    _emit(args, obj, "\n".join(lines))


def _surrogate6_loads(args: argparse.Namespace, q: tuple[float, ...]) -> tuple[dict[str, Any], list[str]]:
    import numpy as np

    from .pose import POSE6
    from .surrogate import design_record, load_surrogate
    from .surrogate.six import BOX_NAMES, BOX_UNITS

    if args.backend not in ("kriging", "polyfourier"):
        raise KneeContactError(f"--backend {args.backend}: a six-DOF model answers with --backend kriging or "
                               "polyfourier")
    sur = load_surrogate(args.model, args.backend, _load(args))  # refuses a model built for another config
    sur.check_pose(q)
    t0 = time.perf_counter()
    b = sur.evaluate(np.array([q]))
    wall = time.perf_counter() - t0
    f, m = b.total[0, :3], b.total[0, 3:]
    obj = {"backend": args.backend, "model": str(args.model), "dof": 6, "pose6": dict(zip(POSE6, q, strict=True)),
           "fx": float(f[0]), "fy": float(f[1]), "mz": float(m[2]), "force": f.tolist(), "moment": m.tolist(),
           "jacobian": b.jacobian[0].tolist(), "in_domain": bool(b.in_domain[0]),
           "edge_contact": None if b.edge is None else any(bool(f[0]) for f in b.edge.values()),
           "regions": {nm: {"force": w[0, :3].tolist(), "moment": w[0, 3:].tolist(),
                            "edge_contact": bool(b.edge[nm][0]) if b.edge is not None else None}
                       for nm, w in b.regions.items()},
           "domain": {"names": list(BOX_NAMES), "lo": list(sur.domain.lo), "hi": list(sur.domain.hi),
                      "fy_max": sur.domain.fy_max}, "model_design": design_record(args.model), "eval_wall_s": wall}
    lines = [_pose_line(args.backend, args),
             f"  F = ({f[0]:.3f}, {f[1]:.3f}, {f[2]:.3f}) N   M = ({m[0]:.4f}, {m[1]:.4f}, {m[2]:.4f}) N*m "
             "(about the femoral origin)"]
    for nm, w in b.regions.items():
        lines.append(f"  {nm:>8}: F_y = {w[0, 1]:9.3f} N")
    if not obj["in_domain"]:
        why = [f"{n} = {v:.6g} {u} outside [{lo:.6g}, {hi:.6g}]"
               for n, u, v, lo, hi in zip(BOX_NAMES, BOX_UNITS, (q[0], q[2], q[3], q[4], q[5]), sur.domain.lo,
                                          sur.domain.hi, strict=True) if not lo <= v <= hi]
        why += [f"{nm} F_y above the sampled {sur.domain.fy_limit(nm):.6g} N" for nm, w in b.regions.items()
                if w[0, 1] > sur.domain.fy_limit(nm)]
        why += [f"{nm}: edge contact (its nearest design point had its patch cut by the region's boundary below "
                f"this F_y)" for nm, f in (b.edge or {}).items() if f[0]]
        lines.append("  OUTSIDE the sampled domain: " + "; ".join(why) + " -- the answer is an extrapolation")
    return obj, lines


def _ef_loads(args: argparse.Namespace, q: tuple[float, ...]) -> tuple[dict[str, Any], list[str]]:
    from .ef import ef_model_from_config
    from .pose import POSE6

    x, y, _, zr, _, _ = q
    model = ef_model_from_config(_load(args))
    t0 = time.perf_counter()
    w = model.wrench(q, jacobian=True)  # refuses a bad pose (in the planar names at a planar pose)
    wall = time.perf_counter() - t0
    j = w.jacobian
    # The planar interface's fields, read off the wrench (its totals are the planar loads').
    planar = {"fx": float(w.force[0]), "fy": float(w.force[1]), "mz": float(w.moment[2]),
              "contact_area": w.contact_area, "peak_pressure": w.peak_pressure,
              "max_penetration": w.max_penetration, "elements_in_contact": w.elements_in_contact,
              "dfx_dx": float(j[0, 0]), "dfx_dy": float(j[0, 1]), "dfy_dx": float(j[1, 0]), "dfy_dy": float(j[1, 1])}
    obj = {"backend": "ef", "pose": {"x_t": x, "y_t": y, "z_r": zr}, "pose6": dict(zip(POSE6, q, strict=True)),
           **planar, "force": w.force.tolist(), "moment": w.moment.tolist(),
           "jacobian": j.tolist(),
           "edge_contact": w.edge_contact,
           "regions": {name: {"fx": float(r.force[0]), "fy": float(r.force[1]), **r.to_dict()}
                       for name, r in w.regions.items()},
           "elements": model.n_elements, "eval_wall_s": wall}
    f, m = w.force, w.moment
    lines = [_pose_line("EF", args),
             f"  F = ({f[0]:.3f}, {f[1]:.3f}, {f[2]:.3f}) N   M = ({m[0]:.4f}, {m[1]:.4f}, {m[2]:.4f}) N*m "
             "(about the femoral origin)",
             f"  contact area {w.contact_area * 1e6:.2f} mm^2, peak pressure "
             f"{w.peak_pressure / 1e6:.2f} MPa, max penetration {w.max_penetration * 1e3:.4f} mm, "
             f"{w.elements_in_contact} of {model.n_elements} elements in contact"]
    for name, r in w.regions.items():
        cop = ("centre of pressure (" + ", ".join(f"{v * 1e3:.2f}" for v in r.center_of_pressure) + ") mm"
               if r.contact_area > 0 else "no contact")
        lines.append(f"  {name:>8}: F_y = {r.force[1]:9.3f} N, area {r.contact_area * 1e6:7.2f} mm^2, "
                     f"peak {r.peak_pressure / 1e6:6.2f} MPa, {cop}")
    lines += _edge_warnings(w.regions, model.contact)
    return obj, lines


def _edge_warnings(regions, contact) -> list[str]:
    """Lines for the EF regions whose patch runs into the region's boundary (also on stderr, so
    that a --json run says it too): the loads miss what lies beyond it."""
    out = []
    for name, r in regions.items():
        if r.edge_contact:
            out.append(f"  EDGE CONTACT in region {name}: {r.edge_share:.1%} of its force is on its outermost "
                       f"{contact.edge_ring_cells} cell(s) (more than contact.edge_share {contact.edge_share:g}); "
                       f"the patch is cut by the region's boundary and the loads miss what lies beyond it")
            print(f"knee-contact: warning: edge contact in region {name} ({r.edge_share:.1%} of its force on its "
                  f"boundary cells): the patch is cut by contact.regions.{name}", file=sys.stderr)
    return out


def _surrogate_loads(args: argparse.Namespace, x: float, y: float, zr: float) -> tuple[dict[str, Any], list[str]]:
    import numpy as np

    from .surrogate import design_record, load_surrogate

    if not args.model:
        raise KneeContactError(f"--backend {args.backend} needs --model DIR (make one with build-surrogate)")
    sur = load_surrogate(args.model, args.backend, _load(args))  # refuses a model built for another config
    sur.check_pose(x, y, zr)
    t0 = time.perf_counter()
    b = sur.evaluate(np.array([x]), np.array([y]), np.array([zr]))
    wall = time.perf_counter() - t0
    fields = {nm: {k: float(v[0]) for k, v in f.items()}
              for nm, f in sur.field_values(np.array([x]), np.array([zr])).items()}
    keys = ("fx", "fy", "mz", "dfx_dx", "dfx_dy", "dfy_dx", "dfy_dy")
    fy_r = np.array([[b.regions[nm][0, 1] for nm in sur.regions]])
    edge = None if sur.domain.edge is None else b.edge[0]
    regions = {nm: {**{k: float(b.regions[nm][0, i]) for i, k in enumerate(keys)},
                    "edge_contact": None if edge is None else bool(edge[r]), "fields": fields[nm]}
               for r, nm in enumerate(sur.regions)}
    obj = {"backend": args.backend, "model": str(args.model), "pose": {"x_t": x, "y_t": y, "z_r": zr},
           **{k: float(getattr(b, k)[0]) for k in keys}, "in_domain": bool(b.in_domain[0]),
           "edge_contact": None if edge is None else bool(edge.any()), "regions": regions,
           "domain": {"x": list(sur.domain.x), "z_r": list(sur.domain.z_r), "fy_max": sur.domain.fy_max,
                      "fy_limit": {nm: sur.domain.fy_limit(nm) for nm in sur.regions},
                      "edge_recorded": sur.domain.edge is not None},
           "model_design": design_record(args.model), "eval_wall_s": wall}
    lines = [_pose_line(args.backend, args),
             f"  F_x = {obj['fx']:10.3f} N   F_y = {obj['fy']:10.3f} N   M_z = {obj['mz']:9.4f} N*m"]
    for nm, f in fields.items():
        if sur.law.name == "hertz":
            law = f"k = {f['k']:.4g} N/m^n, n = {f['n']:.4f}"
        else:  # the approach below the onset at each reference load
            law = ", ".join(f"d({load:g} N) = {(f['y_max'] - f[k]) * 1e6:.2f} um"
                            for load, k in zip(sur.law.loads_n, ("y_lo", "y_mid", "y_hi"), strict=True))
        lines.append(f"  {nm}: F_y = {regions[nm]['fy']:10.3f} N, {law}, "
                     f"y_max = {f['y_max'] * 1e3:.5f} mm, ratio = {f['ratio']:.5f}")
    if not obj["in_domain"]:
        lines.append("  OUTSIDE the sampled domain: " + _outside_reason(sur.domain, x, zr, fy_r))
    return obj, lines


def _outside_reason(domain, x: float, zr: float, fy: Any) -> str:
    """Why an answer with region forces fy (1, R) at (x_t, z_r) is outside the domain."""
    import numpy as np

    from .surrogate.model import LOAD_MARGIN

    why = []
    if not bool(domain.contains(np.array([x]), np.array([zr]))[0]):
        why.append(f"the pose is outside the design box x_t [{domain.x[0] * 1e3:g}, {domain.x[1] * 1e3:g}] mm, "
                   f"flexion [{math.degrees(domain.z_r[0]):g}, {math.degrees(domain.z_r[1]):g}] deg")
    cut = domain.edge_exceeded(np.array([x]), np.array([zr]), fy)[0]
    for r, nm in enumerate(domain.regions):
        if fy[0, r] > domain.fy_limit(nm):
            why.append(f"{nm} F_y is above its sampled load range (at most {domain.fy_limit(nm):.6g} N: its heaviest "
                       f"sample {domain.fy_max[nm]:.6g} N plus {LOAD_MARGIN:.0%})")
        if cut[r]:
            why.append(f"{nm} edge contact: the nearest design point had its patch cut by a region's boundary below "
                       "this F_y (not fitted there)")
    return "; ".join(why) + " -- the answer is an extrapolation"


def _pose_line(name: str, args: argparse.Namespace) -> str:
    six = ""
    if (args.z_mm, args.adduction_deg, args.rotation_deg) != (0.0, 0.0, 0.0):
        six = (f", z_t = {args.z_mm:g} mm, adduction = {args.adduction_deg:g} deg, "
               f"rotation = {args.rotation_deg:g} deg")
    return (f"{name} loads at x_t = {args.x_mm:g} mm, y_t = {args.y_mm:g} mm, "
            f"flexion = {args.flexion_deg:g} deg{six}")


def cmd_build_surrogate(args: argparse.Namespace) -> None:
    import dataclasses
    import re

    from .config import MODEL_SECTIONS
    from .surrogate.build import build_surrogate
    from .surrogate.model import FAMILIES

    cfg = _load(args)
    changes: dict[str, object] = {}
    if args.workers is not None:
        if args.workers < 0:
            raise KneeContactError(f"--workers {args.workers}: expected 0 (all cores) or a positive count")
        changes["workers"] = args.workers
    if args.scheduler is not None:
        if not re.fullmatch(r"(tcp|tls|inproc|ws|wss)://\S+", args.scheduler):
            raise KneeContactError(f"--scheduler {args.scheduler!r}: expected an address such as tcp://HOST:PORT")
        changes["scheduler"] = args.scheduler
    section = MODEL_SECTIONS[args.dof][-1]  # the DOF's design section: --design sets its design
    for sec, keys in (("surrogate", changes), (section, {"design": args.design} if args.design else {})):
        if keys:
            part = dataclasses.replace(getattr(cfg, sec), **keys)
            part.validate(sec)
            cfg = dataclasses.replace(cfg, **{sec: part})
    log = (lambda m: None) if args.json else (lambda m: print(m, file=sys.stderr))
    if args.range_from:
        cfg = _ranges_from(args.range_from, cfg, args.dof, log)
    rep = build_surrogate(cfg, Path(args.out), dof=args.dof, rebuild=args.rebuild, progress=_progress(args), log=log)
    what = "six-DOF surrogate model" if args.dof == 6 else "surrogate model"
    lines = [f"{what} in {rep['model_dir']}" + (" (reused: config unchanged)" if rep["reused"] else "")]
    if rep.get("design_analyses", rep.get("static_analyses")):
        fails = f", {len(rep['failed_fits'])} failed fits" if "failed_fits" in rep else ""
        lines.append(f"  {rep.get('design', 'lhs')} design: {rep['static_analyses']} static analyses computed, "
                     f"{rep.get('resumed_analyses', 0)} resumed{fails}, built in {rep['wall_s']:.1f} s")
        if rep.get("adaptive"):
            discarded = ("" if args.dof == 6
                         else f" ({rep.get('discarded_analyses', 0)} of a cancelled batch discarded)")
            lines.append(f"  adaptive: stopped by {rep['adaptive']['stopped_by']} after {rep['design_analyses']} "
                         f"analyses{discarded}; learning curve in {Path(rep['model_dir']) / 'learning_curve.png'}")
        for name, h in rep.get("holdout", {}).items():
            if not isinstance(h, dict):
                continue
            if args.dof == 6:
                if name not in FAMILIES:  # the Kriging family's per condyle, repeated under its name
                    continue
                per = ", ".join(f"{nm} {v['fy_rel_rms'] * 100:.2f} %" for nm, v in h.items() if isinstance(v, dict))
                lines.append(f"  hold-out {name:>11}: F_y rel RMS {per}")
            else:
                lines.append(f"  hold-out {name:>11}: F_y rel RMS {h['fy_rel_rms'] * 100:.2f} %, "
                             f"F_x rel RMS {h['fx_rel_rms'] * 100:.2f} %")
    _emit(args, rep, "\n".join(lines))


def _ranges_from(run: str, cfg, dof: int, log):
    """``cfg`` with the design ranges of the run's bag ``run`` (placement.ranges_from_run)."""
    from .bag import read_run
    from .placement import ranges_from_run, with_ranges

    ranges = ranges_from_run(read_run(run))
    section = "surrogate6" if dof == 6 else "surrogate"
    if section not in ranges:
        raise KneeContactError(f"--range-from {run}: a planar run has no z_t, adduction or rotation; "
                               f"--dof 6 needs a six-DOF run (simulate --dof 6)")
    log(f"design ranges from {run}: " + ", ".join(f"{k} {v}" for k, v in ranges[section].items()))
    return with_ranges(cfg, {section: ranges[section]})


def cmd_import_implant(args: argparse.Namespace) -> None:
    from .config import load_config
    from .placement import implant_config, pilot_ranges, place_implant, plot_placement, read_mesh, write_config

    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise KneeContactError(f"--out {out}: expected a .yaml file to write")
    paths = [Path(args.femur).expanduser(), Path(args.insert).expanduser()]
    femur, units = read_mesh(paths[0], args.units, "femoral")
    insert, units_t = read_mesh(paths[1], args.units, "tibial")
    if units_t != units:
        raise KneeContactError(f"the femoral mesh reads as {units} and the insert as {units_t} (by their sizes): "
                               f"geometry.mesh_units is one for both; pass --units mm or --units m")
    placement = place_implant(femur, insert)
    data = implant_config(placement, paths[0], paths[1], units, out)
    notes = placement.notes
    write_config(data, notes, out)
    ranges: dict[str, Any] = {}
    if not args.no_pilot:
        ranges = pilot_ranges(load_config(out), notes)
        for sec, keys in ranges.items():
            data.setdefault(sec, {}).update(keys)
        write_config(data, notes, out)
    figure = out.with_name("implant.png")
    plot_placement(placement, figure)
    obj = {"config": str(out), "figure": str(figure), "units": units, **placement.summary(), "design_ranges": ranges}
    text = [f"wrote {out} and {figure}",
            f"  femoral origin (mesh, mm): {list(placement.femoral_frame.origin_mm)}; flexion axis from the posterior "
            f"arcs R {', '.join(f'{a.radius * 1e3:.2f}' for a in placement.arcs)} mm",
            f"  insert origin (mesh, mm): {list(placement.tibial_frame.origin_mm)}; regions "
            + "; ".join(f"{k} x {v['x_mm']} z {v['z_mm']} mm" for k, v in placement.regions.items())]
    text += [f"  design ranges {sec}: {keys}" for sec, keys in ranges.items()]
    text += [f"  note: {n}" for n in notes]
    _emit(args, obj, "\n".join(text))


def _progress(args: argparse.Namespace) -> bool:
    """Progress bars on stderr: only on a terminal, never in --json runs (or logs, pipes)."""
    return not args.no_progress and not args.json and sys.stderr.isatty()


def cmd_static(args: argparse.Namespace) -> None:
    from .ef import ef_model_from_config
    from .static import static_analysis

    x = _finite("--x-mm", args.x_mm) * 1e-3
    zr = math.radians(_finite("--flexion-deg", args.flexion_deg))
    load = _finite("--load-n", args.load_n)
    z, ad, ro = _off_plane(args)
    cfg = _load(args)
    model = ef_model_from_config(cfg)
    t0 = time.perf_counter()
    held = model.at(z, ad, ro)  # the other five coordinates as given; y_t is solved for
    (res,) = static_analysis(held, x, zr, [load])
    wall = time.perf_counter() - t0
    w = held.wrench(x, res.y, zr)
    obj = {**res.to_dict(), "z_t": z, "adduction": ad, "rotation": ro, "force": w.force.tolist(),
           "moment": w.moment.tolist(), "regions": {k: r.to_dict() for k, r in w.regions.items()}, "wall_s": wall}
    six = ""
    if (z, ad, ro) != (0.0, 0.0, 0.0):
        six = f", z_t = {args.z_mm:g} mm, adduction = {args.adduction_deg:g} deg, rotation = {args.rotation_deg:g} deg"
    shares = ", ".join(f"{k} {r.force[1]:.1f} N" for k, r in w.regions.items())
    text = (f"static analysis at x_t = {args.x_mm:g} mm, flexion = {args.flexion_deg:g} deg{six}, load {load:g} N\n"
            f"  y_t = {res.y * 1e3:.6f} mm   F_x = {res.fx:.3f} N   F_y = {res.fy:.6f} N   "
            f"M_z = {res.mz:.4f} N*m\n  F_y by region: {shares}\n"
            f"  {res.evaluations} EF evaluations, {wall * 1e3:.1f} ms")
    text = "\n".join([text, *_edge_warnings(w.regions, model.contact)])
    _emit(args, obj, text)


def cmd_simulate(args: argparse.Namespace) -> None:
    import dataclasses

    from .backends import insert_width, make_backend, run_gait
    from .bag import check_new_bag, write_trajectory
    from .dynamics import simulation
    from .gait import parse_columns_flag
    from .progress import CycleProgress
    from .scene import check_marker_rate

    _default_backend(args)
    cfg = _load(args)
    if args.gait_close:
        cfg = dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, gait_close=args.gait_close))
    if args.gait_columns is not None:
        cfg = dataclasses.replace(cfg, dynamics=dataclasses.replace(
            cfg.dynamics, gait_columns=parse_columns_flag(args.gait_columns)))
    model_dofs = None  # 3 or 6: the surrogate model's, read once
    if args.model and args.backend != "ef":
        from .surrogate.files import model_dof

        model_dofs = model_dof(args.model)
        if args.dof is None and model_dofs == 6:
            args.dof = 6  # a six-DOF model runs the cycle it was built for; --dof 3 its planar restriction
    if args.dof:
        cfg = cfg.with_dof(args.dof)
    if args.control:
        cfg = dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, control=args.control))
    if cfg.dynamics.dof == 6 and args.backend != "ef":
        if not args.model:
            raise KneeContactError(f"--backend {args.backend} needs --model DIR (make one with build-surrogate)")
        if model_dofs != 6:
            raise KneeContactError(f"--backend {args.backend}: the model in {args.model} is planar; a six-DOF "
                                   "cycle (--dof 6) needs --backend ef or a six-DOF model (build-surrogate --dof 6)")
    out = Path(args.out)
    check_marker_rate(args.markers_hz, "--markers-hz")
    check_new_bag(out, make_parents=True)  # before the run, not after it
    backend = make_backend(cfg, args.backend, args.model)
    gait = run_gait(cfg, args.gait, args.gait_loads)
    if gait.note:
        print(f"knee-contact: note: {gait.note}", file=sys.stderr)
    sim = simulation(backend, gait, cfg.dynamics, lambda: insert_width(cfg))
    with CycleProgress(sim, gait.period, _progress(args), desc=f"{args.backend} cycle"):
        traj = sim.run()
    info = {**traj.info, "config": cfg.to_dict(), "config_hash": cfg.hash(), "model_dir": args.model}
    scene = None
    if not args.no_scene:  # after the integration, from its output: the run is unchanged
        from .scene import scene_messages

        scene = scene_messages(traj, cfg, args.markers_hz)
    wear = None
    if args.wear:
        from .bag import wear_message
        from .wear import run_summary

        try:
            wear = run_summary(backend, traj, cfg)
        except KneeContactError as e:  # the run is recorded all the same
            print(f"knee-contact: warning: wear not computed: {e}", file=sys.stderr)
    if wear is not None:
        scene = sorted([*(scene or []), wear_message(wear, float(traj.t[-1]))], key=lambda m: m[2])
    counts = write_trajectory(out, traj, info, scene)
    keys = ("backend", "control", "cpu_s", "wall_s", "force_evaluations", "rhs_calls", "jacobian_calls", "solver",
            "solver_status", "solver_message", "samples", "in_domain", "in_domain_fraction", "edge_contact",
            "edge_contact_fraction", "edge_contact_regions", "edge_contact_basis", "model_hash")
    obj = {**{k: traj.info.get(k) for k in keys}, "bag": str(out), "messages": counts, "gait_note": gait.note,
           "x_range": [float(traj.x.min()), float(traj.x.max())],
           "y_range": [float(traj.y.min()), float(traj.y.max())], "dof": traj.dof}
    if traj.dof == 6:
        obj.update(_six_dof_summary(traj))
    if wear is not None:
        obj["wear"] = wear
    if traj.info.get("control") == "displacement":  # the machine's outputs (on /knee/applied_wrench)
        obj["ap_force_range"] = [float(traj.applied_fx.min()), float(traj.applied_fx.max())]
        if traj.dof == 6:
            obj["ie_torque_range"] = [float(traj.applied_ie.min()), float(traj.applied_ie.max())]
    text = (f"{args.backend}: one cycle in {traj.info['cpu_s']:.3f} s CPU ({traj.info['force_evaluations']} force "
            f"evaluations, solver {traj.info['solver']} status {traj.info['solver_status']}), {len(traj.t)} samples"
            f"{'' if traj.info['in_domain'] else ', LEFT the surrogate domain'} -> {out}")
    if wear is not None:
        text += (f"\n  wear ({cfg.wear.law}, k = {cfg.wear.k_mm3_per_nm:g} mm^3/(N m)): "
                 f"{wear['volume_mm3_per_mc']:.4g} mm^3 per million cycles, deepest "
                 f"{wear['max_depth_mm_per_mc']:.4g} mm/Mc")
    if traj.info.get("edge_contact"):
        frac = traj.info["edge_contact_fraction"]
        per = ", ".join(f"{nm} {v:.1%}" for nm, v in traj.info["edge_contact_regions"].items() if v > 0)
        print(f"knee-contact: warning: edge contact in {frac:.1%} of the samples{f' ({per})' if per else ''}: "
              f"{traj.info['edge_contact_basis']}", file=sys.stderr)
    _emit(args, obj, text)


def _six_dof_summary(traj) -> dict[str, Any]:
    """Ranges of the off-plane coordinates and the medial share of the axial load over stance."""
    from .compare import medial_share

    out: dict[str, Any] = {f"{k}_range": [float(getattr(traj, k).min()), float(getattr(traj, k).max())]
                           for k in ("z_t", "adduction", "rotation")}
    out["medial_share_stance"] = medial_share(traj)
    return out


def _steps_flag(text: str) -> tuple[float, ...]:
    try:
        steps = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise KneeContactError(f"--step-mc {text!r}: expected numbers separated by commas, e.g. 0.5 or "
                               "0.1,0.4,0.5") from None
    if not all(math.isfinite(v) and v > 0 for v in steps):
        raise KneeContactError(f"--step-mc {text!r}: expected positive steps in million cycles")
    return steps


def cmd_wear(args: argparse.Namespace) -> None:
    import dataclasses

    from .bag import read_run
    from .contact_maps import config_of_run
    from .wear import analyse_run

    user = _load(args)
    run = read_run(args.run)
    # The insert and the cycle are the run's; the wear law is this configuration's.
    cfg = dataclasses.replace(config_of_run(run, user if args.config else None), wear=user.wear)
    to_mc = steps = None
    if args.to_mc is not None or args.step_mc is not None:
        to_mc = _finite("--to-mc", args.to_mc) if args.to_mc is not None else cfg.wear.to_mc
        if to_mc <= 0:
            raise KneeContactError(f"--to-mc {to_mc}: expected a positive number of million cycles")
        steps = _steps_flag(args.step_mc) if args.step_mc is not None else cfg.wear.step_mc
    obj = analyse_run(run, cfg, Path(args.out), to_mc, steps, args.gait, _progress(args), label=str(args.run))
    lines = [f"wear of {args.run} ({obj['backend']} run, {cfg.wear.law}, k = {cfg.wear.k_mm3_per_nm:g} mm^3/(N m)): "
             f"{obj['volume_mm3_per_mc']:.4g} mm^3 per million cycles, deepest {obj['max_depth_mm_per_mc']:.4g} mm/Mc"]
    lines += [f"  {nm}: {r['volume_mm3_per_mc']:.4g} mm^3/Mc, deepest {r['max_depth_mm_per_mc']:.4g} mm/Mc"
              for nm, r in obj["regions"].items()]
    if to_mc is not None:
        lines.append(f"  surface evolved to {to_mc:g} Mc: {obj['volume_mm3']:.4g} mm^3, deepest "
                     f"{obj['max_depth_mm']:.4g} mm -> {obj['wear_state']}")
    lines.append(f"  figures: {obj['files']['wear_map.png']}, {obj['files']['wear_cycles.png']}")
    _emit(args, obj, "\n".join(lines))


def cmd_study(args: argparse.Namespace) -> None:
    from .study import load_spec, run_study

    spec = load_spec(args.spec)
    if args.workers is not None and args.workers < 0:
        raise KneeContactError(f"--workers {args.workers}: expected 0 (all cores) or more")
    res = run_study(spec, Path(args.out), workers=args.workers, scheduler=args.scheduler, fresh=args.fresh,
                    progress=_progress(args), log=lambda s: print(f"knee-contact: {s}", file=sys.stderr))
    lines = [f"study {args.spec}: {res['cycles']} cycles ({res['computed']} computed, {res['resumed']} resumed, "
             f"{res['failed']} failed) on {res['workers']} worker(s) in {res['wall_s']:.1f} s -> {args.out}"]
    for k, v in res["outputs"].items():
        lines.append(f"  {k:>24}: {v['p5']:.5g} / {v['p50']:.5g} / {v['p95']:.5g} (5/50/95 %)")
    if "ef_check" in res:
        diffs = res["ef_check"]["envelope_rms_diff"]
        lines.append(f"  EF check on {res['ef_check']['samples']} samples, envelopes' RMS differences (worst "
                     "percentile, SI): " + ", ".join(f"{nm} {max(d.values()):.3g}" for nm, d in diffs.items()))
    _emit(args, res, "\n".join(lines))


def cmd_compare(args: argparse.Namespace) -> None:
    from .compare import compare

    res = compare(args.ref_bag, args.bags, args.out, cfg=_load(args) if args.config else None)
    lines = [f"reference {res['reference']} ({res['reference_backend']}, {res['reference_cpu_s']:.3f} s CPU)",
             f"  {'backend':>12} {'RMS x_t um':>11} {'RMS y_t um':>11} {'RMS F_x N':>10} {'RMS F_y N':>10} "
             f"{'CPU ratio':>10}"]
    for r in res["runs"]:
        ratio = f"{r['cpu_ratio']:.1f}" if r["cpu_ratio"] else "n/a"
        lines.append(f"  {r['backend']:>12} {r['rms']['x_t'] * 1e6:11.3f} {r['rms']['y_t'] * 1e6:11.3f} "
                     f"{r['rms']['fx']:10.3f} {r['rms']['fy']:10.3f} {ratio:>10}")
    lines.append(f"  figure: {res['figure']}")
    figs = res.get("contact_figures") or {}
    if figs:
        lines.append(f"  contact: {figs['pressure_maps']}, {figs['contact_paths']}")
    _emit(args, res, "\n".join(lines))


def cmd_recover(args: argparse.Namespace) -> None:
    from .bag import recover

    res = recover(args.bag, args.out)
    text = (f"recovered {sum(res['messages'].values())} messages into {res['recovered']}: {res['messages']}"
            + (" (the damaged file's unfinished tail was skipped)" if res["truncated_tail"] else ""))
    _emit(args, res, text)


def cmd_export(args: argparse.Namespace) -> None:
    from .geometry import export_meshes, load_implant

    cfg = _load(args)
    implant = load_implant(cfg.geometry, Path(cfg.source).parent if cfg.source else None)
    out = Path(args.out)
    try:
        paths = export_meshes(implant, out)
    except OSError as e:
        raise KneeContactError(f"cannot write to '{out}': {e.strerror or e}") from None
    obj = {"implant": implant.name, "files": [str(p) for p in paths]}
    _emit(args, obj, "\n".join(f"wrote {p}" for p in paths))


def cmd_export_sto(args: argparse.Namespace) -> None:
    from .opensim_io import export_opensim

    res = export_opensim(args.bag, args.out, args.femur_body, args.tibia_body)
    _emit(args, res, f"{res['rows']} rows of {res['bag']}:\n" + "\n".join(f"wrote {p}" for p in res["files"].values()))


def cmd_demo(args: argparse.Namespace) -> None:
    from .ros.orchestrate import BACKENDS, MODES, run_demo

    cfg = _load(args)
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    bad = [b for b in backends if b not in BACKENDS]
    if bad or not backends:
        raise KneeContactError(f"--backends {args.backends!r}: expected a comma-separated subset of "
                               f"{', '.join(BACKENDS)}")
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if not modes or any(m not in MODES for m in modes) or len(set(modes)) != len(modes):
        raise KneeContactError(f"--modes {args.modes!r}: expected a comma-separated subset of {', '.join(MODES)}")
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    res = run_demo(cfg, args.config, Path(args.out) if args.out else None,
                   Path(args.model) if args.model else None, backends, say=say, modes=modes,
                   six_dof=not args.no_six_dof, model6_dir=Path(args.model6) if args.model6 else None)
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    else:
        print(Path(res["out"], "report.md").read_text())


def cmd_replay(args: argparse.Namespace) -> None:
    cfg = _load(args)
    try:
        from .ros.replay_node import parse_topics, replay
    except ImportError as e:
        raise KneeContactError(f"replay needs ROS 2 (rclpy): {e}") from None
    res = replay(args.bag, args.rate, args.wait_subscribers, parse_topics(args.wait_topics),
                 cfg.ros.startup_timeout_s)
    text = (f"replayed {res['bag']}: " + ", ".join(f"{t} {n}" for t, n in res["published"].items())
            + ("" if res["acknowledged"] else " (not every message was acknowledged)")
            + "".join(f"; not replayed: {t} ({m} is not available in this ROS 2 environment)"
                      for t, m in res.get("skipped", {}).items()))
    _emit(args, res, text)


def cmd_config(args: argparse.Namespace) -> None:
    import yaml

    cfg = _load(args)
    d = cfg.to_dict()
    _emit(args, {"config": d, "hash": cfg.hash()}, yaml.safe_dump(d, sort_keys=False).rstrip())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except KneeContactError as e:
        print(f"knee-contact: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 2)  # 2, or a node's own status (replay: 5, no subscribers)
    except KeyboardInterrupt:
        print("knee-contact: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
