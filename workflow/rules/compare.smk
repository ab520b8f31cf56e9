# Experiment against simulation: end points, the claim, path differences, accuracy.


rule compare:
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=COMPARABLE),
        sims=[sim_file(a) for a in ANGLES],
    output:
        endpoints=report(f"{R}/endpoints.json", caption="../report/endpoints.rst", category="2. End points"),
        endpoints_md=report(f"{R}/endpoints.md", caption="../report/endpoints.rst", category="2. End points"),
        comparison=report(f"{R}/comparison.csv", caption="../report/comparison.rst", category="2. End points"),
    params:
        runs=COMPARABLE,
        angles={r: RUN_BY_ID[r].grasp_angle_deg for r in COMPARABLE},
        sim_angles=ANGLES,
        claim=config["claim"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/compare.log",
    script:
        "../scripts/compare.py"


rule accuracy:
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=RUN_IDS),
        truth=expand(f"{R}/truth/{{run}}.csv", run=RUN_IDS),
    output:
        table=report(f"{R}/accuracy.csv", caption="../report/accuracy.rst", category="4. Extraction accuracy"),
    params:
        runs=RUN_IDS,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/accuracy.log",
    script:
        "../scripts/accuracy.py"


rule figures:
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=COMPARABLE),
        sims=[sim_file(a) for a in ANGLES],
        endpoints=f"{R}/endpoints.json",
    output:
        fig8=report(f"{R}/fig8.png", caption="../report/fig8.rst", category="1. Figures"),
        fig8_pdf=f"{R}/fig8.pdf",
        fig9=report(f"{R}/fig9.png", caption="../report/fig9.rst", category="1. Figures"),
    params:
        runs=COMPARABLE,
        angles={r: RUN_BY_ID[r].grasp_angle_deg for r in COMPARABLE},
        sim_angles=ANGLES,
        end_point_mm=config["claim"]["end_point_mm"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/figures.log",
    script:
        "../scripts/figures.py"
