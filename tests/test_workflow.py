"""The Snakemake workflow: dry run, lint, config validation, a reduced campaign end to end,
reruns, the HTML report, reanalysis of archives through a non-local executor."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import SESSION_DIR
from runs import assert_is_figure

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]
# Snakemake keeps its metadata and locks in its working directory's .snakemake/: the tests give
# it one of their own (the workflow and the profiles are still the checkout's), so the suite
# never touches the checkout's .snakemake/ and a finished campaign there stays as it was.
WORKDIR = SESSION_DIR / "snakemake"
WORKDIR.mkdir(exist_ok=True)


def smk(*args, check=True, timeout=600, workdir=WORKDIR):
    p = subprocess.run([*SNAKEMAKE, "--directory", str(workdir), *args], cwd=REPO, capture_output=True, text=True,
                       timeout=timeout, stdin=subprocess.DEVNULL)
    if check and p.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}")
    return p


def write_config(path: Path, **cfg) -> Path:
    path.write_text(yaml.safe_dump(cfg))
    return path


def jobs_of(dry_run_output: str) -> dict:
    out, on = {}, False
    for line in dry_run_output.splitlines():
        if line.startswith("job ") and "count" in line:
            on = True
            continue
        if on:
            parts = line.split()
            if len(parts) == 2 and parts[1].isdigit():
                if parts[0] == "total":
                    break
                out[parts[0]] = int(parts[1])
    return out


def test_dry_run_of_the_paper_campaign():
    """The paper campaign (config/config.yaml) as a fresh checkout sees it: every job planned."""
    fresh = SESSION_DIR / "fresh-checkout"
    fresh.mkdir(exist_ok=True)
    p = smk("-n", "--profile", "workflow/profiles/default", "--configfile", "config/config.yaml", workdir=fresh)
    assert "This was a dry-run" in p.stdout
    assert jobs_of(p.stdout) == {"acquire": 5, "extract": 5, "truth": 5, "simulate": 5, "simulate_fitted": 5,
                                 "contact_sheet": 5, "appendix": 1, "sensitivity": 1, "accuracy": 1, "compare": 1,
                                 "identify": 1, "figures": 1, "summary": 1, "all": 1}


@pytest.mark.slow          # ~10 s of Snakemake's linter: make test, not test-fast
def test_the_workflow_passes_snakemakes_lint():
    fresh = SESSION_DIR / "fresh-checkout"
    fresh.mkdir(exist_ok=True)
    smk("--lint", "--configfile", "config/config.yaml", workdir=fresh)


def test_a_broken_config_fails_before_any_job_naming_the_key(tmp_path):
    """Through Snakemake once (it stops before any job, naming the key, and writes nothing);
    every other case through the same validation (lmee.campaign.validate_campaign, which
    common.smk calls first)."""
    from lmee.campaign import validate_campaign
    from lmee.errors import ConfigError

    cfg = write_config(tmp_path / "bad.yaml", campaign="broken", results=str(tmp_path / "results"),
                       grasp_angles_deg=[2.4, "x"])
    p = smk("--profile", "workflow/profiles/default", "--configfile", str(cfg), check=False)
    assert p.returncode != 0 and "lmee workflow: config: key grasp_angles_deg[1]: 'x' is not of type 'number'" \
        in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "results").exists() and "rule " not in p.stdout
    for bad, key in (({"vision": {"treshold": 100}}, "'vision.treshold'"),
                     ({"frame_every_steps": 0}, "key frame_every_steps"),
                     ({"claim": {"end_point_mm": -1}}, "key claim.end_point_mm"),
                     ({"analysis": False, "archive": {"runs": [str(tmp_path / "*.mcap")]}}, "key analysis")):
        with pytest.raises(ConfigError, match=re.escape(key)):
            validate_campaign({"campaign": "broken", **bad}, REPO / "workflow" / "schemas" / "config.schema.yaml")


# The reduced campaign the workflow tests share. Its twin has a hand of its own, not
# config/hand.yaml's (L 81.99 mm): identification starts from hand.yaml and must move to it.
TWIN_L_MM = 83.5
# (`params` named absolutely: the copy of the workflow in the code-change test sees the same inputs)
CAMPAIGN = dict(params=str(REPO / "config" / "hand.yaml"), rig="sim", grasp_angles_deg=[2.4, 7.2], repetitions=1, protocol_step_deg=1.0, frame_every_steps=1,
                rig_set={"sim.speed": 50, "can.channel": "lmee-wf-test", "sim.seed": 3,
                         "sim.twin_hand": f"{{L_mm: {TWIN_L_MM}}}"},
                identify={"bootstrap": 4}, sensitivity={"points": 5})


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("wf")
    cfg = write_config(d / "ci.yaml", campaign="ci", results=str(d / "results"), **CAMPAIGN)
    # from an empty results folder, the report made in the same invocation (as `make reproduce`):
    # the first report a lab sees (test_html_report reads it)
    smk("--profile", "workflow/profiles/default", "--configfile", str(cfg), "--report",
        str(d / "results" / "ci" / "report.html"), "--report-after-run")
    return cfg, d / "results" / "ci"


@pytest.mark.slow
def test_reduced_campaign_outputs(campaign):
    _, out = campaign
    doc = json.loads((out / "endpoints.json").read_text())
    claim = doc["claim"]
    assert doc["provenance"]["rig"] == "sim" and doc["provenance"]["simulated"] is True
    # the claim's numbers, recomputed here by hand from the end points in the same file
    ends = pd.DataFrame(doc["ends"])
    manip = ends[[(o, c) in {(2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3)}
                  for o, c in zip(ends["op"], ends["cycle"])]]
    assert len(manip) == 7 * 2
    assert claim["mean_abs_x_mm"] == pytest.approx(float(np.mean(np.abs(manip["exp_x_mm"]))), abs=1e-12)
    spread = max(float(np.ptp(g.groupby("grasp_angle_deg")["exp_x_mm"].mean())) for _, g in manip.groupby(["op", "cycle"]))
    assert claim["spread_mm"] == pytest.approx(spread, abs=1e-12)
    assert claim["end_point_mm"] == 28.0 and claim["statement"].startswith("the manipulation end points agree at "
                                                                           "about ±28 mm")
    # the twin's longer fingers carry the end points further out than hand.yaml's 28 mm, the
    # same at both grasp angles; still within the claim's "about" (1 mm): it holds
    assert 28.1 < claim["mean_abs_x_mm"] < 29.0 and claim["spread_mm"] < 0.1 and claim["tolerance_mm"] == 1.0
    assert claim["holds"] is True
    md = (out / "endpoints.md").read_text()
    assert "SIMULATED" in md and doc["provenance"]["config_hash"] in md
    # the paper's five claims judged (claims.json), the end points' verdict one row of them
    claims = json.loads((out / "claims.json").read_text())
    assert claims["provenance"] == doc["provenance"]
    rows = {c["number"]: c for c in claims["claims"]}
    assert sorted(rows) == [1, 2, 3, 4, 5]
    assert {c["verdict"] for c in rows.values()} <= {"holds", "does not hold", "cannot be judged"}
    assert rows[4]["verdict"] == "holds" and rows[4]["reason"] == claim["reason"]
    assert rows[4]["experiment"]["mean_abs_x_mm"] == claim["mean_abs_x_mm"]
    assert rows[1]["data"]["runs"] == ["g2.4deg_r1", "g7.2deg_r1"]
    summary = (out / "summary.md").read_text()
    assert "## The paper's claims, judged from these data" in summary
    for c in rows.values():
        assert c["reason"].replace("|", "\\|") in summary
    # path differences: every operation of both runs has frames; one row recomputed here
    comp = pd.read_csv(out / "comparison.csv")
    assert set(comp["run"]) == {"g2.4deg_r1", "g7.2deg_r1"} and len(comp) == 2 * 10
    assert (comp["frames"] > 0).all() and comp.filter(like="rms_").notna().all().all()
    assert (comp["force_max_N"] > 0).all() and (comp["force_max_N"] >= comp["force_mean_N"]).all()
    poses = pd.read_csv(out / "poses" / "g7.2deg_r1.csv")
    sim = pd.read_csv(out / "sim" / "g7.2deg.csv")
    e = poses[poses["ok"] & (poses["op"] == 1)]
    s1 = sim[sim["op"] == 1]
    j = np.argmin(np.hypot(e["theta_r_deg"].to_numpy()[:, None] - s1["theta_r_deg"].to_numpy()[None],
                           e["theta_l_deg"].to_numpy()[:, None] - s1["theta_l_deg"].to_numpy()[None]), axis=1)
    dy = s1["y_mm"].to_numpy()[j] - e["y_mm"].to_numpy()
    row = comp[(comp["run"] == "g7.2deg_r1") & (comp["op"] == 1)].iloc[0]
    assert row["rms_y_mm"] == pytest.approx(float(np.sqrt(np.mean(dy ** 2))), abs=1e-7)     # (8 decimals)
    assert row["max_y_mm"] > 0.3                          # the twin sinks further than LMEE while grasping
    # extraction against the twin's truth: the README's ≤ 0.006 mm, ≤ 0.015 deg, with room
    acc = pd.read_csv(out / "accuracy.csv")
    assert len(acc) == 2 and (acc[["max_x_mm", "max_y_mm"]] < 0.02).all().all(), acc
    assert (acc["max_theta_obj_deg"] < 0.05).all(), acc
    for f in ("fig8.png", "fig9.png", "appendix.png", "tornado.png"):
        assert_is_figure(out / f)
    pdf = (out / "fig8.pdf").read_bytes()
    assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF") and b"/Type /Page" in pdf
    summary = (out / "summary.md").read_text()
    assert "SIMULATED" in summary
    assert "No run was suspended" in summary
    # whether the claim survives the fitted hand's uncertainty follows from the numbers stated
    import re
    m = re.search(r"the LMEE end point is ([0-9.]+) ± ([0-9.]+) mm .*the claim \*\*(survives|does not survive)\*\*",
                  summary)
    assert m, summary
    e, delta = float(m[1]), float(m[2])
    assert (m[3] == "survives") == (abs(e - 28.0) + delta <= 1.0), m[0]
    assert e == pytest.approx(claim["mean_abs_x_mm"], abs=0.5)        # the fitted hand's, near the measured
    fit = json.loads((out / "fit.json").read_text())
    assert set(fit["fit"]["estimate"]) == {"hand.L_mm", "hand.d_fi_mm"}
    for run in fit["fit"]["residual_rms"]:                   # each run's residual and own fit are shown
        assert f"| {run} | " in summary
    # identification started from hand.yaml and moved to the twin's fingers (within the
    # model error's bias the README reports, +0.2 mm)
    assert fit["configured"]["hand.L_mm"] == pytest.approx(81.99)
    L = fit["fit"]["estimate"]["hand.L_mm"]
    assert abs(L - TWIN_L_MM) < 0.6 and abs(L - 81.99) > 0.9, fit["fit"]["estimate"]
    lo, hi = fit["fit"]["ci"]["hand.L_mm"]
    assert lo < L < hi
    sens = pd.read_csv(out / "sensitivity.csv").set_index("key")
    assert set(sens.index) == {"hand.L_mm", "hand.d_fi_mm", "hand.W_fi_mm", "hand.a_mm"}
    # the end point's slope in L, checked against two direct simulations of the campaign's angles
    from lmee.analysis.identify import end_point_metrics
    from lmee.model.params import load_params, with_overrides
    base = load_params()
    m0, _ = end_point_metrics(base, (2.4, 7.2), 1.0)
    m1, _ = end_point_metrics(with_overrides(base, {"hand.L_mm": base.hand.L_mm + 1}), (2.4, 7.2), 1.0)
    slope = sens.loc["hand.L_mm", "d_mean_abs_x_per_unit"]
    assert 0.25 < slope < 0.45 and slope == pytest.approx(m1 - m0, rel=0.1), (slope, m1 - m0)
    # every table opens with a plain pandas.read_csv; each folder's descriptor validates and
    # says where its tables came from
    from frictionless import validate
    for folder in (out, out / "poses", out / "sim", out / "sim" / "fitted", out / "truth"):
        for f in folder.glob("*.csv"):
            assert len(pd.read_csv(f)) > 0, f
        report = validate(str(folder / "datapackage.json"))
        assert report.valid, (folder, report.flatten(["type", "note"]))
    from lmee.tables import table_info
    info = table_info(out / "poses" / "g2.4deg_r1.csv")
    assert info["provenance"]["simulated"] is True and info["run"]["grasp_angle_deg"] == 2.4
    assert info["run"]["protocol_step_deg"] == 1.0 and info["provenance"]["source_run"].endswith("g2.4deg_r1.mcap")


@pytest.mark.slow
def test_rerun_does_nothing_and_a_vision_change_never_reacquires(campaign, tmp_path):
    cfg, _ = campaign
    p = smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(cfg))
    assert "Nothing to be done" in p.stdout
    changed = yaml.safe_load(cfg.read_text())
    changed["vision"] = {"threshold": 120}
    c2 = write_config(tmp_path / "vision.yaml", **changed)
    jobs = jobs_of(smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(c2)).stdout)
    assert "acquire" not in jobs and "simulate" not in jobs
    assert {"extract", "compare", "figures", "summary", "identify"} <= set(jobs)
    assert "sensitivity" not in jobs              # depends on the parameters only


@pytest.mark.slow
def test_a_recording_campaign_plans_the_runs_and_nothing_after_them(campaign, tmp_path):
    """analysis: false (a campaign recorded now, reanalysed later): only acquire jobs, and for
    a finished campaign nothing at all."""
    cfg, _ = campaign
    rec = yaml.safe_load(cfg.read_text())
    rec.update(analysis=False, grasp_angles_deg=[2.4, 4.8, 7.2])
    jobs = jobs_of(smk("-n", "--profile", "workflow/profiles/default", "--configfile",
                       str(write_config(tmp_path / "rec.yaml", **rec))).stdout)
    assert jobs == {"acquire": 1, "all": 1}


@pytest.mark.slow
def test_a_change_of_lmee_code_reruns_the_analysis_never_the_acquisition(campaign, tmp_path):
    """Outputs say which lmee made them (a code fingerprint in the provenance line); after
    a change to lmee every analysis rule reruns, and no run is re-recorded. In a copy of the
    workflow with its metadata (mtimes kept), so the repository is untouched."""
    cfg, out = campaign
    from lmee.campaign import code_fingerprint

    assert f"(code {code_fingerprint(REPO / 'lmee')})" in (out / "summary.md").read_text()
    copy = tmp_path / "repo"
    copy.mkdir()
    for name in ("Snakefile", "workflow", "config", "lmee"):
        src = REPO / name
        (shutil.copytree(src, copy / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "conda*"))
         if src.is_dir() else shutil.copy2(src, copy / name))
    shutil.copytree(WORKDIR / ".snakemake", copy / ".snakemake", symlinks=True,
                    ignore=shutil.ignore_patterns("conda*", "locks"))

    def dry():
        p = subprocess.run([*SNAKEMAKE, "-n", "--profile", "workflow/profiles/default", "--configfile", str(cfg)],
                           cwd=copy, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
        assert p.returncode == 0, p.stderr[-3000:]
        return p.stdout

    assert "Nothing to be done" in dry()                       # the copy sees the same state
    with open(copy / "lmee" / "analysis" / "endpoints.py", "a") as f:
        f.write("\n# a change\n")
    jobs = jobs_of(dry())
    assert "acquire" not in jobs
    assert {"extract", "truth", "simulate", "compare", "figures", "identify", "summary"} <= set(jobs)


@pytest.mark.slow
def test_interrupted_campaign_resumes_with_only_the_missing_run(campaign, tmp_path):
    cfg, out = campaign
    more = yaml.safe_load(cfg.read_text())
    more["grasp_angles_deg"] = [2.4, 4.8, 7.2]
    c2 = write_config(tmp_path / "more.yaml", **more)
    jobs = jobs_of(smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(c2)).stdout)
    assert jobs.get("acquire") == 1 and jobs.get("simulate") == 1 and jobs.get("extract") == 1


@pytest.mark.slow
def test_html_report(campaign):
    """The report made with the campaign's first run (--report-after-run): its first page has
    the verdict and the claims, computed by that run (they were read when the Snakefile was
    parsed, before the run: only a second report had them)."""
    cfg, out = campaign
    report = out / "report.html"
    html = report.read_text()
    doc = json.loads((out / "endpoints.json").read_text())
    assert html.lstrip().lower().startswith("<!doctype html") and html.rstrip().endswith("</html>")
    assert "SIMULATED" in html and doc["provenance"]["config_hash"] in html
    assert "fig8.png" in html and "fig9.png" in html and "endpoints" in html
    # the first page states the verdict and its numbers, not only a pointer to the summary
    assert "Verdict: the claim holds" in html and f"{doc['claim']['mean_abs_x_mm']:.2f} mm" in html
    # ... and the table of the paper's five claims with their verdicts
    claims = json.loads((out / "claims.json").read_text())["claims"]
    assert "The paper's claims, judged from these data" in html
    for c in claims:                                 # (the page's text sits in the HTML as JSON)
        assert json.dumps(c["source"])[1:-1] in html and f"<strong>{c['verdict']}</strong>" in html
    goodness = json.loads((out / "fit.json").read_text())["fit"]["goodness"]    # and whether the fit explains the runs
    assert f"chi2/nu = {goodness['reduced']:.3g}" in html
    assert f"chi2/nu = {goodness['reduced']:.3g}" in (out / "summary.md").read_text()
    for run in ("g2.4deg_r1", "g7.2deg_r1"):                 # a contact sheet per run
        _is_figure_gray(out / "frames" / f"{run}.png")
        assert f"{run}.png" in html


def _is_figure_gray(path: Path) -> None:
    """A contact sheet: a PNG of camera frames (grey scenes with the annotation in colour)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 400, path
    assert len(np.unique(img[..., 0])) > 100, path                      # camera images, not a blank page


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


# Archive reanalysis: one recorded run of the campaign (ten analysis jobs), once locally as the
# reference that the cluster paths are compared with. What these tests are about is where the
# jobs run and that the outputs are the same, not the fit: it is of L alone, without bootstrap,
# its sensitivity at 5 points (the campaign's own analysis is tested in full above)
ARCHIVED = "g7.2deg_r1"
REANALYSIS = dict(identify={"params": ["hand.L_mm"], "bootstrap": 0}, sensitivity={"points": 5})


@pytest.fixture(scope="module")
def archive(campaign, tmp_path_factory):
    _, out = campaign
    d = tmp_path_factory.mktemp("archive")
    shutil.copy(out / "runs" / f"{ARCHIVED}.mcap", d / f"{ARCHIVED}.mcap")
    return d


@pytest.fixture(scope="module")
def local_reanalysis(archive, tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    cfg = write_config(d / "re.yaml", campaign="re", results=str(d), archive={"runs": [str(archive / "*.mcap")]},
                       **REANALYSIS)
    smk("--profile", "workflow/profiles/default", "--configfile", str(cfg))
    return d / "re"


REANALYSIS_OUTPUTS = ("endpoints.json", "claims.json", "comparison.csv", "endpoints.md", "summary.md", f"poses/{ARCHIVED}.csv")


def _timeless(d):                                           # fit.json says how long the fit took
    return {k: _timeless(v) for k, v in d.items() if k != "seconds"} if isinstance(d, dict) else d


def _same_outputs(a: Path, b: Path) -> None:
    """The same outputs byte for byte; when the two campaigns' configs differ (a query instead
    of a glob), up to their config hashes."""
    ha, hb = (json.loads((d / "endpoints.json").read_text())["provenance"]["config_hash"].encode() for d in (a, b))
    for name in REANALYSIS_OUTPUTS:
        assert (a / name).read_bytes().replace(ha, hb) == (b / name).read_bytes(), name
    assert _timeless(json.loads((a / "fit.json").read_text().replace(ha.decode(), hb.decode()))) == \
        _timeless(json.loads((b / "fit.json").read_text()))


@pytest.mark.slow
def test_an_archive_reanalysis_says_what_it_is(local_reanalysis):
    """The reanalysis of archived runs has its own verdict and says plainly that they come from
    a simulated rig (the run files' rig kind); from one grasp angle "whatever the grasp force"
    cannot be judged."""
    res = local_reanalysis
    doc = json.loads((res / "endpoints.json").read_text())
    assert doc["provenance"]["rig"] == "archive" and "holds" in doc["claim"]
    assert doc["provenance"]["archive_rigs"] == {"sim": 1}
    assert "data: archived runs of a SIMULATED rig" in (res / "endpoints.md").read_text()
    claims = {c["number"]: c for c in json.loads((res / "claims.json").read_text())["claims"]}
    assert sorted(claims) == [1, 2, 3, 4, 5] and claims[4]["verdict"] == "cannot be judged"
    assert claims[1]["data"]["runs"] == [ARCHIVED] and "claims, judged" in (res / "summary.md").read_text()
    assert not (res / "accuracy.csv").exists()


def _slurm_missing() -> str | None:
    """Why the SLURM test cannot run here (None: it can)."""
    if shutil.which("sinfo") is None or shutil.which("sacct") is None:
        return "no SLURM here (sinfo/sacct not found; ci/slurm-up.sh brings up a one-node cluster)"
    try:
        p = subprocess.run(["sinfo", "-h", "-o", "%a %t"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer within 20 s"
    if p.returncode != 0 or not any(line.split()[:1] == ["up"] for line in p.stdout.splitlines()):
        return f"sinfo shows no partition up: {(p.stdout + p.stderr).strip()[:200]}"
    try:
        import snakemake_executor_plugin_slurm  # noqa: F401
    except ImportError:
        return "snakemake-executor-plugin-slurm is not installed (pip install -e '.[cluster]')"
    return None


@pytest.mark.slow
@pytest.mark.slurm
def test_reanalysis_through_a_real_slurm_equals_the_local_one(archive, local_reanalysis, tmp_path):
    """The archive reanalysis through workflow/profiles/slurm on a real SLURM: every analysis
    job is a SLURM job that sacct shows COMPLETED, and the outputs equal the local run's; a
    corrupt archive file fails its own job in one line, the good one's completes. On CI
    (LMEE_REQUIRE_SLURM=1) a missing cluster fails instead of skipping. (One cluster executor
    test: the cluster-generic plugin's test of the corrupt file became this one's second part.)"""
    import re
    import time

    why = _slurm_missing()
    if why:
        if os.environ.get("LMEE_REQUIRE_SLURM"):
            pytest.fail(f"LMEE_REQUIRE_SLURM is set but {why}")
        pytest.skip(why)
    # the runs selected by a query of the run catalogue (lmee runs), frozen into the campaign's manifest
    from lmee.catalog import Catalog, run_files

    url = f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    Catalog(url).index(run_files([str(archive)]))
    cfg = write_config(tmp_path / "slurm.yaml", campaign="re", results=str(tmp_path / "slurm"),
                       archive={"query": [f"run_id={ARCHIVED}", "state=complete"], "catalog": url}, **REANALYSIS)
    t0 = time.perf_counter()
    # the shipped profile unchanged, but the first status check after 1 s, not 40 (a level of jobs here
    # takes 6-11 s and the plugin adds 10 s to the interval after a check that finds none finished)
    p = smk("--profile", "workflow/profiles/slurm", "--slurm-init-seconds-before-status-checks", "1",
            "--latency-wait", "5", "--configfile", str(cfg), timeout=600)
    secs = time.perf_counter() - t0
    log = p.stdout + p.stderr
    submitted = dict(re.findall(r"submitted with SLURM jobid (\d+) \(log: \S*/rule_(\w+)/", log))
    stats = jobs_of(log)
    # the seconds-long aggregations run here (localrule), every other analysis job on SLURM
    local = set(re.findall(r"^localrule (\w+):", log, re.M))
    assert local == {"all", "compare", "figures", "summary"}, local
    analysis = {rule: n for rule, n in stats.items() if rule not in local}
    assert analysis and sorted(submitted.values()) == sorted(r for r, n in analysis.items() for _ in range(n))
    q = subprocess.run(["sacct", "-n", "-X", "-P", "-j", ",".join(submitted), "-o", "JobID,State,Comment"],
                       capture_output=True, text=True, timeout=30, check=True)
    states = {line.split("|")[0]: line.split("|")[1:] for line in q.stdout.splitlines() if line}
    assert set(states) == set(submitted), q.stdout
    for jid, (state, comment) in states.items():
        assert state == "COMPLETED" and comment.startswith(f"rule_{submitted[jid]}"), (jid, state, comment)
    manifest = json.loads((tmp_path / "slurm" / "re" / "manifest.json").read_text())
    assert [Path(e["path"]).name for e in manifest["runs"]] == [f"{ARCHIVED}.mcap"] and manifest["runs"][0]["sha256"]
    _same_outputs(tmp_path / "slurm" / "re", local_reanalysis)
    print(f"reanalysis of 1 run through SLURM: {secs:.1f} s ({len(submitted)} SLURM jobs)")
    # a corrupt archive file beside the good one, through the same cluster executor (each job its
    # own SLURM job): it fails its own extract job in one line while the good one completes, and
    # nothing recorded is touched (the two extract jobs, not the analysis after them)
    both = tmp_path / "with-broken"
    both.mkdir()
    shutil.copy(archive / f"{ARCHIVED}.mcap", both / f"{ARCHIVED}.mcap")
    (both / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(3000))
    before = {f.name: _sha(f) for f in both.iterdir()}
    cfg = write_config(tmp_path / "broken.yaml", campaign="re", results=str(tmp_path / "slurm-broken"),
                       archive={"runs": [str(both / "*.mcap")]}, **REANALYSIS)
    res = tmp_path / "slurm-broken" / "re"
    p = smk("--profile", "workflow/profiles/slurm", "--slurm-init-seconds-before-status-checks", "1",
            "--latency-wait", "5", "--configfile", str(cfg), "--keep-going", str(res / "poses" / f"{ARCHIVED}.csv"),
            str(res / "poses" / "broken.csv"), check=False, timeout=600)
    assert p.returncode != 0                                         # the broken file's job failed ...
    assert (res / "poses" / f"{ARCHIVED}.csv").exists() and not (res / "poses" / "broken.csv").exists()
    log = (res / "logs" / "extract" / "broken.log").read_text()
    assert "broken.mcap" in log and "unreadable MCAP header" in log and "Traceback" not in log
    assert "rule acquire" not in p.stdout + p.stderr
    assert {f.name: _sha(f) for f in both.iterdir()} == before        # nothing recorded was touched
    # ... and the good one's poses are the local reanalysis's
    assert (res / "poses" / f"{ARCHIVED}.csv").read_bytes() == \
        (local_reanalysis / "poses" / f"{ARCHIVED}.csv").read_bytes()


@pytest.mark.slow
def test_the_finished_campaign_is_still_up_to_date(campaign):
    """After every other workflow test (reruns planned, reports, reanalyses of its runs, other
    campaigns in the same working directory), the campaign is still finished."""
    cfg, _ = campaign
    assert "Nothing to be done" in smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(cfg)).stdout


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_a_campaign_on_the_sim_lab_rig(tmp_path):
    """rig: sim-lab end to end: the drives over slcan in their own process (python-can's slcan
    backend on a pty), the camera an MJPEG stream read by the lab's mjpeg backend (a frame exposed
    after every move, by its X-Timestamp: ~65 ms a frame, so coarse steps). Run beside the rest
    of the suite's load, as any test. Against the same runs on the in-process
    sim rig (seed, twin, steps): the same joints in every frame, poses as close to the twin's
    truth; the bus traffic recorded; the claim judged as on sim. (Up to the claim and the
    extraction's accuracy: what comes after them — the fit, the figures, the report — is the
    same code on every rig, the reduced campaign's tests.)"""
    from hardware.rig import load_rig_config, run_protocol
    from lmee.runfile import RunReader
    from lmee.vision.extract import extract_poses

    rig_set = {"sim.speed": 50, "sim.seed": 11, "sim.bad_frame_rate": 0}
    cfg = write_config(tmp_path / "simlab.yaml", campaign="simlab", results=str(tmp_path / "results"), rig="sim-lab",
                       rig_set=rig_set, grasp_angles_deg=[2.4, 7.2], repetitions=1, protocol_step_deg=2.0,
                       frame_every_steps=2, identify={"bootstrap": 0}, sensitivity={"points": 3})
    out = tmp_path / "results" / "simlab"
    smk(*(str(out / f) for f in ("endpoints.json", "endpoints.md", "accuracy.csv")),        # (before --configfile,
        "--profile", "workflow/profiles/default", "--configfile", str(cfg))                # which takes several)
    doc = json.loads((out / "endpoints.json").read_text())
    assert doc["provenance"]["rig"] == "sim-lab" and doc["provenance"]["simulated"] is True
    assert doc["claim"]["holds"] and abs(doc["claim"]["mean_abs_x_mm"] - 28.0) < 1.0
    for g in (2.4, 7.2):
        run = f"g{g}deg_r1"
        r = RunReader(out / "runs" / f"{run}.mcap")
        counts = r.expected_counts()              # the summary's message counts per topic
        md = r.scan().metadata["rig"]
        assert md["can"]["interface"] == "slcan" and md["can"]["channel"].startswith("/dev/pts/")
        assert md["camera"]["backend"] == "mjpeg"
        assert md["camera"]["freshness"] == "exposure time stamp (X-Timestamp)"   # fresh by proof (item 9)
        assert counts["/can/frames"] > 4 * counts["/hand/joint_command"]     # the bus traffic, as on a lab
        sim_cfg = load_rig_config("sim", overrides={**rig_set, "sim.speed": 200, "camera.frame_every_steps": 2,
                                                    "can.channel": f"wf-simlab-{os.getpid()}-{g}"})
        sim = extract_poses(run_protocol(sim_cfg, tmp_path / f"sim-{run}.mcap", g, step_deg=2.0).path).table
        lab = pd.read_csv(out / "poses" / f"{run}.csv")
        cols = ["op", "cycle", "theta_r_deg", "theta_l_deg"]
        assert len(lab) == len(sim) > 50
        pd.testing.assert_frame_equal(lab[cols], sim[cols], check_dtype=False)
    acc = pd.read_csv(out / "accuracy.csv")                   # in-process sim: ~0.004 mm, 0.015 deg
    assert (acc[["max_x_mm", "max_y_mm"]] < 0.02).all().all() and (acc["max_theta_obj_deg"] < 0.05).all(), acc
    assert "SIMULATED" in (out / "endpoints.md").read_text()
