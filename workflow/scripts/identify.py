"""identify: fit the hand's geometry to the campaign's runs (lmee.analysis.identify)."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import json

from lmee.analysis.identify import identify, load_runs
from lmee.model.params import load_params
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
base = load_params(snakemake.input.params)
runs, excluded = load_runs(zip(p.runs, snakemake.input.poses))   # each run's step from its datapackage.json
fit = identify(runs, list(p.fit_keys), base, bootstrap=p.bootstrap, excluded=excluded,
               determined_within=p.determined_within)
doc = {"provenance": PROV, "configured": {k: base.get(k) for k in p.fit_keys},
       "provenance_of_configured": {k: base.provenance.get(k, "assumed") for k in p.fit_keys}, "fit": fit.as_dict()}
with open(snakemake.output.fit, "w") as fh:
    json.dump(doc, fh, indent=1)
