# The summary page of the campaign (its text also heads the HTML report).


rule summary:
    input:
        endpoints=f"{R}/endpoints.json",
    output:
        summary=report(f"{R}/summary.md", caption="../report/summary.rst", category="0. Summary"),
    params:
        config=_validated,
    conda:
        "../envs/lmee.yaml"
    log:
        f"{R}/logs/summary.log",
    script:
        "../scripts/summary.py"
