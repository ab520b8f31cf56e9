# Experiment against simulation: end points, the claim, path differences, accuracy.


rule compare:
    # seconds of work on small tables: on a cluster it runs here (a job in the queue would wait longer)
    localrule: True
    priority: 5
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=COMPARABLE),
        sims=[sim_file(a) for a in ANGLES],
        params=config["params"],
    output:
        claims=report(f"{R}/claims.json", caption="../report/claims.rst", category="0. Summary"),
        endpoints=report(f"{R}/endpoints.json", caption="../report/endpoints.rst", category="2. End points"),
        endpoints_md=report(f"{R}/endpoints.md", caption="../report/endpoints.rst", category="2. End points"),
        comparison=report(f"{R}/comparison.csv", caption="../report/comparison.rst", category="2. End points"),
    params:
        lmee_code=LMEE_CODE,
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
    # seconds of work on small tables: on a cluster it runs here (a job in the queue would wait longer)
    localrule: True
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=RUN_IDS),
        truth=expand(f"{R}/truth/{{run}}.csv", run=RUN_IDS),
    output:
        table=report(f"{R}/accuracy.csv", caption="../report/accuracy.rst", category="4. Extraction accuracy"),
    params:
        lmee_code=LMEE_CODE,
        runs=RUN_IDS,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/accuracy.log",
    script:
        "../scripts/accuracy.py"


rule identify:
    priority: 10
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=IDENTIFIED),
        params=config["params"],
    output:
        fit=report(f"{R}/fit.json", caption="../report/identify.rst", category="5. The hand identified"),
    params:
        lmee_code=LMEE_CODE,
        runs=IDENTIFIED,
        fit_keys=config["identify"]["params"],
        bootstrap=config["identify"]["bootstrap"],
        determined_within=config["identify"]["determined_within"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/identify.log",
    resources:
        mem_mb=2000,
        runtime=20,
    script:
        "../scripts/identify.py"


rule sensitivity:
    input:
        params=config["params"],
    output:
        table=f"{R}/sensitivity.csv",
        tornado=report(f"{R}/tornado.png", caption="../report/sensitivity.rst", category="5. The hand identified"),
    params:
        lmee_code=LMEE_CODE,
        sweep_keys=config["sensitivity"]["params"],
        rel_range=config["sensitivity"]["rel_range"],
        points=config["sensitivity"]["points"],
        angles=ANGLES,
        step=SIM_STEP,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/sensitivity.log",
    # one core: it needs no run, so it fills the gaps while the hand records (with two it
    # waited for both cores, which the campaign's end gives first: 9 s on its critical path)
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    script:
        "../scripts/sensitivity.py"


rule contact_sheet:
    input:
        run=run_file,
        poses=f"{R}/poses/{{run}}.csv",
        sim=lambda w: sim_file(RUN_BY_ID[w.run].grasp_angle_deg),
    output:
        sheet=report(f"{R}/frames/{{run}}.png", caption="../report/frames.rst", category="6. Frames",
                     subcategory="{run}"),
    params:
        lmee_code=LMEE_CODE,
        vision=config["vision"],
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/contact_sheet/{{run}}.log",
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/contact_sheet.py"


rule figures:
    # seconds of work on small tables: on a cluster it runs here (a job in the queue would wait longer)
    localrule: True
    input:
        poses=expand(f"{R}/poses/{{run}}.csv", run=COMPARABLE),
        sims=[sim_file(a) for a in ANGLES],
        fitted=[fitted_sim_file(a) for a in ANGLES],
        endpoints=f"{R}/endpoints.json",
        fit=f"{R}/fit.json",
    output:
        fig8=report(f"{R}/fig8.png", caption="../report/fig8.rst", category="1. Figures"),
        fig8_pdf=f"{R}/fig8.pdf",
        fig9=report(f"{R}/fig9.png", caption="../report/fig9.rst", category="1. Figures"),
    params:
        lmee_code=LMEE_CODE,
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
