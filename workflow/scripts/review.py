"""review: a Foxglove review file for one run (lmee.view.review_run). The run file is only read."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
import logging

from lmee.view import review_run
from lmee.vision.extract import settings_from_mapping
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
p = snakemake.params
settings = settings_from_mapping({"vision": dict(p.vision), "marker": dict(p.marker),
                                  "calibration": dict(p.calibration)}, where="config")
res = review_run(snakemake.input.run, snakemake.output.review, settings=settings)
logging.getLogger("review").info("%d frames, %d images, %.1f s", res["frames"], res["images"], res["seconds"])
