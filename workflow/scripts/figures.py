"""figures: Fig. 8 (PNG and PDF) and Fig. 9."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import json

import pandas as pd

from lmee.campaign import load_poses_and_sims, provenance_line, script_logging
from lmee.plots import plot_fig8, plot_fig9

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
poses, sims = load_poses_and_sims(p.runs, snakemake.input.poses, p.sim_angles, snakemake.input.sims)  # noqa: F821
ends = pd.DataFrame(json.load(open(snakemake.input.endpoints))["ends"])  # noqa: F821
by_angle = {}
for r, a in p.angles.items():
    by_angle.setdefault(float(a), []).append(poses[r])
rows = [(a, by_angle.get(a, []), sims[a]) for a in sorted(sims)]
footer = provenance_line(PROV)
# the simulation with the fitted hand, dashed
from lmee.params import load_params, with_overrides  # noqa: E402
from lmee.simulation import simulate  # noqa: E402

fit = json.load(open(snakemake.input.fit))["fit"]  # noqa: F821
fitted = with_overrides(load_params(snakemake.config["params"]), fit["estimate"])  # noqa: F821
label = "LMEE, fitted hand (" + ", ".join(f"{k.split('.')[1]} {v:.2f}" for k, v in fit["estimate"].items()) + ")"
extra = {a: (label, simulate(a, fitted, p.step)) for a in sorted(sims)}
plot_fig8(rows, snakemake.output.fig8, footer=footer, extra=extra)  # noqa: F821
plot_fig8(rows, snakemake.output.fig8_pdf, footer=footer, extra=extra)  # noqa: F821
plot_fig9([(a, by_angle.get(a, [])) for a in sorted(sims)], ends, snakemake.output.fig9,  # noqa: F821
          end_point_mm=p.end_point_mm, footer=footer)
