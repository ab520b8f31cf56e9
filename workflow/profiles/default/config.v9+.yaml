# Local execution: both cores, one rig.
cores: 2
resources:
  rig: 1
keep-going: true
printshellcmds: true
rerun-incomplete: true
rerun-triggers: [mtime, params, input]   # not code: a script edit never re-acquires a recorded run
