"""acquire: one run on the rig (hardware.rig.run_protocol)."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import logging

from hardware.rig import load_rig_config, run_protocol
from lmee.campaign import script_logging
from lmee.params import load_params

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
from lmee.campaign import acquire_settings, plan_runs  # noqa: E402

config = snakemake.config  # noqa: F821
run = {r.run_id: r for r in plan_runs(config)}[snakemake.wildcards.run]  # noqa: F821
rig_set = {k: str(v) for k, v in acquire_settings(config, run).items()}
cfg = load_rig_config(config["rig"], config["rig_config"], rig_set)
summary = run_protocol(cfg, snakemake.output.run, run.grasp_angle_deg, step_deg=config["protocol_step_deg"],  # noqa: F821
                       params=load_params(config["params"]), run_id=run.run_id,
                       extra_metadata={"campaign": dict(PROV)})
logging.getLogger("acquire").info("%s: %d moves, %d frames (%d dropped) in %.1f s, timers %s", summary.path,
                                  summary.steps, summary.frames, summary.dropped, summary.seconds, summary.timers)
