"""figures: Fig. 8 (PNG and PDF) and Fig. 9."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

import pandas as pd

from lmee.plots import plot_fig8, plot_fig9
from lmee.provenance import provenance_line
from lmee.tables import read_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
poses = {r: read_table(f) for r, f in zip(p.runs, snakemake.input.poses)}
sims = {float(a): read_table(f) for a, f in zip(p.sim_angles, snakemake.input.sims)}
fitted = {float(a): read_table(f) for a, f in zip(p.sim_angles, snakemake.input.fitted)}
ends = pd.DataFrame(json.load(open(snakemake.input.endpoints))["ends"])
estimate = json.load(open(snakemake.input.fit))["fit"]["estimate"]
by_angle = {}
for r, a in p.angles.items():
    by_angle.setdefault(float(a), []).append(poses[r])
rows = [(a, by_angle.get(a, []), sims[a]) for a in sorted(sims)]
footer = provenance_line(PROV)
label = "LMEE, fitted hand (" + ", ".join(f"{k.split('.')[1]} {v:.2f}" for k, v in estimate.items()) + ")"
extra = {a: (label, fitted[a]) for a in sorted(sims)}
plot_fig8(rows, snakemake.output.fig8, footer=footer, extra=extra)
plot_fig8(rows, snakemake.output.fig8_pdf, footer=footer, extra=extra)
plot_fig9([(a, by_angle.get(a, [])) for a in sorted(sims)], ends, snakemake.output.fig9,
          end_point_mm=p.end_point_mm, footer=footer)
