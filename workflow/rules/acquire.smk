# Acquisition: the rig drives the hand through the protocol and records one run file.
# Local (never sent to a cluster) and one at a time: resources rig=1. The settings come from
# the config inside the script, not as params: a recorded run is never re-acquired because a
# setting changed (its file is write-protected; start a new campaign name instead).
if not ARCHIVE:

    rule acquire:
        priority: 20   # the rig's runs are the campaign's critical path: the rig never waits for a CPU job
        output:
            run=protected(f"{R}/runs/{{run}}.mcap"),
        conda:
            "../envs/lmee.yaml"
        log:
            f"{R}/logs/acquire/{{run}}.log",
        resources:
            rig=1,
        localrule: True
        script:
            "../scripts/acquire.py"
