#!/usr/bin/env bash
# A "cluster" for tests: run the job script in the background on this machine and print a job id.
# snakemake --executor cluster-generic --cluster-generic-submit-cmd "bash workflow/scripts/local_submit.sh"
set -euo pipefail
jobscript="$1"
nohup bash "$jobscript" > "${jobscript}.out" 2>&1 &
echo "$!"
