"""Comparison of gait runs against a reference run (EF): table and figure.

``compare(ref, runs, out)`` reads the bags, puts every run on the reference's time grid,
and reports RMS and max differences of x_t, y_t (m), F_x, F_y (N) and the CPU time ratio
(reference CPU / run CPU). It writes ``comparison.json`` and ``comparison.png``: AP and SI
translation, F_x and F_y over the cycle for every run (as in the paper's Fig. 3), and the
differences to the reference.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .bag import BagError, read_run
from .config import Config
from .contact_maps import contact_figures
from .dynamics import Trajectory

KEYS = ("x_t", "y_t", "fx", "fy")


def _series(r: Trajectory, key: str) -> np.ndarray:
    return {"x_t": r.x, "y_t": r.y, "fx": r.fx, "fy": r.fy}[key]


def compare_records(ref: Trajectory, run: Trajectory) -> dict[str, Any]:
    if ref.t[0] > run.t[-1] or run.t[0] > ref.t[-1]:
        raise BagError("runs do not overlap in time")
    rms, mx = {}, {}
    for k in KEYS:
        d = np.interp(ref.t, run.t, _series(run, k)) - _series(ref, k)
        rms[k] = float(np.sqrt(np.mean(d**2)))
        mx[k] = float(np.max(np.abs(d)))
    ref_cpu, run_cpu = ref.info.get("cpu_s"), run.info.get("cpu_s")
    ratio = float(ref_cpu / run_cpu) if ref_cpu and run_cpu else None
    return {"rms": rms, "max": mx, "cpu_ratio": ratio,
            "peak_abs": {k: float(np.max(np.abs(_series(ref, k)))) for k in KEYS}}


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
              "reference_cpu_s": ref.info.get("cpu_s"), "runs": runs}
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


def plot(ref: Trajectory, runs: list[Trajectory], path: Path) -> None:
    """The comparison figure (PNG): motions and loads over the cycle, and differences."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 2, figsize=(11, 9.5), sharex=True)
    period = ref.t[-1] - ref.t[0] or 1.0
    pct = (ref.t - ref.t[0]) / period * 100
    panels = [("x_t", 1e3, "AP translation x_t (mm)"), ("y_t", 1e3, "SI translation y_t (mm)"),
              ("fx", 1.0, "AP force F_x (N)"), ("fy", 1.0, "SI force F_y (N)")]
    for i, (key, scale, label) in enumerate(panels):
        a = ax[i // 2][i % 2] if i < 2 else ax[1][i - 2]
        for rec in [ref, *runs]:
            name = rec.info.get("backend", "?")
            c, ls, lw = STYLES.get(name, ("tab:green", "-.", 1.5))
            tp = (rec.t - rec.t[0]) / period * 100
            tag = f"{name} (reference)" if rec is ref else name
            a.plot(tp, _series(rec, key) * scale, color=c, ls=ls, lw=lw, label=tag)
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0][0].legend(loc="best", fontsize=9)
    for j, (key, scale, unit) in enumerate([("y_t", 1e6, "um"), ("fy", 1.0, "N")]):
        a = ax[2][j]
        for rec in runs:
            name = rec.info.get("backend", "?")
            c, ls, lw = STYLES.get(name, ("tab:green", "-.", 1.5))
            d = np.interp(ref.t, rec.t, _series(rec, key)) - _series(ref, key)
            a.plot(pct, d * scale, color=c, ls=ls, lw=lw, label=name)
        a.axhline(0, color="k", lw=0.8)
        a.set_ylabel(f"{key} difference to {ref.info.get('backend', 'reference')} ({unit})")
        a.set_xlabel("gait cycle (%)")
        a.grid(alpha=0.3)
    cpu = [f"{r.info.get('backend', '?')} {r.info.get('cpu_s', float('nan')):.3g} s" for r in [ref, *runs]]
    fig.suptitle("Gait cycle driven by the EF model and by its surrogates\nCPU: " + ", ".join(cpu))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
