# The LMEE simulation of the same protocol, one per grasp angle.


rule simulate:
    input:
        params=config["params"],
    output:
        sim=f"{R}/sim/g{{angle}}deg.csv",
    params:
        lmee_code=LMEE_CODE,
        solver=config["simulation"]["solver"],
        step=SIM_STEP,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/simulate/g{{angle}}deg.log",
    resources:
        mem_mb=500,
        runtime=10,
    script:
        "../scripts/simulate.py"


rule simulate_fitted:
    priority: 10
    # the same simulation with the hand identified from the runs (fit.json), once for the
    # figures and the summary
    input:
        params=config["params"],
        fit=f"{R}/fit.json",
    output:
        sim=f"{R}/sim/fitted/g{{angle}}deg.csv",
    params:
        lmee_code=LMEE_CODE,
        solver=config["simulation"]["solver"],
        step=SIM_STEP,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/simulate/fitted_g{{angle}}deg.log",
    resources:
        mem_mb=500,
        runtime=10,
    script:
        "../scripts/simulate.py"


rule appendix:
    input:
        params=config["params"],
    output:
        fig=report(f"{R}/appendix.png", caption="../report/appendix.rst", category="3. Appendix check"),
        table=f"{R}/appendix.csv",
    params:
        lmee_code=LMEE_CODE,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/appendix.log",
    script:
        "../scripts/appendix.py"
