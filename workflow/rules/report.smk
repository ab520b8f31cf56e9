# The summary page of the campaign (its text also heads the HTML report).


rule summary:
    # seconds of work on small tables: on a cluster it runs here (a job in the queue would wait longer)
    localrule: True
    input:
        endpoints=f"{R}/endpoints.json",
        claims=f"{R}/claims.json",
        fit=f"{R}/fit.json",
        sensitivity=f"{R}/sensitivity.csv",
        fitted=[fitted_sim_file(a) for a in ANGLES],
        poses=expand(f"{R}/poses/{{run}}.csv", run=RUN_IDS),
    output:
        summary=report(f"{R}/summary.md", caption="../report/summary.rst", category="0. Summary"),
    params:
        lmee_code=LMEE_CODE,
        config=_validated,
        angles=ANGLES,
        runs=RUN_IDS,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/summary.log",
    script:
        "../scripts/summary.py"


if config.get("adaptive"):

    rule adaptive:
        input:
            fit=f"{R}/fit.json",
        output:
            plot=report(f"{R}/adaptive.png", caption="../report/adaptive.rst", category="6. Adaptive campaign"),
        params:
            lmee_code=LMEE_CODE,
            history=config["adaptive"]["history"],
            targets=config["adaptive"]["targets"],
            runs=len(IDENTIFIED),
        conda:
            "../envs/lmee.yaml"
        log:
            f"{R}/logs/adaptive.log",
        script:
            "../scripts/adaptive.py"
