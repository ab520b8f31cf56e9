"""acquire: one run on the rig (hardware.rig.run_protocol)."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import logging
import signal
import sys
import time

from hardware.camera import CameraFault
from hardware.hand import HandFault
from hardware.rig import load_rig_config, run_protocol
from hardware.runner import RunAborted
from lmee.runfile import kept_failed_for, part_path_for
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
began = time.time_ns()
try:
    summary = run_protocol(cfg, snakemake.output.run, run.grasp_angle_deg, step_deg=config["protocol_step_deg"],
                           params=load_params(config["params"]), run_id=run.run_id,
                           extra_metadata={"campaign": {**PROV, "campaign": config["campaign"]}},
                           view=view, rotation_deg=run.rotation_deg)
except (RunAborted, HandFault, CameraFault) as exc:
    # a stop (an abort, SIGTERM, a hold too long) or a fault of the hand or the camera: how the run
    # ended is in its file and this one line, not a traceback
    kept = kept_failed_for(snakemake.output.run, since_ns=began) or part_path_for(snakemake.output.run)
    logging.getLogger("acquire").error("the run ended: %s: %s; the partial run is kept as %s", type(exc).__name__,
                                       exc, kept)
    sys.stderr.write(f"acquire: the run ended: {type(exc).__name__}: {exc}\n")
    sys.exit(1)
# the run is recorded (its file final): a stop from here on changes nothing, and Snakemake would
# remove the complete file of a job killed now (an abort that came in the run's last moment)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.signal(signal.SIGINT, signal.SIG_IGN)
logging.getLogger("acquire").info("%s: %d moves, %d frames (%d dropped) in %.1f s, timers %s", summary.path,
                                  summary.steps, summary.frames, summary.dropped, summary.seconds, summary.timers)
