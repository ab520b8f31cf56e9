"""Figures. Plotting is isolated here; every function takes tables and a path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lmee.protocol import PAPER_END_POINT_MM

__all__ = ["plot_appendix", "plot_fig8", "plot_fig9", "plot_tornado", "plot_contact_sheet"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_appendix(table, path: str | Path) -> Path:
    """The Appendix check: eq. (2) against the spring integral (13), and Fig. 11's ∬kQT².

    ``table`` is :func:`lmee.model.appendix.appendix_table`. Writes a PNG (or any format
    matplotlib infers from the suffix) and returns its path.
    """
    plt = _pyplot()
    path = Path(path)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    t0 = table[table["theta_p_deg"] == 0]
    ax1.plot(t0["d_mm"], t0["ratio_springs_to_eq2"], "o-", label="θ_p = 0")
    for tdeg, grp in table.groupby("theta_p_deg"):
        if tdeg:
            ax1.plot(grp["d_mm"], grp["ratio_springs_to_eq2"], ".--", label=f"θ_p = {tdeg:g}°")
    ax1.axhline(1.0, color="0.5", lw=0.8)
    ax1.set_xlabel("maximum displacement d [mm]")
    ax1.set_ylabel("spring integral (13) / eq. (2)")
    ax1.set_title("Energy: virtual springs vs eq. (2)")
    ax1.legend(fontsize=8)
    ds = sorted(table["d_mm"].unique())
    for d in dict.fromkeys([ds[0], ds[len(ds) // 2], ds[-1]]):
        grp = table[table["d_mm"] == d]
        ax2.plot(grp["theta_p_deg"], grp["qt2_ratio_to_theta0"], "o", ms=7 - 2 * (d != ds[0]),
                 label=f"d = {d:g} mm")
    t = np.linspace(0, table["theta_p_deg"].max(), 100)
    ax2.plot(t, np.cos(np.radians(t)), "k--", lw=0.8, label="cos θ_p")
    ax2.axhline(1.0, color="0.5", lw=0.8, label="Fig. 11: constant")
    ax2.set_xlabel("object orientation θ_p [deg]")
    ax2.set_ylabel("∬ k QT² / its value at θ_p = 0")
    ax2.set_title("Fig. 11's claim")
    ax2.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _footer(fig, text: str | None):
    """The provenance line at the foot of a figure, wrapped to fit its width."""
    if not text:
        return None
    import textwrap

    w, h = fig.get_size_inches()
    per_line = max(40, int(w * 72 / (7 * 0.62)))          # 7 pt characters across the figure
    wrapped = textwrap.fill(text, per_line)
    lines = wrapped.count("\n") + 1
    room = 0.04 + 0.13 * lines                             # inches
    fig.get_layout_engine().set(rect=(0, room / h, 1, 1 - room / h))
    return fig.text(0.005, 0.003, wrapped, fontsize=7, color="0.35", ha="left", va="bottom")


def plot_fig8(rows, path: str | Path, footer: str | None = None, extra=None) -> Path:
    """Fig. 8: one row per grasp angle — the path (x, y) and θ_obj against x, experiment
    (dots) and LMEE simulation (line) overlaid.

    ``rows``: list of (grasp_angle_deg, [pose tables of its runs], simulation table).
    ``extra``: optional {grasp angle: (label, table)} overlaid dashed (e.g. a fitted model).
    """
    plt = _pyplot()
    path = Path(path)
    n = len(rows)
    fig, axes = plt.subplots(n, 2, figsize=(10, 2.6 * n + 0.6), squeeze=False, constrained_layout=True)
    for i, (g, poses, sim) in enumerate(rows):
        ax_p, ax_t = axes[i]
        for k, pose in enumerate(poses):
            ok = pose[pose["ok"].astype(bool)]
            lab = "experiment" if k == 0 else None
            ax_p.plot(ok["x_mm"], ok["y_mm"], ".", ms=1.5, color="C0", label=lab)
            ax_t.plot(ok["x_mm"], ok["theta_obj_deg"], ".", ms=1.5, color="C0", label=lab)
        ax_p.plot(sim["x_mm"], sim["y_mm"], "-", lw=1.0, color="C3", label="LMEE simulation")
        ax_t.plot(sim["x_mm"], sim["theta_obj_deg"], "-", lw=1.0, color="C3", label="LMEE simulation")
        if extra and g in extra:
            lab, tab = extra[g]
            ax_p.plot(tab["x_mm"], tab["y_mm"], "--", lw=0.9, color="C2", label=lab)
            ax_t.plot(tab["x_mm"], tab["theta_obj_deg"], "--", lw=0.9, color="C2", label=lab)
        ax_p.set_ylabel(f"{g:g} deg\ny [mm]")
        ax_t.set_ylabel("θ_obj [deg]")
        for ax in (ax_p, ax_t):
            ax.grid(True, lw=0.3)
        if i == 0:
            ax_p.set_title("path of the object's centre (x, y)")
            ax_t.set_title("orientation against x")
            ax_p.legend(fontsize=7, markerscale=4, loc="lower center")
        if i == n - 1:
            ax_p.set_xlabel("x [mm]")
            ax_t.set_xlabel("x [mm]")
    _footer(fig, footer)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_fig9(rows, ends, path: str | Path, end_point_mm: float = PAPER_END_POINT_MM,
              footer: str | None = None) -> Path:
    """Fig. 9: all experimental paths together, the manipulation end points marked.

    ``rows``: list of (grasp_angle_deg, [pose tables]); ``ends``: :func:`lmee.analysis.endpoints.endpoint_table`.
    """
    from lmee.analysis.endpoints import MANIPULATION_ENDS

    plt = _pyplot()
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for k, (g, poses) in enumerate(rows):
        for j, pose in enumerate(poses):
            ok = pose[pose["ok"].astype(bool)]
            ax.plot(ok["x_mm"], ok["y_mm"], "-", lw=0.7, color=f"C{k}", label=f"{g:g} deg" if j == 0 else None)
        manip = np.array([(int(o), int(c)) in MANIPULATION_ENDS for o, c in zip(ends["op"], ends["cycle"])], bool)
        m = ends[(ends["grasp_angle_deg"].to_numpy() == g) & manip]
        ax.plot(m["exp_x_mm"], m["exp_y_mm"], "o", mfc="none", ms=6, color=f"C{k}")
    for s in (-1, 1):
        ax.axvline(s * end_point_mm, color="0.4", lw=0.8, ls=":")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title(f"all experimental paths; circles: manipulation end points (dotted: ±{end_point_mm:g} mm)")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8, title="grasp angle")
    _footer(fig, footer)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_tornado(slopes, path: str | Path, rel_range: float = 0.1, footer: str | None = None) -> Path:
    """Tornado plot: the change of the LMEE end point (mean |x|) when each parameter moves
    by ±rel_range; ``slopes`` is :func:`lmee.analysis.identify.sensitivity_slopes`."""
    plt = _pyplot()
    path = Path(path)
    t = slopes.assign(width=(slopes["high"] - slopes["low"]).abs()).sort_values("width")
    fig, ax = plt.subplots(figsize=(7, 0.6 * len(t) + 1.6), constrained_layout=True)
    y = np.arange(len(t))
    ax.barh(y, t["low"], color="C0", label=f"parameter −{rel_range:.0%}")
    ax.barh(y, t["high"], color="C3", label=f"parameter +{rel_range:.0%}")
    ax.set_yticks(y, [f"{k} ({v:g})" for k, v in zip(t["key"], t["value"])])
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("change of the manipulation end point, mean |x| [mm]")
    ax.set_title("The end point against the hand's geometry (LMEE)")
    ax.legend(fontsize=8)
    _footer(fig, footer)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_contact_sheet(frames, path: str | Path, title: str = "", footer: str | None = None) -> Path:
    """A contact sheet: annotated camera frames with captions.

    ``frames``: list of dicts with ``image`` (uint8), ``caption``, and when measured
    ``blob`` (:class:`lmee.vision.blob.BlobMeasurement`) and ``outline`` ((N, 2) pixels).
    """
    import math

    plt = _pyplot()
    path = Path(path)
    n = max(len(frames), 1)
    cols = min(4, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows + 0.4), constrained_layout=True,
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, f in zip(axes.ravel(), frames):
        img = f["image"]
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        m = f.get("blob")
        if m is not None and m.ok:
            ax.plot([m.cx_px], [m.cy_px], "+", color="lime", ms=10, mew=1.5)
            half = 0.7 * math.sqrt(max(m.area_px, 1.0))
            c, s = math.cos(math.radians(m.theta_deg)), -math.sin(math.radians(m.theta_deg))
            ax.plot([m.cx_px - half * c, m.cx_px + half * c], [m.cy_px - half * s, m.cy_px + half * s], "-",
                    color="lime", lw=1.2)
            o = f.get("outline")
            if o is not None and len(o):
                ax.plot(np.r_[o[:, 0], o[:1, 0]], np.r_[o[:, 1], o[:1, 1]], "-", color="red", lw=0.8)
            pad = 4 * half
            ax.set_xlim(max(m.cx_px - pad, 0), min(m.cx_px + pad, img.shape[1]))
            ax.set_ylim(min(m.cy_px + pad, img.shape[0]), max(m.cy_px - pad, 0))
        ax.set_title(f["caption"], fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    _footer(fig, footer)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_adaptive(history, fit: dict, runs: int, targets: dict, path: str | Path, footer: str | None = None) -> Path:
    """An adaptive campaign's intervals against runs recorded: for every fitted parameter the
    estimate with its achieved 95 % interval at each step (``history``: the campaign's
    ``adaptive.history``, then this step's ``fit`` at ``runs``), and the half-width achieved
    (solid) beside what each step's proposal predicted (dashed, to the runs it planned), with
    the target where one is set."""
    plt = _pyplot()
    path = Path(path)
    keys = list(fit["keys"])
    steps = [*history, {"runs": runs, "estimate": fit["estimate"],
                        "achieved": {k: 0.5 * (fit["ci"][k][1] - fit["ci"][k][0]) for k in keys}}]
    fig, axes = plt.subplots(len(keys), 2, figsize=(9, 2.6 * len(keys) + 0.8), squeeze=False,
                             constrained_layout=True)
    for row, k in zip(axes, keys):
        n = [s["runs"] for s in steps]
        est = [s["estimate"][k] for s in steps]
        half = [s["achieved"][k] for s in steps]
        row[0].errorbar(n, est, yerr=half, fmt="o-", color="C0", capsize=3)
        row[0].set_ylabel(k)
        row[0].set_title(f"{k}: estimate and 95 % interval", fontsize=9)
        row[1].plot(n, half, "o-", color="C0", label="achieved")
        for i, s in enumerate(history):
            if s.get("predicted") and k in s["predicted"]:
                row[1].plot([s["runs"], s["predicted_runs"]], [s["achieved"][k], s["predicted"][k]], "s--",
                            color="C1", mfc="none", label="predicted by the design" if i == 0 else None)
        if k in targets:
            row[1].axhline(targets[k], color="C2", ls=":", label=f"target ±{targets[k]:g}")
        row[1].set_yscale("log")
        row[1].set_title(f"{k}: 95 % half-width", fontsize=9)
        row[1].legend(fontsize=7)
        for ax in row:
            ax.set_xlabel("runs recorded")
            ax.xaxis.get_major_locator().set_params(integer=True)
    fig.suptitle("Adaptive campaign: what each step's runs did to the hand's intervals")
    _footer(fig, footer)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
