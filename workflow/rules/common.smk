# Config validation (once, before any job), the campaign plan, input functions.
import sys
from pathlib import Path

from lmee import __version__ as LMEE_VERSION
from lmee.campaign import (archive_rig_kinds, campaign_is_simulated, code_fingerprint, config_hash, plan_runs,
                           validate_campaign)
from lmee.errors import ConfigError
from lmee.workflow import ReadWhenUsed
from lmee.provenance import SIMULATED_RIG

_SCHEMA = Path(workflow.basedir) / "workflow" / "schemas" / "config.schema.yaml"
try:
    _validated = validate_campaign(config, _SCHEMA, where="config")
    RUNS = plan_runs(_validated)
    # whether the rig is simulated is its rig config's kind: (a lab's own sim rig, whatever its name)
    _SIMULATED_RIG = _validated["archive"] is None and campaign_is_simulated(_validated, workflow.basedir)
except ConfigError as _exc:
    sys.stderr.write(f"lmee workflow: {_exc}\n")
    raise SystemExit(1)
config.clear()
config.update(_validated)

R = f"{config['results']}/{config['campaign']}"
ARCHIVE = config["archive"] is not None
SIMULATED = _SIMULATED_RIG
CONFIG_HASH = config_hash(_validated)
# A relative `params` file is the working directory's; where it has none (Snakemake run with
# --directory elsewhere, as the tests and `lmee queue run --workdir` do) the workflow's own.
# In the checkout the path stays as written, so a finished campaign's inputs are unchanged.
if not Path(config["params"]).is_absolute() and not Path(config["params"]).exists() \
        and (Path(workflow.basedir) / config["params"]).is_file():
    config["params"] = str(Path(workflow.basedir) / config["params"])
# the analysis rules carry this as a parameter, so a change of lmee's code reruns them (the
# profiles' rerun triggers leave out "code", which sees the rule scripts only); acquisition
# never depends on it: a recorded run is not re-recorded because the analysis changed
LMEE_CODE = code_fingerprint(Path(workflow.basedir) / "lmee")
PROVENANCE = {
    "rig": "archive" if ARCHIVE else config["rig"],
    "simulated": SIMULATED,
    # an archive reanalysis: which rigs recorded its runs, so every output says so plainly
    **({"archive_rigs": archive_rig_kinds(RUNS)} if ARCHIVE else {}),
    "config_hash": CONFIG_HASH,
    "lmee_version": LMEE_VERSION,
    "lmee_code": LMEE_CODE,
}
if SIMULATED or (ARCHIVE and "sim" in PROVENANCE["archive_rigs"]):
    PROVENANCE["note"] = SIMULATED_RIG


config["_provenance"] = PROVENANCE        # for the report's captions (Jinja: snakemake.config)
# the report's first page: the verdict, the claims and the fit of the results as they are when
# the report is made (read then, not at parse time: with --report-after-run the first run's
# report has them too); falsy before compare or identify has run
_CAMPAIGN_DIR = Path(config["results"]) / config["campaign"]
config["_verdict"] = ReadWhenUsed(_CAMPAIGN_DIR / "endpoints.json", "claim")
config["_fit_goodness"] = ReadWhenUsed(_CAMPAIGN_DIR / "fit.json", "fit", "goodness")
config["_claims"] = ReadWhenUsed(_CAMPAIGN_DIR / "claims.json", "claims")

RUN_BY_ID = {r.run_id: r for r in RUNS}
RUN_IDS = [r.run_id for r in RUNS]
# the paper's figures and claims compare the runs of its protocol; identification fits every
# run whose grasp angle is known (a designed run may rotate otherwise: added_runs)
COMPARABLE = [r.run_id for r in RUNS if r.grasp_angle_deg is not None and r.paper_protocol]
IDENTIFIED = [r.run_id for r in RUNS if r.grasp_angle_deg is not None]
ANGLES = sorted({r.grasp_angle_deg for r in RUNS if r.grasp_angle_deg is not None})
SIM_STEP = config["simulation"]["step_deg"] or config["protocol_step_deg"]


def angle_tag(angle):
    return f"{float(angle):g}"


def run_file(wildcards):
    r = RUN_BY_ID[wildcards.run]
    return r.archive_path if r.archive_path else f"{R}/runs/{r.run_id}.mcap"


def sim_file(angle):
    return f"{R}/sim/g{angle_tag(angle)}deg.csv"


def fitted_sim_file(angle):
    return f"{R}/sim/fitted/g{angle_tag(angle)}deg.csv"


def final_outputs():
    if not config.get("analysis", True):      # a recording campaign: the run files and nothing else
        return expand(f"{R}/runs/{{run}}.mcap", run=RUN_IDS)
    out = [f"{R}/fig8.png", f"{R}/fig8.pdf", f"{R}/fig9.png", f"{R}/endpoints.json", f"{R}/endpoints.md",
           f"{R}/claims.json", f"{R}/comparison.csv", f"{R}/appendix.png", f"{R}/summary.md", f"{R}/fit.json", f"{R}/tornado.png"]
    if SIMULATED:
        out.append(f"{R}/accuracy.csv")
    if config.get("adaptive"):
        out.append(f"{R}/adaptive.png")
    out += expand(f"{R}/frames/{{run}}.png", run=COMPARABLE)
    if config["review"]:
        out += expand(f"{R}/review/{{run}}.mcap", run=RUN_IDS)
    if ARCHIVE:      # every archive file gets its own extract job, even one compare cannot use
        out += expand(f"{R}/poses/{{run}}.csv", run=RUN_IDS)
    return out


wildcard_constraints:
    run="[A-Za-z0-9._-]+",
    angle="[0-9.]+",
