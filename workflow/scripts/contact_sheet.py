"""contact_sheet: annotated frames of one run (start, each operation's end, the largest
experiment - simulation difference) for the report."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)

from lmee.analysis.endpoints import contact_frames
from lmee.plots import plot_contact_sheet
from lmee.provenance import provenance_line
from lmee.runfile import RunReader
from lmee.tables import read_table
from lmee.vision.blob import VisionSettings, blob_outline, blob_region
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
pose, sim = read_table(snakemake.input.poses), read_table(snakemake.input.sim)
chosen = contact_frames(pose, sim)
want = {c["frame"] for c in chosen}
images = RunReader(snakemake.input.run).frames(want)     # only the chunks that hold them
vision = VisionSettings(**dict(snakemake.params.vision))
frames = []
for c in chosen:
    img = images[c["frame"]]
    m, mask, x0, y0 = blob_region(img, vision)
    outline = blob_outline(mask, x0, y0) if m.ok else None
    (x, y, t), (px, py, pt) = c["measured"], c["predicted"]
    frames.append({"image": img, "blob": m, "outline": outline,
                   "caption": f"{c['why']}, step {c['step']}\nmeasured x {x:+.2f} y {y:+.2f} mm θ {t:+.2f}°\n"
                              f"LMEE     x {px:+.2f} y {py:+.2f} mm θ {pt:+.2f}°"})
plot_contact_sheet(frames, snakemake.output.sheet, title=f"run {snakemake.wildcards.run}",
                   footer=provenance_line(PROV))
