# LMEE: the paper reproduction as a workflow (DESIGN.md §3). See README.md.
#   snakemake --profile workflow/profiles/default            # the campaign in config/config.yaml
#   snakemake --profile workflow/profiles/default --report results/paper/report.html
from snakemake.utils import min_version

min_version("9.0")


configfile: "config/config.yaml"


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/acquire.smk"
include: "workflow/rules/extract.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/compare.smk"
include: "workflow/rules/report.smk"


rule all:
    input:
        final_outputs(),
    default_target: True
