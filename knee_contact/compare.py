"""Comparison of gait runs against a reference run (EF): table and figure.

``compare(ref, runs, out)`` reads the bags, puts every run on the reference's time grid,
and reports RMS and max differences of x_t, y_t (m), F_x, F_y (N) and the CPU time ratio
(reference CPU / run CPU). It writes ``comparison.json`` and ``comparison.png``: AP and SI
translation, F_x and F_y over the cycle for every run (as in the paper's Fig. 3), and the
differences to the reference. Six-DOF runs with both condyles' loads are compared on
``KEYS[6]`` too (off-plane coordinates, moments, medial and lateral F_y), and their figure
shows the six coordinates and the condyles' axial forces instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .bag import BagError, read_run
from .config import Config
from .contact_maps import contact_figures
from .trajectory import Trajectory

# The compared series by DOF; six-DOF runs add the off-plane coordinates (m, rad), the condyles'
# axial forces (N) and the moments (N*m).
KEYS = {3: ("x_t", "y_t", "fx", "fy"),
        6: ("x_t", "y_t", "z_t", "adduction", "rotation", "fx", "fy", "fz", "medial_fy", "lateral_fy",
            "mx", "my", "mz")}
STANCE = 0.6  # fraction of the cycle in stance (heel strike at 0)


def _series(r: Trajectory, key: str) -> np.ndarray:
    if key in ("x_t", "y_t", "fx", "fy", "mz"):
        return {"x_t": r.x, "y_t": r.y, "fx": r.fx, "fy": r.fy, "mz": r.mz}[key]
    if key.endswith("_fy"):
        return r.regions[key[:-3]][:, 1]
    return getattr(r, key)


def medial_share(run: Trajectory, stance: float = STANCE) -> float | None:
    """The medial condyle's share of the axial contact load over stance (first ``stance`` of the
    cycle): sum of medial F_y over sum of medial plus lateral F_y. None without regions."""
    if not run.regions or "medial" not in run.regions or "lateral" not in run.regions:
        return None
    period = run.t[-1] - run.t[0] or 1.0
    sel = (run.t - run.t[0]) <= stance * period
    med, lat = run.regions["medial"][sel, 1].sum(), run.regions["lateral"][sel, 1].sum()
    return float(med / (med + lat)) if med + lat > 0 else None


def _dof(ref: Trajectory, run: Trajectory) -> int:
    """The DOF two runs are compared in: six where both have them and both condyles' loads."""
    if ref.dof == 6 and run.dof == 6 and ref.regions and run.regions and \
            {"medial", "lateral"} <= set(ref.regions) & set(run.regions):
        return 6
    return 3


def compare_records(ref: Trajectory, run: Trajectory) -> dict[str, Any]:
    if ref.t[0] > run.t[-1] or run.t[0] > ref.t[-1]:
        raise BagError("runs do not overlap in time")
    rms, mx = {}, {}
    dof = _dof(ref, run)
    keys = KEYS[dof]
    for k in keys:
        d = np.interp(ref.t, run.t, _series(run, k)) - _series(ref, k)
        rms[k] = float(np.sqrt(np.mean(d**2)))
        mx[k] = float(np.max(np.abs(d)))
    ref_cpu, run_cpu = ref.info.get("cpu_s"), run.info.get("cpu_s")
    ratio = float(ref_cpu / run_cpu) if ref_cpu and run_cpu else None
    out = {"rms": rms, "max": mx, "cpu_ratio": ratio,
           "peak_abs": {k: float(np.max(np.abs(_series(ref, k)))) for k in keys}}
    if dof == 6:
        out["medial_share_stance"] = medial_share(run)
    return out


def compare(ref_bag: str | Path, bags: list[str | Path], out: str | Path | None = None,
            figure: bool = True, cfg: Config | None = None) -> dict[str, Any]:
    """Compare each bag with ``ref_bag``; writes comparison.json/.png to ``out`` if given.

    With ``figure`` also the contact pictures (:mod:`knee_contact.contact_maps`):
    pressure_maps.png, contact_paths.png and contact_figures.json, from the EF model of the
    configuration recorded in the reference bag (``cfg``: where its relative paths resolve,
    and the configuration of a bag that records none).
    """
    ref = read_run(ref_bag)
    runs = []
    records = []
    for b in bags:
        rec = read_run(b)
        records.append(rec)
        c = compare_records(ref, rec)
        runs.append({"bag": str(b), "backend": rec.info.get("backend", "?"), **c,
                     "cpu_s": rec.info.get("cpu_s"), "samples": len(rec.t),
                     "in_domain": rec.info.get("in_domain")})
    result = {"reference": str(ref_bag), "reference_backend": ref.info.get("backend", "?"),
              "reference_cpu_s": ref.info.get("cpu_s"), "reference_dof": ref.dof, "runs": runs}
    if ref.dof == 6:
        result["reference_medial_share_stance"] = medial_share(ref)
    if out is not None:
        out = Path(out)
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / "comparison.json").write_text(json.dumps(result, indent=2))
            if figure:
                plot(ref, records, out / "comparison.png")
                result["contact_figures"] = contact_figures(ref, records, out, cfg)
        except OSError as e:
            raise BagError(f"cannot write the comparison to '{out}': {e.strerror or e}") from None
        result["figure"] = str(out / "comparison.png") if figure else None
    return result


STYLES = {"ef": ("k", "-", 2.2), "kriging": ("tab:blue", "--", 1.5), "polyfourier": ("tab:orange", ":", 1.8)}


# The comparison figure by the reference's DOF: size, resolution and the panels over the cycle
# (series, scale, label); below them the differences to the reference (planar) or the medial and
# lateral axial contact forces (six DOF).
FIGURES: dict[int, dict[str, Any]] = {
    3: {"rows": 3, "size": (11, 9.5), "dpi": 110, "legend": 9,
        "panels": [("x_t", 1e3, "AP translation x_t (mm)"), ("y_t", 1e3, "SI translation y_t (mm)"),
                   ("fx", 1.0, "AP force F_x (N)"), ("fy", 1.0, "SI force F_y (N)")]},
    6: {"rows": 4, "size": (11, 12), "dpi": 100, "legend": 8,
        "panels": [("x_t", 1e3, "AP translation x_t (mm)"), ("y_t", 1e3, "SI translation y_t (mm)"),
                   ("z_t", 1e3, "ML translation z_t (mm, lateral +)"),
                   ("z_r", 180 / np.pi, "flexion (deg, prescribed)"),
                   ("adduction", 180 / np.pi, "adduction (deg, valgus +)"),
                   ("rotation", 180 / np.pi, "IE rotation (deg, femur internal +)")]},
}
IN_PLANE = ("x_t", "y_t", "z_r", "fx", "fy", "mz")  # the series a planar run has


def _style(rec: Trajectory, dof: int) -> tuple[str, str, float]:
    """A run's line: its backend's, or grey dashed for a run of fewer DOF than the figure."""
    if rec.dof < dof:
        return "0.55", "--", 1.4
    return STYLES.get(rec.info.get("backend", "?"), ("tab:green", "-.", 1.5))


def plot(ref: Trajectory, runs: list[Trajectory], path: Path) -> None:
    """The comparison figure (PNG) of runs of any DOF, its panels chosen by the reference's:
    planar, motions and loads over the cycle and the differences to the reference (as in the
    paper's Fig. 3); six DOF, the five free coordinates, flexion, and the medial and lateral
    axial contact forces over the cycle (planar runs shown in the plane, grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dof = ref.dof
    fig_spec = FIGURES[dof]
    fig, ax = plt.subplots(fig_spec["rows"], 2, figsize=fig_spec["size"], sharex=True)
    period = ref.t[-1] - ref.t[0] or 1.0
    pct = (ref.t - ref.t[0]) / period * 100
    for i, (key, scale, label) in enumerate(fig_spec["panels"]):
        a = ax[i // 2][i % 2]
        for rec in [ref, *runs]:
            if rec.dof < dof and key not in IN_PLANE:
                continue
            name = rec.info.get("backend", "?")
            c, ls, lw = _style(rec, dof)
            tp = (rec.t - rec.t[0]) / period * 100
            ref_tag = "reference" if rec is ref else ""
            tag = f"{name} ({rec.dof} DOF{', ' + ref_tag if ref_tag else ''})" if dof == 6 else \
                (f"{name} ({ref_tag})" if ref_tag else name)
            a.plot(tp, _series(rec, key) * scale, color=c, ls=ls, lw=lw, label=tag)
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0][0].legend(loc="best", fontsize=fig_spec["legend"])
    bottom = ax[fig_spec["rows"] - 1]
    if dof == 6:
        for j, part in enumerate(("medial", "lateral")):
            a = bottom[j]
            for rec in [ref, *runs]:
                if not rec.regions or part not in rec.regions:
                    continue
                c, ls, lw = _style(rec, dof)
                tp = (rec.t - rec.t[0]) / period * 100
                a.plot(tp, rec.regions[part][:, 1], color=c, ls=ls, lw=lw, label=rec.info.get("backend", "?"))
            a.plot(pct, ref.fy, color="0.6", lw=0.8, label="total (reference)")
            a.set_ylabel(f"{part} axial contact force F_y (N)")
        bottom[0].legend(loc="best", fontsize=fig_spec["legend"])
    else:
        for j, (key, scale, unit) in enumerate([("y_t", 1e6, "um"), ("fy", 1.0, "N")]):
            a = bottom[j]
            for rec in runs:
                c, ls, lw = _style(rec, dof)
                d = np.interp(ref.t, rec.t, _series(rec, key)) - _series(ref, key)
                a.plot(pct, d * scale, color=c, ls=ls, lw=lw, label=rec.info.get("backend", "?"))
            a.axhline(0, color="k", lw=0.8)
            a.set_ylabel(f"{key} difference to {ref.info.get('backend', 'reference')} ({unit})")
    for a in bottom:
        a.set_xlabel("gait cycle (%)")
        a.grid(alpha=0.3)
    cpu = [f"{r.info.get('backend', '?')} {r.info.get('cpu_s', float('nan')):.3g} s" for r in [ref, *runs]]
    share = medial_share(ref) if dof == 6 else None
    title = ("Knee-simulator cycle in six DOF" + (f": medial share of the axial load over stance "
                                                  f"{share * 100:.1f} %" if share is not None else "")
             if dof == 6 else "Gait cycle driven by the EF model and by its surrogates")
    fig.suptitle(title + "\nCPU: " + ", ".join(cpu))
    fig.tight_layout()
    fig.savefig(path, dpi=fig_spec["dpi"])
    plt.close(fig)
