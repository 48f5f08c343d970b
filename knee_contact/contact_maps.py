"""Pictures of the contact itself: EF pressure maps and centre-of-pressure paths.

``pressure_maps.png``: the EF pressure on each region's grid (the insert's medial and
lateral condyles) at the instant of peak axial contact load and at the phases
:data:`PHASES` of the cycle, with the insert outline, a colour bar in MPa, each region's
centre of pressure (x), contact area and peak pressure. The poses are those of the run;
a surrogate run has no pressures, so its map is the EF pressure at the surrogate run's
poses (the title says so): the figure still shows where the load goes.

``contact_paths.png``: each region's centre-of-pressure track over the cycle on the
insert outline, coloured by gait phase, for the reference run and every other run (EF
pressure at each run's poses), overlaid, with an enlarged view of each condyle.

The centre of pressure of a region is the pressure-weighted mean of its elements'
centroids (weights p_i A_i), projected on the insert's (x, z) plane: where the
resultant of the region's normal pressure acts. Coordinates in figures are mm, x
anterior (up), z lateral (right); the values in the JSON summary are SI.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, load_config
from .ef import EFModel
from .errors import ContactError
from .trajectory import Trajectory

PHASES = (0.0, 15.0, 30.0, 50.0, 65.0)  # % of the cycle, beside the peak-load instant
MPA = 1e-6
MM = 1e3


@dataclass(frozen=True)
class RegionMap:
    """One region's EF pressure grid at one pose. Grids are (nx, nz), Pa and m^2."""

    name: str
    x_edges: np.ndarray  # (nx + 1,) m
    z_edges: np.ndarray  # (nz + 1,) m
    pressure: np.ndarray  # (nx, nz) Pa, 0 out of contact
    in_contact: np.ndarray  # (nx, nz) bool
    contact_area: float  # m^2, as ContactLoads.regions[name].contact_area
    peak_pressure: float  # Pa
    cop: tuple[float, float] | None  # (x, z) m; None without contact


def config_of_run(run: Trajectory, cfg: Config | None = None) -> Config:
    """The configuration a run was made with (its run info), or ``cfg`` if it records none.

    ``cfg.source`` (the user's config file) is kept, so that relative mesh paths resolve
    as they did for the run.
    """
    rec = run.info.get("config")
    if not isinstance(rec, dict):
        return cfg or load_config()
    out = load_config(overrides=rec)
    return dataclasses.replace(out, source=cfg.source) if cfg is not None else out


def region_maps(model: EFModel, x: float, y: float, zr: float,
                off_plane: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[RegionMap]:
    """Each region's pressure grid, contact area, peak pressure and centre of pressure at the
    pose (x_t, y_t, z_r) with ``off_plane`` = (z_t, adduction, rotation) of a six-DOF run."""
    z, ad, ro = off_plane
    p, frac = model.pressures((x, y, z, zr, ad, ro))
    g = model.grid
    maps = []
    for r, (name, reg) in enumerate(model.contact.regions.items()):
        nx, nz = reg.cells
        sl = g.region_slice(r)
        pr = g.region_field(p, r)  # zero off the insert
        w = p[sl] * g.areas[sl]
        cop = None
        if w.sum() > 0:
            c = g.centroids[sl]
            cop = (float(np.dot(w, c[:, 0]) / w.sum()), float(np.dot(w, c[:, 2]) / w.sum()))
        maps.append(RegionMap(name, np.linspace(*reg.x_mm, nx + 1) / MM, np.linspace(*reg.z_mm, nz + 1) / MM,
                              pr, pr > 0, float(np.sum(g.areas[sl] * frac[sl])), float(pr.max()), cop))
    return maps


def _off_plane(run: Trajectory, i: int) -> tuple[float, float, float]:
    """(z_t, adduction, rotation) of sample i: zeros in a planar run."""
    if run.z_t is None:
        return (0.0, 0.0, 0.0)
    return (float(run.z_t[i]), float(run.adduction[i]), float(run.rotation[i]))


def insert_outline(cfg: Config) -> np.ndarray:
    """Closed outline (k, 2) of the insert seen from above, (x, z) in m: its mesh's convex hull."""
    from scipy.spatial import ConvexHull

    from .geometry import load_implant

    implant = load_implant(cfg.geometry, Path(cfg.source).parent if cfg.source else None)
    v = np.asarray(implant.meshes()[1].vertices)[:, [0, 2]]
    hull = ConvexHull(v)
    pts = v[hull.vertices]
    return np.vstack([pts, pts[:1]])


def map_instants(run: Trajectory, phases: tuple[float, ...] = PHASES) -> list[tuple[str, int]]:
    """(label, sample index): the peak axial contact load, then each phase (% of the cycle)."""
    period = run.t[-1] - run.t[0] or 1.0
    k = int(np.argmax(run.fy))
    out = [(f"peak axial load, {(run.t[k] - run.t[0]) / period * 100:.0f} % ({run.fy[k]:.0f} N)", k)]
    for ph in phases:
        i = int(np.argmin(np.abs(run.t - (run.t[0] + ph / 100 * period))))
        out.append((f"{ph:g} % of the cycle ({run.fy[i]:.0f} N)", i))
    return out


def pressure_summary(model: EFModel, run: Trajectory, instants: list[tuple[str, int]]) -> list[dict[str, Any]]:
    """What each panel shows, SI: instant, pose, per-region maps and their printed numbers."""
    panels = []
    for label, i in instants:
        x, y, zr = float(run.x[i]), float(run.y[i]), float(run.z_r[i])
        maps = region_maps(model, x, y, zr, _off_plane(run, i))
        panels.append({"label": label, "index": i, "t": float(run.t[i]), "pose": {"x_t": x, "y_t": y, "z_r": zr},
                       "peak_pressure": max(m.peak_pressure for m in maps),
                       "contact_area": sum(m.contact_area for m in maps), "maps": maps,
                       "text": {**{m.name: region_text(m) for m in maps},
                                "total": f"total: {sum(m.contact_area for m in maps) * 1e6:.1f} mm², peak "
                                         f"{max(m.peak_pressure for m in maps) * MPA:.2f} MPa"}})
    return panels


def region_text(m: RegionMap) -> str:
    """The numbers printed on a panel for one region."""
    return f"{m.name}: {m.contact_area * 1e6:.1f} mm², peak {m.peak_pressure * MPA:.2f} MPa"


def plot_pressure_maps(model: EFModel, run: Trajectory, outline: np.ndarray, path: Path,
                       phases: tuple[float, ...] = PHASES) -> list[dict[str, Any]]:
    """Write pressure_maps.png; returns the panels' summary (see :func:`pressure_summary`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = pressure_summary(model, run, map_instants(run, phases))
    vmax = max(p["peak_pressure"] for p in panels) * MPA or 1.0
    ncol = 3
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.8 * ncol + 1, 3.6 * nrow + 0.6), squeeze=False,
                             layout="constrained")
    cmap = matplotlib.colormaps["inferno"].with_extremes(bad="#e8e8e8")
    mesh = None
    for ax, panel in zip(axes.flat, panels, strict=False):
        ax.plot(outline[:, 1] * MM, outline[:, 0] * MM, color="k", lw=1.2)
        for m in panel["maps"]:
            img = np.ma.masked_where(~m.in_contact, m.pressure * MPA)
            mesh = ax.pcolormesh(m.z_edges * MM, m.x_edges * MM, img, cmap=cmap, vmin=0, vmax=vmax,
                                 shading="flat")
            ax.add_patch(matplotlib.patches.Rectangle((m.z_edges[0] * MM, m.x_edges[0] * MM),
                                                      (m.z_edges[-1] - m.z_edges[0]) * MM,
                                                      (m.x_edges[-1] - m.x_edges[0]) * MM, fill=False,
                                                      ec="0.6", lw=0.6, ls=":"))
            if m.cop is not None:
                ax.plot(m.cop[1] * MM, m.cop[0] * MM, marker="x", color="cyan", ms=6, mew=1.5)
        ax.text(0.02, 0.02, "\n".join(panel["text"].values()), transform=ax.transAxes, fontsize=7.5,
                va="bottom", bbox=dict(fc="white", ec="none", alpha=0.8))
        ax.set_title(f"{panel['label']}\nflexion {np.degrees(panel['pose']['z_r']):.1f} deg", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("z (mm, lateral +)")
        ax.set_ylabel("x (mm, anterior +)")
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    if mesh is not None:
        fig.colorbar(mesh, ax=axes, shrink=0.8, label="EF contact pressure (MPa)")
    backend = run.info.get("backend", "?")
    src = "EF run" if backend == "ef" else f"EF pressure at the {backend} run's poses (a surrogate has no pressures)"
    fig.suptitle(f"Contact pressure on the insert: {src}; x = centre of pressure")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return panels


def cop_tracks(model: EFModel, run: Trajectory, samples: int = 201) -> dict[str, Any]:
    """Each region's centre of pressure over the cycle (EF pressure at the run's poses).

    Evaluated at ``samples`` instants evenly spread over the run; a region out of contact
    (or a pose the EF model refuses) has NaN there. Returns ``phase`` (%) and per region ``x``, ``z`` (m).
    """
    idx = np.unique(np.linspace(0, len(run.t) - 1, min(samples, len(run.t))).round().astype(int))
    period = run.t[-1] - run.t[0] or 1.0
    names = list(model.contact.regions)
    xs = {n: np.full(len(idx), np.nan) for n in names}
    zs = {n: np.full(len(idx), np.nan) for n in names}
    for j, i in enumerate(idx):
        try:
            maps = region_maps(model, float(run.x[i]), float(run.y[i]), float(run.z_r[i]), _off_plane(run, i))
        except ContactError:  # a surrogate's pose the EF cannot carry (layer exhausted): a gap
            continue
        for m in maps:
            if m.cop is not None:
                xs[m.name][j], zs[m.name][j] = m.cop
    return {"phase": (run.t[idx] - run.t[0]) / period * 100, "index": idx,
            "regions": {n: {"x": xs[n], "z": zs[n]} for n in names}}


STYLES = {"ef": ("-", 3.0), "kriging": ("--", 1.6), "polyfourier": (":", 2.0)}


def plot_contact_paths(model: EFModel, runs: list[Trajectory], outline: np.ndarray, path: Path,
                       samples: int = 201) -> list[dict[str, Any]]:
    """Write contact_paths.png (first run = reference); returns each run's tracks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    tracks = [cop_tracks(model, r, samples) for r in runs]
    names = list(model.contact.regions)
    fig, axes = plt.subplots(1, 1 + len(names), figsize=(5 + 4.2 * len(names), 5.6), layout="constrained",
                             gridspec_kw={"width_ratios": [1.4] + [1] * len(names)})
    norm = matplotlib.colors.Normalize(0, 100)
    cmap = matplotlib.colormaps["viridis"]
    ax = axes[0]
    ax.plot(outline[:, 1] * MM, outline[:, 0] * MM, color="k", lw=1.2)
    for reg in model.contact.regions.values():
        ax.add_patch(matplotlib.patches.Rectangle((reg.z_mm[0], reg.x_mm[0]), reg.z_mm[1] - reg.z_mm[0],
                                                  reg.x_mm[1] - reg.x_mm[0], fill=False, ec="0.6", lw=0.6, ls=":"))
    lc = None
    for k, (run, tr) in enumerate(zip(runs, tracks, strict=True)):
        ls, lw = STYLES.get(run.info.get("backend", "?"), ("-.", 1.6))
        for name in names:
            x, z = tr["regions"][name]["x"] * MM, tr["regions"][name]["z"] * MM
            pts = np.column_stack([z, x])
            seg = np.stack([pts[:-1], pts[1:]], axis=1)
            ok = np.all(np.isfinite(seg), axis=(1, 2))
            lc = LineCollection(seg[ok], cmap=cmap, norm=norm, linestyles=ls, linewidths=lw, zorder=2 + k)
            lc.set_array(0.5 * (tr["phase"][:-1] + tr["phase"][1:])[ok])
            ax.add_collection(lc)
            first = np.flatnonzero(np.isfinite(x))
            if first.size:
                ax.plot(z[first[0]], x[first[0]], "o", color=cmap(norm(tr["phase"][first[0]])), ms=5, zorder=10)
    ax.set_title("centre-of-pressure paths on the insert (colour: gait phase)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("z (mm, lateral +)")
    ax.set_ylabel("x (mm, anterior +)")
    ax.grid(alpha=0.3)
    # The AP travel is what the runs differ in: each condyle's x over the cycle, enlarged.
    for ax, name in zip(axes[1:], names, strict=True):
        for run, tr in zip(runs, tracks, strict=True):
            ls, lw = STYLES.get(run.info.get("backend", "?"), ("-.", 1.6))
            color = "k" if run is runs[0] else None
            ax.plot(tr["phase"], tr["regions"][name]["x"] * MM, ls=ls, lw=lw, color=color,
                    label=run.info.get("backend", "?"))
        ax.set_title(f"{name} condyle: AP centre of pressure")
        ax.set_xlabel("gait cycle (%)")
        ax.set_ylabel("x (mm, anterior +)")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    handles = [Line2D([], [], color="k", ls=STYLES.get(r.info.get("backend", "?"), ("-.", 1.6))[0],
                      lw=STYLES.get(r.info.get("backend", "?"), ("-.", 1.6))[1],
                      label=r.info.get("backend", "?") + (" (reference)" if k == 0 else ""))
               for k, r in enumerate(runs)]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8)
    if lc is not None:
        fig.colorbar(lc, ax=axes, shrink=0.8, label="gait cycle (%)")
    fig.suptitle("Centre of pressure of each condyle over the cycle (EF pressure at each run's poses; o = start)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return tracks


def contact_figures(ref: Trajectory, runs: list[Trajectory], out: Path, cfg: Config | None = None,
                    samples: int = 201) -> dict[str, Any]:
    """pressure_maps.png (of ``ref``), contact_paths.png (``ref`` and ``runs``) and their summary JSON."""
    import json

    from .ef import ef_model_from_config

    run_cfg = config_of_run(ref, cfg)
    model = ef_model_from_config(run_cfg)
    outline = insert_outline(run_cfg)
    panels = plot_pressure_maps(model, ref, outline, out / "pressure_maps.png")
    tracks = plot_contact_paths(model, [ref, *runs], outline, out / "contact_paths.png", samples)
    summary = {
        "pressure_maps": [{k: v for k, v in p.items() if k != "maps"} | {"regions": {
            m.name: {"contact_area": m.contact_area, "peak_pressure": m.peak_pressure,
                     "cop": list(m.cop) if m.cop else None} for m in p["maps"]}} for p in panels],
        "contact_paths": [{"backend": r.info.get("backend", "?"), "phase": t["phase"].tolist(),
                           "regions": {n: {k: [None if not np.isfinite(v) else float(v) for v in a]
                                           for k, a in d.items()} for n, d in t["regions"].items()}}
                          for r, t in zip([ref, *runs], tracks, strict=True)]}
    (out / "contact_figures.json").write_text(json.dumps(summary, indent=1))
    return {"pressure_maps": str(out / "pressure_maps.png"), "contact_paths": str(out / "contact_paths.png"),
            "summary": str(out / "contact_figures.json")}


def plot_wear_map(model: EFModel, depth: np.ndarray, run: Trajectory, outline: np.ndarray, path: Path,
                  title: str, text: dict[str, str]) -> None:
    """Write wear_map.png: the wear depth (n,) m of every grid element on the insert, both condyles,
    with each condyle's centre-of-pressure path over ``run`` (EF pressure at its poses) drawn over
    it; ``text`` per region is printed beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = cop_tracks(model, run)
    fig, ax = plt.subplots(figsize=(8.5, 6.2), layout="constrained")
    ax.plot(outline[:, 1] * MM, outline[:, 0] * MM, color="k", lw=1.2)
    cmap = matplotlib.colormaps["magma_r"].with_extremes(bad="#f2f2f2")
    vmax = float(depth.max()) * MM or 1.0
    mesh = None
    for r, (name, reg) in enumerate(model.contact.regions.items()):
        nx, nz = reg.cells
        d = model.grid.region_field(depth, r) * MM  # zero off the insert
        x_e, z_e = np.linspace(*reg.x_mm, nx + 1), np.linspace(*reg.z_mm, nz + 1)
        mesh = ax.pcolormesh(z_e, x_e, np.ma.masked_where(d <= 0, d), cmap=cmap, vmin=0, vmax=vmax, shading="flat")
        ax.add_patch(matplotlib.patches.Rectangle((reg.z_mm[0], reg.x_mm[0]), reg.z_mm[1] - reg.z_mm[0],
                                                  reg.x_mm[1] - reg.x_mm[0], fill=False, ec="0.6", lw=0.6, ls=":"))
        tr = tracks["regions"][name]
        ax.plot(tr["z"] * MM, tr["x"] * MM, color="tab:cyan", lw=1.4, label="centre of pressure" if r == 0 else None)
    ax.text(0.02, 0.02, "\n".join(f"{k}: {v}" for k, v in text.items()), transform=ax.transAxes, fontsize=8.5,
            va="bottom", bbox=dict(fc="white", ec="none", alpha=0.85))
    if mesh is not None:
        fig.colorbar(mesh, ax=ax, shrink=0.85, label="wear depth (mm)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("z (mm, lateral +)")
    ax.set_ylabel("x (mm, anterior +)")
    ax.set_title(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_wear_cycles(mc: np.ndarray, volume_mm3: np.ndarray, depth_mm: np.ndarray, path: Path, title: str,
                     linear: bool) -> None:
    """Write wear_cycles.png: wear volume and deepest wear against million cycles (``linear``: at
    one cycle's rate, no surface evolution)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.4), layout="constrained")
    style = dict(ls="--") if linear else dict(marker="o", ms=4)
    ax.plot(mc, volume_mm3, color="tab:blue", **style)
    ax.set_xlabel("million cycles")
    ax.set_ylabel("wear volume (mm³)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(mc, depth_mm, color="tab:red", **style)
    ax2.set_ylabel("deepest wear (mm)", color="tab:red")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
