"""Markdown tables of a demo's results (the dict written to demo.json): one renderer for the
demo's report.md and for the tables bench/report.py writes into the docs. A figure missing from
the dict (another version of the demo) is shown as "-", never invented."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

MISSING = "-"
NAMES = {"ef": "EF", "kriging": "Kriging", "polyfourier": "poly-Fourier"}  # backends as tables name them


def get(d: Any, path: str) -> Any:
    """d['a']['b'] for path 'a.b', or None when any step is missing."""
    for key in path.split("."):
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def fmt(v: Any, spec: str = ".3g", scale: float = 1.0, suffix: str = "") -> str:
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
        return MISSING
    return f"{v * scale:{spec}}{suffix}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def demo_table(demo: dict) -> str:
    """The demo table of the README and docs/benchmarks.md, from out/demo-*/demo.json."""
    cmp_runs = {Path(r.get("bag", "")).name: r for r in get(demo, "comparison.runs") or []}
    all_runs = demo.get("runs", {})
    ef_cpu = get(all_runs, "ef.vs_in_process.in_process_cpu_s")
    rows = []
    for b, r in all_runs.items():
        inproc = get(r, "vs_in_process.in_process_cpu_s")
        c = cmp_runs.get(b)
        if c:
            acc = [fmt(get(c, "rms.x_t"), "#.3g", 1e6), fmt(get(c, "rms.y_t"), "#.3g", 1e6),
                   fmt(get(c, "rms.fx"), "#.3g"), fmt(get(c, "rms.fy"), "#.3g"), fmt(get(c, "max.fy"), "#.3g")]
        else:
            acc = [MISSING] * 5
        ratio = f"{ef_cpu / inproc:.0f}x" if b != "ef" and ef_cpu and inproc else MISSING
        rows.append(["EF (reference)" if b == "ef" else NAMES.get(b, b), *acc, fmt(inproc, ".3g"), ratio])
    return table(["backend", "RMS x_t (um)", "RMS y_t (um)", "RMS F_x (N)", "RMS F_y (N)", "max F_y (N)",
                  "CPU of one cycle, in process (s)", "EF / backend CPU"], rows)


def demo_modes_table(demo: dict) -> str:
    """The demo's integration wall / CPU per backend in process and in each contact mode."""
    all_runs = demo.get("runs", {})
    modes = demo.get("modes") or ["model", "service"]
    rows, walls = [], {}
    for b, r in all_runs.items():
        w = {"in process": get(r, "vs_in_process.in_process_wall_s")}
        row = [f"{fmt(w['in process'], '.3g')} / {fmt(get(r, 'vs_in_process.in_process_cpu_s'), '.3g')}"]
        for m in modes:
            w[m] = get(r, f"modes.{m}.integration_wall_s")
            calls = get(r, f"modes.{m}.service_calls")
            row.append(f"{fmt(w[m], '.3g')} / {fmt(get(r, f'modes.{m}.cpu_s'), '.3g')}"
                       + (f" ({calls} calls)" if calls else ""))
        walls[b] = w
        rows.append([NAMES.get(b, b), *row])
    for b in all_runs:
        if b != "ef" and "ef" in walls:
            rows.append([f"EF / {NAMES.get(b, b)}", *(
                f"{walls['ef'][k] / walls[b][k]:.0f}x" if walls["ef"][k] and walls[b][k] else MISSING
                for k in ("in process", *modes))])
    return table(["integration wall / CPU (s)", "in process", *(f"ROS, {m} mode" for m in modes)], rows)


def demo_ros_table(demo: dict) -> str:
    """The demo's runs over ROS: messages published and recorded, and the trajectory against in process."""
    rows = []
    named = [(b, r) for b, r in demo.get("runs", {}).items()]
    if demo.get("six_dof"):
        named.append(("ef_6dof", demo["six_dof"]))
        named += [(f"{b}_6dof", r) for b, r in (demo["six_dof"].get("surrogates") or {}).items()]
    for b, r in named:
        for mode, m in (r.get("modes") or {}).items():
            pub, rec = m.get("published") or {}, m.get("recorded") or {}
            counts = sorted({f"{pub.get(t)} / {rec.get(t)}" for t in pub}) or [MISSING]
            rms = get(m, "vs_in_process.rms") or get(r, "vs_in_process.rms") or {}
            coords = [k for k in ("x_t", "y_t", "z_t") if k in rms]
            rows.append([b, mode, str(len(pub)), ", ".join(counts),
                         ", ".join(f"{k} {fmt(rms[k], '.4f', 1e6)}" for k in coords) or MISSING])
    return table(["run", "contact mode", "topics", "published / recorded per topic",
                  "RMS difference to the in-process run (um)"], rows)


def demo_six_table(demo: dict) -> str:
    """The demo's knee-simulator cycle in six DOF (EF over ROS, model mode)."""
    six = demo.get("six_dof") or {}

    def rng(key: str, scale: float, spec: str) -> str:
        v = get(six, f"ranges.{key}")
        return f"{fmt(v[0], spec, scale)}..{fmt(v[1], spec, scale)}" if isinstance(v, list) and len(v) == 2 else MISSING

    deg = math.degrees(1.0)
    return table(["medial share of the axial load over stance", "z_t (mm)", "adduction (deg)", "rotation (deg)",
                  "CPU in process / over ROS (s)"],
                 [[fmt(get(six, "medial_share_stance"), ".1f", 100, " %"), rng("z_t", 1e3, ".2f"),
                   rng("adduction", deg, ".2f"), rng("rotation", deg, ".1f"),
                   f"{fmt(get(six, 'vs_in_process.in_process_cpu_s'), '.3g')} / {fmt(get(six, 'cpu_s'), '.3g')}"]])


def demo_six_sur_table(demo: dict) -> str:
    """The demo's six-DOF surrogates over ROS (model mode) against its six-DOF EF run."""
    six = demo.get("six_dof") or {}
    ef_cpu = get(six, "vs_in_process.in_process_cpu_s")
    deg = math.degrees(1.0)
    rows = []
    for b, sr in (six.get("surrogates") or {}).items():
        r = get(sr, "vs_ef.rms") or {}
        own = sr.get("vs_in_process") or {}
        cpu = own.get("in_process_cpu_s")
        hold = sr.get("holdout_fy_rel_rms") or {}
        wall, iwall = sr.get("integration_wall_s"), own.get("in_process_wall_s")
        rows.append([NAMES.get(b, b), fmt(r.get("x_t"), ".2f", 1e6), fmt(r.get("y_t"), ".3f", 1e6),
                     fmt(r.get("z_t"), ".2f", 1e6), fmt(r.get("adduction"), ".4f", deg),
                     fmt(r.get("rotation"), ".4f", deg),
                     f"{fmt(r.get('medial_fy'), '.2f')} / {fmt(r.get('lateral_fy'), '.2f')}",
                     " / ".join(fmt(r.get(k), ".3f") for k in ("mx", "my", "mz")),
                     ", ".join(f"{nm} {fmt(v, '.2f', 100)}" for nm, v in hold.items()) or MISSING,
                     fmt(cpu, ".3g"), fmt(ef_cpu / cpu if ef_cpu and cpu else None, ".0f", suffix="x"),
                     fmt(wall / iwall if wall and iwall else None, ".2f", suffix="x"),
                     f"{fmt(sr.get('wear_volume_mm3_per_mc'), '.3g')} "
                     f"({fmt(sr.get('wear_volume_rel_diff'), '+.2f', 100)} %)"])
    return table(["backend", "RMS x_t (um)", "RMS y_t (um)", "RMS z_t (um)", "RMS adduction (deg)",
                  "RMS rotation (deg)", "RMS F_y medial / lateral (N)", "RMS moments x / y / z (N m)",
                  "hold-out F_y (%)", "CPU of one cycle, in process (s)",
                  "EF / backend CPU", "ROS / in-process wall", "wear (mm³/Mc, against the EF's)"], rows)


