"""extract: poses from one run file (lmee.vision.extract). The run file is only read."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import logging

from lmee.vision.extract import extract_poses, settle_process, settings_from_mapping, write_poses
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
settle_process()
p = snakemake.params
settings = settings_from_mapping({"vision": dict(p.vision), "marker": dict(p.marker),
                                  "calibration": dict(p.calibration)}, where="config")
res = extract_poses(snakemake.input.run, settings, workers=snakemake.threads)
write_poses(res.table, snakemake.output.poses, {**PROV, "source_run": str(snakemake.input.run)}, res.run,
            res.suspensions)
cal = res.calibration
logging.getLogger("extract").info("%d frames, %d usable, bad %s, calibration %s, complete %s", res.frames,
                                  res.ok_frames, res.bad_reasons, cal.method if cal else None, res.complete)
