"""extract: poses from one run file (lmee.extract). The run file is only read."""
import sys  # noqa: E402
from pathlib import Path as _P  # noqa: E402

sys.path.insert(0, str(_P(snakemake.scriptdir).resolve().parents[1]))  # noqa: F821  lmee from the source tree
import logging

from lmee.campaign import provenance_line, script_logging
from lmee.extract import extract_poses, settings_from_mapping, write_poses

script_logging(snakemake)  # noqa: F821
PROV = snakemake.config["_provenance"]  # noqa: F821
p = snakemake.params  # noqa: F821
settings = settings_from_mapping({"vision": dict(p.vision), "marker": dict(p.marker),
                                  "calibration": dict(p.calibration)}, where="config")
res = extract_poses(snakemake.input.run, settings)  # noqa: F821
write_poses(res.table, snakemake.output.poses, provenance_line(PROV), res.run)  # noqa: F821
cal = res.calibration
logging.getLogger("extract").info("%d frames, %d usable, bad %s, calibration %s, complete %s", res.frames,
                                  res.ok_frames, res.bad_reasons, cal.method if cal else None, res.complete)
