"""acquire: one run on the rig (hardware.rig.run_protocol)."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import logging
import signal

from hardware.rig import load_rig_config, run_protocol
from lmee.campaign import acquire_settings, plan_runs
from lmee.model.params import load_params
from lmee.vision.extract import settings_from_mapping
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
config = snakemake.config
run = {r.run_id: r for r in plan_runs(config)}[snakemake.wildcards.run]
rig_set = {k: str(v) for k, v in acquire_settings(config, run).items()}
cfg = load_rig_config(config["rig"], config["rig_config"], rig_set)
view = settings_from_mapping(config, where="config")   # a live view (queue --live) measures as extract does
summary = run_protocol(cfg, snakemake.output.run, run.grasp_angle_deg, step_deg=config["protocol_step_deg"],
                       params=load_params(config["params"]), run_id=run.run_id,
                       extra_metadata={"campaign": {**PROV, "campaign": config["campaign"]}},
                       view=view, rotation_deg=run.rotation_deg)
# the run is recorded (its file final): a stop from here on changes nothing, and Snakemake would
# remove the complete file of a job killed now (an abort that came in the run's last moment)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.signal(signal.SIGINT, signal.SIG_IGN)
logging.getLogger("acquire").info("%s: %d moves, %d frames (%d dropped) in %.1f s, timers %s", summary.path,
                                  summary.steps, summary.frames, summary.dropped, summary.seconds, summary.timers)
