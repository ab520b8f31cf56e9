# Pose extraction: frames -> binary -> centroid and second-moment orientation -> mm.


rule extract:
    priority: 10       # on the campaign's critical path (identify, compare); contact sheets and truth wait
    input:
        run=run_file,
    output:
        poses=f"{R}/poses/{{run}}.csv",
    params:
        lmee_code=LMEE_CODE,
        vision=config["vision"],
        marker=config["marker"],
        calibration=config["calibration"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/extract/{{run}}.log",
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/extract.py"


rule review:
    # a Foxglove-ready file per run (config review: true): frames, pose, prediction, transforms
    input:
        run=run_file,
    output:
        review=f"{R}/review/{{run}}.mcap",
    params:
        lmee_code=LMEE_CODE,
        vision=config["vision"],          # measured as extract measures (the same poses)
        marker=config["marker"],
        calibration=config["calibration"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/review/{{run}}.log",
    threads: 2     # the review reads and measures in one process and writes in another
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/review.py"


rule truth:
    # the simulated rig only: the twin's true pose, for the extraction-accuracy table
    input:
        run=run_file,
    output:
        truth=f"{R}/truth/{{run}}.csv",
    params:
        lmee_code=LMEE_CODE,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/truth/{{run}}.log",
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/truth.py"
