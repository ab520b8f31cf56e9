"""Figures. Plotting is isolated here; every function takes tables and a path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_appendix"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_appendix(table, path: str | Path) -> Path:
    """The Appendix check: eq. (2) against the spring integral (13), and Fig. 11's ∬kQT².

    ``table`` is :func:`lmee.appendix.appendix_table`. Writes a PNG (or any format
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
