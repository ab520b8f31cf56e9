"""identify: fit the hand's geometry to the campaign's runs (lmee.identify)."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import json  # noqa: E402

from lmee.campaign import read_csv, script_logging  # noqa: E402
from lmee.errors import InputError  # noqa: E402
from lmee.identify import identify, run_data_from_poses  # noqa: E402
from lmee.params import load_params  # noqa: E402

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
base = load_params(snakemake.input.params)  # noqa: F821
runs, excluded = [], {}
for name, f in zip(p.runs, snakemake.input.poses):  # noqa: F821
    try:
        runs.append(run_data_from_poses(read_csv(f), name, p.step))
    except InputError as exc:
        excluded[name] = str(exc)
fit = identify(runs, list(p.fit_keys), base, bootstrap=p.bootstrap, excluded=excluded,
               determined_within=p.determined_within)
doc = {"provenance": dict(PROV), "configured": {k: base.get(k) for k in p.fit_keys},
       "provenance_of_configured": {k: base.provenance.get(k, "assumed") for k in p.fit_keys}, "fit": fit.as_dict()}
with open(snakemake.output.fit, "w") as fh:  # noqa: F821
    json.dump(doc, fh, indent=1)
