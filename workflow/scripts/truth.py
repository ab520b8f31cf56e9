"""truth: the simulated rig's /sim/truth as a table (only for the accuracy table)."""
import _source_tree  # noqa: F401  (first: lmee from this source tree)
from lmee.runfile import RunReader, truth_table
from lmee.tables import write_table
from lmee.workflow import script_setup

PROV = script_setup(snakemake)
reader = RunReader(snakemake.input.run)
table = truth_table(reader)
write_table(table, snakemake.output.truth, PROV, title="the twin's true object pose (simulated rig only)",
            start_ns=reader.metadata.get("run", {}).get("start_ns"), source_run=str(snakemake.input.run))
