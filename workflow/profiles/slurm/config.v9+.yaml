# SLURM (snakemake-executor-plugin-slurm: pip install snakemake-executor-plugin-slurm).
# Acquisition stays local (rule acquire is a localrule holding the rig), and so do the seconds-long
# aggregations over small tables (compare, accuracy, figures, summary); the analysis fans out.
#   snakemake --profile workflow/profiles/slurm --config archive='{runs: ["/data/runs/*.mcap"]}'
executor: slurm
jobs: 50
local-cores: 2
resources:
  rig: 1
keep-going: true
rerun-incomplete: true
rerun-triggers: [mtime, params, input]   # not code: a script edit never re-acquires a recorded run
latency-wait: 30
default-resources:
  slurm_partition: "main"
  mem_mb: 1000
  runtime: 15
  cpus_per_task: 1
set-resources:
  extract: {mem_mb: 2000, runtime: 20}
  truth: {mem_mb: 1000, runtime: 10}
  simulate: {mem_mb: 500, runtime: 5}
  compare: {mem_mb: 2000, runtime: 10}
  figures: {mem_mb: 2000, runtime: 10}
